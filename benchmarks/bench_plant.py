"""Plant simulator benchmark (docs/design.md section 3; plant/newmark.py, plant/simulator.py).

Table 1, for the default paper mesh and a fine mesh (≥ 10 000 DOFs, from
``load_scenario("paper")`` with ``mesh.divisions`` replaced), median over
``--repeat`` repetitions (wall clock):
  factor ms    SuperLU factorisation of K̄ = K + c0 M + c1 C as the plant does
               it (`NewmarkIntegrator`: MMD on Kᵀ+K, symmetric mode, diagonal pivots)
  solve ms     one K̄ x = F̄ solve with that factorisation
  COLAMD …     fill, factorisation and solve of the same K̄ with scipy's default
               splu (COLAMD, partial pivoting), for comparison
  setup ms     whole `Plant(...)` construction (K̄, factorisation, RHS matrix)
  substep ms   one Newmark sub-step (one sparse product + one solve)
  Ts step ms   one `Plant.step` = one sampling period Ts incl. all sub-steps,
               median (and p90) over ``--steps`` steps with random commands

Table 2 (default mesh, ``--no-accuracy`` skips it): accuracy and cost per
sub-step count, for the dissipative (plant default) and paper rules. Input:
0 V, then 100 V on all actuators for 25 Ts, then 25 random commands in
[0, 150] V. Reference: the paper rule with 400 sub-steps per Ts and the
acceleration made consistent after every command jump (second order, its
own error ≈ 3e-5 of the peak). Error: max over the run of
|y_true − y_ref| at the observation points, relative to max |y_ref|.

    python benchmarks/bench_plant.py [--fine-divisions 34] [--repeat 5] [--steps 50] [--no-accuracy]

Prints the tables and writes nothing.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from launcher.summary import distribution  # noqa: E402
from plant.model import build_model  # noqa: E402
from plant.newmark import (  # noqa: E402
    PAPER,
    SETTINGS,
    SUPERLU_OPTIONS,
    NewmarkConstants,
    NewmarkIntegrator,
    effective_stiffness,
    setting_by_name,
)
from plant.scenario import MeshSpec, load_scenario  # noqa: E402
from plant.simulator import DEFAULT_SUBSTEPS, Plant  # noqa: E402


def median_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return distribution(times, ("median",), scale=1e3)["median"]


def paper_model(divisions: int | None):
    sc = load_scenario("paper")
    if divisions is not None:
        sc = dataclasses.replace(sc, mesh=MeshSpec(divisions=divisions))
    return build_model(sc)


def timing_row(label: str, model, repeat: int, steps: int, ts: float, substeps: int) -> dict:
    setting = setting_by_name("dissipative")
    consts = NewmarkConstants(setting.alpha, setting.delta, ts / substeps)
    kbar = effective_stiffness(model.M, model.C, model.K, consts)
    factor = median_ms(lambda: spla.splu(kbar, permc_spec="MMD_AT_PLUS_A", options=SUPERLU_OPTIONS), repeat)
    lu = spla.splu(kbar, permc_spec="MMD_AT_PLUS_A", options=SUPERLU_OPTIONS)
    colamd = median_ms(lambda: spla.splu(kbar), max(1, min(repeat, 3)))
    lu_colamd = spla.splu(kbar)
    b = np.random.default_rng(1).standard_normal(kbar.shape[0])
    solve = median_ms(lambda: lu.solve(b), 200)
    solve_colamd = median_ms(lambda: lu_colamd.solve(b), 200)
    setup = median_ms(lambda: Plant(model, ts=ts, substeps=substeps), repeat)

    integ = NewmarkIntegrator(model.M, model.C, model.K, ts / substeps, setting.alpha, setting.delta)
    n = model.n_dof
    rng = np.random.default_rng(0)
    x, v, a = rng.standard_normal((3, n)) * 1e-6
    f = model.D @ rng.uniform(0, 150, model.n_inputs)
    substep = median_ms(lambda: integ.step(x, v, a, f), max(50, 10 * repeat))

    plant = Plant(model, ts=ts, substeps=substeps, seed=0)
    commands = rng.uniform(0, 150, (steps, model.n_inputs))
    times = []
    for u in commands:
        t0 = time.perf_counter()
        plant.step(u)
        times.append(time.perf_counter() - t0)
    ts_ms = distribution(times, ("median", "p90"), scale=1e3)
    return {
        "mesh": label,
        "dofs": n,
        "fill": lu.L.nnz + lu.U.nnz,
        "factor": factor,
        "colamd": colamd,
        "solve": solve,
        "solve_colamd": solve_colamd,
        "fill_colamd": lu_colamd.L.nnz + lu_colamd.U.nnz,
        "setup": setup,
        "substep": substep,
        "ts_med": ts_ms["median"],
        "ts_p90": ts_ms["p90"],
    }


def accuracy_rows(model, ts: float, substep_list) -> list[dict]:
    rng = np.random.default_rng(0)
    m = model.n_inputs
    commands = [np.zeros(m)] + [np.full(m, 100.0)] * 25 + [rng.uniform(0, 150, m) for _ in range(25)]

    # reference: paper rule, 400 sub-steps, acceleration consistent after each jump
    ref_steps = 400
    integ = NewmarkIntegrator(model.M, model.C, model.K, ts / ref_steps, *PAPER)
    minv_d = spla.spsolve(model.M.tocsc(), model.D)
    n = model.n_dof
    x, v, a = np.zeros(n), np.zeros(n), np.zeros(n)
    u_old = np.zeros(m)
    ref = []
    for u in commands:
        a = a + minv_d @ (u - u_old)
        f = model.D @ u
        for _ in range(ref_steps):
            x, v, a = integ.step(x, v, a, f)
        u_old = u
        ref.append(x[model.obs_dofs])
    ref = np.array(ref)
    scale = np.max(np.abs(ref))

    rows = []
    for name in sorted(SETTINGS):                  # dissipative, paper
        for s in substep_list:
            plant = Plant(model, ts=ts, substeps=s, integrator=name, noise_sigma=0.0)
            t0 = time.perf_counter()
            y = np.array([plant.step(u).y_true for u in commands])
            elapsed = (time.perf_counter() - t0) / len(commands)
            rows.append({"rule": name, "substeps": s, "dt_ms": 1e3 * ts / s,
                         "err": float(np.max(np.abs(y - ref)) / scale), "step_ms": 1e3 * elapsed})
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fine-divisions", type=int, default=34, help="mesh divisions of the fine mesh (34: ≈ 10 600 DOFs)")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--steps", type=int, default=50, help="plant steps timed per mesh")
    p.add_argument("--ts", type=float, default=0.02)
    p.add_argument("--substeps", type=int, default=DEFAULT_SUBSTEPS)
    p.add_argument("--no-accuracy", action="store_true", help="skip the accuracy-vs-substeps table")
    args = p.parse_args()

    rows = []
    for label, div in (("paper (default)", None), (f"fine (divisions {args.fine_divisions})", args.fine_divisions)):
        model = paper_model(div)
        rows.append(timing_row(label, model, args.repeat, args.steps, args.ts, args.substeps))
        if div is None:
            default_model = model

    print(f"Plant timing: dissipative rule, Ts = {args.ts * 1e3:g} ms, {args.substeps} sub-steps "
          f"(Δt = {args.ts / args.substeps * 1e3:g} ms); medians over {args.repeat} (factor) / {args.steps} (Ts step)")
    head = (f"{'mesh':26s} {'DOFs':>6s} {'LU fill':>9s} {'factor ms':>10s} {'solve ms':>9s} "
            f"{'COLAMD fill':>11s} {'factor ms':>10s} {'solve ms':>9s} "
            f"{'setup ms':>9s} {'substep ms':>11s} {'Ts step ms':>11s} {'p90 ms':>8s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['mesh']:26s} {r['dofs']:6d} {r['fill']:9d} {r['factor']:10.1f} {r['solve']:9.3f} "
              f"{r['fill_colamd']:11d} {r['colamd']:10.1f} {r['solve_colamd']:9.3f} "
              f"{r['setup']:9.1f} {r['substep']:11.3f} {r['ts_med']:11.2f} {r['ts_p90']:8.2f}")

    if not args.no_accuracy:
        acc = accuracy_rows(default_model, args.ts, (5, 10, 20, 40))
        print()
        print(f"Accuracy vs sub-steps ({default_model.n_dof} DOFs, 51 Ts; error = max |y − y_ref| / max |y_ref|)")
        head = f"{'rule':12s} {'substeps':>8s} {'Δt ms':>7s} {'rel error':>10s} {'Ts step ms':>11s}"
        print(head)
        print("-" * len(head))
        for r in acc:
            print(f"{r['rule']:12s} {r['substeps']:8d} {r['dt_ms']:7.2f} {r['err']:10.2e} {r['step_ms']:11.2f}")


if __name__ == "__main__":
    main()
