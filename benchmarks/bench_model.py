"""Build-time benchmark of the reflector FE model (docs/design.md section 3).

For the default mesh and finer ones (≥ 10 000 DOFs) it times, best of
``--repeat`` runs (wall clock, seconds):
  mesh       hexagon_mesh
  elements   DKT stiffness + lumped mass of all elements
  assembly   global sparse assembly of K and M (one COO build each)
  build      build_model total (mesh, elements, 6 sector assemblies, clamp,
             actuators, observation points, Rayleigh fit by eigsh)
  static     G = Cobs K⁻¹ D (splu of K + m solves)
  bvls       bounded least squares on G
  factor     splu of K̄ = K + c0 M + c1 C (Newmark, paper α = ¼, δ = ½, Δt = Ts = 0.02 s),
             scipy defaults (COLAMD, partial pivoting)
  factor_sym the same with plant.statics.spd_factor (symmetric mode, no pivoting)
  solve      one K̄ x = F̄ solve with that factorization (the plant's per-step cost)

    python benchmarks/bench_model.py [--divisions 16 34 48] [--repeat 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from plant.dkt import assemble, dkt_stiffness, plate_mass  # noqa: E402
from plant.laminate import laminate_bending_stiffness  # noqa: E402
from plant.mesh import hexagon_mesh  # noqa: E402
from plant.model import build_model  # noqa: E402
from plant.newmark import PAPER, NewmarkConstants, effective_stiffness  # noqa: E402
from plant.scenario import MeshSpec, load_scenario  # noqa: E402
from plant.statics import bounded_least_squares, spd_factor, static_influence_matrix  # noqa: E402


def best_of(fn, repeat: int):
    """(best wall time [s], last result) of ``repeat`` calls."""
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench(divisions: int, repeat: int) -> dict:
    sc = dataclasses.replace(load_scenario("paper"), mesh=MeshSpec(divisions))
    lam = sc.laminate
    D = laminate_bending_stiffness(lam.angles_deg, lam.ply_thickness_m, lam.E1_pa, lam.E2_pa, lam.G12_pa, lam.nu12)
    t_mesh, mesh = best_of(lambda: hexagon_mesh(sc.geometry.apothem_m, divisions), repeat)
    xy = mesh.element_xy()
    h = lam.thickness_m
    t_el, (Ke, Me) = best_of(lambda: (dkt_stiffness(xy, D), plate_mass(xy, lam.density_kg_m3 * h,
                                                                        lam.density_kg_m3 * h**3 / 12)), repeat)
    t_asm, _ = best_of(lambda: (assemble(Ke, mesh.triangles, mesh.n_nodes), assemble(Me, mesh.triangles, mesh.n_nodes)),
                       repeat)
    t_build, model = best_of(lambda: build_model(sc), repeat)
    t_static, G = best_of(lambda: static_influence_matrix(model), repeat)
    t_bvls, res = best_of(lambda: bounded_least_squares(model, G), repeat)
    consts = NewmarkConstants.from_setting(PAPER, 0.02)
    Kbar = effective_stiffness(model.M, model.C, model.K, consts)
    t_fact, lu = best_of(lambda: spla.splu(sp.csc_matrix(Kbar)), repeat)
    t_fsym, _ = best_of(lambda: spd_factor(Kbar), repeat)
    rhs = np.asarray(model.D @ np.full(model.n_inputs, 100.0))
    t_solve, _ = best_of(lambda: lu.solve(rhs), max(repeat, 5))
    return {
        "divisions": divisions, "nodes": mesh.n_nodes, "elements": mesh.n_elements, "dofs": model.n_dof,
        "nnz_K": model.K.nnz, "mesh": t_mesh, "elements_t": t_el, "assembly": t_asm, "build": t_build,
        "static": t_static, "bvls": t_bvls, "factor": t_fact, "factor_sym": t_fsym, "solve": t_solve,
        "bvls_rms_um": res.residual_rms_m * 1e6, "uncontrolled_um": res.uncontrolled_rms_m * 1e6,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--divisions", type=int, nargs="+", default=[16, 34, 48])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    rows = [bench(n, args.repeat) for n in args.divisions]
    cols = [("divisions", "{}"), ("nodes", "{}"), ("elements", "{}"), ("dofs", "{}"), ("nnz_K", "{}"),
            ("mesh", "{:.4f}"), ("elements_t", "{:.3f}"), ("assembly", "{:.3f}"), ("build", "{:.3f}"),
            ("static", "{:.3f}"), ("bvls", "{:.3f}"), ("factor", "{:.3f}"), ("factor_sym", "{:.3f}"), ("solve", "{:.4f}"),
            ("bvls_rms_um", "{:.2f}"), ("uncontrolled_um", "{:.2f}")]
    head = ["divisions", "nodes", "elements", "DOFs", "nnz(K)", "mesh s", "elements s", "assembly s", "build s",
            "G s", "BVLS s", "splu(K̄) s", "sym splu(K̄) s", "solve s", "BVLS µm", "target µm"]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join("---:" for _ in head) + "|")
    for r in rows:
        print("| " + " | ".join(fmt.format(r[k]) for k, fmt in cols) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
