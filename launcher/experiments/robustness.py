"""The robustness study (`launch.py experiment robustness`, docs/model.md "The plant is not the
model"): the default DMPC, which keeps the nominal model, on every plant of the standard
mismatch set (plant/mismatch.py `STANDARD_MISMATCHES`), each beside that plant's own floor of
the first-second mean (launcher/experiments/floor.py on the perturbed plant) and its own static
limit; then the disturbances (an initial sag or vibration, a target step, an impulse, a thermal
drift) on the nominal plant, each with how fast the loop is back.

Goals (verdicts in the findings): every case stable, the last-50 mean within 1 % of
that plant's static limit, settling ≤ 10 steps and the first-second mean within 2 % of that
plant's floor; back within 5 % ≤ 10 steps after a target step or an impulse; under the thermal
drift the RMS within 2 % of the instantaneous static limit after the first second.
"""
from __future__ import annotations

import numpy as np

from launcher import figures
from launcher.experiments.cache import UM, run_case
from launcher.experiments.study import ExperimentResult, Options
from launcher.summary import recovery_steps, settling_step

COLUMNS = ["case", "settle_step", "first_second_mean_um", "floor_um", "above_floor_pct",
           "last50_mean_um", "static_limit_um", "above_limit_pct", "recovery_steps", "verdict", "paper"]

#: the default DMPC (the dynamics study's "default" row): the run options besides the plant's
DEFAULT_DMPC = dict(horizon=None, points=None, blocks=None, combine="subspace")

#: goals: last-50 within 1 % of the limit, settling ≤ 10 steps, first second within 2 % of the
#: floor, back within 5 % in ≤ 10 steps, thermal RMS within 2 % of the instantaneous limit
GOALS = dict(limit_pct=1.0, settle_steps=10, floor_pct=2.0, recovery_band=0.05,
             recovery_steps=10, thermal_pct=2.0)

def disturbances(n_steps: int) -> dict:
    """The disturbance cases on the nominal plant: label → (run options, the step the recovery
    counts from, or None); the events at step 100, or half-way through a shorter run."""
    k = min(100, n_steps // 2)
    return {
        "initial: released 1-g sag (20 µm RMS)": (dict(initial_state="sag"), None),
        "initial: first mode vibrating (20 µm RMS)": (dict(initial_state="mode1"), None),
        f"target step ×0.9 at step {k}": (dict(target_step_at=k, target_scale=0.9), k),
        f"impulse 2 mN·s at step {k}": (dict(impulse_at=k, impulse=2e-3), k),
        "thermal drift 20 µm RMS, 2 s cycle": (dict(thermal_rms=20e-6, thermal_period=2.0), None),
    }


def mismatch_options(mm) -> dict:
    """The run options (launcher/config.py) of a `plant.mismatch.PlantMismatch`."""
    return dict(plant_stiffness=mm.stiffness, plant_mass=mm.mass, plant_damping=mm.damping,
                plant_authority=mm.authority, plant_authority_spread=mm.authority_spread,
                plant_lag=mm.lag_s, plant_seed=mm.seed, plant_divisions=mm.divisions)


def plant_limits(model, cfg) -> tuple:
    """(the perturbed plant's model, its static limit [m]) of ``cfg``."""
    from launcher.system import run_plant_model
    from plant.statics import bounded_least_squares

    pm = run_plant_model(cfg, model)
    return pm, bounded_least_squares(pm).residual_rms_m


def thermal_limits(model, cfg, t) -> np.ndarray:
    """The instantaneous static limit [m] (K+1,) under the thermal drift of ``cfg`` at the
    times t: the bounded least squares of the target minus the drift's quasi-static shape
    s(t)·x_T at the observation points (the drift's period ≫ the first mode's)."""
    from scipy.optimize import lsq_linear

    from plant.mismatch import thermal_shape
    from plant.statics import static_influence_matrix

    dist = cfg.plant_disturbance
    G = static_influence_matrix(model)
    xT = thermal_shape(model, dist.thermal_rms_m)[model.obs_dofs]
    s = 1.0 / float(np.max(np.abs(model.target)))
    out = []
    for tk in np.asarray(t, dtype=float):
        b = model.target - dist.thermal_level(tk) * xT
        sol = lsq_linear(G * s, b * s, bounds=(model.u_min, model.u_max), method="bvls",
                         tol=1e-12, max_iter=10_000)
        out.append(float(np.sqrt(np.mean((G @ sol.x - b) ** 2))))
    return np.array(out)


def plant_floor(model, opt: Options, cfg, label: str = "") -> float:
    """The first-second floor [m] of the plant ``cfg`` drives (launcher/experiments/floor.py),
    computed once per invocation (kept in ``opt.runs`` under ("floor", cfg))."""
    from launcher.experiments.floor import run_floor

    key = ("floor", cfg)
    value = opt.runs.get(key)
    if value is None:
        opt.say(f"  [robustness] {label}: the plant's floor …")
        value = run_floor(model, cfg)[1].value
        opt.runs.put(key, value)
    return value


def _row(label, run, floor_m, limit_m, recovery="—") -> dict:
    rms = np.asarray(run.traj["rms_m"], dtype=float) * UM
    t = np.asarray(run.traj["t"], dtype=float)
    fs = float(rms[t <= 1.0 + 1e-12].mean())
    last = float(rms[-50:].mean())
    lim = limit_m * UM
    return {"case": label, "settle_step": settling_step(rms), "first_second_mean_um": fs,
            "floor_um": None if floor_m is None else floor_m * UM,
            "above_floor_pct": None if floor_m is None else 100.0 * (fs / (floor_m * UM) - 1.0),
            "last50_mean_um": last, "static_limit_um": lim,
            "above_limit_pct": 100.0 * (last / lim - 1.0), "recovery_steps": recovery,
            "stable": bool(np.all(np.isfinite(rms)) and rms[-50:].max() < 2.0 * lim),
            "paper": None}                 # the paper has no such table


def _verdict(row, g=GOALS) -> str:
    bad = []
    if not row["stable"]:
        bad.append("unstable")
    if "thermal_worst_pct" in row:             # the drift: every step after the first second
        if row["thermal_worst_pct"] is not None and row["thermal_worst_pct"] > g["thermal_pct"]:
            bad.append(f"up to {row['thermal_worst_pct']:+.2f} % of the instantaneous limit")
    elif row["above_limit_pct"] is not None and row["above_limit_pct"] > g["limit_pct"]:
        bad.append(f"last-50 {row['above_limit_pct']:+.2f} % of limit")
    if row.get("floor_um") is not None:        # a mismatch case
        if row["settle_step"] > g["settle_steps"]:
            bad.append(f"settles at {row['settle_step']}")
        if row["above_floor_pct"] > g["floor_pct"]:
            bad.append(f"first second {row['above_floor_pct']:+.2f} % of floor")
    if row.get("recovery_steps") is None:
        bad.append("not back within 5 %")
    elif isinstance(row.get("recovery_steps"), int) and row["recovery_steps"] > g["recovery_steps"]:
        bad.append(f"back in {row['recovery_steps']} steps")
    return "met" if not bad else "NOT met: " + "; ".join(bad)


def exp_robustness(model, opt: Options) -> ExperimentResult:
    """Every plant of the standard mismatch set and every disturbance, under the default DMPC."""
    from plant.mismatch import STANDARD_MISMATCHES

    rows, curves = [], []
    names = STANDARD_MISMATCHES if opt.mismatch_cases is None else opt.mismatch_cases
    for label in names:
        cfg = opt.config(**DEFAULT_DMPC, **mismatch_options(STANDARD_MISMATCHES[label]))
        run = run_case(model, opt, label, cfg, tag="robustness")
        _, limit = plant_limits(model, cfg)
        floor = None
        if opt.n_steps >= 50:              # the floor of the first second, which the run covers
            floor = plant_floor(model, opt, cfg, label)
        rows.append(_row(label, run, floor, limit))
        curves.append((label, run.traj["t"], run.traj["rms_m"]))
    thermal = None
    for label, (kw, k0) in disturbances(opt.n_steps).items():
        cfg = opt.config(**DEFAULT_DMPC, **kw)
        run = run_case(model, opt, label, cfg, tag="robustness")
        rms = np.asarray(run.traj["rms_m"], dtype=float)
        t = np.asarray(run.traj["t"], dtype=float)
        if cfg.thermal_rms > 0:
            lim_t = thermal_limits(model, cfg, t)
            row = _row(label, run, None, float(lim_t[-50:].mean()))
            late = t > 1.0
            row["thermal_worst_pct"] = (float(100.0 * np.max(rms[late] / lim_t[late] - 1.0))
                                        if late.any() else None)
            row["above_limit_pct"] = row["thermal_worst_pct"]
            pct = 100.0 * (rms[late] / lim_t[late] - 1.0)
            row["thermal_mean_pct"] = float(pct.mean()) if late.any() else None
            row["thermal_steps_over"] = int((pct > GOALS["thermal_pct"]).sum())
            row["thermal_steps"] = int(late.sum())
            thermal = (t, rms, lim_t)
        else:
            _, limit = plant_limits(model, cfg)
            if cfg.target_step_at is not None:     # the new target's limit after the step
                limit = _scaled_target_limit(model, cfg.target_scale)
            rec = "—" if k0 is None else recovery_steps(rms, limit, k0, GOALS["recovery_band"])
            row = _row(label, run, None, limit, rec)
        rows.append(row)
        curves.append((label, t, rms))
    for row in rows:
        row["verdict"] = _verdict(row)
    fig = robustness_figure(curves, thermal, opt.out / "robustness.png")
    return ExperimentResult(
        "robustness", "A plant that is not the model: mismatch and disturbances",
        "beyond the paper", COLUMNS, rows,
        notes=[f"Default DMPC ({opt.n_steps} steps, seed {opt.seed}, Kalman estimator, "
               f"{opt.transport} transport); the controllers keep the nominal model, the plant "
               "is perturbed as the case says (plant/mismatch.py; docs/model.md gives the "
               "source of each figure). `floor_um`: the least first-second mean of any input "
               "sequence on that plant (launcher/experiments/floor.py); `static_limit_um`: that "
               "plant's bounded least-squares limit (thermal drift: the mean over the last 50 "
               "steps of the instantaneous limit, `above_limit_pct` there the worst step after "
               "the first second); `settle_step` on a 5-sample moving median "
               "(launcher/summary.py); `recovery_steps`: steps after the event until that "
               "median is back within 5 % of the limit for good."],
        figures=[fig], findings=findings(rows))


def _scaled_target_limit(model, scale: float) -> float:
    import dataclasses

    from plant.statics import bounded_least_squares

    return bounded_least_squares(dataclasses.replace(model, target=scale * model.target)
                                 ).residual_rms_m


def robustness_figure(curves, thermal, path):
    """RMS residual of every case (the mismatch set, then the disturbances) and the thermal
    drift's RMS beside its instantaneous static limit."""
    plt = figures.pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(8.0, 8.0))
    for label, t, rms in curves:
        axes[0].plot(t, np.asarray(rms) * UM, lw=1.0, label=label)
    axes[0].set_ylim(15, 60)
    axes[0].set_xlabel("time [s]")
    axes[0].set_ylabel("RMS residual [µm]")
    axes[0].grid(alpha=0.3)
    axes[0].legend(fontsize=6, ncol=2)
    if thermal is not None:
        t, rms, lim = thermal
        axes[1].plot(t, rms * UM, lw=1.1, label="DMPC, thermal drift")
        axes[1].plot(t, lim * UM, "k--", lw=1.0, label="instantaneous static limit")
        axes[1].legend(fontsize=8)
    axes[1].set_xlabel("time [s]")
    axes[1].set_ylabel("RMS residual [µm]")
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    return figures.save(fig, path)


def findings(rows) -> list:
    met = [r["case"] for r in rows if r["verdict"] == "met"]
    missed = [f"{r['case']} ({r['verdict'][9:]})" for r in rows if r["verdict"] != "met"]
    out = [f"Goals met in {len(met)} of {len(rows)} cases"
           + (f"; not met: {', '.join(missed)}." if missed else ".")]
    mm = [r for r in rows if r.get("floor_um") is not None]
    if mm:
        out.append(
            "Offset-free on every plant of the mismatch set: the last-50 mean ends "
            f"{min(r['above_limit_pct'] for r in mm):+.2f} … {max(r['above_limit_pct'] for r in mm):+.2f} % "
            "from that plant's static limit; the first second is "
            f"{min(r['above_floor_pct'] for r in mm):+.2f} … {max(r['above_floor_pct'] for r in mm):+.2f} % "
            "above that plant's floor, settling at steps "
            f"{min(r['settle_step'] for r in mm)} … {max(r['settle_step'] for r in mm)}.")
    for r in rows:
        if isinstance(r.get("recovery_steps"), int) or (r.get("recovery_steps") is None):
            out.append(f"{r['case']}: back within 5 % of the static limit "
                       + (f"{r['recovery_steps']} steps after the event"
                          if r["recovery_steps"] is not None else "never")
                       + f", last-50 mean {r['last50_mean_um']:.2f} µm "
                       f"({r['above_limit_pct']:+.2f} % of the limit {r['static_limit_um']:.2f} µm).")
        if r.get("thermal_worst_pct") is not None:
            out.append(f"{r['case']}: after the first second the RMS is on average "
                       f"{r['thermal_mean_pct']:+.2f} % from the instantaneous static limit of the "
                       f"drifting shape, {r['thermal_worst_pct']:+.2f} % at the worst step; "
                       f"{r['thermal_steps_over']} of {r['thermal_steps']} steps are more than "
                       f"{GOALS['thermal_pct']:g} % above it (the figure's lower panel). What "
                       "is left is mostly DIC noise passed through the filter's state estimate "
                       "into the commands (seed 0, 200 steps: the nominal plant alone has its "
                       "worst step +1.43 % above its limit); the default filter's slow gain (`--kalman-state 0.01`) passes little of it, "
                       "one gain of 0.1 passed +4.11 % here (`--kalman-state 0.1 --kalman-fast "
                       "0`), and no one gain meets this goal and the impulse's (docs/model.md, "
                       "'What limits the impulse and the drift goals').")
        if "impulse" in r["case"] and isinstance(r.get("recovery_steps"), int):
            out.append(f"{r['case']}: the recovery is the estimator's, not the actuators': with "
                       "the plant's exact state (`--estimator truth`) the same DMPC, and the "
                       "CMPC, are back in 6 steps (seed 0, 200 steps); the default filter's fast "
                       "gain (`--kalman-fast 0.3`, used from the impulse's innovation on) gives 6 "
                       "too, where its slow gain alone would take 26 steps and one gain of 0.1 "
                       "takes 11 (docs/model.md).")
    return out
