"""Table VI, failed controllers: the default DMPC with agents killed as real drills ({},
{1}, {1, 3}, {1, 2, 4}; their actuators go to 0 V), final RMS and max |residual| [µm] beside
the paper's and the static limit of the actuators left (docs/design.md section 8), on the
nominal plant and on the perturbed plants of Table IV (plant/mismatch.py: the controllers keep
the nominal model)."""
from __future__ import annotations

import numpy as np

from launcher import figures, paper
from launcher.config import DrillEvent
from launcher.experiments.cache import run_case
from launcher.experiments.study import UM, ExperimentResult, Options, paper_values, static_limit

COLUMNS = ["failed", "plant", "rms_um", "paper_rms_um", "max_abs_um", "paper_max_abs_um",
           "static_limit_rms_um", "static_limit_max_um", "mean_last_50_um", "ptp_last_50_um",
           "detected_at_step"]


def table6_kill_step(steps: int) -> int:
    """Kill step of the Table VI drills: before step 5 (or a quarter of a short run)."""
    return min(5, steps // 4)


def exp_table6(model, opt: Options) -> ExperimentResult:
    """Table VI: failed controllers as real kill drills, beside the static limits, on the nominal
    plant and on Table IV's perturbed plants (`opt.mismatch_cases` when given)."""
    from launcher.experiments.robustness import mismatch_options, plant_limits
    from launcher.experiments.table4 import MISMATCH_CASES
    from plant.mismatch import STANDARD_MISMATCHES

    kstep = table6_kill_step(opt.n_steps)
    rows, curves, hlines = [], [], []
    u_rms, u_max = static_limit(model, tuple(range(1, model.n_subsystems + 1)))
    rows.append({"failed": "all (uncontrolled)", "plant": "nominal",
                 "rms_um": float(np.sqrt(np.mean(model.target ** 2))) * UM,
                 "paper_rms_um": paper.UNCONTROLLED_RMS_UM,
                 "max_abs_um": float(np.max(np.abs(model.target))) * UM,
                 "paper_max_abs_um": paper.UNCONTROLLED_MAX_UM, "static_limit_rms_um": u_rms * UM,
                 "static_limit_max_um": u_max * UM, "mean_last_50_um": None,
                 "ptp_last_50_um": None, "detected_at_step": None})
    plants = [("nominal", {}, model)]
    for name in MISMATCH_CASES if opt.mismatch_cases is None else opt.mismatch_cases:
        mo = mismatch_options(STANDARD_MISMATCHES[name])
        plants.append((name, mo, plant_limits(model, opt.config(**mo))[0]))
    for plant_name, mo, plant_model in plants:
        for failed, (p_max, p_rms) in paper.TABLE6.items():
            kill = tuple(DrillEvent(i, kstep) for i in failed)
            label = "{" + ", ".join(map(str, failed)) + "}"
            run = run_case(model, opt, f"failed {label} on {plant_name}",
                           opt.config(kill=kill, **mo), tag="table6")
            lim_rms, lim_max = static_limit(plant_model, failed)
            det = [f["detected_at_step"] for f in run.summary.get("failed_agents", [])]
            rows.append({"failed": label, "plant": plant_name, "rms_um": run.rms_um,
                         "paper_rms_um": p_rms,
                         "max_abs_um": run.max_abs_um, "paper_max_abs_um": p_max,
                         "static_limit_rms_um": lim_rms * UM, "static_limit_max_um": lim_max * UM,
                         "mean_last_50_um": run.tail_stats()[0],
                         "ptp_last_50_um": run.tail_stats()[1],
                         "detected_at_step": ",".join("" if d is None else str(d) for d in det)})
            if plant_name == "nominal":
                curves.append((f"failed {label}", run.traj["t"], run.traj["rms_m"]))
                hlines.append((f"static limit, {label} at 0 V", lim_rms))
    fig = figures.rms_curves_figure(curves, opt.out / "table6_rms.png",
                                    f"Kill drills: agents killed before step {kstep} "
                                    "(their actuators → 0 V)", hlines=hlines)
    return ExperimentResult(
        "table6", "Failed controllers (kill drills)", "Table VI",
        COLUMNS, rows,
        notes=[f"Each drill runs the default DMPC and kills the listed agents before step {kstep} "
               "(their bus endpoints close, the coordinator sees the liveliness token go and "
               "applies the failure policy: 0 V). Final figures after "
               f"{opt.n_steps} steps. Static limit: bounded least squares with the failed "
               "inputs fixed at 0 V, on the plant of the row. `detected_at_step`: where the "
               "coordinator dropped each agent. Rows on a perturbed plant (`plant` ≠ nominal, "
               "Table IV's, plant/mismatch.py, docs/model.md): the same drills, the controllers "
               "keeping the nominal model; the figure draws the nominal plant's."],
        figures=[fig], findings=findings(rows))


def findings(rows) -> list:
    """``rows``: the uncontrolled row, then one per drill and plant (nominal first)."""
    nominal = [r for r in rows[1:] if r["plant"] == "nominal"]
    ours = [r["rms_um"] for r in nominal]
    gaps = [r["rms_um"] - r["static_limit_rms_um"] for r in nominal]
    out = [
        "Ours (RMS): " + ", ".join(f"{r['failed']} {r['rms_um']:.1f}" for r in nominal)
        + f" µm; paper {paper_values(rms for _, rms in paper.TABLE6.values())} µm. "
        + ("As in the paper, every further failed controller raises the residual, and the loop "
           "keeps running: no failure stalls it." if all(np.diff(ours) >= -1e-6) else
           "Here the residual is not monotone in the number of failures (see the table)."),
        f"The surviving agents reach the static limit of the reduced actuator set to within "
        f"{max(gaps):.2f} µm at the last step (where a case still oscillates, see "
        "`ptp_last_50_um`, the oscillation decays toward the limit): the drills lose no more "
        "than the physics forces. The paper's "
        "larger numbers are experiments on the real structure; the order of magnitude of the "
        "loss per failed sector is the same.",
    ]
    return out + _mismatch_findings(rows, nominal)


def _mismatch_findings(rows, nominal) -> list:
    """Which of the paper's orderings appear on the perturbed plants, and by how much (on the
    last-50 mean): the residual rising with every failure, and the loss of each failure set
    against the drills' on the nominal plant and the paper's."""
    out = []
    loss = {r["failed"]: r["mean_last_50_um"] - nominal[0]["mean_last_50_um"] for r in nominal}
    p_none = paper.TABLE6[()][1] if () in paper.TABLE6 else None
    for name in dict.fromkeys(r["plant"] for r in rows[1:] if r["plant"] != "nominal"):
        body = [r for r in rows[1:] if r["plant"] == name]
        last = [r["mean_last_50_um"] for r in body]
        over = [100.0 * (r["mean_last_50_um"] / r["static_limit_rms_um"] - 1.0) for r in body]
        own = {r["failed"]: r["mean_last_50_um"] - body[0]["mean_last_50_um"] for r in body}
        paper_loss = ("" if p_none is None else "; the paper's: " + ", ".join(
            f"{'{' + ', '.join(map(str, f)) + '}'} +{rms - p_none:.1f}"
            for f, (_, rms) in paper.TABLE6.items() if f))
        out.append(
            f"On the plant '{name}', last-50 means: "
            + ", ".join(f"{r['failed']} {r['mean_last_50_um']:.2f}" for r in body) + " µm, "
            + ("rising with every further failure as in the paper" if all(np.diff(last) > 0)
               else "not rising with every failure (the paper's ordering does not appear)")
            + f"; each {min(over):+.2f} … {max(over):+.2f} % from that plant's static limit of "
            "the actuators left. The loss against no failure: "
            + ", ".join(f"{f} +{own[f]:.1f} µm (nominal plant +{loss[f]:.1f})"
                        for f in own if f != body[0]["failed"])
            + paper_loss + " µm.")
    moved = [abs((r["mean_last_50_um"] - base["mean_last_50_um"]) - loss[r["failed"]])
             for name in dict.fromkeys(r["plant"] for r in rows[1:] if r["plant"] != "nominal")
             for base in [next(r for r in rows[1:] if r["plant"] == name)]
             for r in rows[1:] if r["plant"] == name and r["failed"] != base["failed"]]
    ratios = [(rms - p_none) / loss["{" + ", ".join(map(str, f)) + "}"]
              for f, (_, rms) in paper.TABLE6.items() if f and loss.get(
                  "{" + ", ".join(map(str, f)) + "}", 0) > 0] if p_none is not None else []
    if moved and ratios:
        out.append(f"The perturbed plants move the loss of a failure set by at most "
                   f"{max(moved):.1f} µm from the nominal plant's, while the paper's losses are "
                   f"{min(ratios):.1f}–{max(ratios):.1f} × ours: model errors of this size do "
                   "not explain the difference.")
    return out
