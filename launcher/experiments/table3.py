"""Table III / Fig. 6, the model check: the static response to a uniform voltage on all
actuators (RMS and max |w| over the observation points [µm]) beside the paper's."""
from __future__ import annotations

import numpy as np

from launcher import figures, paper
from launcher.experiments.study import UM, ExperimentResult, Options, static_field

COLUMNS = ["voltage_v", "rms_um", "paper_rms_um", "paper_rms_exp_um", "max_um", "paper_max_um",
           "paper_max_exp_um", "rms_ratio"]


def exp_table3(model, opt: Options) -> ExperimentResult:
    """Table III / Fig. 6: static response to a uniform voltage on all actuators."""
    from plant.statics import static_influence_matrix, uniform_voltage_response

    G = static_influence_matrix(model)
    rows = []
    for v, (mx_e, mx_n, rms_e, rms_n) in paper.TABLE3.items():
        rms, mx = uniform_voltage_response(model, v, G)
        rows.append({"voltage_v": v, "rms_um": rms * UM, "paper_rms_um": rms_n,
                     "paper_rms_exp_um": rms_e, "max_um": mx * UM, "paper_max_um": mx_n,
                     "paper_max_exp_um": mx_e, "rms_ratio": rms * UM / rms_n})
    opt.say(f"  [table3] static solves: 70 V RMS {rows[1]['rms_um']:.2f} µm")
    w70 = static_field(model, np.full(model.n_inputs, 70.0))
    fig = figures.field_figure(
        model, [("z-displacement w, 70 V on all 30 actuators (static)", w70)],
        opt.out / "table3_field_70V.png", ncols=1)
    return ExperimentResult(
        "table3", "Model check: uniform voltage on all actuators", "Table III, Fig. 6",
        COLUMNS, rows,
        notes=["Static solve K x = D u with the same voltage on every actuator; RMS and max |w| "
               "over the observation points (the paper's DIC surface). `paper_*` are the paper's "
               "numerical values, `paper_*_exp` its experiment."],
        figures=[fig], findings=findings(rows))


def findings(rows) -> list:
    ratio = float(np.mean([r["rms_ratio"] for r in rows]))
    return [f"The model responds linearly as the paper's does (RMS ∝ V), but {ratio:.2f}× "
            "stronger: with the actuator eccentricity chosen so that the bounded "
            "least-squares limit gives the paper's ≈ 80 % reduction (docs/design.md section 3), "
            "the uniform-voltage response cannot also match Table III.",
            "The 70 V field is a trough rather than a bowl: the laminate is much stiffer "
            "along x (0° fibres outermost, D11 ≈ 4.4 D22), so the uniform actuator moments "
            "bend the plate mainly about the x axis and it rises toward the corners at "
            "±y. The paper's Fig. 6 is a picture without numbers; its text calls the "
            "numerical and measured fields 'very close' to each other, which we cannot "
            "check in detail."]
