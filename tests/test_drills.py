"""Nothing lost: drills that kill the coordinator or the plant, or hang an agent,
over real processes (`launch.py run`, loopback, multicast off); the run directory is complete
whatever dies, the exit code says whether a drill asked for it."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from harness import reaped

ROOT = Path(__file__).resolve().parent.parent


def _run(out, *extra, timeout=400):
    return subprocess.run([sys.executable, "launch.py", "run", "--out", str(out), "--no-monitor",
                           "--no-multicast", "--quiet", "--namespace", out.name, *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _drill(out, *extra):
    """A drill run that must end with exit code 0: (process, summary, trajectory, records)."""
    p = _run(out, *extra)
    assert p.returncode == 0, p.stderr[-2000:]
    return (p, *_complete(out))


def _complete(out):
    s = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz", allow_pickle=False) as f:
        traj = {k: f[k] for k in f.files}
    lines = (out / "telemetry.jsonl").read_text().splitlines()
    return s, traj, [json.loads(line) for line in lines]


def test_kill_coordinator_drill_leaves_a_complete_run_dir(tmp_path):
    p, s, traj, records = _drill(tmp_path / "killcoord", "--steps", "10", "--kill", "coordinator@5")
    lost = s["coordinator_lost"]
    assert lost["planned"] and lost["step"] == 5 and lost["plant_policy"] == "hold"
    assert s["lost_roles"] == [lost]
    assert s["steps"] == 10 and len(traj["rms_m"]) == 11 and np.all(np.isfinite(traj["rms_m"]))
    # the plant held the last command after the loss
    k = lost["plant_detected_at_step"]
    assert np.array_equal(traj["u"][k + 1], traj["u"][-1])
    steps = [r for r in records if r["kind"] == "step"]
    assert steps and max(r["k"] for r in steps) <= 5       # what the coordinator did before
    assert "coordinator lost" in p.stdout and "drill" in p.stdout


@pytest.mark.slow
def test_kill_plant_drill_leaves_a_complete_run_dir(tmp_path):
    p, s, traj, records = _drill(tmp_path / "killplant", "--steps", "12", "--kill", "plant@6")
    lost = s["plant_lost"]
    assert lost["planned"] and 4 <= lost["step"] <= 6
    assert len(traj["rms_m"]) == lost["step"] + 1 and np.all(np.isfinite(traj["rms_m"]))
    assert np.all(np.isfinite(traj["max_abs_m"]))
    assert any(r["kind"] == "step" for r in records)


@pytest.mark.slow
def test_an_unplanned_coordinator_death_is_a_complete_run_dir_and_exit_1(tmp_path):
    out = tmp_path / "crash"
    proc = subprocess.Popen([sys.executable, "launch.py", "run", "--out", str(out),
                             "--no-monitor", "--no-multicast", "--quiet", "--namespace", "crash",
                             "--steps", "2000"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    with reaped(proc):
        coord = None
        t_end = time.monotonic() + 300
        while time.monotonic() < t_end and coord is None:
            time.sleep(0.5)
            log = out / "logs" / "plant.log"
            if log.exists() and "plant ready" in log.read_text(errors="replace"):
                for d in Path("/proc").iterdir():
                    if d.name.isdigit():
                        try:
                            cmd = (d / "cmdline").read_bytes().split(b"\0")
                        except OSError:
                            continue
                        if b"coordinator" in cmd and str(out).encode() + b"/run-config.json" in cmd:
                            coord = int(d.name)
        assert coord is not None
        time.sleep(4.0)                                # some steps under the coordinator
        os.kill(coord, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 1, stderr[-2000:]
    assert "the coordinator was lost at step" in stderr and "no drill asked for it" in stderr
    s, traj, _ = _complete(out)
    assert s["coordinator_lost"]["planned"] is False and s["steps"] == 2000


@pytest.mark.slow
def test_a_hung_agent_costs_one_deadline_and_is_reported(tmp_path):
    out = tmp_path / "hang"
    p, s, traj, records = _drill(out, "--steps", "40", "--hang", "3@10")
    assert s["hung_agents"][0]["id"] == 3 and s["hung_agents"][0]["step"] == 10
    late = {x["id"]: x for x in s["late_agents"]}
    # one deadline for the hung agent in the whole run, not one per step (on a loaded machine
    # another agent's first, cold solve of step 0 may miss one too: it answers and is back)
    assert late[3]["deadlines_missed"] == 1 and 9 <= late[3]["first_step"] <= 10
    assert all(x["first_step"] == 0 and x["deadlines_missed"] == 1
               for i, x in late.items() if i != 3), late
    steps = {r["k"]: r for r in records if r["kind"] == "step"}
    assert all(steps[k]["live"][2] == 0 for k in range(12, 40))
    assert all(steps[k]["live"][i] == 1 for k in range(12, 40) for i in (0, 1, 3, 4, 5))
    log = (out / "logs" / "coordinator.log").read_text()
    assert "WARNING" in log and "agent 3 missed the iteration deadline" in log
    assert "late / hung agents" in p.stdout


@pytest.mark.slow
def test_a_run_out_of_time_still_keeps_the_steps_done(tmp_path):
    """The launcher's time budget ends the run: RunFailed carries the summary of the steps
    done (launch.py run writes it into the run directory and exits 1)."""
    from bus_schemas.zenoh_transport import BusOptions
    from launcher.config import RunConfig
    from launcher.zenoh_run import RunFailed, run_zenoh

    with pytest.raises(RunFailed, match="did not finish") as ei:
        run_zenoh(RunConfig(steps=100000, transport="zenoh"), tmp_path,
                  BusOptions(namespace="budget", multicast_scouting=False), timeout_s=45.0)
    summary, records, traj = ei.value.result
    assert summary["steps"] > 5 and len(traj["rms_m"]) == summary["steps"] + 1
    assert "did not finish" in summary["failed"] and summary["security"]["tls"]
