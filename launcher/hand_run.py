"""What a hand-started run leaves (`launch.py plant|coordinator|agent` without the launcher,
docs/design.md section 10): the coordinator writes the run directory `launch.py run` writes
(summary.json, telemetry.jsonl, trajectory.npz; ``--out`` or a new runs/<timestamp>) and
prints the same final table; the plant writes its own trajectory (plant.npz) and plant.json
with its RMS there (launcher/roles.py).

The coordinator's host has no plant: the trajectory is the one the bus shows (each
measurement's time, outputs and inputs, and the plant's true RMS from its step telemetry,
NaN where that droppable telemetry was lost), `launcher.zenoh_run.BusRecord`, the same record
that stands in for a lost plant in a launcher's run.
"""
from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from bus_schemas import keys
from bus_schemas.transport import Message

log = logging.getLogger("reflector-dmpc")

#: how long the coordinator waits after the run for the plant's last RMS telemetry
TAIL_S = 1.0


class Watched:
    """A node whose every item ``sink`` sees first; telemetry items go to ``sink`` only (the
    node reads no telemetry: to it they would be malformed proposals). Every other member is
    the node's."""

    def __init__(self, node, namespace: str, sink):
        self._node, self._key, self._sink = node, keys.telemetry(namespace), sink

    def _theirs(self, item) -> bool:
        self._sink(item)
        return not (isinstance(item, Message) and item.key == self._key)

    def handle(self, item) -> None:
        if self._theirs(item):
            self._node.handle(item)

    def handle_batch(self, items) -> None:
        items = [it for it in items if self._theirs(it)]
        if hasattr(self._node, "handle_batch"):
            self._node.handle_batch(items)
        else:
            for it in items:
                self._node.handle(it)

    def __getattr__(self, name):
        return getattr(self._node, name)


def run_directory(out) -> Path:
    """``--out`` (created) or a new runs/<timestamp>."""
    from launcher.results import default_run_dir

    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        return Path(out)
    return default_run_dir()


def await_tail(transport, record, steps: int, timeout_s: float = TAIL_S) -> None:
    """Fold what still arrives until the plant's RMS of every step 0..``steps`` is in
    ``record`` or ``timeout_s`` passed."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and not all(k in record.rms for k in range(steps + 1)):
        record.fold(transport.receive(0.05))


def write_coordinator_run(cfg, system, node, record, bus_opts, out) -> Path | None:
    """The run directory of a hand-started run, from the coordinator: summary.json,
    telemetry.jsonl, trajectory.npz (the bus's trajectory) and coordinator.json, and the
    final table on stdout; None when no step was seen."""
    from launcher.results import write_run
    from launcher.summary import collect_summary, plant_report, print_summary
    from launcher.zenoh_run import security_summary
    from plant.statics import bounded_least_squares

    traj = record.trajectory()
    if len(traj["rms_m"]) == 0:
        return None
    summary = collect_summary(
        cfg, traj, node.records, bounded_least_squares(system.model).residual_rms_m,
        transport="zenoh", events=node.events, rejected=[node.rejects.counts, record.rejects.counts],
        plant=plant_report(cfg, system.model, system.plant_model()),
        extra={"started_by": "hand", "trajectory_from": "bus",
               "security": security_summary("insecure" if bus_opts.keys is None
                                            else str(bus_opts.keys))})
    d = run_directory(out)
    events = [dict(e, kind="event") for e in node.events]
    out_dir = write_run(d, summary, node.records + events, traj)
    print_summary(summary, out_dir)
    sys.stdout.flush()
    return out_dir

