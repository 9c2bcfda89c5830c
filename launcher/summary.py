"""The run summary (summary.json, docs/design.md section 10): built by `collect_summary` for
every runner (in-process, Zenoh processes, the static baselines, the experiments' runs) and
shown by `print_summary` beside the paper's numbers (launcher/paper.py).

RMS figures are the true plant displacement at the observation points [m], not the noisy DIC;
voltages in V, times in ms (``build_s`` in s).
"""
from __future__ import annotations

import sys

import numpy as np

from bus_schemas.telemetry import AgentDead, AgentLate, AgentRefused
from launcher import paper


def collect_summary(cfg, trajectory: dict, records: list, bvls_rms_m: float, *, transport: str,
                    events=(), kills=(), hangs=(), rejected=(), deadline_misses: int = 0,
                    build_s: float | None = None, plant_rejected_commands: int | None = None,
                    plant: dict | None = None, extra: dict | None = None) -> dict:
    """The summary.json dictionary of one run.

    ``trajectory``: the plant's (``t``, ``rms_m``, ``max_abs_m``, ``u``, ``y``; row 0 the
    initial state); ``records``: the coordinator's step and iteration records; ``events``: the
    coordinator's events (``agent-dead``, ``agent-late``, …); ``kills``: the launcher's kill
    drills ({id, step, wall_s}); ``hangs``: its hang drills ({id, step}); ``rejected``: the
    reject counts {kind: n} of each node, summed
    here; ``build_s`` / ``plant_rejected_commands``: given by the closed-loop runners (left out
    of a static baseline's summary); ``plant``: `plant_report` (a plant that is not the model);
    ``extra``: the runner's own keys (a Zenoh run's lost roles,
    restarts, latency, security; a baseline's static residual), added last.
    """
    rms = trajectory["rms_m"]
    u = trajectory["u"][1:] if len(trajectory["u"]) > 1 else trajectory["u"]
    steps = [r for r in records if r.get("kind") == "step"]
    iters = [s["iterations"] for s in steps]
    agent_events = [e for e in events if "event" in e and "agent" in e]
    counts: dict = {}
    for node_counts in rejected:
        for kind, n in node_counts.items():
            counts[kind] = counts.get(kind, 0) + n
    rms0, rms_final = float(rms[0]), float(rms[-1])
    summary = {
        "controller": cfg.controller,
        "agents": cfg.n_agents if cfg.controller in ("dmpc", "cmpc") else 0,
        "steps": int(len(rms) - 1),
        "transport": transport,
        "config": cfg.as_dict(),
        "rms_initial_m": rms0,
        "rms_final_m": rms_final,
        "max_abs_final_m": float(trajectory["max_abs_m"][-1]),
        "reduction_pct": 100.0 * (1.0 - rms_final / rms0) if rms0 > 0 else 0.0,
        "bvls_limit_rms_m": float(bvls_rms_m),
        "settle_step": settling_step(rms),
        "step_time_ms": distribution([s["step_ms"] for s in steps]),
        "iterations": {"mean": float(np.mean(iters)) if iters else 0.0,
                       "max": int(max(iters)) if iters else 0},
        "converged_steps": int(sum(bool(s.get("converged")) for s in steps)),
        "deadline_misses": int(deadline_misses),
        "failed_agents": failed_agents_report(kills, agent_events, rms, hangs),
        "absent_agent_steps": absent_agent_steps(steps),
        "late_agents": late_agents_report(agent_events),
        "late_agent_events": sum(e["event"] == AgentLate.name for e in agent_events),
        "refused_agents": [{"id": int(e["agent"]), "step": int(e["k"]), "why": e.get("why")}
                           for e in agent_events if e["event"] == AgentRefused.name],
        "voltage_min_v": float(np.min(u)),
        "voltage_max_v": float(np.max(u)),
        "rejected_messages": counts,
        "rejected_messages_total": int(sum(counts.values())),
        "combine": getattr(cfg, "combine_rule", None),
        "combine_note": getattr(cfg, "combine_note", None),
    }
    if build_s is not None:
        summary["build_s"] = build_s
    if plant_rejected_commands is not None:
        summary["plant_rejected_commands"] = plant_rejected_commands
    if plant is not None:
        summary["plant"] = plant
    if extra:
        summary.update(extra)
    return summary


def moving_median(values, window: int = 5) -> np.ndarray:
    """The centred moving median (K,) of ``values`` (K,) over ``window`` (odd) samples, the
    window cut at both ends to the samples there are (a monotone sequence is its own median)."""
    v = np.asarray(values, dtype=float)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be an odd number >= 1, got {window}")
    h = window // 2
    return np.array([np.median(v[max(0, k - h):k + h + 1]) for k in range(v.size)])


def settling_step(rms, band: float = 0.05, tail: int = 20, window: int = 5) -> int:
    """The first step k from which the moving median (`moving_median`, ``window`` samples) of
    the RMS stays within ``band``·final of final, the mean of the last ``tail`` values, for
    every j ≥ k (0 if it never leaves the band). The median ignores the DIC noise's excursions
    of fewer than window/2 samples (a lone sample outside the band does not restart the clock),
    and equals the RMS where that is monotone (a transient's settling step is unchanged)."""
    rms = np.asarray(rms, dtype=float)
    if rms.size == 0:
        raise ValueError("settling_step needs at least one value")
    final = rms[-min(tail, rms.size):].mean()
    med = moving_median(rms, window)
    outside = np.flatnonzero(np.abs(med - final) > band * abs(final))
    return 0 if outside.size == 0 else int(outside[-1] + 1)


def recovery_steps(rms, reference, k0: int, band: float = 0.05, window: int = 5) -> int | None:
    """Steps after ``k0`` until the moving median of the RMS (K+1,) is back within ``band`` of
    ``reference`` (K+1,) or a scalar [same unit] for good (None: never back)."""
    rms = np.asarray(rms, dtype=float)
    ref = np.broadcast_to(np.asarray(reference, dtype=float), rms.shape)
    med = moving_median(rms, window)
    outside = np.flatnonzero(np.abs(med[k0:] - ref[k0:]) > band * np.abs(ref[k0:]))
    if outside.size and outside[-1] == rms.size - 1 - k0:
        return None
    return 0 if outside.size == 0 else int(outside[-1] + 1)


def relative_rms_gap(rms, rms_ref, from_step: int = 10) -> np.ndarray:
    """|rms(k) − rms_ref(k)| / rms_ref(k) for from_step ≤ k < min(len(rms), len(rms_ref))
    (a fraction; empty when one history is that short): how far a run's RMS history (K+1,) is
    from a reference run's, e.g. the DMPC's from the CMPC's of the same scenario and seed."""
    a, b = np.asarray(rms, dtype=float), np.asarray(rms_ref, dtype=float)
    n = min(a.size, b.size)
    if n <= from_step:
        return np.empty(0)
    return np.abs(a[from_step:n] - b[from_step:n]) / b[from_step:n]


def plant_report(cfg, model, plant_model) -> dict | None:
    """The summary's ``plant``: how the plant differed from the controllers' model (the
    mismatch, each actuator's authority factor, the disturbance) and that plant's
    bounded least-squares static limit [m]; None for the nominal plant without disturbance."""
    from dataclasses import asdict

    from plant.statics import bounded_least_squares

    mm, dist = cfg.plant_mismatch, cfg.plant_disturbance
    if mm.is_nominal and dist.is_none:
        return None
    return {"mismatch": asdict(mm),
            "authority_factors": mm.authority_factors(model.n_inputs).tolist(),
            "disturbance": {k: (list(v) if isinstance(v, tuple) else v)
                            for k, v in asdict(dist).items()},
            "bvls_limit_rms_m": float(bounded_least_squares(plant_model).residual_rms_m)}


#: What `distribution` can report of a sample.
_STATISTICS = {"median": np.median, "p99": lambda v: np.percentile(v, 99),
               "p90": lambda v: np.percentile(v, 90), "max": np.max, "min": np.min}


def distribution(values, keys=("median", "p99", "max"), scale: float = 1.0) -> dict:
    """The statistics ``keys`` (of median, p99, p90, max, min, and n: the sample size) of
    ``values`` × ``scale`` as floats; None for each but n of an empty sample. The one place
    that summarises a distribution: the summary's step time and latency, the bench's
    figures."""
    v = scale * np.asarray(list(values), dtype=float)           # × 1.0 is exact
    return {k: int(v.size) if k == "n" else float(_STATISTICS[k](v)) if v.size else None
            for k in keys}


def absent_agent_steps(steps) -> dict:
    """{agent id: steps it was not live in}, for the agents absent at least once (killed, late,
    or never seen: a run that had to start without an agent says so here)."""
    out: dict[str, int] = {}
    for rec in steps:
        for i, live in enumerate(rec.get("live") or (), start=1):
            if not live:
                out[str(i)] = out.get(str(i), 0) + 1
    return out


def failed_agents_report(kills, events, rms_m=None, hangs=()) -> list:
    """Every agent death of the run, in the order they happened.

    Each kill drill (``planned``: true) with the step it happened before, the coordinator's
    detection of it, and what happened to the true RMS residual: at the kill and just before
    the next kill (or the end). Each death no drill asked for (``planned``: false: the
    coordinator's ``agent-dead`` event that no kill explains — a crash, a kill from outside, a
    host lost) with the step the coordinator saw it at (``died_at_step``; -1: before step 0).
    A hung agent (``hangs``: the ``--hang`` drills, {id, step}) whose token expired is its
    drill's (``planned``: "hang")."""
    out = []
    steps = sorted({k["step"] for k in kills})
    explained = set()
    for kill in kills:
        n_det = next((n for n, e in enumerate(events) if e["event"] == AgentDead.name
                      and n not in explained and e["agent"] == kill["id"]
                      and (e.get("wall_s") or 0.0) >= kill["wall_s"] - 1e-3), None)
        det = None if n_det is None else events[n_det]
        explained.add(n_det)
        out.append({"id": kill["id"], "planned": True, "killed_before_step": kill["step"],
                    "detected_at_step": None if det is None else det["k"],
                    "detection_latency_ms": None if det is None
                    else max(0.0, 1e3 * (det["wall_s"] - kill["wall_s"]))})
        if rms_m is not None and len(rms_m):
            later = [k for k in steps if k > kill["step"]]
            until = min(later[0] if later else len(rms_m) - 1, len(rms_m) - 1)
            out[-1]["rms_at_kill_m"] = float(rms_m[min(kill["step"], len(rms_m) - 1)])
            out[-1]["rms_before_next_event_m"] = float(rms_m[until])
    hung = {int(h["id"]): int(h["step"]) for h in hangs}
    for n, e in enumerate(events):
        if e.get("event") != AgentDead.name or n in explained:
            continue
        k = int(e["k"]) if e.get("k") is not None else None
        drill = int(e["agent"]) in hung and (k is None or k >= hung[int(e["agent"])] - 1)
        out.append({"id": int(e["agent"]), "planned": "hang" if drill else False,
                    "died_at_step": k, "detected_at_step": k})
    return out


def failed_agents_text(failed) -> str:
    """The final table's "failed agents": id (step, drill / unplanned) for each death."""
    def one(f):
        step = f.get("killed_before_step", f.get("died_at_step"))
        how = {True: "drill", "hang": "hang drill"}.get(f.get("planned"), "unplanned")
        return f"{f['id']} (step {step}, {how})"
    return ", ".join(one(f) for f in failed) or "none"


def late_agents_report(events) -> list:
    """Each agent that missed an iteration deadline: the first step it did, how many
    deadlines it missed in all (a hung agent costs one per episode, coordinator/node.py)."""
    out: dict = {}
    for e in events:
        if e.get("event") == AgentLate.name:
            x = out.setdefault(int(e["agent"]), {"id": int(e["agent"]), "first_step": int(e["k"]),
                                                 "deadlines_missed": 0})
            x["deadlines_missed"] += 1
    return [out[i] for i in sorted(out)]


def print_summary(summary: dict, out_dir, stream=sys.stdout) -> None:
    """The summary as a table, each figure beside the paper's, and the run directory."""
    from rich.console import Console
    from rich.table import Table

    s = summary
    table = Table(title=f"{s['controller'].upper()} run, {s['agents']} agents, {s['steps']} steps "
                        f"({s['transport']})")
    table.add_column("figure")
    table.add_column("ours", justify="right")
    table.add_column("paper", justify="right")
    um = 1e6
    table.add_row("initial RMS residual", f"{s['rms_initial_m'] * um:.2f} µm",
                  f"{paper.UNCONTROLLED_RMS_UM:.2f} µm")
    table.add_row("final RMS residual", f"{s['rms_final_m'] * um:.2f} µm",
                  f"{paper.TABLE4['DMPC'][0]:.2f} µm (DMPC)")
    table.add_row("reduction", f"{s['reduction_pct']:.1f} %", f"{paper.FIG7.reduction_pct:.1f} %")
    table.add_row("bounded least-squares limit", f"{s['bvls_limit_rms_m'] * um:.2f} µm", "")
    if s.get("plant"):
        table.add_row("the perturbed plant's static limit",
                      f"{s['plant']['bvls_limit_rms_m'] * um:.2f} µm", "")
    if s.get("settle_step") is not None:
        table.add_row("settling step (5 % band on a 5-sample median)", str(s["settle_step"]), "")
    table.add_row("final max |residual|", f"{s['max_abs_final_m'] * um:.2f} µm", "")
    st = s["step_time_ms"]
    if st["median"] is not None:
        table.add_row("step time median / p99", f"{st['median']:.2f} / {st['p99']:.2f} ms",
                      f"{paper.TABLE4['DMPC'][1]:.2f} ms")
    lat = s.get("command_latency_ms") or {}
    if lat.get("median") is not None:
        table.add_row("loop latency median / p99 (measurement published → command at the plant)",
                      f"{lat['median']:.2f} / {lat['p99']:.2f} ms", "")
    table.add_row("iterations mean / max", f"{s['iterations']['mean']:.2f} / {s['iterations']['max']}", "")
    table.add_row("voltages", f"{s['voltage_min_v']:.1f} … {s['voltage_max_v']:.1f} V",
                  "{:.0f} … {:.0f} V".format(*paper.VOLTAGE_RANGE_V))
    table.add_row("failed agents", failed_agents_text(s["failed_agents"]), "")
    absent = s.get("absent_agent_steps") or {}
    table.add_row("agents absent (steps)",
                  ", ".join(f"{i} ({n})" for i, n in sorted(absent.items(), key=lambda x: int(x[0])))
                  or "none", "")
    late = s.get("late_agents") or []
    if late:
        table.add_row("late / hung agents (first step, deadlines missed)",
                      ", ".join(f"{x['id']} ({x['first_step']}, {x['deadlines_missed']})"
                                for x in late), "")
    for x in s.get("lost_roles") or ():
        table.add_row(f"{x['role']} lost", f"step {x['step']}"
                      + (" (drill)" if x.get("planned") else " [bold red](unplanned)[/]")
                      + (f", back at step {x['back_at_step']}"
                         if x.get("back_at_step") is not None else "")
                      + (f" ({x['why']})" if x.get("why") else ""), "")
    for line in s.get("results_not_written") or ():
        table.add_row("[bold red]not written[/]", line, "")
    table.add_row("rejected messages", str(s["rejected_messages_total"]), "")
    first = (s.get("startup") or {}).get("first_step_s")
    if first is not None:
        table.add_row("start-up (launch to step 0)", f"{first:.1f} s", "")
    sec = s.get("security")
    if sec is not None:
        table.add_row("security", "mutual TLS + ACL" if sec.get("tls") else
                      "[bold red]INSECURE[/]: plain TCP, no authentication", "")
    console = Console(file=stream)
    console.print(table)
    console.print(f"run directory: {out_dir}")
