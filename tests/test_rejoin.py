"""A restarted agent rejoins a converging iteration (controllers/node.py, the estimate's
handover): after ``--kill 3@20 --restart 3@30`` the others hand it their filter's state, its
cost is theirs to the last bit and the subspace rule takes its proposals again; the iterations
per step and the converged steps are those of the run without the drill within 10 steps of
the restart (before: a Jacobi step at every iteration, p_max for the rest of the run)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _run(out, *extra):
    p = subprocess.run([sys.executable, "launch.py", "run", "--steps", "60", "--quiet",
                        "--no-monitor", "--no-multicast", "--namespace", out.name,
                        "--out", str(out), *extra],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    records = [json.loads(line) for line in (out / "telemetry.jsonl").read_text().splitlines()]
    steps = {r["k"]: r for r in records if r.get("kind") == "step"}
    fallbacks = {}
    for r in records:
        if r.get("kind") == "iteration":
            fallbacks[r["k"]] = r.get("fallbacks", 0)
    return steps, fallbacks


def _check(tmp_path, *transport):
    clean, _ = _run(tmp_path / "clean", *transport)
    drill, fallbacks = _run(tmp_path / "drill", *transport, "--kill", "3@20", "--restart", "3@30")
    after = range(40, 60)                         # within 10 steps of the restart
    assert all(drill[k]["live"][2] == 1 for k in after)
    assert all(drill[k]["converged"] for k in after)
    assert fallbacks[59] == fallbacks[40]         # no Jacobi step since
    mean = lambda steps: sum(steps[k]["iterations"] for k in after) / len(after)
    assert mean(drill) <= mean(clean) + 0.5, (mean(drill), mean(clean))


def test_a_restarted_agent_rejoins_a_converging_iteration_in_process(tmp_path):
    _check(tmp_path, "--transport", "inproc")


@pytest.mark.slow
def test_a_restarted_agent_rejoins_a_converging_iteration_over_zenoh(tmp_path):
    _check(tmp_path, "--transport", "zenoh")
