"""The moves study (docs/design.md section 5): the paper's literal T = Ts with N = 10 free
moves against the held input block of the paper's experiments; the RMS between samples [µm],
the voltage switches [V] and why (the CMPC Hessian's null direction)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from launcher import figures, paper
from launcher.config import RunConfig
from launcher.experiments.cache import run_case
from launcher.experiments.study import UM, ExperimentResult, Options, bvls_limit_m

COLUMNS = ["case", "rms_um", "mean_rms_last_um", "max_between_samples_last_um",
           "switches_over_100V_per_step", "hessian_min_eig", "r_weight", "eigvec_alternation",
           "replay_check_um", "paper"]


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
    cases = [("held blocks (T = 0.16 s, N = 10, Nu = 1)", opt.paper_config()),
             ("paper literal (T = 0.02 s, N = 10, free moves)", opt.paper_config(moves="free"))]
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
                     "paper": f"the paper's setting (its result: {paper.TABLE4['DMPC'][0]:.2f} µm)"
                     if "literal" in label else None})
        curves.append((label, t_f, rms_f, run.traj["t"], run.traj["rms_m"]))
        volt.append((label, run))
    f1 = figures.sampled_rms_figure(curves, opt.out / "moves_rms.png",
                                    "Held blocks vs the paper's literal free moves (DMPC, eq. 34)",
                                    hline=("bounded LS static limit", bvls_limit_m(model)))
    f2 = voltage_figure(volt, opt.out / "moves_voltages.png")
    return ExperimentResult(
        "moves", "The paper's literal parametrization vs held blocks", "docs/design.md section 5",
        COLUMNS, rows,
        notes=["The DMPC with the paper's combination (eq. 34, ω = 1/6) and each "
               "parametrization (the default DMPC, 8 uneven held blocks over T = 0.32 s with the "
               "subspace combination, is the dynamics study's). Between-sample RMS: the applied commands "
               "replayed on a noise-free plant with the run's integrator, recorded at every "
               "Newmark sub-step (`replay_check_um`: the largest difference from the run's "
               "sampled RMS). Last-steps statistics over the last "
               f"{max(1, min(50, opt.n_steps // 2))} steps. Hessian of the CMPC with the same "
               "setting."],
        figures=[f1, f2], findings=findings(rows))


def findings(rows) -> list:
    """``rows``: held blocks, then the paper's literal setting."""
    lit = rows[1]
    return [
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
        "Ts) does feel. The paper reports "
        f"{paper.TABLE4['DMPC'][0]:.2f} µm with this setting in its experiment, so its "
        "implementation must differ from the text as we read it in some detail we cannot "
        "identify (e.g. how the inputs are held between prediction points).",
    ]


def voltage_figure(volt, path):
    plt = figures.pyplot()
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
    return figures.save(fig, path)
