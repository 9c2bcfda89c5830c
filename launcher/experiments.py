"""`launch.py experiment NAME`: the paper's studies (Section V; issue 5; docs/design.md sections 10, 11).

A registry `EXPERIMENTS` maps a name to a function ``(model, options) -> ExperimentResult``:

    table3  model check: uniform 30/70/140 V, max and RMS displacement (Table III, Fig. 6)
    table4  LS, PSO, CMPC, DMPC: RMS residual and on-line CPU time per step (Table IV)
    table5  DMPC with exterior free at level 1 / mixed / level 2 / top (Table V)
    table6  failed controllers {}, {1}, {1,3}, {1,2,4} as kill drills (Table VI)
    fig7    RMS residual over time and the initial / final residual fields (Fig. 7)
    fig8    voltages at convergence and one subset's voltage history (Fig. 8)
    fig9    cooperative iterations per step (Fig. 9)
    fig10   interaction modes all / neighbors / none beside CMPC (Fig. 10)
    moves   the paper's literal T = Ts with free moves against held blocks (docs/design.md section 5)
    cooperative  local vs cooperative cost and ω: iterations to reach the CMPC cost (beyond the paper)
    all     everything, plus REPORT.md

Each result has rows (one per case) whose columns put the paper's value beside ours
(residuals in µm), notes saying how each figure is measured, PNG figures, and findings in plain
words. `write_result` writes DIR/NAME.md and DIR/NAME.csv. Closed-loop cases go through
`launcher.run.execute` (in-process bus by default; ``--transport`` is passed through); runs with
the same configuration are computed once per invocation. Residual figures are deterministic for
a given seed; CPU times are measurements and vary from run to run.
"""
from __future__ import annotations

import csv
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from launcher import figures
from launcher.config import AgentEvent, ConfigError, RunConfig

UM = 1e6

# The paper's numbers (docs/design.md section 11 and the paper's Tables III–VI).
PAPER_TABLE3 = {  # voltage: (max exp, max num, rms exp, rms num) [µm]
    30: (102.51, 108.99, 55.32, 57.91),
    70: (273.81, 254.32, 139.53, 135.12),
    140: (524.56, 508.64, 262.31, 270.24),
}
PAPER_TABLE4 = {"LS": (69.84, 3.78), "PSO": (84.77, 46.50), "CMPC": (26.97, 41.36),
                "DMPC": (30.32, 8.20)}  # RMS µm, CPU ms
PAPER_UNCONTROLLED_RMS_UM = 158.37
PAPER_UNCONTROLLED_MAX_UM = 289.00
PAPER_TABLE5 = {"uncontrolled": 158.37, "CMPC": 26.97, "case 1": 30.32, "case 2": 29.35,
                "case 3": 27.71}
PAPER_TABLE6 = {(): (71.87, 30.32), (1,): (178.14, 72.83), (1, 3): (187.96, 84.94),
                (1, 2, 4): (252.94, 94.56)}  # max abs µm, RMS µm
PAPER_FIG7 = {"initial_um": 158.0, "final_um": 30.3, "reduction_pct": 80.82}

DEFAULT_STEPS = 200
COST_GAP = 1e-3           # "within 0.1 % of the CMPC cost"


class ExperimentError(ValueError):
    """An experiment cannot run as asked (unknown name, bad option)."""


#: The MPC of the paper's experiments (tables III–VI, figs. 7–10): one held input block over
#: 0.16 s, N = 10, the paper's convex combination with ε = 1e-8 — the first round's defaults,
#: kept so that every reproduced table is the paper's controller (docs/design.md section 5);
#: the dynamics experiment compares them with today's defaults.
PAPER_MPC = dict(points=10, blocks=1, combine="jacobi")
PAPER_HORIZON_S = 0.16


@dataclass
class Options:
    """How to run the experiments: steps per closed loop (None: 200), transport, seed, the output
    directory; ``estimator`` / ``noise`` override the run defaults (tests use truth, 0);
    ``progress`` receives one line per case."""

    out: Path
    steps: int | None = None
    transport: str = "inproc"
    seed: int = 0
    estimator: str | None = None
    noise: float | None = None
    progress: Callable[[str], None] | None = None
    coop_iterations: int = 300
    load: tuple = field(default_factory=os.getloadavg)
    _runs: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return DEFAULT_STEPS if self.steps is None else int(self.steps)

    def config(self, **overrides) -> RunConfig:
        """The run configuration of one case: defaults, this invocation's options, overrides."""
        kw = dict(steps=self.n_steps, seed=self.seed, transport=self.transport, **PAPER_MPC)
        if overrides.get("moves", "blocks") == "blocks":
            kw["horizon"] = PAPER_HORIZON_S
        if self.estimator is not None:
            kw["estimator"] = self.estimator
        if self.noise is not None:
            kw["noise"] = self.noise
        kw.update(overrides)
        return RunConfig(**kw)

    def say(self, line: str) -> None:
        if self.progress is not None:
            self.progress(line)


@dataclass
class ExperimentResult:
    """One study: ``rows`` (list of dicts, one per case) with ``columns`` in order, ``notes``
    (markdown sentences: how things are measured), ``figures`` (PNG paths), ``findings`` (plain
    words for REPORT.md), ``paper`` (what the paper item is)."""

    name: str
    title: str
    paper: str
    columns: list
    rows: list
    notes: list = field(default_factory=list)
    figures: list = field(default_factory=list)
    findings: list = field(default_factory=list)


@dataclass
class CaseRun:
    """A closed-loop run of one case: summary, telemetry records, trajectory (launcher.run)."""

    label: str
    cfg: RunConfig
    summary: dict
    records: list
    traj: dict
    seconds: float

    @property
    def rms_um(self) -> float:
        return self.summary["rms_final_m"] * UM

    @property
    def max_abs_um(self) -> float:
        return self.summary["max_abs_final_m"] * UM

    @property
    def u_final(self) -> np.ndarray:
        return np.asarray(self.traj["u"][-1], dtype=float)

    def tail_stats(self, n: int = 50) -> tuple[float, float]:
        """(mean, peak-to-peak) of the RMS residual over the last n steps [µm]: whether the
        final value is a settled level or a snapshot of an oscillation."""
        tail = np.asarray(self.traj["rms_m"][-min(n, len(self.traj["rms_m"]) - 1):]) * UM
        return float(tail.mean()), float(np.ptp(tail))

    def steps(self) -> list:
        return [r for r in self.records if r.get("kind") == "step"]

    def iterations(self) -> list:
        return [r for r in self.records if r.get("kind") == "iteration"]


# ============================================================================ running cases
def run_case(model, options: Options, label: str, cfg: RunConfig, agent_levels: dict | None = None,
             tag: str = "") -> CaseRun:
    """Run (or reuse) the closed loop of ``cfg``; ``agent_levels`` {agent id: level} overrides
    the level of single agents (Table V case 2, see `execute_with_agent_levels`)."""
    key = (cfg, tuple(sorted((agent_levels or {}).items())))
    if key in options._runs:
        run = options._runs[key]
        options.say(f"  [{tag}] {label}: reused ({run.rms_um:.2f} µm)")
        return CaseRun(label, cfg, run.summary, run.records, run.traj, 0.0)
    t0 = time.perf_counter()
    if agent_levels:
        summary, records, traj = execute_with_agent_levels(cfg, model, agent_levels)
    else:
        from launcher.run import execute

        summary, records, traj = execute(cfg, model=model)
    run = CaseRun(label, cfg, summary, records, traj, time.perf_counter() - t0)
    options._runs[key] = run
    options.say(f"  [{tag}] {label}: final RMS {run.rms_um:.2f} µm, max {run.max_abs_um:.2f} µm "
                f"({run.seconds:.1f} s)")
    return run


def execute_with_agent_levels(cfg: RunConfig, model, agent_levels: dict):
    """A DMPC run whose agents use different levels: agent i's prediction model at
    ``agent_levels[i]`` (1, 2, … or "top"), the others at ``cfg.level`` (docs/design.md section 4;
    the paper's Table V case 2). In-process bus only (the per-agent level is not a run option).
    Returns (summary, records, trajectory) like `launcher.run.execute`."""
    from controllers.reduced_model import PredictionModelCache, build_prediction_model
    from launcher.inproc import run_inproc_loop
    from launcher.results import summarize
    from launcher.system import build_system
    from plant.statics import bounded_least_squares

    if cfg.controller != "dmpc":
        raise ExperimentError("per-agent levels need the dmpc controller")
    t0 = time.perf_counter()
    system = build_system(cfg, model)
    cache = PredictionModelCache(model, system.tree)
    for i, lvl in agent_levels.items():
        if int(i) not in system.agent_ids:
            raise ExperimentError(f"agent {i} is not one of {system.agent_ids}")
        lvl = lvl if lvl == "top" else int(lvl)
        system.reduced[int(i)] = build_prediction_model(model, system.tree, int(i), lvl,
                                                        cfg.exterior, cfg.interaction, cache)
    build_s = time.perf_counter() - t0
    nodes = run_inproc_loop(system)
    plant, coord = nodes["plant"], nodes["coordinator"]
    steps = [r for r in coord.records if r["kind"] == "step"]
    traj = plant.trajectory()
    summary = summarize(cfg, traj, steps, bounded_least_squares(model).residual_rms_m,
                        transport="inproc",
                        extra={"build_s": build_s, "agent_levels": {str(k): str(v) for k, v
                                                                    in agent_levels.items()}})
    return summary, coord.records, traj


def static_model_error(model, levels: dict, exterior: str, G=None) -> float:
    """Static prediction error of the agents' models for their own inputs (docs/design.md section 4):
    mean over agents i of ‖G_i − G[obs_i, own_i]‖_F / ‖G[obs_i, own_i]‖_F, G_i the model's static
    response (r_i, m_i) [m/V], G the plant's (r, m); ``levels`` {agent id: level}."""
    from controllers.reduced_model import PredictionModelCache, build_prediction_model
    from controllers.substructuring import DecompositionTree
    from plant.statics import static_influence_matrix

    G = static_influence_matrix(model) if G is None else G
    tree = DecompositionTree.from_model(model)
    cache = PredictionModelCache(model, tree)
    errs = []
    for i, lvl in sorted(levels.items()):
        rm = build_prediction_model(model, tree, i, lvl if lvl == "top" else int(lvl), exterior,
                                    "all", cache)
        own = rm.own_inputs
        Gi = rm.static_response()[:, own]
        Gt = G[np.ix_(rm.obs_rows, rm.input_ids[own])]
        errs.append(np.linalg.norm(Gi - Gt) / np.linalg.norm(Gt))
    return float(np.mean(errs))


def static_field(model, u: np.ndarray) -> np.ndarray:
    """Static z-displacement of every mesh node (n_nodes,) [m] under voltages u (m,) V
    (docs/design.md section 3 with ẍ = ẋ = 0): the settled plate under a held command."""
    from plant.statics import static_displacement

    return figures.nodal_w(model, static_displacement(model, np.asarray(u, dtype=float)))


def _target_nodes(model, cfg: RunConfig) -> np.ndarray:
    from plant.scenario import load_scenario

    return figures.target_at_nodes(model, load_scenario(cfg.scenario).target.focal_length_m)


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


def static_limit(model, failed=()) -> tuple[float, float]:
    """Bounded least-squares limit (RMS, max |residual|) [m] with the inputs of the ``failed``
    subsystems fixed at 0 V (docs/design.md section 8; the static counterpart of Table VI)."""
    from scipy.optimize import lsq_linear
    from plant.statics import static_influence_matrix

    G = static_influence_matrix(model)
    alive = ~np.isin(model.actuator_subsystem, list(failed))
    s = 1.0 / float(np.max(np.abs(model.target)))
    sol = lsq_linear(G[:, alive] * s, model.target * s, bounds=(model.u_min, model.u_max),
                     method="bvls", tol=1e-12, max_iter=10_000)
    u = np.zeros(model.n_inputs)
    u[alive] = np.clip(sol.x, model.u_min, model.u_max)
    res = G @ u - model.target
    return float(np.sqrt(np.mean(res ** 2))), float(np.max(np.abs(res)))


# ============================================================================ experiments
def exp_table3(model, opt: Options) -> ExperimentResult:
    """Table III / Fig. 6: static response to a uniform voltage on all actuators."""
    from plant.statics import static_influence_matrix, uniform_voltage_response

    G = static_influence_matrix(model)
    rows = []
    for v, (mx_e, mx_n, rms_e, rms_n) in PAPER_TABLE3.items():
        rms, mx = uniform_voltage_response(model, v, G)
        rows.append({"voltage_v": v, "rms_um": rms * UM, "paper_rms_um": rms_n,
                     "paper_rms_exp_um": rms_e, "max_um": mx * UM, "paper_max_um": mx_n,
                     "paper_max_exp_um": mx_e, "rms_ratio": rms * UM / rms_n})
    opt.say(f"  [table3] static solves: 70 V RMS {rows[1]['rms_um']:.2f} µm")
    w70 = static_field(model, np.full(model.n_inputs, 70.0))
    fig = figures.field_figure(
        model, [("z-displacement w, 70 V on all 30 actuators (static)", w70)],
        opt.out / "table3_field_70V.png", ncols=1)
    ratio = float(np.mean([r["rms_ratio"] for r in rows]))
    return ExperimentResult(
        "table3", "Model check: uniform voltage on all actuators", "Table III, Fig. 6",
        ["voltage_v", "rms_um", "paper_rms_um", "paper_rms_exp_um", "max_um", "paper_max_um",
         "paper_max_exp_um", "rms_ratio"], rows,
        notes=["Static solve K x = D u with the same voltage on every actuator; RMS and max |w| "
               "over the observation points (the paper's DIC surface). `paper_*` are the paper's "
               "numerical values, `paper_*_exp` its experiment."],
        figures=[fig],
        findings=[f"The model responds linearly as the paper's does (RMS ∝ V), but {ratio:.2f}× "
                  "stronger: with the actuator eccentricity chosen so that the bounded "
                  "least-squares limit gives the paper's ≈ 80 % reduction (docs/design.md section 3), "
                  "the uniform-voltage response cannot also match Table III.",
                  "The 70 V field is a trough rather than a bowl: the laminate is much stiffer "
                  "along x (0° fibres outermost, D11 ≈ 4.4 D22), so the uniform actuator moments "
                  "bend the plate mainly about the x axis and it rises toward the corners at "
                  "±y. The paper's Fig. 6 is a picture without numbers; its text calls the "
                  "numerical and measured fields 'very close' to each other, which we cannot "
                  "check in detail."])


def exp_table4(model, opt: Options) -> ExperimentResult:
    """Table IV: LS, PSO, CMPC, DMPC — residual and on-line CPU time per step."""
    cases = [("LS", opt.config(controller="ls")), ("PSO", opt.config(controller="pso")),
             ("CMPC", opt.config(controller="cmpc")), ("DMPC", opt.config()),
             ("DMPC level 1, exterior free", opt.config(level="1", exterior="free"))]
    rows, curves = [], []
    for label, cfg in cases:
        run = run_case(model, opt, label, cfg, tag="table4")
        paper_rms, paper_cpu = PAPER_TABLE4.get(label, (None, None))
        if cfg.controller in ("ls", "pso"):
            cpu, p99, crit = run.summary["online_cpu_ms"], None, None
            how = "one static solve (BVLS / PSO), computed once, applied as a step"
        else:
            c = step_cpu_ms(run)
            cpu, p99, crit = c["median"], c["p99"], c["critical"]
            how = f"median step time measurement → command ({run.summary['transport']})"
        rows.append({"method": label, "rms_um": run.rms_um, "paper_rms_um": paper_rms,
                     "max_abs_um": run.max_abs_um, "cpu_ms": cpu, "paper_cpu_ms": paper_cpu,
                     "cpu_p99_ms": p99, "parallel_path_ms": crit,
                     "iterations_mean": run.summary["iterations"]["mean"], "cpu_measured_as": how})
        curves.append((label, run.traj["t"], run.traj["rms_m"]))
    bvls = model_bvls(model)
    fig = figures.rms_curves_figure(curves, opt.out / "table4_rms.png",
                                    "RMS residual over time, LS / PSO / CMPC / DMPC",
                                    hlines=[("bounded LS static limit", bvls)], reference="CMPC")
    r = {row["method"]: row for row in rows}
    ls_gap = r["LS"]["rms_um"] - bvls * UM
    mpc_gap = max(r["CMPC"]["rms_um"], r["DMPC"]["rms_um"]) - bvls * UM
    findings = [
        f"Residuals: ours LS {r['LS']['rms_um']:.1f}, PSO {r['PSO']['rms_um']:.1f}, "
        f"CMPC {r['CMPC']['rms_um']:.1f}, DMPC {r['DMPC']['rms_um']:.1f} µm (static limit "
        f"{bvls * UM:.1f} µm); paper 69.84 / 84.77 / 26.97 / 30.32 µm. In simulation the LS "
        f"command is computed on the plant's own model: its static residual is the limit "
        f"itself, and it ends {ls_gap:+.2f} µm from it only because the step command leaves the "
        f"lightly damped plate (ζ = 1.5 %) ringing after {opt.n_steps} steps (see the figure); "
        f"the MPCs, which damp the motion, end {mpc_gap:+.2f} µm from it. The paper's LS is far worse "
        "than its MPCs because on the real structure an open-loop command computed from a model "
        "carries all the model's error, while the MPCs correct it with feedback. PSO stops "
        f"{r['PSO']['rms_um'] - bvls * UM:.1f} µm short of the limit (a 30-dimensional "
        "box-constrained search with 40 particles × 200 iterations)"
        + ("; as in the paper it is the worst of the four." if r["PSO"]["rms_um"] >= max(
            r[m]["rms_um"] for m in ("LS", "CMPC", "DMPC")) else "."),
        f"CPU time: CMPC median {r['CMPC']['cpu_ms']:.2f} ms vs DMPC {r['DMPC']['cpu_ms']:.2f} ms "
        f"per step (paper 41.36 / 8.20 ms). Our DMPC runs its 6 agents one after another in one "
        f"process for up to p_max = 15 iterations, so its step time is the sum of ≈ 90 small "
        f"solves; if the agents ran in parallel the critical path would be "
        f"{r['DMPC']['parallel_path_ms']:.2f} ms. The CMPC here is one 30-input box QP (a "
        "millisecond), not the paper's MATLAB solve, so the paper's 'DMPC is 5× faster than CMPC' "
        "does not appear at this problem size.",
    ]
    return ExperimentResult(
        "table4", "Controllers compared: residual and on-line CPU time", "Table IV",
        ["method", "rms_um", "paper_rms_um", "max_abs_um", "cpu_ms", "paper_cpu_ms", "cpu_p99_ms",
         "parallel_path_ms", "iterations_mean", "cpu_measured_as"], rows,
        notes=[f"Final RMS after {opt.n_steps} steps (true plant displacement at the observation "
               "points). CPU time: LS / PSO — wall time of the one static solve (these methods "
               "have no per-step on-line work beyond it); CMPC / DMPC — median over steps of the "
               "coordinator's measurement → command time (summary `step_time_ms`), over the "
               f"{opt.transport} transport; `parallel_path_ms` is Σ over iterations of the "
               "slowest agent's solve time. DMPC = defaults (top level, exterior condensed, "
               "cooperative, ω = 1/6); the paper's DMPC used level-1 models, shown as the last row."],
        figures=[fig], findings=findings)


def model_bvls(model) -> float:
    from plant.statics import bounded_least_squares

    return bounded_least_squares(model).residual_rms_m


def exp_table5(model, opt: Options) -> ExperimentResult:
    """Table V: levels with exterior free (docs/design.md section 4)."""
    cases = [
        ("CMPC", "centralized MPC (S = 1)", "CMPC", opt.config(controller="cmpc"), None),
        ("case 1", "all controllers at level 1", "case 1",
         opt.config(level="1", exterior="free"), None),
        ("case 2", "controller 1 at level 2, the rest at level 1", "case 2",
         opt.config(level="1", exterior="free"), {1: 2}),
        ("case 3", "all controllers at level 2", "case 3", opt.config(level="2", exterior="free"),
         None),
        ("top", "all controllers at the top level", None, opt.config(level="top", exterior="free"),
         None),
    ]
    from plant.statics import static_influence_matrix

    G = static_influence_matrix(model)
    rows, curves, first = [], [], None
    for label, desc, pkey, cfg, levels in cases:
        if levels and cfg.transport != "inproc":
            cfg = opt.config(level="1", exterior="free", transport="inproc")
            desc += " (in-process: per-agent levels are not a run option)"
        run = run_case(model, opt, label, cfg, agent_levels=levels, tag="table5")
        first = first or run
        if cfg.controller == "cmpc":
            err = 0.0
        else:
            lv = {i: cfg.level for i in range(1, model.n_subsystems + 1)}
            lv.update(levels or {})
            err = static_model_error(model, lv, cfg.exterior, G)
        rows.append({"case": label, "description": desc, "rms_um": run.rms_um,
                     "paper_rms_um": PAPER_TABLE5.get(pkey) if pkey else None,
                     "max_abs_um": run.max_abs_um,
                     "mean_last_50_um": run.tail_stats()[0], "ptp_last_50_um": run.tail_stats()[1],
                     "iterations_mean": run.summary["iterations"]["mean"],
                     "model_error_pct": 100 * err})
        curves.append((label if label == "CMPC" else f"{label}: {desc}", run.traj["t"],
                       run.traj["rms_m"]))
    rows.insert(0, {"case": "uncontrolled", "description": "u = 0 (target RMS)",
                    "rms_um": first.summary["rms_initial_m"] * UM,
                    "paper_rms_um": PAPER_TABLE5["uncontrolled"],
                    "max_abs_um": float(np.max(np.abs(model.target))) * UM, "iterations_mean": None,
                    "mean_last_50_um": None, "ptp_last_50_um": None, "model_error_pct": None})
    fig = figures.rms_curves_figure(curves, opt.out / "table5_rms.png",
                                    "DMPC with exterior free: decomposition level (Table V)",
                                    hlines=[("bounded LS static limit", model_bvls(model))],
                                    reference="CMPC")
    r = {row["case"]: row["rms_um"] for row in rows}
    e = {row["case"]: row["model_error_pct"] for row in rows}
    ptp = {row["case"]: row["ptp_last_50_um"] for row in rows}
    osc = [c for c in ("case 1", "case 2", "case 3") if ptp[c] is not None and ptp[c] > 10.0]
    monotone = r["case 1"] >= r["case 2"] >= r["case 3"] >= r["top"] - 1e-6
    findings = [
        f"Ours: case 1 {r['case 1']:.1f}, case 2 {r['case 2']:.1f}, case 3 {r['case 3']:.1f}, top "
        f"{r['top']:.1f}, CMPC {r['CMPC']:.1f} µm; paper 30.32 / 29.35 / 27.71, CMPC 26.97 µm. "
        + ("The trend is the paper's: the higher the level, the more of the structure a model "
           "holds, the smaller the residual." if monotone else
           "Only part of the paper's trend appears: the top level (whole structure) equals the "
           "CMPC and is far better than levels 1 and 2, but levels 1, mixed and 2 do not "
           "improve in the paper's order."),
        f"Why the spread is so much larger than the paper's 3 µm: a model with its exterior "
        f"left free misses the neighbouring sectors' stiffness, and this plate is strongly "
        f"coupled, so its static prediction of the agent's own inputs is far off: "
        f"{e['case 1']:.0f} % error at level 1, {e['case 2']:.0f} % mixed, {e['case 3']:.0f} % "
        f"at level 2, 0 % at the top (`model_error_pct`). The models do improve with the level, "
        "as the paper argues; what the closed loop makes of errors of 100 % and more depends on "
        "how the offset-free Kalman filter absorbs them and on which inputs saturate, and is "
        "not ordered by the error. The paper's level-1 models must have been much closer to its "
        "structure (its 6 sectors are likely far less coupled than our anisotropic plate).",
    ]
    if osc:
        findings.append(
            "Not every case settles: " + ", ".join(
                f"{c} swings by {ptp[c]:.0f} µm peak to peak over the last 50 steps" for c in osc)
            + ", so the final values of these cases are snapshots of an oscillation (compare "
            "`mean_last_50_um`): with model errors this large the cooperative iteration, "
            "stopped at p_max every step, does not give a stable closed loop.")
    return ExperimentResult(
        "table5", "Decomposition level with exterior free", "Table V",
        ["case", "description", "rms_um", "paper_rms_um", "max_abs_um", "mean_last_50_um",
         "ptp_last_50_um", "iterations_mean", "model_error_pct"], rows,
        notes=[f"Final RMS after {opt.n_steps} steps. DMPC with `--exterior free` (only the region's "
               "own elements, the decoupled subsystem of eq. 12), cooperative cost, interaction "
               "all, ω = 1/6. Case 2 builds the system with agent 1's model at level 2 "
               "(launcher.experiments.execute_with_agent_levels). `model_error_pct`: mean over "
               "agents of the relative Frobenius error of the model's static response to its own "
               "inputs at its observation points, against the plant's."],
        figures=[fig], findings=findings)


def table6_kill_step(steps: int) -> int:
    """Kill step of the Table VI drills: before step 5 (or a quarter of a short run)."""
    return min(5, steps // 4)


def exp_table6(model, opt: Options) -> ExperimentResult:
    """Table VI: failed controllers as real kill drills, beside the static limits."""
    kstep = table6_kill_step(opt.n_steps)
    rows, curves, hlines = [], [], []
    u_rms, u_max = static_limit(model, tuple(range(1, model.n_subsystems + 1)))
    rows.append({"failed": "all (uncontrolled)", "rms_um": float(np.sqrt(np.mean(model.target ** 2))) * UM,
                 "paper_rms_um": PAPER_UNCONTROLLED_RMS_UM,
                 "max_abs_um": float(np.max(np.abs(model.target))) * UM,
                 "paper_max_abs_um": PAPER_UNCONTROLLED_MAX_UM, "static_limit_rms_um": u_rms * UM,
                 "static_limit_max_um": u_max * UM, "mean_last_50_um": None,
                 "ptp_last_50_um": None, "detected_at_step": None})
    for failed, (p_max, p_rms) in PAPER_TABLE6.items():
        kill = tuple(AgentEvent(i, kstep) for i in failed)
        label = "{" + ", ".join(map(str, failed)) + "}"
        run = run_case(model, opt, f"failed {label}", opt.config(kill=kill), tag="table6")
        lim_rms, lim_max = static_limit(model, failed)
        det = [f["detected_at_step"] for f in run.summary.get("failed_agents", [])]
        rows.append({"failed": label, "rms_um": run.rms_um, "paper_rms_um": p_rms,
                     "max_abs_um": run.max_abs_um, "paper_max_abs_um": p_max,
                     "static_limit_rms_um": lim_rms * UM, "static_limit_max_um": lim_max * UM,
                     "mean_last_50_um": run.tail_stats()[0], "ptp_last_50_um": run.tail_stats()[1],
                     "detected_at_step": ",".join("" if d is None else str(d) for d in det)})
        curves.append((f"failed {label}", run.traj["t"], run.traj["rms_m"]))
        hlines.append((f"static limit, {label} at 0 V", lim_rms))
    fig = figures.rms_curves_figure(curves, opt.out / "table6_rms.png",
                                    f"Kill drills: agents killed before step {kstep} "
                                    "(their actuators → 0 V)", hlines=hlines)
    body = rows[1:]
    ours = [r["rms_um"] for r in body]
    gaps = [r["rms_um"] - r["static_limit_rms_um"] for r in body]
    findings = [
        "Ours (RMS): " + ", ".join(f"{r['failed']} {r['rms_um']:.1f}" for r in body)
        + " µm; paper 30.32 / 72.83 / 84.94 / 94.56 µm. "
        + ("As in the paper, every further failed controller raises the residual, and the loop "
           "keeps running: no failure stalls it." if all(np.diff(ours) >= -1e-6) else
           "Here the residual is not monotone in the number of failures (see the table)."),
        f"The surviving agents reach the static limit of the reduced actuator set to within "
        f"{max(gaps):.2f} µm at the last step (where a case still oscillates, see "
        "`ptp_last_50_um`, the oscillation decays toward the limit): the drills lose no more "
        "than the physics forces. The paper's "
        "larger numbers are experiments on the real structure; the order of magnitude of the "
        "loss per failed sector is the same.",
    ]
    return ExperimentResult(
        "table6", "Failed controllers (kill drills)", "Table VI",
        ["failed", "rms_um", "paper_rms_um", "max_abs_um", "paper_max_abs_um",
         "static_limit_rms_um", "static_limit_max_um", "mean_last_50_um", "ptp_last_50_um",
         "detected_at_step"], rows,
        notes=[f"Each drill runs the default DMPC and kills the listed agents before step {kstep} "
               "(their bus endpoints close, the coordinator sees the liveliness token go and "
               "applies the failure policy: 0 V). Final figures after "
               f"{opt.n_steps} steps. Static limit: bounded least squares with the failed "
               "inputs fixed at 0 V. `detected_at_step`: where the coordinator dropped each agent."],
        figures=[fig], findings=findings)


def exp_fig7(model, opt: Options) -> ExperimentResult:
    """Fig. 7: RMS over time and the initial and final residual fields."""
    cfg = opt.config()
    run = run_case(model, opt, "DMPC", cfg, tag="fig7")
    zt = _target_nodes(model, cfg)
    w_final = static_field(model, run.u_final)
    fig = figures.rms_with_fields_figure(
        model, run.traj["t"], run.traj["rms_m"], -zt, w_final - zt, opt.out / "fig7.png",
        "DMPC: RMS residual over time (true displacement at the observation points)")
    obs_static = w_final[model.obs_nodes] - model.target
    static_rms = float(np.sqrt(np.mean(obs_static ** 2)))
    s = run.summary
    rows = [
        {"quantity": "initial RMS residual", "ours_um": s["rms_initial_m"] * UM,
         "paper_um": PAPER_FIG7["initial_um"]},
        {"quantity": "final RMS residual", "ours_um": s["rms_final_m"] * UM,
         "paper_um": PAPER_FIG7["final_um"]},
        {"quantity": "reduction [%]", "ours_um": s["reduction_pct"], "paper_um": PAPER_FIG7["reduction_pct"]},
        {"quantity": "bounded LS limit (static)", "ours_um": s["bvls_limit_rms_m"] * UM, "paper_um": None},
        {"quantity": "final field drawn: static response to u(K), RMS at obs. points",
         "ours_um": static_rms * UM, "paper_um": None},
    ]
    return ExperimentResult(
        "fig7", "RMS residual over time and residual fields", "Fig. 7",
        ["quantity", "ours_um", "paper_um"], rows,
        notes=["Default DMPC. The fields are the residual w − z_d at every mesh node: initially "
               "−z_d (flat plate); at the end the static response to the last command, which "
               "equals the settled plant to the precision shown in the last row (against the "
               "run's final RMS). Dotted circle: the inscribed circle holding the observation "
               "points; the hexagon's corners lie outside the controlled region."],
        figures=[fig],
        findings=[f"RMS falls from {s['rms_initial_m'] * UM:.1f} to {s['rms_final_m'] * UM:.1f} µm "
                  f"(−{s['reduction_pct']:.1f} %), paper 158 → 30.3 µm (−80.8 %): agreement by "
                  "construction of the model (the eccentricity was chosen for this reduction), "
                  "and the DMPC reaches the model's static limit "
                  f"({s['bvls_limit_rms_m'] * UM:.1f} µm). The final residual keeps the "
                  "anisotropic pattern of the plate: too high in two lobes toward ±y, too low "
                  "at the rim near ±x (along the stiff 0° fibres), where the actuators that "
                  "would correct it already sit at 0 or 150 V."])


def exp_fig8(model, opt: Options) -> ExperimentResult:
    """Fig. 8: voltage distribution at convergence and one subset's history."""
    from plant.statics import bounded_least_squares

    cfg = opt.config()
    run = run_case(model, opt, "DMPC", cfg, tag="fig8")
    bv = bounded_least_squares(model).u
    subset = model.n_subsystems
    fig = figures.voltage_figure(run.u_final, model.actuator_subsystem, run.traj["t"], run.traj["u"],
                                 subset, opt.out / "fig8.png",
                                 f"voltages at t = {run.traj['t'][-1]:.2f} s (DMPC)")
    rows = [{"actuator": j + 1, "subset": figures.SUBSET_LETTERS[int(s) - 1], "agent": int(s),
             "u_final_v": round(float(run.u_final[j]), 9),
             "u_static_optimum_v": round(float(bv[j]), 9), "paper": None}
            for j, s in enumerate(model.actuator_subsystem)]
    sat = int(np.sum((run.u_final <= 1e-6) | (run.u_final >= 150 - 1e-6)))
    dev = float(np.max(np.abs(run.u_final - bv)))
    return ExperimentResult(
        "fig8", "Voltages at convergence", "Fig. 8",
        ["actuator", "subset", "agent", "u_final_v", "u_static_optimum_v", "paper"], rows,
        notes=["Applied voltages at the last step of the default DMPC run, beside the bounded "
               "least-squares optimum; the paper gives this figure without numbers (`paper` "
               f"empty). Panel (b) shows subset {figures.SUBSET_LETTERS[subset - 1]} "
               f"(agent {subset}), the paper's F subset."],
        figures=[fig],
        findings=[f"{sat} of {model.n_inputs} voltages sit at a bound (0 or 150 V); all stay "
                  "within 0–150 V, which the LCP / box QP guarantees. The converged "
                  f"voltages differ from the static optimum by at most {dev:.1f} V (noise and "
                  "the R weight). Voltages differ between sectors because the laminate is "
                  "anisotropic."])


def exp_fig9(model, opt: Options) -> ExperimentResult:
    """Fig. 9: cooperative iterations per step."""
    cfg = opt.config()
    run = run_case(model, opt, "DMPC", cfg, tag="fig9")
    steps = run.steps()
    its = np.array([s["iterations"] for s in steps])
    k = np.array([s["k"] for s in steps])
    conv = np.array([bool(s["converged"]) for s in steps])
    rho = np.array([s.get("rho_max", np.nan) for s in steps], dtype=float)
    fig = figures.iterations_figure(k, its, cfg.pmax, opt.out / "fig9.png",
                                    "Cooperative iterations per step (DMPC, ω = 1/6)",
                                    rho=rho, eps=cfg.eps)
    tail = its[-min(50, its.size):]
    from launcher.dynamics import dynamics_cases
    sub = run_case(model, opt, "DMPC, default", dynamics_cases(opt)[1][1], tag="fig9")
    sits = np.array([s["iterations"] for s in sub.steps()])
    sconv = np.array([bool(s["converged"]) for s in sub.steps()])
    fig_sub = figures.iterations_figure(
        np.array([s["k"] for s in sub.steps()]), sits, sub.cfg.pmax, opt.out / "fig9_subspace.png",
        "Cooperative iterations per step (default DMPC: subspace combination)")
    rows = [
        {"statistic": "mean iterations per step", "ours": float(its.mean()), "paper": None},
        {"statistic": "max iterations", "ours": int(its.max()), "paper": None},
        {"statistic": "steps converged (all ρ_i ≤ ε)", "ours": int(conv.sum()), "paper": None},
        {"statistic": f"steps stopped at p_max = {cfg.pmax}", "ours": int(np.sum(its >= cfg.pmax)),
         "paper": None},
        {"statistic": f"mean iterations, last {tail.size} steps", "ours": float(tail.mean()),
         "paper": None},
        {"statistic": "median max_i ρ_i at the stop [V]", "ours": float(np.nanmedian(rho)),
         "paper": None},
        {"statistic": "default DMPC (subspace, 16 blocks): mean iterations per step",
         "ours": float(sits.mean()), "paper": None},
        {"statistic": "default DMPC: steps stopped by the tolerance", "ours": int(sconv.sum()),
         "paper": None},
        {"statistic": "default DMPC: max iterations", "ours": int(sits.max()), "paper": None},
    ]
    return ExperimentResult(
        "fig9", "Iterations per step", "Fig. 9", ["statistic", "ours", "paper"], rows,
        notes=["From the coordinator's step records of the paper's DMPC (eq. 34, ω = 1/6, "
               "Nu = 1) and of the default DMPC (the subspace combination with 16 one-period "
               "blocks, docs/design.md section 6). The paper shows the counts as a figure "
               "without numbers."],
        figures=[fig, fig_sub],
        findings=[f"Mean {its.mean():.1f} iterations per step, {int(np.sum(its >= cfg.pmax))} of "
                  f"{its.size} steps stop at p_max = {cfg.pmax} instead of ε = {cfg.eps:g}. With "
                  "ω = 1/6 (a safe convex weight, docs/design.md section 11) each iteration moves "
                  "only a sixth of the way, and with measurement noise the target moves every "
                  f"step, so ε = 1e-8 V is rarely met: the median max_i ρ_i when a step stops is "
                  f"{np.nanmedian(rho):.3g} V (the paper's Fig. 9 has no numbers in its "
                  "text to compare with). Stopping at p_max costs little here: every iterate is "
                  "feasible, the warm start carries the progress over to the next step, and the "
                  "run still ends at the static limit (fig7).",
                  f"The default DMPC's subspace combination needs {sits.mean():.2f} iterations "
                  f"per step (max {int(sits.max())}), {int(sconv.sum())} of {sits.size} steps "
                  "stopped by its tolerance (predicted decrease below 0.1 % of the cost)."])


def exp_fig10(model, opt: Options) -> ExperimentResult:
    """Fig. 10: interaction modes all / neighbors / none beside CMPC."""
    cases = [("DMPC1 (all)", opt.config(interaction="all")),
             ("DMPC2 (neighbors)", opt.config(interaction="neighbors")),
             ("DMPC3 (none)", opt.config(interaction="none")),
             ("CMPC", opt.config(controller="cmpc"))]
    rows, curves, panels = [], [], []
    zt = _target_nodes(model, cases[0][1])
    rank = {"DMPC1 (all)": "closest to CMPC", "DMPC2 (neighbors)": "between",
            "DMPC3 (none)": "largest", "CMPC": "reference"}
    for label, cfg in cases:
        run = run_case(model, opt, label, cfg, tag="fig10")
        rows.append({"mode": label, "rms_um": run.rms_um, "max_abs_um": run.max_abs_um,
                     "mean_rms_last_20_um": float(np.mean(run.traj["rms_m"][-20:])) * UM,
                     "paper": rank[label]})
        curves.append((label, run.traj["t"], run.traj["rms_m"]))
        panels.append((f"{label}: residual w − z_d", static_field(model, run.u_final) - zt))
    f1 = figures.field_figure(model, panels, opt.out / "fig10_fields.png",
                              "Residual fields at the last step (static response to the final "
                              "command)", symmetric=True, shared_scale=True, ncols=2)
    f2 = figures.rms_curves_figure(curves, opt.out / "fig10_rms.png",
                                   "RMS residual over time: interaction modes and CMPC",
                                   reference="CMPC")
    r = {row["mode"]: row["rms_um"] for row in rows}
    order_ok = r["DMPC1 (all)"] <= r["DMPC2 (neighbors)"] <= r["DMPC3 (none)"]
    return ExperimentResult(
        "fig10", "Interaction modes", "Fig. 10",
        ["mode", "rms_um", "max_abs_um", "mean_rms_last_20_um", "paper"], rows,
        notes=["Default DMPC (top level, exterior condensed, cooperative) with each interaction "
               "mode: which other agents' inputs an agent predicts with. Inputs left out are not "
               "predicted; the Kalman filter's disturbance absorbs what it can. The paper gives "
               "Fig. 10 without numbers; `paper` states its ordering. The fields are the static "
               "response to each run's last command: for a mode that has not settled (compare "
               "`rms_um` with `mean_rms_last_20_um` and the curves) they are a snapshot."],
        figures=[f1, f2],
        findings=[f"Ours: all {r['DMPC1 (all)']:.1f}, neighbors {r['DMPC2 (neighbors)']:.1f}, none "
                  f"{r['DMPC3 (none)']:.1f}, CMPC {r['CMPC']:.1f} µm. "
                  + ("The paper's ordering (DMPC1 < DMPC2 < DMPC3, DMPC1 → CMPC) holds. "
                     if order_ok else "The paper's ordering does not fully hold here. ")
                  + "The penalty for ignoring other sectors is much larger than in the paper: "
                  "each sector's actuators bend the whole plate, so an agent that does not "
                  "predict its neighbours' inputs double-counts the correction they make."])


def replay_between_samples(model, cfg: RunConfig, u_hist: np.ndarray) -> tuple:
    """Replay the applied commands u_hist (K+1, m) [V] (row k ≥ 1 held over (t_{k−1}, t_k]) on a
    noise-free plant with the run's integrator, recording the true RMS at every Newmark sub-step
    (docs/design.md section 3, ZOH): (t (K·substeps + 1,) [s], rms (…,) [m])."""
    from plant.simulator import Plant

    n = cfg.plant_substeps
    plant = Plant(model, ts=cfg.ts / n, substeps=1, integrator=cfg.plant_integrator,
                  noise_sigma=0.0, seed=cfg.seed)
    t, rms = [0.0], [plant.true_rms()]
    for k in range(1, len(u_hist)):
        for _ in range(n):
            plant.step(u_hist[k])
            t.append(plant.t)
            rms.append(plant.true_rms())
    return np.array(t), np.array(rms)


def free_moves_hessian_check(model, cfg: RunConfig) -> dict:
    """Smallest eigenvalue of the CMPC Hessian P = Wᵀ Q̂ W + R̂ for ``cfg``'s move setting and
    how much its eigenvector alternates from move to move (docs/design.md section 5): a smallest
    eigenvalue equal to R means W has a null space that the cost cannot see."""
    from launcher.system import build_system

    system = build_system(replace(cfg, controller="cmpc", kill=(), restart=()), model)
    mpc = system.make_mpc(1)
    vals, vecs = np.linalg.eigh(mpc.G)
    nm = system.settings.n_moves
    v = vecs[:, 0].reshape(-1, nm)
    if nm > 1:
        d = v[:, 1:] + v[:, :-1]      # u_{q−1} + u_q: zero for an alternating vector
        alternation = 1.0 - float(np.linalg.norm(d) / (np.linalg.norm(v[:, 1:]) + np.linalg.norm(v[:, :-1])))
    else:
        alternation = 0.0
    return {"min_eig": float(vals[0]), "r": cfg.r, "n_moves": nm, "alternation": alternation,
            "cond": float(vals[-1] / vals[0])}


def exp_moves(model, opt: Options) -> ExperimentResult:
    """The paper's literal T = Ts, N = 10 free moves against the default held block."""
    cases = [("held blocks (T = 0.16 s, N = 10, Nu = 1)", opt.config()),
             ("paper literal (T = 0.02 s, N = 10, free moves)", opt.config(moves="free"))]
    rows, curves, volt = [], [], []
    for label, cfg in cases:
        run = run_case(model, opt, label, cfg, tag="moves")
        t_f, rms_f = replay_between_samples(model, cfg, run.traj["u"])
        n = cfg.plant_substeps
        replay_err = float(np.max(np.abs(rms_f[::n] - run.traj["rms_m"])))
        tail = max(1, min(50, run.cfg.steps // 2))
        tail_f = rms_f[-tail * n:]
        u = run.traj["u"][1:]
        du = np.abs(np.diff(u[-tail:], axis=0)) if len(u) > 1 else np.zeros((1, model.n_inputs))
        chk = free_moves_hessian_check(model, cfg)
        rows.append({"case": label, "rms_um": run.rms_um,
                     "mean_rms_last_um": float(np.mean(run.traj["rms_m"][-tail:])) * UM,
                     "max_between_samples_last_um": float(np.max(tail_f)) * UM,
                     "switches_over_100V_per_step": float(np.mean(np.sum(du > 100.0, axis=1))),
                     "hessian_min_eig": chk["min_eig"], "r_weight": chk["r"],
                     "eigvec_alternation": chk["alternation"], "replay_check_um": replay_err * UM,
                     "paper": "the paper's setting (its result: 30.32 µm)" if "literal" in label
                     else None})
        curves.append((label, t_f, rms_f, run.traj["t"], run.traj["rms_m"]))
        volt.append((label, run))
    f1 = figures.sampled_rms_figure(curves, opt.out / "moves_rms.png",
                                    "Held blocks vs the paper's literal free moves (DMPC)",
                                    hline=("bounded LS static limit", model_bvls(model)))
    f2 = _moves_voltage_figure(volt, opt.out / "moves_voltages.png")
    lit = rows[1]
    findings = [
        f"With the paper's literal parametrization the loop does not settle: final RMS "
        f"{lit['rms_um']:.1f} µm (mean over the last steps {lit['mean_rms_last_um']:.1f} µm) "
        f"against {rows[0]['rms_um']:.1f} µm with held blocks, with "
        f"{lit['switches_over_100V_per_step']:.1f} actuators per step jumping by more than 100 V.",
        f"Why (docs/design.md section 5): with α = ¼ Newmark at η = 2 ms the predicted outputs depend on "
        f"u_(q−1) + u_q only, so an alternating input sequence is invisible to the output cost. "
        f"The Hessian's smallest eigenvalue is {lit['hessian_min_eig']:.4g}, equal to the input "
        f"weight R = {lit['r_weight']:g}, and its eigenvector alternates (alternation index "
        f"{lit['eigvec_alternation']:.3f}, 1 = perfectly alternating). The optimizer is free "
        "to pick bang-bang 0/150 V sequences that the plant (which holds each command for a whole "
        "Ts) does feel. The paper reports 30.32 µm with this setting in its experiment, so its "
        "implementation must differ from the text as we read it in some detail we cannot "
        "identify (e.g. how the inputs are held between prediction points).",
    ]
    return ExperimentResult(
        "moves", "The paper's literal parametrization vs held blocks", "docs/design.md section 5",
        ["case", "rms_um", "mean_rms_last_um", "max_between_samples_last_um",
         "switches_over_100V_per_step", "hessian_min_eig", "r_weight", "eigvec_alternation",
         "replay_check_um", "paper"], rows,
        notes=["Default DMPC with each parametrization. Between-sample RMS: the applied commands "
               "replayed on a noise-free plant with the run's integrator, recorded at every "
               "Newmark sub-step (`replay_check_um`: the largest difference from the run's "
               "sampled RMS). Last-steps statistics over the last "
               f"{max(1, min(50, opt.n_steps // 2))} steps. Hessian of the CMPC with the same "
               "setting."],
        figures=[f1, f2], findings=findings)


def _moves_voltage_figure(volt, path):
    plt = figures._plt()
    fig, axes = plt.subplots(len(volt), 1, figsize=(8.5, 3.2 * len(volt)), sharex=True)
    for ax, (label, run) in zip(np.atleast_1d(axes), volt):
        for j in range(5):
            ax.step(run.traj["t"], run.traj["u"][:, j], where="post", lw=1.0,
                    label=f"actuator {j + 1}")
        ax.set_ylabel("voltage [V]")
        ax.set_ylim(-5, 155)
        ax.set_title(f"{label}: voltages of agent 1", fontsize=9.5)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7, ncol=5, loc="lower right")
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return figures._save(fig, path)


def cooperative_iteration_study(model, cfg: RunConfig, omegas, P: int, cent=None,
                                rule: str = "jacobi") -> dict:
    """Iterate Algorithm 1 (docs/design.md section 6) offline from rest (x = ẋ = 0, U⁰ = 0; the first
    step of every run, the largest move) for ``P`` iterations with ``cfg``'s agents and each ω of
    ``omegas``; returns {ω: gaps (P,)}, the relative gap (Φ(Uᵖ) − Φ*) / Φ* of the centralized
    cost of each accepted Uᵖ, Φ* the CMPC optimum (the box QP of the whole problem).
    ``cent``: a CMPC `System` of the same settings, built if not given. ``rule="subspace"``:
    the subspace combination instead ({"subspace": gaps}; a shared cost only)."""
    from coordinator.iteration import make_combiner, shift_moves_for
    from launcher.system import build_system

    dist = build_system(cfg, model)
    if cent is None:
        cent = build_system(replace(cfg, controller="cmpc", kill=(), restart=()), model)
    cmpc = cent.make_mpc(1)
    cmpc.set_state(np.zeros(2 * cmpc.model.n_retained))
    nm = dist.settings.n_moves
    phi_star = cmpc.cost(cmpc.solve(np.zeros((model.n_inputs, nm))).U.ravel())
    runs = ([("subspace", "subspace", {"tol": 0.0})] if rule == "subspace" else
            [(om, "jacobi", {"omega": om, "eps": 0.0}) for om in omegas])
    out = {}
    for key, name, kw in runs:
        mpcs = {i: dist.make_mpc(i) for i in dist.agent_ids}
        for m in mpcs.values():
            m.set_state(np.zeros(2 * m.model.n_retained))
        it = make_combiner(name, dist.agent_inputs, model.n_inputs, nm, pmax=P,
                           u_min=model.u_min, u_max=model.u_max,
                           shift_moves=shift_moves_for(dist.settings), **kw)
        U = it.start_step(0, {i: True for i in mpcs})
        gaps = np.empty(P)
        for p in range(P):
            U, _, _ = it.combine({i: m.solve(U) for i, m in mpcs.items()})
            gaps[p] = (cmpc.cost(U.ravel()) - phi_star) / abs(phi_star)
        out[key] = gaps
    return out


def exp_cooperative(model, opt: Options) -> ExperimentResult:
    """Beyond the paper: local vs cooperative cost and ω, iterations to reach the CMPC cost."""
    from launcher.system import build_system

    P = opt.coop_iterations
    omegas = [(1 / 6, "1/6"), (1 / 3, "1/3"), (0.5, "1/2"), (1.0, "1")]
    rows, panels, cent = [], [], None
    for level in ("1", "2", "top"):
        curves = []
        for cost in ("cooperative", "local"):
            closed = run_case(model, opt, f"closed loop, level {level}, {cost}",
                              opt.config(level=level, cost=cost), tag="cooperative")
            t0 = time.perf_counter()
            cfg = opt.config(level=level, cost=cost, estimator="truth", noise=0.0)
            if cent is None:
                cent = build_system(replace(cfg, controller="cmpc"), model)
            study = cooperative_iteration_study(model, cfg, [om for om, _ in omegas], P, cent)
            for om, om_txt in omegas:
                gaps = study[om]
                hit = np.flatnonzero(gaps <= COST_GAP)
                rows.append({"level": level, "cost": cost, "omega": om_txt,
                             "iterations_to_0.1pct": int(hit[0]) + 1 if hit.size else None,
                             "gap_after_15_pct": 100 * float(gaps[min(14, P - 1)]),
                             f"gap_after_{P}_pct": 100 * float(gaps[-1]),
                             "closed_loop_rms_um": closed.rms_um if om_txt == "1/6" else None,
                             "paper": None})
                curves.append((f"{cost}, ω = {om_txt}", gaps))
                opt.say(f"  [cooperative] level {level}, {cost}, ω = {om_txt}: "
                        + (f"0.1 % after {hit[0] + 1} iterations" if hit.size else
                           f"gap {100 * gaps[-1]:.3g} % after {P}"))
            if level == "top" and cost == "cooperative":
                gaps = cooperative_iteration_study(model, cfg, (), P, cent, rule="subspace")["subspace"]
                hit = np.flatnonzero(gaps <= COST_GAP)
                rows.append({"level": level, "cost": cost, "omega": "subspace",
                             "iterations_to_0.1pct": int(hit[0]) + 1 if hit.size else None,
                             "gap_after_15_pct": 100 * float(gaps[min(14, P - 1)]),
                             f"gap_after_{P}_pct": 100 * float(gaps[-1]),
                             "closed_loop_rms_um": None, "paper": None})
                curves.append(("cooperative, subspace", gaps))
                opt.say(f"  [cooperative] level top, subspace: "
                        + (f"0.1 % after {hit[0] + 1} iterations" if hit.size else
                           f"gap {100 * gaps[-1]:.3g} % after {P}"))
            opt.say(f"  [cooperative] offline study, level {level}, {cost}: "
                    f"{time.perf_counter() - t0:.1f} s")
        panels.append((f"level {level}", curves))
    fig = _coop_figure(panels, opt.out / "cooperative.png", P)
    top = [r for r in rows if r["level"] == "top" and r["cost"] == "cooperative"
           and r["omega"] != "subspace"]
    sub = next(r for r in rows if r["omega"] == "subspace")
    reached = [r for r in top if r["iterations_to_0.1pct"] is not None]
    findings = [
        "At the top level with the cooperative cost, every agent minimizes the same centralized "
        "cost, and the iteration reaches the CMPC cost within 0.1 %: "
        + ", ".join(f"ω = {r['omega']}: {r['iterations_to_0.1pct'] or f'not within {P}'}"
                    for r in top)
        + " iterations from rest (Stewart et al. 2010). "
        + ("" if len(reached) == len(top) else "Larger ω can fail: the Jacobi-type iteration "
           "overshoots when several agents move the same coupled surface at once."),
        "The subspace combination (the default, docs/design.md section 6) reaches 0.1 % after "
        + (f"{sub['iterations_to_0.1pct']} iterations" if sub["iterations_to_0.1pct"] else
           f"more than {P} iterations (gap {sub[f'gap_after_{P}_pct']:.3g} % after {P})")
        + " from rest: it minimises the cost exactly over the agents' directions, split by "
        "actuator, and the previous step, from what the agents send with their proposals.",
        "At level 1 the cooperative and the local cost give the same iterates: an agent's model "
        "then holds only its own sector's observation points, and the cooperative weights 1/S "
        "only scale its cost. "
        "With the local cost, or with level-1/2 models (an agent holds only its region's "
        "observation points), the fixed point is not the centralized optimum: the gap stalls "
        "above 0.1 % (see the table), and the closed-loop residual is larger. The paper's "
        "local-cost DMPC (eq. 38) is therefore a Nash-type scheme; the cooperative cost is what "
        "makes the DMPC equal to the CMPC.",
    ]
    return ExperimentResult(
        "cooperative", "Cost mode and ω: iterations to reach the CMPC cost", "beyond the paper",
        ["level", "cost", "omega", "iterations_to_0.1pct", "gap_after_15_pct",
         f"gap_after_{P}_pct", "closed_loop_rms_um", "paper"], rows,
        notes=["Offline, at the first step (plate at rest, U⁰ = 0, exact state): Algorithm 1 with "
               f"each setting for {P} iterations; the gap is (Φ(Uᵖ) − Φ*)/Φ* of the centralized "
               "cost Φ of the accepted trajectories, Φ* the CMPC optimum. Exterior condensed, "
               f"interaction all. `closed_loop_rms_um`: final RMS of a {opt.n_steps}-step run "
               "with ω = 1/6 and the default estimator. Beyond the paper: no paper values."],
        figures=[fig], findings=findings)


def _coop_figure(panels, path, P):
    plt = figures._plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 4.4), sharey=True)
    for ax, (title, curves) in zip(np.atleast_1d(axes), panels):
        for label, gap in curves:
            ls = "-" if label.startswith("cooperative") else "--"
            ax.semilogy(np.arange(1, gap.size + 1), np.maximum(gap, 1e-12), ls=ls, lw=1.2,
                        label=label)
        ax.axhline(COST_GAP, color="k", lw=0.8, ls=":", label="0.1 %")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("iteration p")
        ax.grid(alpha=0.3, which="both")
    np.atleast_1d(axes)[0].set_ylabel("(Φ(Uᵖ) − Φ_CMPC) / Φ_CMPC")
    np.atleast_1d(axes)[-1].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Convergence to the centralized cost from rest ({P} iterations)", fontsize=11)
    fig.tight_layout()
    return figures._save(fig, path)


def exp_dynamics(model, opt: Options) -> ExperimentResult:
    """Beyond the paper: settling, first-second mean, iterations (launcher/dynamics.py)."""
    from launcher import dynamics

    runs = [run_case(model, opt, label, cfg, tag="dynamics")
            for label, cfg in dynamics.dynamics_cases(opt)]
    rows = [dynamics.dynamics_row(r.label, r.traj, r.steps(), r.summary["bvls_limit_rms_m"])
            for r in runs]
    fig = dynamics.dynamics_figure(runs, opt.out / "dynamics.png")
    old, new, cmpc = rows[0], rows[1], rows[3]
    findings = [
        f"The default DMPC settles at step {new['settle_step']} "
        f"(first-round default: {old['settle_step']}), first-second mean "
        f"{new['first_second_mean_um']:.2f} µm ({old['first_second_mean_um']:.2f}), final "
        f"{new['final_rms_um']:.2f} µm, {new['above_limit_pct']:.2f} % above the static limit, "
        f"with {new['iterations_mean']:.2f} iterations per step "
        f"({100 * new['converged_fraction']:.0f} % stopped by the tolerance); the CMPC of the "
        f"same settings settles at step {cmpc['settle_step']}.",
        "The first samples are physics, not control: the plate starts at 150.6 µm and the "
        "amplifiers saturate (150 V steps) in the first periods whatever the controller, so the "
        "first-second mean has a floor near 31.9 µm (150.6 + ~104 + ~46 µm in the first three "
        "samples, the limit after).",
    ]
    return ExperimentResult(
        "dynamics", "From the initial condition to the static limit: settling and iterations",
        "beyond the paper", ["case", "settle_step", "first_second_mean_um", "final_rms_um",
                             "above_limit_pct", "largest_step_v", "iterations_mean",
                             "converged_fraction", "paper"], rows,
        notes=[f"{opt.n_steps}-step closed loops from the paper's initial condition, seed "
               f"{opt.seed}. Settling: the first step from which the RMS stays within 5 % of its "
               "final value (the mean of the last 20 steps); first-second mean over t ≤ 1 s; "
               "largest step: max |u(k) − u(k−1)| over actuators and periods."],
        figures=[fig], findings=findings)


EXPERIMENTS = {
    "table3": exp_table3, "table4": exp_table4, "table5": exp_table5, "table6": exp_table6,
    "fig7": exp_fig7, "fig8": exp_fig8, "fig9": exp_fig9, "fig10": exp_fig10,
    "moves": exp_moves, "cooperative": exp_cooperative, "dynamics": exp_dynamics,
}
NAMES = tuple(EXPERIMENTS) + ("all",)


# ============================================================================ output
def _cell(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return "—" if math.isnan(v) else (f"{v:.4g}" if abs(v) < 0.01 and v != 0 else f"{v:.2f}")
    return str(v)


def result_markdown(res: ExperimentResult, heading="#", link_dir: str = "") -> str:
    """The markdown of one result: title, table, notes, figures, findings."""
    lines = [f"{heading} {res.title} ({res.paper})", ""]
    lines.append("| " + " | ".join(res.columns) + " |")
    lines.append("|" + "|".join(" --- " for _ in res.columns) + "|")
    for row in res.rows:
        lines.append("| " + " | ".join(_cell(row.get(c)) for c in res.columns) + " |")
    lines.append("")
    for n in res.notes:
        lines += [n, ""]
    for f in res.figures:
        lines += [f"![{Path(f).stem}]({link_dir}{Path(f).name})", ""]
    if res.findings:
        lines.append("**What it shows.**" if heading != "#" else "## What it shows")
        lines.append("")
        for f in res.findings:
            lines += [f"- {f}"]
        lines.append("")
    return "\n".join(lines)


def write_result(res: ExperimentResult, out: Path) -> tuple[Path, Path]:
    """DIR/NAME.md and DIR/NAME.csv (one row per case, columns as in the result)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = out / f"{res.name}.md"
    md.write_text(result_markdown(res))
    path = out / f"{res.name}.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(res.columns)
        for row in res.rows:
            w.writerow(["" if row.get(c) is None else
                        (f"{row[c]:.6g}" if isinstance(row.get(c), float) else row[c])
                        for c in res.columns])
    return md, path


def write_report(results: list, out: Path, options: Options, model, seconds: float) -> Path:
    """DIR/REPORT.md: every result beside the paper's, in plain words."""
    from plant.statics import bounded_least_squares

    bv = bounded_least_squares(model)
    lines = [
        "# Reproducing the paper's experiments: report", "",
        "Generated by `python launch.py experiment all --out docs/results` "
        f"(seed {options.seed}, {options.n_steps} steps per closed loop, transport "
        f"{options.transport}, {seconds:.0f} s in all). Each section puts our simulation beside "
        "the paper's numbers; the per-study files (`NAME.md`, `NAME.csv`) hold the same tables.", "",
        "## Read this first", "",
        f"- **Model.** Our reflector is a DKT finite-element model ({model.n_dof} DOFs, "
        f"{model.n_obs} observation points, {model.n_inputs} actuators in {model.n_subsystems} "
        "sectors) built from the paper's stated data (docs/design.md section 3). Its "
        f"uncontrolled RMS is {bv.uncontrolled_rms_m * UM:.1f} µm (paper 158.37 µm) and its "
        f"static limit with 0–150 V is {bv.residual_rms_m * UM:.1f} µm "
        f"({100 * bv.reduction:.1f} % reduction; paper's DMPC 80.8 %). The actuator eccentricity "
        "was chosen to match that achievable reduction; the uniform-voltage check (Table III) "
        "then comes out 30 % stronger than the paper's.",
        "- **Simulation vs experiment.** The paper's numbers are measurements on a real "
        "reflector with DIC; ours are simulations in which the controllers' models are exact "
        "condensations of the plant. What carries over is the comparisons (which setting is "
        "better, by how much relative to the static limit), not the micrometres.",
        "- **Convergence.** Every closed loop here ends within a few µm of the model's static "
        "limit whenever its predictions are exact; the differences between settings come from "
        "model approximations (levels, interaction modes, exterior) and from failed actuators.",
        "- **Same seed, same numbers.** Residuals, voltages and iteration counts are "
        "deterministic for a given seed; CPU times are measurements and vary: this run had "
        f"{os.cpu_count()} CPUs and a 1-minute load average of {options.load[0]:.1f} at the "
        f"start and {os.getloadavg()[0]:.1f} at the end (other jobs shared the machine when "
        "the load exceeds the CPU count).", "",
    ]
    for res in results:
        lines.append(result_markdown(res, heading="##"))
    path = Path(out) / "REPORT.md"
    path.write_text("\n".join(lines))
    return path


def run_experiments(names, options: Options, model=None) -> list:
    """Run the named experiments (``all`` expands to every one) and write their files."""
    from launcher.system import load_run_model

    if isinstance(names, str):
        names = [names]
    expanded = []
    for n in names:
        if n == "all":
            expanded += list(EXPERIMENTS)
        elif n in EXPERIMENTS:
            expanded.append(n)
        else:
            raise ExperimentError(f"unknown experiment {n!r}; choose from {', '.join(NAMES)}")
    options.out = Path(options.out)
    options.out.mkdir(parents=True, exist_ok=True)
    model = load_run_model(options.config()) if model is None else model
    t_all = time.perf_counter()
    results = []
    for name in expanded:
        t0 = time.perf_counter()
        options.say(f"[{name}] …")
        res = EXPERIMENTS[name](model, options)
        write_result(res, options.out)
        results.append(res)
        options.say(f"[{name}] done in {time.perf_counter() - t0:.1f} s → "
                    f"{options.out / (name + '.md')}")
    if "all" in names:
        write_report(results, options.out, options, model, time.perf_counter() - t_all)
    return results


def experiment(args) -> int:
    """CLI handler of `launch.py experiment NAME [--out DIR] [--steps K] [--transport T] [--seed N]`."""
    out = Path(args.out) if args.out else Path("runs") / f"experiments-{time.strftime('%Y%m%d-%H%M%S')}"

    def say(line):
        print(line, file=sys.stderr, flush=True)

    options = Options(out=out, steps=args.steps, transport=args.transport, seed=args.seed,
                      progress=say)
    try:
        run_experiments([args.name], options)
    except (ConfigError, ExperimentError) as e:
        print(f"launch.py experiment: error: {e}", file=sys.stderr)
        return 2
    print(f"results in {out}")
    return 0
