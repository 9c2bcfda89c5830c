"""The cooperative study (beyond the paper): Algorithm 1 offline from rest with the local or the
cooperative cost, ω = 1/6 … 1 and the subspace combination, at levels 1, 2 and top: how many
iterations reach the CMPC cost (within 0.1 %), beside each setting's closed-loop RMS [µm]."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from controllers.mpc import COST_MODES
from launcher import figures
from launcher.config import RunConfig
from launcher.experiments.cache import run_case
from launcher.experiments.study import ExperimentResult, Options

COST_GAP = 1e-3           # "within 0.1 % of the CMPC cost"


def columns(P: int) -> list:
    return ["level", "cost", "omega", "iterations_to_0.1pct", "gap_after_15_pct",
            f"gap_after_{P}_pct", "closed_loop_rms_um", "paper"]


def gap_row(level: str, cost: str, omega: str, gaps: np.ndarray, closed_rms_um) -> dict:
    """The table row of one setting from its relative gaps (P,) after each iteration."""
    P = gaps.size
    hit = np.flatnonzero(gaps <= COST_GAP)
    return {"level": level, "cost": cost, "omega": omega,
            "iterations_to_0.1pct": int(hit[0]) + 1 if hit.size else None,
            "gap_after_15_pct": 100 * float(gaps[min(14, P - 1)]),
            f"gap_after_{P}_pct": 100 * float(gaps[-1]),
            "closed_loop_rms_um": closed_rms_um, "paper": None}


def _reached(gaps: np.ndarray) -> str:
    hit = np.flatnonzero(gaps <= COST_GAP)
    return (f"0.1 % after {hit[0] + 1} iterations" if hit.size else
            f"gap {100 * gaps[-1]:.3g} % after {gaps.size}")


def cooperative_iteration_study(model, cfg: RunConfig, omegas, P: int, cent=None,
                                rule: str = "jacobi") -> dict:
    """Iterate Algorithm 1 (docs/design.md section 6) offline from rest (x = ẋ = 0, U⁰ = 0; the first
    step of every run, the largest move) for ``P`` iterations with ``cfg``'s agents and each ω of
    ``omegas``; returns {ω: gaps (P,)}, the relative gap (Φ(Uᵖ) − Φ*) / Φ* of the centralized
    cost of each accepted Uᵖ, Φ* the CMPC optimum (the box QP of the whole problem).
    ``cent``: a CMPC `System` of the same settings, built if not given. ``rule="subspace"``:
    the subspace combination instead ({"subspace": gaps}; a shared cost only)."""
    from coordinator.iteration import make_combiner, shift_map_for, shift_moves_for
    from launcher.system import build_system

    dist = build_system(replace(cfg, combine=rule), model)   # (subspace: extended blocks)
    if cent is None:
        cent = build_system(replace(cfg, controller="cmpc", kill=(), restart=()), model)
    cmpc = cent.make_mpc(1)
    cmpc.set_state(np.zeros(2 * cmpc.model.n_retained))
    nm = dist.settings.n_moves
    phi_star = cmpc.cost(cmpc.solve(np.zeros((model.n_inputs, nm))).U.ravel())
    # the subspace rule as a run builds it (`System.make_combiner`): with the coarse level the
    # coordinator holds the shared Hessian and the agents send no G-products
    coarse = dist.coarse_data(rule) if rule == "subspace" else {}
    runs = ([("subspace", "subspace", {"tol": 0.0, **coarse})] if rule == "subspace" else
            [(om, "jacobi", {"omega": om, "eps": 0.0}) for om in omegas])
    out = {}
    for key, name, kw in runs:
        mpcs = {i: dist.make_mpc(i) for i in dist.agent_ids}
        for m in mpcs.values():
            m.set_state(np.zeros(2 * m.model.n_retained))
        it = make_combiner(name, dist.agent_inputs, model.n_inputs, nm, pmax=P,
                           u_min=model.u_min, u_max=model.u_max,
                           shift_moves=shift_moves_for(dist.settings),
                           shift_map=shift_map_for(dist.settings), **kw)
        U = it.start_step(0, {i: True for i in mpcs})
        gaps = np.empty(P)
        for p in range(P):
            U, _, _ = it.combine({i: m.solve(U) for i, m in mpcs.items()})
            gaps[p] = (cmpc.cost(U.ravel()) - phi_star) / abs(phi_star)
        out[key] = gaps
    return out


def exp_cooperative(model, opt: Options) -> ExperimentResult:
    """Beyond the paper: local vs cooperative cost and ω, iterations to reach the CMPC cost."""
    from launcher.system import build_system

    P = opt.coop_iterations
    omegas = [(1 / 6, "1/6"), (1 / 3, "1/3"), (0.5, "1/2"), (1.0, "1")]
    rows, panels, cent = [], [], None
    for level in ("1", "2", "top"):
        curves = []
        for cost in COST_MODES:
            closed = run_case(model, opt, f"closed loop, level {level}, {cost}",
                              opt.paper_config(level=level, cost=cost), tag="cooperative")
            t0 = time.perf_counter()
            cfg = opt.paper_config(level=level, cost=cost, estimator="truth", noise=0.0)
            if cent is None:
                cent = build_system(replace(cfg, controller="cmpc"), model)
            study = cooperative_iteration_study(model, cfg, [om for om, _ in omegas], P, cent)
            for om, om_txt in omegas:
                gaps = study[om]
                rows.append(gap_row(level, cost, om_txt, gaps,
                                    closed.rms_um if om_txt == "1/6" else None))
                curves.append((f"{cost}, ω = {om_txt}", gaps))
                opt.say(f"  [cooperative] level {level}, {cost}, ω = {om_txt}: "
                        + _reached(gaps))
            if level == "top" and cost == "cooperative":
                gaps = cooperative_iteration_study(model, cfg, (), P, cent, rule="subspace")["subspace"]
                rows.append(gap_row(level, cost, "subspace", gaps, None))
                curves.append(("cooperative, subspace", gaps))
                opt.say("  [cooperative] level top, subspace: " + _reached(gaps))
            opt.say(f"  [cooperative] offline study, level {level}, {cost}: "
                    f"{time.perf_counter() - t0:.1f} s")
        panels.append((f"level {level}", curves))
    fig = figure(panels, opt.out / "cooperative.png", P)
    return ExperimentResult(
        "cooperative", "Cost mode and ω: iterations to reach the CMPC cost", "beyond the paper",
        columns(P), rows,
        notes=["Offline, at the first step (plate at rest, U⁰ = 0, exact state): Algorithm 1 with "
               f"each setting for {P} iterations; the gap is (Φ(Uᵖ) − Φ*)/Φ* of the centralized "
               "cost Φ of the accepted trajectories, Φ* the CMPC optimum. Exterior condensed, "
               f"interaction all. `closed_loop_rms_um`: final RMS of a {opt.n_steps}-step run "
               "with the paper's settings (ω = 1/6, Nu = 1 over T = 0.16 s, N = 10) and the "
               "default estimator. Beyond the paper: no paper values."],
        figures=[fig], findings=findings(rows, P))


def findings(rows, P: int) -> list:
    """``P``: the offline iterations of each setting."""
    top = [r for r in rows if r["level"] == "top" and r["cost"] == "cooperative"
           and r["omega"] != "subspace"]
    sub = next(r for r in rows if r["omega"] == "subspace")
    reached = [r for r in top if r["iterations_to_0.1pct"] is not None]
    return [
        "At the top level with the cooperative cost, every agent minimizes the same centralized "
        "cost, and the iteration reaches the CMPC cost within 0.1 %: "
        + ", ".join(f"ω = {r['omega']}: {r['iterations_to_0.1pct'] or f'not within {P}'}"
                    for r in top)
        + " iterations from rest (Stewart et al. 2010). "
        + ("" if len(reached) == len(top) else "Larger ω can fail: the Jacobi-type iteration "
           "overshoots when several agents move the same coupled surface at once."),
        "The subspace combination (the default, docs/design.md section 6) reaches 0.1 % after "
        + (f"{sub['iterations_to_0.1pct']} iteration{'s' * (sub['iterations_to_0.1pct'] > 1)}"
           if sub["iterations_to_0.1pct"] else
           f"more than {P} iterations (gap {sub[f'gap_after_{P}_pct']:.3g} % after {P})")
        + " from rest: it minimises the cost exactly over the agents' directions (split by "
        "actuator, each agent's extended block where --overlap K > 0, and the "
        "previous steps split by agent), from what the agents send with their proposals.",
        "At level 1 the cooperative and the local cost give the same iterates: an agent's model "
        "then holds only its own sector's observation points, and the cooperative weights 1/S "
        "only scale its cost. "
        "With the local cost, or with level-1/2 models (an agent holds only its region's "
        "observation points), the fixed point is not the centralized optimum: the gap stalls "
        "above 0.1 % (see the table), and the closed-loop residual is larger. The paper's "
        "local-cost DMPC (eq. 38) is therefore a Nash-type scheme; the cooperative cost is what "
        "makes the DMPC equal to the CMPC.",
    ]


def figure(panels, path, P):
    plt = figures.pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 4.4), sharey=True)
    for ax, (title, curves) in zip(np.atleast_1d(axes), panels):
        for label, gap in curves:
            ls = "-" if label.startswith("cooperative") else "--"
            ax.semilogy(np.arange(1, gap.size + 1), np.maximum(gap, 1e-12), ls=ls, lw=1.2,
                        label=label)
        ax.axhline(COST_GAP, color="k", lw=0.8, ls=":", label="0.1 %")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("iteration p")
        ax.grid(alpha=0.3, which="both")
    np.atleast_1d(axes)[0].set_ylabel("(Φ(Uᵖ) − Φ_CMPC) / Φ_CMPC")
    np.atleast_1d(axes)[-1].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Convergence to the centralized cost from rest ({P} iterations)", fontsize=11)
    fig.tight_layout()
    return figures.save(fig, path)
