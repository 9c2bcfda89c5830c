"""Benchmark of the substructuring and prediction-model builds (docs/design.md section 4).

Times, for the paper scenario at the given mesh divisions: the multilevel
solve of K̄x = F̄ against a direct sparse solve (with the max relative
difference), and the build of all S agents' prediction models for each
(level, exterior, interaction) setting with one shared cache, plus one agent
alone (what one agent process pays). Results are printed and, with --out,
written as JSON.

    python benchmarks/bench_substructuring.py [--divisions 16 33] [--repeat 3] [--out FILE]

Dense BLAS on small matrices is very sensitive to thread oversubscription:
run with OPENBLAS_NUM_THREADS=1 on a loaded machine (as agent processes should).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.reduced_model import PredictionModelCache, build_prediction_model, build_prediction_models  # noqa: E402
from controllers.substructuring import DecompositionTree, MultilevelCondensation  # noqa: E402
from plant.model import build_model  # noqa: E402
from plant.scenario import load_scenario  # noqa: E402

SETTINGS = [("top", "condensed", "all"), (1, "condensed", "all"), (2, "condensed", "neighbors"),
            ("top", "condensed", "none"), (1, "free", "all"), (2, "free", "all")]


def _best(fn, repeat: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench(divisions: int, repeat: int) -> dict:
    sc = load_scenario("paper")
    sc = dataclasses.replace(sc, mesh=dataclasses.replace(sc.mesh, divisions=divisions))
    model = build_model(sc)
    tree = DecompositionTree.from_model(model)
    res = {"divisions": divisions, "n_dof": model.n_dof, "n_obs": model.n_obs, "n_inputs": model.n_inputs}

    # multilevel solve of K̄x = F̄ (Newmark α = 1/4, δ = 1/2, Δt = 2 ms), one factorisation
    c0, c1 = 1 / (0.25 * 2e-3 ** 2), 0.5 / (0.25 * 2e-3)
    g, b = model.rayleigh_gamma, model.rayleigh_beta
    Kb = [(K + c0 * M + c1 * (g * M + b * K)).tocsr() for K, M in zip(model.K_sub, model.M_sub)]
    F = model.D @ np.full(model.n_inputs, 70.0)
    t_setup, ml = _best(lambda: MultilevelCondensation(Kb, tree), repeat)
    t_solve, x = _best(lambda: ml.solve(F), repeat)
    Ksum = sum(Kb[1:], Kb[0]).tocsc()
    t_lu, lu = _best(lambda: spla.splu(Ksum), repeat)
    t_lus, x_ref = _best(lambda: lu.solve(F), repeat)
    res["multilevel_setup_ms"], res["multilevel_solve_ms"] = 1e3 * t_setup, 1e3 * t_solve
    res["direct_factor_ms"], res["direct_solve_ms"] = 1e3 * t_lu, 1e3 * t_lus
    res["multilevel_vs_direct_rel"] = float(np.abs(x - x_ref).max() / np.abs(x_ref).max())

    res["builds"] = []
    for level, exterior, interaction in SETTINGS:
        t_all, models = _best(lambda: build_prediction_models(model, tree, level, exterior, interaction), repeat)
        t_one, _ = _best(lambda: build_prediction_model(model, tree, 1, level, exterior, interaction,
                                                        cache=PredictionModelCache(model, tree)), repeat)
        res["builds"].append({"level": level, "exterior": exterior, "interaction": interaction,
                              "all_agents_ms": 1e3 * t_all, "one_agent_ms": 1e3 * t_one,
                              "n_retained": [m.n_retained for m in models.values()],
                              "n_inputs": [m.n_inputs for m in models.values()]})
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--divisions", type=int, nargs="+", default=[16, 33])
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    results = {"OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"), "cases": []}
    for d in a.divisions:
        r = bench(d, a.repeat)
        results["cases"].append(r)
        print(f"divisions {d}: n = {r['n_dof']}, r = {r['n_obs']}, m = {r['n_inputs']}")
        print(f"  multilevel K̄ solve: setup {r['multilevel_setup_ms']:.1f} ms, solve {r['multilevel_solve_ms']:.2f} ms"
              f" | direct splu {r['direct_factor_ms']:.1f} ms, solve {r['direct_solve_ms']:.2f} ms"
              f" | max rel diff {r['multilevel_vs_direct_rel']:.1e}")
        for bld in r["builds"]:
            print(f"  level {bld['level']!s:>3} {bld['exterior']:9} {bld['interaction']:9}: all agents "
                  f"{bld['all_agents_ms']:7.1f} ms, one agent {bld['one_agent_ms']:7.1f} ms, "
                  f"nr {min(bld['n_retained'])}-{max(bld['n_retained'])}, m_pred {min(bld['n_inputs'])}-{max(bld['n_inputs'])}")
    if a.out:
        a.out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
