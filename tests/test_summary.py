"""The run summary (launcher/summary.py) on a hand-checkable run, and the paper's numbers in one
module (launcher/paper.py)."""
import re
from pathlib import Path

import numpy as np
import pytest

from launcher import paper
from launcher.config import RunConfig
from launcher.summary import collect_summary

ROOT = Path(__file__).resolve().parent.parent


def _run():
    """Three steps: RMS 100 → 50 → 40 → 20 µm, agent 2 killed before step 1 and seen dead at
    step 1, agent 3 late once at step 2."""
    traj = {"t": np.arange(4) * 0.02, "rms_m": np.array([100.0, 50.0, 40.0, 20.0]) * 1e-6,
            "max_abs_m": np.array([200.0, 90.0, 70.0, 35.0]) * 1e-6,
            "u": np.array([[0.0, 0.0], [150.0, 10.0], [120.0, 20.0], [100.0, 5.0]]),
            "y": np.zeros((4, 3))}
    live = [True] * 6
    records = [{"kind": "step", "k": 0, "iterations": 4, "converged": True, "step_ms": 2.0,
                "live": live},
               {"kind": "iteration", "k": 0, "p": 1},
               {"kind": "step", "k": 1, "iterations": 6, "converged": False, "step_ms": 4.0,
                "live": [True, False] + [True] * 4},
               {"kind": "step", "k": 2, "iterations": 2, "converged": True, "step_ms": 3.0,
                "live": [True, False, False] + [True] * 3}]
    events = [{"event": "agent-dead", "agent": 2, "k": 1, "wall_s": 10.5},
              {"event": "agent-late", "agent": 3, "k": 2, "wall_s": 11.0},
              {"event": "started"}]
    kills = [{"id": 2, "step": 1, "wall_s": 10.0}]
    return traj, records, events, kills


def test_collect_summary_of_a_hand_checked_run():
    traj, records, events, kills = _run()
    s = collect_summary(RunConfig(steps=3), traj, records, 15e-6, transport="inproc",
                        events=events, kills=kills, rejected=[{"size": 1}, {"size": 2, "decode": 1}],
                        build_s=0.5, plant_rejected_commands=0)
    assert s["steps"] == 3 and s["transport"] == "inproc"
    assert s["rms_initial_m"] == pytest.approx(100e-6, rel=1e-15)
    assert s["reduction_pct"] == pytest.approx(80.0, rel=1e-12)
    assert s["iterations"] == {"mean": 4.0, "max": 6} and s["converged_steps"] == 2
    assert s["step_time_ms"]["median"] == 3.0 and s["step_time_ms"]["max"] == 4.0
    assert (s["voltage_min_v"], s["voltage_max_v"]) == (5.0, 150.0)   # row 0 (before u) left out
    assert s["absent_agent_steps"] == {"2": 2, "3": 1}
    [f] = s["failed_agents"]
    assert (f["id"], f["killed_before_step"], f["detected_at_step"]) == (2, 1, 1)
    assert f["detection_latency_ms"] == pytest.approx(500.0)
    assert f["rms_at_kill_m"] == traj["rms_m"][1] and f["rms_before_next_event_m"] == traj["rms_m"][3]
    assert s["late_agents"] == [{"id": 3, "first_step": 2, "deadlines_missed": 1}]
    assert s["late_agent_events"] == 1
    assert s["rejected_messages"] == {"size": 3, "decode": 1}
    assert s["rejected_messages_total"] == 4
    assert s["build_s"] == 0.5 and s["plant_rejected_commands"] == 0


def test_a_static_baseline_has_the_same_keys_but_the_closed_loop_ones():
    traj, records, events, kills = _run()
    loop = collect_summary(RunConfig(steps=3), traj, records, 15e-6, transport="inproc",
                           events=events, kills=kills, build_s=0.1, plant_rejected_commands=0)
    static = collect_summary(RunConfig(steps=3, controller="ls"), traj, records[:1], 15e-6,
                             transport="none", extra={"online_cpu_ms": 1.0})
    assert set(loop) - set(static) == {"build_s", "plant_rejected_commands"}
    assert set(static) - set(loop) == {"online_cpu_ms"}
    assert static["agents"] == 0 and static["failed_agents"] == []


# each value of launcher/paper.py as a literal elsewhere in launcher/ would be a second definition
_PAPER_VALUES = {f"{v:.2f}" for t in paper.TABLE3.values() for v in t} | {
    f"{v:.2f}" for t in (*paper.TABLE4.values(), *paper.TABLE6.values()) for v in t} | {
    f"{v:.2f}" for v in paper.TABLE5.values()} | {"80.82", "80.8", "158.37"}


def test_the_paper_numbers_are_written_only_in_launcher_paper():
    hits = []
    for path in sorted((ROOT / "launcher").rglob("*.py")):
        if path.name == "paper.py":
            continue
        for n, line in enumerate(path.read_text().splitlines(), start=1):
            code = line.split("#")[0]
            for value in _PAPER_VALUES:
                if re.search(rf"(?<![\d.]){re.escape(value)}(?![\d])", code):
                    hits.append(f"{path.relative_to(ROOT)}:{n}: {value}")
    assert not hits, hits


def test_one_distribution_helper():
    """`distribution` is the summary's and the bench's median / p99: numpy's, by hand here."""
    from launcher.summary import distribution

    v = [4.0, 1.0, 3.0, 2.0]
    d = distribution(v)
    assert set(d) == {"median", "p99", "max"} and d["median"] == 2.5 and d["max"] == 4.0
    assert abs(d["p99"] - (3.0 + 0.97 * (4.0 - 3.0))) < 1e-12     # linear between the top two
    assert distribution(v, ("min", "n"), scale=1e3) == {"min": 1e3, "n": 4}
    assert distribution([], ("median", "n")) == {"median": None, "n": 0}
    assert abs(distribution(v, ("p90",))["p90"] - 3.7) < 1e-12


def test_no_other_module_takes_a_percentile():
    """The benchmarks and the launcher summarise a sample by `distribution` alone."""
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    takes = [str(p.relative_to(root)) for folder in ("benchmarks", "launcher", "coordinator")
             for p in (root / folder).rglob("*.py")
             if "percentile(" in p.read_text() and p != root / "launcher" / "summary.py"]
    assert not takes, takes


def test_a_run_that_never_reached_step_0_is_a_one_line_failure(tmp_path):
    """The plant wrote its files but recorded no state (the coordinator never started step
    0): the launcher says so in one line, it does not index an empty trajectory."""
    import json

    from launcher.zenoh_run import RunFailed, _gather

    roles = tmp_path / "roles"
    roles.mkdir()
    np.savez(roles / "plant.npz", t=np.zeros(0), rms_m=np.zeros(0), u=np.zeros((0, 30)),
             max_abs_m=np.zeros(0))
    (roles / "plant.json").write_text(json.dumps({"events": [], "deadline_misses": 0}))
    with pytest.raises(RunFailed, match=r"^no step was run: the plant recorded no state"):
        _gather(RunConfig(), tmp_path, 0.0, [], [], None, 0.0)
