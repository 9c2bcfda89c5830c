"""Fig. 7: the default DMPC's RMS residual over time [µm] and the residual fields w − z_d at
the start and at the end (the static response to the last command), beside the paper's."""
from __future__ import annotations

import numpy as np

from launcher import figures, paper
from launcher.experiments.cache import run_case
from launcher.experiments.study import UM, ExperimentResult, Options, static_field, target_nodes

COLUMNS = ["quantity", "ours_um", "paper_um"]


def exp_fig7(model, opt: Options) -> ExperimentResult:
    """Fig. 7: RMS over time and the initial and final residual fields."""
    cfg = opt.config()
    run = run_case(model, opt, "DMPC", cfg, tag="fig7")
    zt = target_nodes(model, cfg)
    w_final = static_field(model, run.u_final)
    fig = figures.rms_with_fields_figure(
        model, run.traj["t"], run.traj["rms_m"], -zt, w_final - zt, opt.out / "fig7.png",
        "DMPC (the default of launch.py run): RMS residual over time (true displacement at the "
        "observation points)")
    obs_static = w_final[model.obs_nodes] - model.target
    static_rms = float(np.sqrt(np.mean(obs_static ** 2)))
    s = run.summary
    rows = [
        {"quantity": "initial RMS residual", "ours_um": s["rms_initial_m"] * UM,
         "paper_um": paper.FIG7.initial_um},
        {"quantity": "final RMS residual", "ours_um": s["rms_final_m"] * UM,
         "paper_um": paper.FIG7.final_um},
        {"quantity": "reduction [%]", "ours_um": s["reduction_pct"],
         "paper_um": paper.FIG7.reduction_pct},
        {"quantity": "bounded LS limit (static)", "ours_um": s["bvls_limit_rms_m"] * UM, "paper_um": None},
        {"quantity": "final field drawn: static response to u(K), RMS at obs. points",
         "ours_um": static_rms * UM, "paper_um": None},
    ]
    return ExperimentResult(
        "fig7", "RMS residual over time and residual fields", "Fig. 7", COLUMNS, rows,
        notes=["Default DMPC. The fields are the residual w − z_d at every mesh node: initially "
               "−z_d (flat plate); at the end the static response to the last command, which "
               "equals the settled plant to the precision shown in the last row (against the "
               "run's final RMS). Dotted circle: the inscribed circle holding the observation "
               "points; the hexagon's corners lie outside the controlled region."],
        figures=[fig], findings=findings(s))


def findings(s: dict) -> list:
    """``s``: the run's summary."""
    p = paper.FIG7
    return [f"RMS falls from {s['rms_initial_m'] * UM:.1f} to {s['rms_final_m'] * UM:.1f} µm "
            f"(−{s['reduction_pct']:.1f} %), paper {p.initial_um:.0f} → {p.final_um:.1f} µm "
            f"(−{p.reduction_pct:.1f} %): agreement by "
            "construction of the model (the eccentricity was chosen for this reduction), "
            "and the DMPC reaches the model's static limit "
            f"({s['bvls_limit_rms_m'] * UM:.1f} µm). The final residual keeps the "
            "anisotropic pattern of the plate: too high in two lobes toward ±y, too low "
            "at the rim near ±x (along the stiff 0° fibres), where the actuators that "
            "would correct it already sit at 0 or 150 V."]
