"""Run directory outputs (docs/design.md section 10): summary.json, telemetry.jsonl, trajectory.npz.

The summary itself is built by launcher/summary.py. The trajectory arrays have one row per
published measurement k = 0..K (row 0 is the initial state, with u = 0 applied before it).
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
