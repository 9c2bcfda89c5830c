"""Table V, the decomposition level with exterior free (docs/design.md section 4): DMPC with
every agent at level 1, agent 1 at level 2 and the rest at 1, every agent at level 2, and at
the top level, beside the CMPC; final RMS residual [µm] and the agents' static model error."""
from __future__ import annotations

import numpy as np

from launcher import figures, paper
from launcher.experiments.cache import run_case
from launcher.experiments.study import UM, ExperimentResult, Options, bvls_limit_m, paper_values

COLUMNS = ["case", "description", "rms_um", "paper_rms_um", "max_abs_um", "mean_last_50_um",
           "ptp_last_50_um", "iterations_mean", "model_error_pct"]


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
                     "paper_rms_um": paper.TABLE5.get(pkey) if pkey else None,
                     "max_abs_um": run.max_abs_um,
                     "mean_last_50_um": run.tail_stats()[0], "ptp_last_50_um": run.tail_stats()[1],
                     "iterations_mean": run.summary["iterations"]["mean"],
                     "model_error_pct": 100 * err})
        curves.append((label if label == "CMPC" else f"{label}: {desc}", run.traj["t"],
                       run.traj["rms_m"]))
    rows.insert(0, {"case": "uncontrolled", "description": "u = 0 (target RMS)",
                    "rms_um": first.summary["rms_initial_m"] * UM,
                    "paper_rms_um": paper.TABLE5["uncontrolled"],
                    "max_abs_um": float(np.max(np.abs(model.target))) * UM, "iterations_mean": None,
                    "mean_last_50_um": None, "ptp_last_50_um": None, "model_error_pct": None})
    fig = figures.rms_curves_figure(curves, opt.out / "table5_rms.png",
                                    "DMPC (default settings) with exterior free: decomposition level (Table V)",
                                    hlines=[("bounded LS static limit", bvls_limit_m(model))],
                                    reference="CMPC")
    return ExperimentResult(
        "table5", "Decomposition level with exterior free", "Table V",
        COLUMNS, rows,
        notes=[f"Final RMS after {opt.n_steps} steps. DMPC with `--exterior free` (only the region's "
               "own elements, the decoupled subsystem of eq. 12), otherwise the default DMPC of "
               "`launch.py run` (cooperative cost, interaction all, 8 uneven held blocks, the "
               "subspace combination). Case 2 builds the system with agent 1's model at level 2 "
               "(launcher.run.execute, `agent_levels`). `model_error_pct`: mean over "
               "agents of the relative Frobenius error of the model's static response to its own "
               "inputs at its observation points, against the plant's."],
        figures=[fig], findings=findings(rows))


def findings(rows) -> list:
    r = {row["case"]: row["rms_um"] for row in rows}
    e = {row["case"]: row["model_error_pct"] for row in rows}
    ptp = {row["case"]: row["ptp_last_50_um"] for row in rows}
    osc = [c for c in ("case 1", "case 2", "case 3") if ptp[c] is not None and ptp[c] > 10.0]
    monotone = r["case 1"] >= r["case 2"] >= r["case 3"] >= r["top"] - 1e-6
    out = [
        f"Ours: case 1 {r['case 1']:.1f}, case 2 {r['case 2']:.1f}, case 3 {r['case 3']:.1f}, top "
        f"{r['top']:.1f}, CMPC {r['CMPC']:.1f} µm; paper "
        f"{paper_values(paper.TABLE5[c] for c in ('case 1', 'case 2', 'case 3'))}, CMPC "
        f"{paper.TABLE5['CMPC']:.2f} µm. "
        + ("The trend is the paper's: the higher the level, the more of the structure a model "
           "holds, the smaller the residual." if monotone else
           "Only part of the paper's trend appears: the top level (whole structure) equals the "
           "CMPC and is far better than levels 1 and 2, but levels 1, mixed and 2 do not "
           "improve in the paper's order."),
        f"Why the spread is so much larger than the paper's "
        f"{paper.TABLE5['case 1'] - paper.TABLE5['case 3']:.0f} µm: a model with its exterior "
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
        out.append(
            "Not every case settles: " + ", ".join(
                f"{c} swings by {ptp[c]:.0f} µm peak to peak over the last 50 steps" for c in osc)
            + ", so the final values of these cases are snapshots of an oscillation (compare "
            "`mean_last_50_um`): with model errors this large the cooperative iteration "
            "does not give a stable closed loop.")
    return out
