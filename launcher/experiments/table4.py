"""Table IV, the controllers compared: LS, PSO, CMPC and DMPC, their final RMS residual [µm]
and on-line CPU time per step [ms] beside the paper's."""
from __future__ import annotations

import numpy as np

from launcher import figures, paper
from launcher.experiments.cache import CaseRun, run_case
from launcher.experiments.study import (PAPER_SETTINGS, UM, ExperimentResult, Options,
                                        bvls_limit_m, paper_values)

PAPER_DMPC = f"DMPC, {PAPER_SETTINGS}"
PAPER_DMPC_LEVEL1 = "DMPC, paper's settings, level 1, exterior free"
#: the plants of the standard mismatch set (plant/mismatch.py) the table also runs on
MISMATCH_CASES = ("authority −10 %", "combined")

COLUMNS = ["method", "plant", "rms_um", "last50_mean_um", "plant_limit_um", "paper_rms_um",
           "max_abs_um", "cpu_ms", "paper_cpu_ms",
           "cpu_p99_ms", "parallel_path_ms", "iterations_mean", "cpu_measured_as"]


def step_cpu_ms(run: CaseRun) -> dict:
    """On-line CPU figures of an MPC run [ms]: ``median`` / ``p99`` of the step time
    measurement → command (the coordinator's clock, summary step_time_ms), and ``critical`` the
    median over steps of Σ_p max_i (agent solve time): the step time if the agents ran in
    parallel with a free bus (the in-process run executes them one after the other)."""
    st = run.summary["step_time_ms"]
    per_step: dict = {}
    for rec in run.iterations():
        solve = rec.get("solve_ms") or {}
        per_step[rec["k"]] = per_step.get(rec["k"], 0.0) + (max(solve.values()) if solve else 0.0)
    crit = float(np.median(list(per_step.values()))) if per_step else float("nan")
    return {"median": st["median"], "p99": st["p99"], "critical": crit}


def exp_table4(model, opt: Options) -> ExperimentResult:
    """Table IV: LS, PSO, CMPC, DMPC — residual and on-line CPU time per step."""
    cases = [("LS", opt.config(controller="ls")), ("PSO", opt.config(controller="pso")),
             ("CMPC", opt.config(controller="cmpc")), ("DMPC", opt.config()),
             (PAPER_DMPC, opt.paper_config()),
             (PAPER_DMPC_LEVEL1, opt.paper_config(level="1", exterior="free"))]
    from launcher.experiments.robustness import mismatch_options, plant_limits
    from plant.mismatch import STANDARD_MISMATCHES

    bvls = bvls_limit_m(model)
    cases = [(label, cfg, "nominal", bvls) for label, cfg in cases]
    for name in MISMATCH_CASES if opt.mismatch_cases is None else opt.mismatch_cases:
        mo = mismatch_options(STANDARD_MISMATCHES[name])
        limit = plant_limits(model, opt.config(**mo))[1]
        cases += [(m, opt.config(**kw, **mo), name, limit) for m, kw in
                  (("LS", dict(controller="ls")), ("PSO", dict(controller="pso")),
                   ("CMPC", dict(controller="cmpc")), ("DMPC", {}))]
    rows, curves = [], []
    for label, cfg, plant_name, limit in cases:
        run = run_case(model, opt, f"{label} on {plant_name}", cfg, tag="table4")
        paper_rms, paper_cpu = paper.TABLE4.get("DMPC" if label == PAPER_DMPC else label,
                                                (None, None))
        if cfg.controller in ("ls", "pso"):
            cpu, p99, crit = run.summary["online_cpu_ms"], None, None
            how = "one static solve (BVLS / PSO), computed once, applied as a step"
        else:
            c = step_cpu_ms(run)
            cpu, p99, crit = c["median"], c["p99"], c["critical"]
            how = f"median step time measurement → command ({run.summary['transport']})"
        rows.append({"method": label, "plant": plant_name, "rms_um": run.rms_um,
                     "last50_mean_um": run.tail_stats(50)[0],
                     "plant_limit_um": limit * UM, "paper_rms_um": paper_rms,
                     "max_abs_um": run.max_abs_um, "cpu_ms": cpu, "paper_cpu_ms": paper_cpu,
                     "cpu_p99_ms": p99, "parallel_path_ms": crit,
                     "iterations_mean": run.summary["iterations"]["mean"], "cpu_measured_as": how})
        if plant_name == "nominal" and label != PAPER_DMPC_LEVEL1:
            curves.append((label if label != PAPER_DMPC else "DMPC, paper's settings",
                           run.traj["t"], run.traj["rms_m"]))
    fig = figures.rms_curves_figure(curves, opt.out / "table4_rms.png",
                                    "RMS residual over time, LS / PSO / CMPC / DMPC (default; and with "
                                    "the paper's settings)",
                                    hlines=[("bounded LS static limit", bvls)], reference="CMPC")
    return ExperimentResult(
        "table4", "Controllers compared: residual and on-line CPU time", "Table IV",
        COLUMNS, rows,
        notes=[f"Final RMS after {opt.n_steps} steps (true plant displacement at the observation "
               "points). CPU time: LS / PSO — wall time of the one static solve (these methods "
               "have no per-step on-line work beyond it); CMPC / DMPC — median over steps of the "
               "coordinator's measurement → command time (summary `step_time_ms`), over the "
               f"{opt.transport} transport; `parallel_path_ms` is Σ over iterations of the "
               "slowest agent's solve time. CMPC and DMPC: the defaults of `launch.py run` (top "
               "level, exterior condensed, cooperative cost, 8 uneven held blocks over T = "
               "0.32 s, N = 32, the subspace combination stopped by its gap estimate). "
               f"DMPC, {PAPER_SETTINGS}: the paper's controller as its text describes it; the "
               "paper's value sits beside both DMPC rows. The paper's DMPC used level-1 models "
               "with the exterior free: the last row (not drawn). Rows on a "
               "perturbed plant (`plant` ≠ nominal, plant/mismatch.py, docs/model.md): LS and "
               "PSO computed on the nominal model and applied open loop to that plant, CMPC and "
               "DMPC (defaults) in closed loop with the nominal model; `plant_limit_um` that "
               "plant's static limit, `last50_mean_um` the mean of the last 50 steps."],
        figures=[fig], findings=findings(rows, bvls, opt.n_steps))


def findings(rows, bvls: float, n_steps: int) -> list:
    """``bvls``: the static limit [m]; ``n_steps``: the runs' length."""
    r = {row["method"]: row for row in rows if row["plant"] == "nominal"}
    return _nominal_findings(r, bvls, n_steps) + _mismatch_findings(rows)


def _mismatch_findings(rows) -> list:
    """Which of the paper's orderings appear on the perturbed plants, and by how much (on the
    last-50 mean: an open-loop step leaves the plate ringing, its last sample is a snapshot)."""
    out = []
    for name in dict.fromkeys(row["plant"] for row in rows if row["plant"] != "nominal"):
        r = {row["method"]: row["last50_mean_um"] for row in rows if row["plant"] == name}
        ranked = sorted(("LS", "PSO", "CMPC", "DMPC"), key=r.get)
        order = ranked[0] + "".join((" = " if abs(r[b] - r[a]) < 0.005 else " < ") + b
                                    for a, b in zip(ranked, ranked[1:]))
        gap = r["LS"] - max(r["CMPC"], r["DMPC"])
        out.append(
            f"On the plant '{name}' (static limit "
            f"{next(x['plant_limit_um'] for x in rows if x['plant'] == name):.2f} µm), last-50 "
            f"means: LS {r['LS']:.2f}, PSO {r['PSO']:.2f}, CMPC {r['CMPC']:.2f}, DMPC "
            f"{r['DMPC']:.2f} µm, ordering {order} (paper's: CMPC < DMPC < LS < PSO; '=' within "
            "0.005 µm: the top-level DMPC is the CMPC). "
            + (f"Both MPCs beat the open-loop LS by {gap:.2f} µm (paper "
               f"{paper.TABLE4['LS'][0] - paper.TABLE4['DMPC'][0]:.2f} µm)."
               if gap > 0 else
               f"The open-loop LS is {-gap:.2f} µm better than the worse MPC: the nominal "
               "command happens to suit this plant."))
    return out


def _nominal_findings(r: dict, bvls: float, n_steps: int) -> list:
    ls_gap = r["LS"]["rms_um"] - bvls * UM
    mpc_gap = max(r["CMPC"]["rms_um"], r["DMPC"]["rms_um"]) - bvls * UM
    methods = ("LS", "PSO", "CMPC", "DMPC")
    return [
        f"Residuals: ours LS {r['LS']['rms_um']:.1f}, PSO {r['PSO']['rms_um']:.1f}, "
        f"CMPC {r['CMPC']['rms_um']:.1f}, DMPC {r['DMPC']['rms_um']:.1f} µm (static limit "
        f"{bvls * UM:.1f} µm); paper {paper_values(paper.TABLE4[m][0] for m in methods)} µm. "
        f"In simulation the LS "
        f"command is computed on the plant's own model: its static residual is the limit "
        f"itself, and it ends {ls_gap:+.2f} µm from it only because the step command leaves the "
        f"lightly damped plate (ζ = 1.5 %) ringing after {n_steps} steps (see the figure); "
        f"the MPCs, which damp the motion, end {mpc_gap:+.2f} µm from it. The paper's LS is far worse "
        "than its MPCs because on the real structure an open-loop command computed from a model "
        "carries all the model's error, while the MPCs correct it with feedback. PSO stops "
        f"{r['PSO']['rms_um'] - bvls * UM:.1f} µm short of the limit (a 30-dimensional "
        "box-constrained search with 40 particles × 200 iterations)"
        + ("; as in the paper it is the worst of the four." if r["PSO"]["rms_um"] >= max(
            r[m]["rms_um"] for m in ("LS", "CMPC", "DMPC")) else "."),
        f"CPU time: CMPC median {r['CMPC']['cpu_ms']:.2f} ms vs DMPC {r['DMPC']['cpu_ms']:.2f} ms "
        f"per step (paper {paper_values(paper.TABLE4[m][1] for m in ('CMPC', 'DMPC'))} ms). "
        f"Our DMPC runs its 6 agents one after another in one "
        f"process, {r['DMPC']['iterations_mean']:.2f} iterations per step on average (with the "
        f"paper's settings {r[PAPER_DMPC]['iterations_mean']:.2f}, at "
        f"{r[PAPER_DMPC]['cpu_ms']:.2f} ms per step), so its step time is the sum of "
        f"≈ {6 * r['DMPC']['iterations_mean']:.0f} small solves; if the agents ran in parallel "
        f"the critical path would be {r['DMPC']['parallel_path_ms']:.2f} ms. The CMPC here is one 30-input box QP (a "
        "millisecond), not the paper's MATLAB solve, so the paper's 'DMPC is 5× faster than CMPC' "
        "does not appear at this problem size.",
    ]
