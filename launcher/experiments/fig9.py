"""Fig. 9: cooperative iterations per step of the default DMPC (the subspace combination,
docs/design.md section 6) and of the DMPC with the paper's settings (eq. 34, ω = 1/6)."""
from __future__ import annotations

import numpy as np

from launcher import figures
from launcher.experiments.cache import run_case
from launcher.experiments.study import PAPER_SETTINGS, ExperimentResult, Options

COLUMNS = ["statistic", "ours", "paper"]


def exp_fig9(model, opt: Options) -> ExperimentResult:
    """Fig. 9: cooperative iterations per step, of the default DMPC and with the paper's
    settings."""
    sub = run_case(model, opt, "DMPC", opt.config(), tag="fig9")
    sits = np.array([s["iterations"] for s in sub.steps()])
    sconv = np.array([bool(s["converged"]) for s in sub.steps()])
    fig_sub = figures.iterations_figure(
        np.array([s["k"] for s in sub.steps()]), sits, sub.cfg.pmax, opt.out / "fig9.png",
        "Cooperative iterations per step (DMPC, the default: subspace combination)")
    cfg = opt.paper_config()
    run = run_case(model, opt, f"DMPC, {PAPER_SETTINGS}", cfg, tag="fig9")
    steps = run.steps()
    its = np.array([s["iterations"] for s in steps])
    k = np.array([s["k"] for s in steps])
    conv = np.array([bool(s["converged"]) for s in steps])
    rho = np.array([s.get("rho_max", np.nan) for s in steps], dtype=float)
    fig = figures.iterations_figure(k, its, cfg.pmax, opt.out / "fig9_paper.png",
                                    "Cooperative iterations per step (DMPC with the paper's "
                                    "settings: eq. 34, ω = 1/6)", rho=rho, eps=cfg.eps)
    tail = its[-min(50, its.size):]
    p = "paper's settings: "
    rows = [
        {"statistic": "DMPC (default): mean iterations per step", "ours": float(sits.mean()),
         "paper": None},
        {"statistic": "DMPC (default): steps stopped by the tolerance", "ours": int(sconv.sum()),
         "paper": None},
        {"statistic": "DMPC (default): max iterations", "ours": int(sits.max()), "paper": None},
        {"statistic": p + "mean iterations per step", "ours": float(its.mean()), "paper": None},
        {"statistic": p + "max iterations", "ours": int(its.max()), "paper": None},
        {"statistic": p + "steps converged (all ρ_i ≤ ε)", "ours": int(conv.sum()),
         "paper": None},
        {"statistic": p + f"steps stopped at p_max = {cfg.pmax}",
         "ours": int(np.sum(its >= cfg.pmax)), "paper": None},
        {"statistic": p + f"mean iterations, last {tail.size} steps", "ours": float(tail.mean()),
         "paper": None},
        {"statistic": p + "median max_i ρ_i at the stop [V]", "ours": float(np.nanmedian(rho)),
         "paper": None},
    ]
    return ExperimentResult(
        "fig9", "Iterations per step", "Fig. 9", COLUMNS, rows,
        notes=["From the coordinator's step records of the default DMPC (`launch.py run`: the "
               "subspace combination with 8 uneven blocks of 1,1,1,1,2,2,4,4 periods, stopped "
               "by its gap estimate, docs/design.md sections 5–6; fig9.png) and of the DMPC "
               f"with the {PAPER_SETTINGS} (fig9_paper.png). The paper shows the counts as a "
               "figure without numbers."],
        figures=[fig_sub, fig],
        findings=findings(its, rho, sits, sconv, cfg.pmax, cfg.eps))


def findings(its, rho, sits, sconv, pmax: int, eps: float) -> list:
    """``its`` / ``rho``: the paper's DMPC's iterations and max_i ρ_i [V] per step; ``sits`` /
    ``sconv``: the default DMPC's iterations and stops by the tolerance per step."""
    return [f"The default DMPC's subspace combination needs {sits.mean():.2f} iterations "
            f"per step (max {int(sits.max())}), {int(sconv.sum())} of {sits.size} steps "
            "stopped by its tolerance (the estimated distance to the optimum below "
            "0.01 % of the cost, `--stop gap`"
            + ("; the others are the saturated first steps, at p_max)."
               if sconv.sum() < sits.size else ")."),
            f"With the paper's settings: mean {its.mean():.1f} iterations per step, "
            f"{int(np.sum(its >= pmax))} of {its.size} steps stop at p_max = {pmax} instead of "
            f"ε = {eps:g}. With ω = 1/6 (a safe convex weight, docs/design.md section 11) each "
            "iteration moves only a sixth of the way, and with measurement noise the target "
            f"moves every step, so ε = 1e-8 V is rarely met: the median max_i ρ_i when a step "
            f"stops is {np.nanmedian(rho):.3g} V (the paper's Fig. 9 has no numbers in its "
            "text to compare with). Stopping at p_max costs little in the residual: every "
            "iterate is feasible, the warm start carries the progress over to the next step, "
            "and the run still ends near the static limit (table4), but it costs "
            f"{its.mean() / max(sits.mean(), 1e-9):.0f}× the default's iterations."]
