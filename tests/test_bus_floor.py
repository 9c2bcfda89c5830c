"""benchmarks/bench_bus_floor.py: the bus's own cost of a step at S agents, one process
per agent on a real Zenoh router (docs/performance.md, "What two cores can carry")."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import bench_bus_floor

REPO = Path(__file__).resolve().parent.parent


def test_floor_run_moves_every_message_at_the_scenarios_sizes():
    r = bench_bus_floor.measure(6, steps=20, warmup=3)
    assert (r["n_inputs"], r["inputs_per_agent"], r["n_moves"]) == (30, [5] * 6, 8)
    assert r["n_obs"] > 30
    assert r["step_ms"]["median"] > 0 and r["step_ms"]["p99"] >= r["step_ms"]["median"]
    c = r["cpu_ms_per_step"]
    assert c["per_agent"] > 0 and c["plant_coordinator"] > 0 and c["router"] >= 0
    assert c["all"] == pytest.approx(c["agents"] + c["router"] + c["plant_coordinator"],
                                     rel=1e-12)
    assert c["agents"] == pytest.approx(6 * c["per_agent"], rel=1e-12)


@pytest.mark.parametrize("args", [["--steps", "0"], ["--agents", "7"]])
def test_bad_arguments_are_one_line_errors(args):
    p = subprocess.run([sys.executable, "benchmarks/bench_bus_floor.py", *args], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "error:" in p.stderr and "Traceback" not in p.stderr
