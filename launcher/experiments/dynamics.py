"""The dynamics study (`launch.py experiment dynamics`, docs/design.md sections 5–6):
how fast each controller takes the reflector from the paper's initial condition to its static
limit, and what the cooperative iteration costs per step.

Measures (pure functions below, tested in tests/test_dynamics.py):

- settling step (`launcher.summary.settling_step`): the first step from which the RMS
  residual's 5-sample moving median stays within ``band`` (5 %) of its final value, the mean of
  the last ``tail`` (20) steps;
- first-second mean: the mean RMS over the samples with t ≤ 1 s;
- largest actuator step per period: max over k and actuators of |u(k) − u(k−1)| [V];
- iterations per step (mean) and the fraction of steps stopped by the tolerance (not p_max).
"""
from __future__ import annotations

import numpy as np

from launcher import figures
from launcher.experiments.cache import UM, run_case
from launcher.experiments.study import PAPER_SETTINGS, ExperimentResult, Options
from launcher.summary import settling_step  # noqa: F401  (the measure, launcher/summary.py)

COLUMNS = ["case", "settle_step", "first_second_mean_um", "final_rms_um", "last_20_mean_um",
           "above_limit_pct",
           "largest_step_v", "iterations_mean", "converged_fraction", "paper"]


def first_second_mean(t, rms, window_s: float = 1.0) -> float:
    """Mean of the RMS values sampled at t ≤ ``window_s`` [s]."""
    t, rms = np.asarray(t, dtype=float), np.asarray(rms, dtype=float)
    return float(rms[t <= window_s + 1e-12].mean())


def largest_step_v(u) -> float:
    """max_k,j |u_j(k) − u_j(k−1)| [V] of a trajectory u (K+1, m) (row 0: before the first
    command)."""
    u = np.asarray(u, dtype=float)
    return float(np.abs(np.diff(u, axis=0)).max()) if len(u) > 1 else 0.0


def dynamics_row(label: str, traj: dict, steps: list, limit_m: float) -> dict:
    """The table row of one run: the measures above from its trajectory and step records;
    ``final_rms_um`` the last step's (the run's summary), ``above_limit_pct`` that of the mean
    of the last 20 steps (``last_20_mean_um``, the settled value the settling band is around)."""
    rms = np.asarray(traj["rms_m"], dtype=float) * UM
    iters = np.array([s["iterations"] for s in steps], dtype=float)
    conv = np.array([bool(s["converged"]) for s in steps])
    settled = float(rms[-20:].mean())
    return {"case": label, "settle_step": settling_step(rms),
            "first_second_mean_um": first_second_mean(traj["t"], rms),
            "final_rms_um": float(rms[-1]), "last_20_mean_um": settled,
            "above_limit_pct": 100.0 * (settled / (limit_m * UM) - 1.0),
            "largest_step_v": largest_step_v(traj["u"]),
            "iterations_mean": float(iters.mean()) if iters.size else 0.0,
            "converged_fraction": float(conv.mean()) if conv.size else 0.0,
            "paper": None}                        # the paper reports no transient figures


def dynamics_cases(opt):
    """(label, RunConfig) of the compared controllers (same steps, seed and estimator): the
    default DMPC first (`launch.py run`)."""
    return [
        ("DMPC (default: 8 blocks of 1,1,1,1,2,2,4,4 periods, T = 0.32 s, subspace)",
         opt.config()),
        (f"DMPC, {PAPER_SETTINGS}", opt.paper_config()),
        ("DMPC, paper literal (--moves free, jacobi)",
         opt.paper_config(moves="free")),
        ("CMPC, default settings", opt.config(controller="cmpc")),
        ("DMPC, 16 even one-period blocks (--blocks 16)", opt.config(blocks=16)),
    ]


def dynamics_figure(runs, path, floor_um=None):
    """RMS residual of every case (the CMPC thin, dashed and on top, so that the default DMPC
    under it stays visible; the legend beside the axes, over no curve) and the voltages of
    sector 1 for the first two; ``floor_um`` the first-second floor, dotted."""
    plt = figures.pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(11.0, 9.0), sharex=True)
    for j, run in enumerate(runs):
        t, r = run.traj["t"], np.asarray(run.traj["rms_m"]) * UM
        if run.cfg.controller == "cmpc":
            axes[0].plot(t, r, lw=1.0, ls="--", color="k", label=run.label, zorder=5)
        else:
            axes[0].plot(t, r, lw=2.4 if j == 0 else 1.1, label=run.label, color=f"C{j}",
                         zorder=4 if j == 0 else 3)
    if floor_um is not None:
        axes[0].axhline(floor_um, color="0.4", ls=":", lw=1.0,
                        label=f"floor of the first-second mean ({floor_um:.2f} µm): no "
                              "controller does better")
    axes[0].set_ylabel("RMS residual [µm]")
    axes[0].set_ylim(20, 80)
    axes[0].grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    for ax, run in zip(axes[1:], runs[:2]):
        u = np.asarray(run.traj["u"])
        for j in range(min(5, u.shape[1])):
            ax.step(run.traj["t"], u[:, j], where="post", lw=1.0, label=f"actuator {j + 1}")
        ax.set_ylabel("voltage [V]")
        ax.set_title(f"{run.label}: sector 1", fontsize=9)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(0, 1.0)
    fig.tight_layout()
    return figures.save(fig, path)


FLOOR_CASE = "floor: best open-loop inputs, perfect knowledge (no controller does better)"


def floor_row(model, cfg, window_s: float = 1.0) -> dict:
    """The table row of the first-second floor (launcher/experiments/floor.py): the least
    first-second mean RMS of any input sequence in the box on the plant ``cfg`` drives, over
    the samples t ≤ ``window_s``; ``first_second_mean_um`` is the optimum f(û), certified to
    within ``floor_gap_um`` (eq. F4 there); ``largest_step_v`` of û from the 0 V start."""
    from launcher.experiments.floor import run_floor

    resp, fl = run_floor(model, cfg, window_s)
    u = np.vstack([np.zeros(resp.shape[1]), fl.u])
    return {"case": FLOOR_CASE, "settle_step": None, "first_second_mean_um": fl.value * UM,
            "final_rms_um": None, "last_20_mean_um": None, "above_limit_pct": None, "largest_step_v": largest_step_v(u),
            "iterations_mean": None, "converged_fraction": None, "paper": None,
            "floor_gap_um": fl.gap * UM, "squared_um": fl.squared["value"] * UM,
            "rms_um": fl.rms * UM, "window_s": float(resp.t[-1])}


def exp_dynamics(model, opt: Options) -> ExperimentResult:
    """Beyond the paper: settling, first-second mean, iterations, and the floor of the
    first-second mean (the optimal open-loop inputs: ~25 s idle, 60 s loaded, mostly the 30
    pulse responses of the plant)."""
    cases = dynamics_cases(opt)
    runs = [run_case(model, opt, label, cfg, tag="dynamics") for label, cfg in cases]
    rows = [dynamics_row(r.label, r.traj, r.steps(), r.summary["bvls_limit_rms_m"])
            for r in runs]
    default_cfg = cases[0][1]
    window = min(1.0, opt.n_steps * default_cfg.ts)       # the samples the runs have
    rows.append(floor_row(model, default_cfg, window))
    opt.say(f"  [dynamics] floor: {rows[-1]['first_second_mean_um']:.3f} µm, the least mean RMS "
            f"over t ≤ {window:g} s of any input sequence in the box (no controller does better; "
            f"the default DMPC: {rows[0]['first_second_mean_um']:.3f} µm)")
    fig = dynamics_figure(runs, opt.out / "dynamics.png", rows[-1]["first_second_mean_um"])
    return ExperimentResult(
        "dynamics", "From the initial condition to the static limit: settling and iterations",
        "beyond the paper", COLUMNS, rows,
        notes=[f"{opt.n_steps}-step closed loops from the paper's initial condition, seed "
               f"{opt.seed}. Settling: the first step from which the RMS stays within 5 % of its "
               "settled value (`last_20_mean_um`, the mean of the last 20 steps; `final_rms_um` is the "
               "last step's, as the run's summary and progress line show it); first-second mean over t ≤ 1 s; "
               "largest step: max |u(k) − u(k−1)| over actuators and periods. The floor row: "
               "the least first-second mean of any input sequence in the 0–150 V box on the same "
               "plant from the same rest state (its 30 pulse responses, a convex sum of norms "
               "minimised by L-BFGS-B and certified by its Frank–Wolfe gap; "
               "launcher/experiments/floor.py): a lower bound for every controller."],
        figures=[fig], findings=findings(rows))


def findings(rows) -> list:
    """``rows``: default, paper's settings, paper literal, CMPC, 16 even blocks, floor."""
    new, old, cmpc, even, fl = rows[0], rows[1], rows[3], rows[4], rows[5]
    rms = fl["rms_um"]
    return [
        f"The default DMPC settles at step {new['settle_step']} "
        f"(with the paper's settings: {old['settle_step']}), first-second mean "
        f"{new['first_second_mean_um']:.2f} µm ({old['first_second_mean_um']:.2f}), final "
        f"{new['final_rms_um']:.2f} µm, {new['above_limit_pct']:.2f} % above the static limit, "
        f"with {new['iterations_mean']:.2f} iterations per step "
        f"({100 * new['converged_fraction']:.0f} % stopped by the tolerance); the CMPC of the "
        f"same settings settles at step {cmpc['settle_step']}.",
        f"With 16 even one-period blocks (`--blocks 16`): settling step "
        f"{even['settle_step']}, first-second mean {even['first_second_mean_um']:.2f} µm, final "
        f"{even['final_rms_um']:.2f} µm, {even['iterations_mean']:.2f} iterations per step "
        f"({100 * even['converged_fraction']:.0f} % stopped by the tolerance); the 8 uneven "
        "blocks halve the decision variables an agent and the coordinator handle per step.",
        f"No controller can do better than {fl['first_second_mean_um']:.3f} µm mean RMS over "
        f"t ≤ {fl['window_s']:g} s: the optimal open-loop input sequence with perfect knowledge (a convex problem, "
        f"certified to {fl['floor_gap_um']:.1e} µm; launcher/experiments/floor.py) starts at "
        f"{rms[0]:.2f} µm and passes {', '.join(f'{v:.2f}' for v in rms[1:4])} µm in samples "
        f"1–3; the default DMPC is {new['first_second_mean_um'] - fl['first_second_mean_um']:.2f}"
        f" µm above it, and the minimiser of the squared RMS reaches "
        f"{fl['squared_um']:.2f} µm.",
    ]
