"""The scaling study (`launch.py experiment scaling`, beyond the paper): the default DMPC
beside the CMPC of the same scenario at 6, 12 and 24 agents — the paper's reflector with each
60° sector split into 1, 2 or 4 subsystems of 5 actuators (scenarios paper, paper12, paper24;
docs/model.md) — their RMS histories, the DMPC's iterations per step and how far its RMS is
from the CMPC's (docs/design.md section 6).

Measures, per agent count (pure functions in launcher/summary.py and below):

- off the CMPC (`launcher.summary.relative_rms_gap`): |RMS_DMPC(k) − RMS_CMPC(k)| / RMS_CMPC(k)
  at every step k ≥ 10, its max and mean [%] (the same seed, so the same DIC noise);
- iterations per step (mean, max) and the fraction of steps stopped by the tolerance (not
  p_max), from the coordinator's step records;
- the step time median [ms]: a measurement on this machine, in one process unless
  ``--transport zenoh`` (it varies with the load; the counts and residuals do not).
"""
from __future__ import annotations

import numpy as np

from launcher import figures
from launcher.experiments.cache import UM, run_case
from launcher.experiments.study import ExperimentResult, Options
from launcher.summary import relative_rms_gap

#: agent count -> scenario: the paper's reflector with each 60° sector split into 1, 2 or 4
#: subsystems of 5 actuators, or 8 of 2 or 3 (`[decomposition] subsystems_per_sector`); the
#: study runs `Options.scaling_agents` of them (6, 12, 24), bench_scaling any
AGENT_SCENARIOS = {6: "paper", 12: "paper12", 24: "paper24", 48: "paper48"}
#: closed-loop steps per run (fewer when ``--steps`` asks for fewer): 1.2 s, the transient
#: and its settling; a 24-agent DMPC step takes ~1 s in one process
SCALING_STEPS = 60
#: the step from which the DMPC's RMS is compared with the CMPC's (the transient before it
#: saturates the box and both follow the same bounds)
FROM_STEP = 10
#: the goals the study is read against (issue goals for paper12 / paper24, docs/performance.md)
GOAL_ITERATIONS, GOAL_CONVERGED, GOAL_OFF_PCT = 3.0, 0.95, 1.0
#: the figure's lower limit of the distance to the CMPC [%] (steps where the two are equal)
GAP_FLOOR_PCT = 1e-4

COLUMNS = ["case", "agents", "scenario", "steps", "iterations_mean", "iterations_max",
           "converged_fraction", "final_rms_um", "off_cmpc_max_pct", "off_cmpc_mean_pct",
           "step_ms_median", "paper"]


def scaling_steps(opt: Options) -> int:
    """Steps of each run: `SCALING_STEPS`, or ``--steps`` when that is fewer."""
    return min(opt.n_steps, SCALING_STEPS)


def scaling_row(label: str, agents: int, scenario: str, run, rms_cmpc=None) -> dict:
    """The table row of one run (`cache.CaseRun`); ``rms_cmpc`` (K+1,) [m] the CMPC's RMS
    history the DMPC is compared with (None: the CMPC's own row, nothing to compare)."""
    steps = run.steps()
    it = np.array([s["iterations"] for s in steps], dtype=float)
    conv = np.array([bool(s["converged"]) for s in steps])
    gap = (relative_rms_gap(run.traj["rms_m"], rms_cmpc, FROM_STEP) if rms_cmpc is not None
           else np.empty(0))
    st = run.summary["step_time_ms"]
    return {"case": label, "agents": agents, "scenario": scenario, "steps": len(steps),
            "iterations_mean": float(it.mean()) if it.size else None,
            "iterations_max": int(it.max()) if it.size else None,
            "converged_fraction": float(conv.mean()) if conv.size else None,
            "final_rms_um": run.rms_um,
            "off_cmpc_max_pct": 100.0 * float(gap.max()) if gap.size else None,
            "off_cmpc_mean_pct": 100.0 * float(gap.mean()) if gap.size else None,
            "step_ms_median": st.get("median"),
            "paper": None}                 # the paper runs its 6 agents only


def exp_scaling(model, opt: Options) -> ExperimentResult:
    """DMPC (the default of `launch.py run`) and CMPC at each agent count of
    ``opt.scaling_agents`` (`AGENT_SCENARIOS`), `scaling_steps` steps each."""
    from launcher.system import load_run_model

    n = scaling_steps(opt)
    rows, runs = [], []
    for agents in opt.scaling_agents:
        scenario = AGENT_SCENARIOS[agents]
        cfg = opt.config(scenario=scenario, steps=n)
        m = model if (model.n_subsystems == agents and opt.config().scenario == scenario) \
            else load_run_model(cfg)
        cmpc = run_case(m, opt, f"CMPC, {agents} agents' scenario ({scenario})",
                        opt.config(scenario=scenario, steps=n, controller="cmpc"),
                        tag="scaling")
        dmpc = run_case(m, opt, f"DMPC, {agents} agents ({scenario})", cfg, tag="scaling")
        del m
        rms_c = np.asarray(cmpc.traj["rms_m"], dtype=float)
        rows.append(scaling_row(f"DMPC, {agents} agents", agents, scenario, dmpc, rms_c))
        rows.append(scaling_row(f"CMPC ({scenario})", agents, scenario, cmpc))
        runs.append((agents, dmpc, cmpc))
    fig = scaling_figure(runs, opt.out / "scaling.png")
    transport = "one process (`--transport inproc`)" if opt.transport == "inproc" \
        else f"`--transport {opt.transport}`"
    return ExperimentResult(
        "scaling", "Scaling in agents: DMPC and CMPC at "
        + ", ".join(str(a) for a in opt.scaling_agents) + " agents",
        "beyond the paper", COLUMNS, rows,
        notes=[f"Scenarios {', '.join(AGENT_SCENARIOS[a] for a in opt.scaling_agents)} "
               "(the paper's reflector, each sector split into 1, 2 or 4 subsystems of 5 "
               "actuators; paper12 and paper24 on the finer 32-division mesh), the default "
               f"DMPC of `launch.py run` and the CMPC of the same scenario, {n} steps each "
               f"(clock sim, seed {opt.seed}, {transport}). Off the CMPC: |RMS_DMPC(k) − "
               f"RMS_CMPC(k)| / RMS_CMPC(k) over the steps k ≥ {FROM_STEP}, max and mean; "
               "converged fraction: the steps stopped by the tolerance, not at p_max; the step "
               "time is this machine's, under its load (the other figures are deterministic "
               "for a seed). The paper runs 6 agents only: no paper column to fill.",
               "`python launch.py bench` measures the same counts over Zenoh (one process per "
               "role): step time, CPU and bytes per agent, the critical path (docs/performance.md)."],
        figures=[fig], findings=findings(rows))


def scaling_figure(runs, path):
    """Three panels against time: the RMS residual of the DMPC (solid) and the CMPC (dashed)
    at each agent count (one colour per count); the DMPC's distance to the CMPC [%] (log),
    with the 1 % goal and the first compared step; the DMPC's iterations per step."""
    plt = figures.pyplot()
    fig, (a, b, c) = plt.subplots(3, 1, figsize=(9.0, 9.5), sharex=True)
    for j, (agents, dmpc, cmpc) in enumerate(runs):
        col = f"C{j}"
        t, rms = np.asarray(dmpc.traj["t"]), np.asarray(dmpc.traj["rms_m"], dtype=float)
        tc, rms_c = np.asarray(cmpc.traj["t"]), np.asarray(cmpc.traj["rms_m"], dtype=float)
        a.plot(t, rms * UM, color=col, lw=1.5, label=f"DMPC, {agents} agents")
        a.plot(tc, rms_c * UM, color=col, lw=1.0, ls="--", label=f"CMPC, {agents}-agent scenario")
        k = min(rms.size, rms_c.size)
        gap = np.abs(rms[:k] - rms_c[:k]) / rms_c[:k]
        b.semilogy(t[:k], np.maximum(100.0 * gap, GAP_FLOOR_PCT), color=col, lw=1.2,
                   label=f"{agents} agents")
        st = dmpc.steps()
        ts = float(t[1] - t[0]) if t.size > 1 else 1.0
        c.step([ts * s["k"] for s in st], [s["iterations"] for s in st], where="mid", color=col,
               lw=1.2, label=f"{agents} agents")
    if runs:
        t = np.asarray(runs[0][1].traj["t"])
        if t.size > FROM_STEP:
            b.axvline(t[FROM_STEP], color="0.5", lw=0.8, ls=":", label=f"step {FROM_STEP}")
    b.axhline(GOAL_OFF_PCT, color="C3", lw=1.0, ls="--", label=f"{GOAL_OFF_PCT:g} %")
    b.set_ylim(bottom=GAP_FLOOR_PCT)
    top = max((s["iterations"] for _, d, _ in runs for s in d.steps()), default=1)
    c.set_ylim(0, 1.45 * top + 0.5)                 # the legend above the curves
    a.set_ylabel("RMS residual [µm]")
    a.set_yscale("log")
    a.set_title("DMPC (default, solid) and CMPC (dashed) at "
                + ", ".join(str(agents) for agents, _, _ in runs) + " agents", fontsize=10.5)
    b.set_ylabel("DMPC off the CMPC [%]")
    c.set_ylabel("DMPC iterations per step")
    c.set_xlabel("time [s]")
    for ax in (a, b, c):
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7.5, loc="upper right", ncol=2 if ax is a else 3 if ax is c else 1)
    fig.tight_layout()
    return figures.save(fig, path)


def findings(rows: list) -> list:
    """Plain words from the table: each count's iterations, stops and distance to the CMPC
    against the goals (`GOAL_ITERATIONS`, `GOAL_CONVERGED`, `GOAL_OFF_PCT`)."""
    out = []
    for r in (r for r in rows if r["case"].startswith("DMPC")):
        off = r["off_cmpc_max_pct"]
        met = (r["iterations_mean"] <= GOAL_ITERATIONS and r["converged_fraction"] >= GOAL_CONVERGED
               and off is not None and off <= GOAL_OFF_PCT)
        out.append(
            f"{r['agents']} agents ({r['scenario']}): {r['iterations_mean']:.2f} iterations per "
            f"step (max {r['iterations_max']}), {100 * r['converged_fraction']:.0f} % of the "
            f"{r['steps']} steps stopped by the tolerance; "
            + (f"the RMS is at most {off:.3g} % (mean {r['off_cmpc_mean_pct']:.3g} %) off the "
               f"CMPC's from step {FROM_STEP}" if off is not None
               else f"too few steps to compare from step {FROM_STEP}")
            + (f": within the goals (≤ {GOAL_ITERATIONS:g} iterations, ≥ "
               f"{100 * GOAL_CONVERGED:.0f} % stopped by the tolerance, ≤ {GOAL_OFF_PCT:g} % "
               "off)." if met else
               f"; the goals are ≤ {GOAL_ITERATIONS:g} iterations, ≥ {100 * GOAL_CONVERGED:.0f} % "
               f"stopped by the tolerance and ≤ {GOAL_OFF_PCT:g} % off."))
    return out
