"""Fig. 10, the interaction modes: the default DMPC with every agent predicting all other
agents' inputs, its neighbours' or none, beside the CMPC; final RMS [µm] and residual fields."""
from __future__ import annotations

import numpy as np

from launcher import figures
from launcher.experiments.cache import run_case
from launcher.experiments.study import UM, ExperimentResult, Options, static_field, target_nodes

COLUMNS = ["mode", "rms_um", "max_abs_um", "mean_rms_last_20_um", "paper"]


def exp_fig10(model, opt: Options) -> ExperimentResult:
    """Fig. 10: interaction modes all / neighbors / none beside CMPC."""
    cases = [("DMPC1 (all)", opt.config(interaction="all")),
             ("DMPC2 (neighbors)", opt.config(interaction="neighbors")),
             ("DMPC3 (none)", opt.config(interaction="none")),
             ("CMPC", opt.config(controller="cmpc"))]
    rows, curves, panels = [], [], []
    zt = target_nodes(model, cases[0][1])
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
    return ExperimentResult(
        "fig10", "Interaction modes", "Fig. 10",
        COLUMNS, rows,
        notes=["Default DMPC (top level, exterior condensed, cooperative) with each interaction "
               "mode: which other agents' inputs an agent predicts with. Inputs left out are not "
               "predicted; the Kalman filter's disturbance absorbs what it can. The paper gives "
               "Fig. 10 without numbers; `paper` states its ordering. The fields are the static "
               "response to each run's last command: for a mode that has not settled (compare "
               "`rms_um` with `mean_rms_last_20_um` and the curves) they are a snapshot."],
        figures=[f1, f2], findings=findings(rows))


def findings(rows) -> list:
    r = {row["mode"]: row["rms_um"] for row in rows}
    order_ok = r["DMPC1 (all)"] <= r["DMPC2 (neighbors)"] <= r["DMPC3 (none)"]
    return [f"Ours: all {r['DMPC1 (all)']:.1f}, neighbors {r['DMPC2 (neighbors)']:.1f}, none "
            f"{r['DMPC3 (none)']:.1f}, CMPC {r['CMPC']:.1f} µm. "
            + ("The paper's ordering (DMPC1 < DMPC2 < DMPC3, DMPC1 → CMPC) holds. "
               if order_ok else "The paper's ordering does not fully hold here. ")
            + "The penalty for ignoring other sectors is much larger than in the paper: "
            "each sector's actuators bend the whole plate, so an agent that does not "
            "predict its neighbours' inputs double-counts the correction they make."]
