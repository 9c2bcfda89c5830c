"""The experiments' closed-loop runs, each computed once per invocation (docs/experiments.md):
a `CaseRun` is one case's summary, records and trajectory from `launcher.run.execute` (the
runner of `launch.py run`), and `run_case` reuses a run whose configuration was seen before
(the default DMPC serves table4, table6 {}, fig7 … fig10)."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from launcher.config import RunConfig

UM = 1e6


@dataclass
class CaseRun:
    """A closed-loop run of one case: summary, telemetry records, trajectory (launcher.run)."""

    label: str
    cfg: RunConfig
    summary: dict
    records: list
    traj: dict
    seconds: float

    @property
    def rms_um(self) -> float:
        return self.summary["rms_final_m"] * UM

    @property
    def max_abs_um(self) -> float:
        return self.summary["max_abs_final_m"] * UM

    @property
    def u_final(self) -> np.ndarray:
        return np.asarray(self.traj["u"][-1], dtype=float)

    def tail_stats(self, n: int = 50) -> tuple[float, float]:
        """(mean, peak-to-peak) of the RMS residual over the last n steps [µm]: whether the
        final value is a settled level or a snapshot of an oscillation."""
        tail = np.asarray(self.traj["rms_m"][-min(n, len(self.traj["rms_m"]) - 1):]) * UM
        return float(tail.mean()), float(np.ptp(tail))

    def steps(self) -> list:
        return [r for r in self.records if r.get("kind") == "step"]

    def iterations(self) -> list:
        return [r for r in self.records if r.get("kind") == "iteration"]


class RunCache:
    """The runs of one invocation by (configuration, per-agent levels)."""

    def __init__(self):
        self._runs: dict = {}

    @staticmethod
    def key(cfg: RunConfig, agent_levels: dict | None) -> tuple:
        return cfg, tuple(sorted((agent_levels or {}).items()))

    def get(self, key) -> CaseRun | None:
        return self._runs.get(key)

    def put(self, key, run: CaseRun) -> None:
        self._runs[key] = run

    def items(self):
        return self._runs.items()


def run_case(model, options, label: str, cfg: RunConfig, agent_levels: dict | None = None,
             tag: str = "") -> CaseRun:
    """Run (or reuse, from ``options.runs``) the closed loop of ``cfg``; ``agent_levels``
    {agent id: level} overrides the level of single agents (Table V case 2,
    `launcher.run.execute`)."""
    from launcher.run import execute

    key = RunCache.key(cfg, agent_levels)
    run = options.runs.get(key)
    if run is not None:
        options.say(f"  [{tag}] {label}: reused ({run.rms_um:.2f} µm)")
        return CaseRun(label, cfg, run.summary, run.records, run.traj, 0.0)
    t0 = time.perf_counter()
    summary, records, traj = execute(cfg, model=model, agent_levels=agent_levels or None)
    run = CaseRun(label, cfg, summary, records, traj, time.perf_counter() - t0)
    options.runs.put(key, run)
    options.say(f"  [{tag}] {label}: final RMS {run.rms_um:.2f} µm, max {run.max_abs_um:.2f} µm "
                f"({run.seconds:.1f} s)")
    return run
