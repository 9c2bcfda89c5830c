"""The dynamics study (`launch.py experiment dynamics`, docs/design.md sections 5–6):
how fast each controller takes the reflector from the paper's initial condition to its static
limit, and what the cooperative iteration costs per step.

Measures (pure functions below, tested in tests/test_dynamics.py):

- settling step: the first step from which the RMS residual stays within ``band`` (5 %) of its
  final value, the mean of the last ``tail`` (20) steps;
- first-second mean: the mean RMS over the samples with t ≤ 1 s;
- largest actuator step per period: max over k and actuators of |u(k) − u(k−1)| [V];
- iterations per step (mean) and the fraction of steps stopped by the tolerance (not p_max).
"""
from __future__ import annotations

import numpy as np

from launcher import figures, paper
from launcher.experiments.cache import UM, run_case
from launcher.experiments.study import ExperimentResult, Options

COLUMNS = ["case", "settle_step", "first_second_mean_um", "final_rms_um", "above_limit_pct",
           "largest_step_v", "iterations_mean", "converged_fraction", "paper"]


def settling_step(rms, band: float = 0.05, tail: int = 20) -> int:
    """The first step k from which |rms[j] − final| ≤ band·final for every j ≥ k, final the mean
    of the last ``tail`` values (0 if the run never leaves the band)."""
    rms = np.asarray(rms, dtype=float)
    if rms.size == 0:
        raise ValueError("settling_step needs at least one value")
    final = rms[-min(tail, rms.size):].mean()
    outside = np.flatnonzero(np.abs(rms - final) > band * abs(final))
    return 0 if outside.size == 0 else int(outside[-1] + 1)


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
    """The table row of one run: the measures above from its trajectory and step records."""
    rms = np.asarray(traj["rms_m"], dtype=float) * UM
    iters = np.array([s["iterations"] for s in steps], dtype=float)
    conv = np.array([bool(s["converged"]) for s in steps])
    final = float(rms[-20:].mean())
    return {"case": label, "settle_step": settling_step(rms),
            "first_second_mean_um": first_second_mean(traj["t"], rms),
            "final_rms_um": final, "above_limit_pct": 100.0 * (final / (limit_m * UM) - 1.0),
            "largest_step_v": largest_step_v(traj["u"]),
            "iterations_mean": float(iters.mean()) if iters.size else 0.0,
            "converged_fraction": float(conv.mean()) if conv.size else 0.0,
            "paper": None}                        # the paper reports no transient figures


def dynamics_cases(opt):
    """(label, RunConfig) of the compared controllers (same steps, seed and estimator)."""
    new = dict(horizon=None, points=None, blocks=16, combine="subspace")
    return [
        ("DMPC, first-round default (Nu = 1, T = 0.16 s, jacobi)",
         opt.config(horizon=paper.HORIZON_S, **paper.MPC)),
        ("DMPC, default (16 one-period blocks, T = 0.32 s, subspace)", opt.config(**new)),
        ("DMPC, paper literal (--moves free, jacobi)",
         opt.config(moves="free", horizon=None, combine="jacobi")),
        ("CMPC, default settings", opt.config(controller="cmpc", **new)),
    ]


def dynamics_figure(runs, path):
    """RMS residual of every case and the voltages of sector 1 for two of them."""
    plt = figures.pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8.0, 9.0), sharex=True)
    for run in runs:
        axes[0].plot(run.traj["t"], np.asarray(run.traj["rms_m"]) * UM, lw=1.1, label=run.label)
    axes[0].set_ylabel("RMS residual [µm]")
    axes[0].set_ylim(20, 80)
    axes[0].grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    for ax, run in zip(axes[1:], runs[:2]):
        u = np.asarray(run.traj["u"])
        for j in range(min(5, u.shape[1])):
            ax.step(run.traj["t"], u[:, j], where="post", lw=1.0, label=f"actuator {j + 1}")
        ax.set_ylabel("voltage [V]")
        ax.set_title(f"{run.label}: sector 1", fontsize=9)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, ncol=5)
    axes[-1].set_xlabel("time [s]")
    axes[-1].set_xlim(0, 1.0)
    fig.tight_layout()
    return figures.save(fig, path)


def exp_dynamics(model, opt: Options) -> ExperimentResult:
    """Beyond the paper: settling, first-second mean, iterations."""
    runs = [run_case(model, opt, label, cfg, tag="dynamics")
            for label, cfg in dynamics_cases(opt)]
    rows = [dynamics_row(r.label, r.traj, r.steps(), r.summary["bvls_limit_rms_m"])
            for r in runs]
    fig = dynamics_figure(runs, opt.out / "dynamics.png")
    return ExperimentResult(
        "dynamics", "From the initial condition to the static limit: settling and iterations",
        "beyond the paper", COLUMNS, rows,
        notes=[f"{opt.n_steps}-step closed loops from the paper's initial condition, seed "
               f"{opt.seed}. Settling: the first step from which the RMS stays within 5 % of its "
               "final value (the mean of the last 20 steps); first-second mean over t ≤ 1 s; "
               "largest step: max |u(k) − u(k−1)| over actuators and periods."],
        figures=[fig], findings=findings(rows))


def findings(rows) -> list:
    """``rows``: first-round default, default, paper literal, CMPC."""
    old, new, cmpc = rows[0], rows[1], rows[3]
    return [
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
