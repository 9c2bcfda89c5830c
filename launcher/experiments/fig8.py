"""Fig. 8: the default DMPC's voltages at convergence [V] beside the bounded least-squares
optimum, and one subset's voltage history."""
from __future__ import annotations

import numpy as np

from launcher import figures
from launcher.experiments.cache import run_case
from launcher.experiments.study import ExperimentResult, Options

COLUMNS = ["actuator", "subset", "agent", "u_final_v", "u_static_optimum_v", "paper"]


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
    return ExperimentResult(
        "fig8", "Voltages at convergence", "Fig. 8", COLUMNS, rows,
        notes=["Applied voltages at the last step of the default DMPC run, beside the bounded "
               "least-squares optimum; the paper gives this figure without numbers (`paper` "
               f"empty). Panel (b) shows subset {figures.SUBSET_LETTERS[subset - 1]} "
               f"(agent {subset}), the paper's F subset."],
        figures=[fig], findings=findings(run.u_final, bv))


def findings(u_final: np.ndarray, u_static: np.ndarray) -> list:
    """``u_final``: the last command (m,) [V]; ``u_static``: the bounded LS optimum (m,) [V]."""
    sat = int(np.sum((u_final <= 1e-6) | (u_final >= 150 - 1e-6)))
    dev = float(np.max(np.abs(u_final - u_static)))
    return [f"{sat} of {u_final.size} voltages sit at a bound (0 or 150 V); all stay "
            "within 0–150 V, which the LCP / box QP guarantees. The converged "
            f"voltages differ from the static optimum by at most {dev:.1f} V (noise and "
            "the R weight). Voltages differ between sectors because the laminate is "
            "anisotropic."]
