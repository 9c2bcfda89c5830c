"""Run directory outputs (docs/design.md section 10): summary.json, telemetry.jsonl, trajectory.npz.

RMS figures are the true plant displacement at the observation points, not the noisy DIC.
The trajectory arrays have one row per published measurement k = 0..K (row 0 is the initial
state, with u = 0 applied before it).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


RUN_DIR_MARKERS = ("summary.json", "run-config.json", "telemetry.jsonl", "roles", "logs")


def default_run_dir(parent="runs") -> Path:
    """A new, empty ``runs/<timestamp>`` (created here): ``-2``, ``-3``, ... are appended when
    runs start in the same second, and the creation itself claims the name, so two runs never
    share a directory."""
    base = Path(parent) / time.strftime("%Y%m%d-%H%M%S")
    base.parent.mkdir(parents=True, exist_ok=True)
    n = 1
    while True:
        d = base if n == 1 else base.with_name(f"{base.name}-{n}")
        try:
            d.mkdir()
            return d
        except FileExistsError:
            n += 1


def claim_run_dir(out=None, replace: bool = False) -> Path:
    """The run directory: ``out`` (``--out``) or a new `default_run_dir`. An existing
    ``out`` must be empty, so that no file of an older run mixes into this one; with
    ``replace`` (``--force``) an older run directory (one holding a summary.json,
    run-config.json, telemetry.jsonl, roles/ or logs/) is deleted first, never anything else.
    ValueError with the reason otherwise."""
    import shutil

    if out is None:
        return default_run_dir()
    d = Path(out)
    if d.exists() and not d.is_dir():
        raise ValueError(f"--out {d}: exists and is not a directory")
    if d.is_dir() and any(d.iterdir()):
        if not replace:
            raise ValueError(f"--out {d}: exists and is not empty (its files would mix with "
                             "this run's); give a new directory, or --force to replace that run")
        if not any((d / m).exists() for m in RUN_DIR_MARKERS):
            raise ValueError(f"--out {d}: --force replaces only an older run directory (one "
                             "with summary.json or run-config.json), and this is not one")
        shutil.rmtree(d)
    d.mkdir(parents=True, exist_ok=True)
    return d


def _stats(values) -> dict:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"median": None, "p99": None, "max": None}
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def summarize(cfg, trajectory: dict, steps: list, bvls_rms_m: float, *, transport: str,
              failed_agents=(), rejected: dict | None = None, deadline_misses: int = 0,
              extra: dict | None = None) -> dict:
    """The summary.json dictionary (docs/design.md section 10 keys, plus a few more)."""
    rms = trajectory["rms_m"]
    u = trajectory["u"][1:] if len(trajectory["u"]) > 1 else trajectory["u"]
    iters = [s["iterations"] for s in steps]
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
        "step_time_ms": _stats([s["step_ms"] for s in steps]),
        "iterations": {"mean": float(np.mean(iters)) if iters else 0.0,
                       "max": int(max(iters)) if iters else 0},
        "converged_steps": int(sum(bool(s.get("converged")) for s in steps)),
        "deadline_misses": int(deadline_misses),
        "failed_agents": list(failed_agents),
        "absent_agent_steps": absent_agent_steps(steps),
        "voltage_min_v": float(np.min(u)),
        "voltage_max_v": float(np.max(u)),
        "rejected_messages": dict(rejected or {}),
        "combine": getattr(cfg, "combine_rule", None),
        "combine_note": getattr(cfg, "combine_note", None),
    }
    summary["rejected_messages_total"] = int(sum(summary["rejected_messages"].values()))
    if extra:
        summary.update(extra)
    return summary


def absent_agent_steps(steps) -> dict:
    """{agent id: steps it was not live in}, for the agents absent at least once (killed, late,
    or never seen: a run that had to start without an agent says so here)."""
    out: dict[str, int] = {}
    for rec in steps:
        for i, live in enumerate(rec.get("live") or (), start=1):
            if not live:
                out[str(i)] = out.get(str(i), 0) + 1
    return out


def failed_agents_report(kills, events, rms_m=None) -> list:
    """Each kill with the step it happened before, the coordinator's detection of it, and what
    happened to the true RMS residual: at the kill and just before the next kill (or the end)."""
    out = []
    steps = sorted({k["step"] for k in kills})
    for kill in kills:
        det = next((e for e in events if e["event"] == "agent-dead" and e["agent"] == kill["id"]
                    and e["wall_s"] >= kill["wall_s"] - 1e-3), None)
        out.append({"id": kill["id"], "killed_before_step": kill["step"],
                    "detected_at_step": None if det is None else det["k"],
                    "detection_latency_ms": None if det is None
                    else max(0.0, 1e3 * (det["wall_s"] - kill["wall_s"]))})
        if rms_m is not None and len(rms_m):
            later = [k for k in steps if k > kill["step"]]
            until = min(later[0] if later else len(rms_m) - 1, len(rms_m) - 1)
            out[-1]["rms_at_kill_m"] = float(rms_m[min(kill["step"], len(rms_m) - 1)])
            out[-1]["rms_before_next_event_m"] = float(rms_m[until])
    return out


def write_run(out_dir, summary: dict, records: list, trajectory: dict) -> Path:
    """Write summary.json, telemetry.jsonl and trajectory.npz into ``out_dir`` (created)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=jsonable) + "\n")
    with open(out / "telemetry.jsonl", "w") as f:
        for rec in records:
            f.write(json.dumps(rec, default=jsonable) + "\n")
    np.savez(out / "trajectory.npz", t=trajectory["t"], rms_m=trajectory["rms_m"],
             u=trajectory["u"], y=trajectory["y"], max_abs_m=trajectory["max_abs_m"])
    return out


def jsonable(o):
    """json.dumps default for numpy arrays and scalars."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def role_cpu(run_dir, steps: int) -> dict | None:
    """CPU time per step of each role process of a Zenoh run [ms] (all its threads, while it
    served its loop: ``loop.cpu_s`` of ``roles/<role>.json``, launcher/roles.py), their sum,
    and the sum over the loop's wall time of the busiest role (utilisation of the cores)."""
    roles = Path(run_dir) / "roles"
    out, wall = {}, 0.0
    for f in sorted(roles.glob("*.json")):
        try:
            loop = json.loads(f.read_text()).get("loop") or {}
        except (OSError, json.JSONDecodeError):
            continue
        if "cpu_s" in loop and steps > 0:
            out[f.stem] = 1e3 * loop["cpu_s"] / steps
            wall = max(wall, loop.get("wall_s", 0.0))
    if not out:
        return None
    agents = [v for k, v in out.items() if k.startswith("agent-")]
    total = sum(out.values())
    return {"per_role_ms_per_step": out, "agents_ms_per_step": sum(agents),
            "total_ms_per_step": total,
            "cores_busy": (total * steps / 1e3) / wall if wall > 0 else None}
