"""A hung agent in `--clock realtime` costs one deadline (docs/runtime.md, late or hung agent):
real processes on Zenoh over loopback (mutual TLS, multicast off), one pair of runs shared by
the tests. The hang run SIGSTOPs agent 3 before step 40 for the rest of the run and agent 5
before step 60 for 3 s (150 periods of 20 ms, `--resume 5@210`); the kill run kills agent 3
before step 40. Nothing here asserts a wall-clock time: what a load changes (deadline misses,
steps without an iteration) is compared with the kill run of the same moment."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bus_schemas.zenoh_transport import BusOptions
from launcher.config import DrillEvent, RunConfig
from launcher.run import execute
from launcher.zenoh_run import PlantClock

STEPS = 300
HANG3, HANG5, RESUME5 = 40, 60, 210


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for name, drills in (("kill", {"kill": (DrillEvent(3, HANG3),)}),
                         ("hang", {"hang": (DrillEvent(3, HANG3), DrillEvent(5, HANG5)),
                                   "resume": (DrillEvent(5, RESUME5),)})):
        cfg = RunConfig(steps=STEPS, transport="zenoh", clock="realtime", **drills)
        run_dir = tmp_path_factory.mktemp(f"rt-{name}")
        summary, records, traj = execute(
            cfg, run_dir=run_dir, bus=BusOptions(namespace=f"rt{name}", multicast_scouting=False))
        roles = run_dir / "roles"
        summary["deadline_miss_steps"] = json.loads(
            (roles / "plant.json").read_text())["deadline_miss_steps"]
        out[name] = (summary, records, traj,
                     json.loads((roles / "coordinator.json").read_text())["events"])
    return out


def _steps(records):
    return {r["k"]: r for r in records if r["kind"] == "step"}


def _longest_gap(steps, lo, hi):
    """The longest run of steps in lo..hi-1 the coordinator has no record of (it never saw
    their measurement)."""
    longest = run = 0
    for k in range(lo, hi):
        run = 0 if k in steps else run + 1
        longest = max(longest, run)
    return longest


def test_a_kill_in_real_time_reports_its_deadline_misses(runs):
    s, _, traj, _ = runs["kill"]
    assert s["steps"] == STEPS and isinstance(s["deadline_misses"], int)
    assert s["command_latency_ms"]["median"] is not None
    np.testing.assert_allclose(np.diff(traj["t"]), 0.02)
    assert [f["id"] for f in s["failed_agents"]] == [3]


def test_an_agent_stopped_for_3_s_is_late_once_then_suspended_and_the_others_go_on(runs):
    s, records, _, events = runs["hang"]
    _, kill_records, _, _ = runs["kill"]
    hung = {h["id"]: h for h in s["hung_agents"]}
    assert hung[5]["step"] >= HANG5 and hung[5]["resumed_step"] >= RESUME5
    steps = _steps(records)
    # the coordinator steps on while the agent is stopped (before: no measurement reached it
    # from the stopped agent's lease end until it went on, 97 steps of a 3 s stop)
    assert _longest_gap(steps, HANG5, RESUME5 + 20) <= 5
    # late at its first missed step after the stop (an agent-late event; the summary lists
    # it), and only once: then suspended (only probed) until it answers after the resume
    late5 = [e["k"] for e in events if e["event"] == "agent-late" and e["agent"] == 5
             and e["k"] >= hung[5]["step"] - 1]
    first = late5[0]
    assert first <= hung[5]["step"] + 2 and 5 in [e["id"] for e in s["late_agents"]]
    assert not [k for k in late5 if k < hung[5]["resumed_step"]][1:], late5
    stopped = [k for k in range(first + 1, RESUME5) if k in steps]
    assert stopped and all(steps[k]["live"][4] == 0 for k in stopped)
    # the healthy agents stay live through it, as in the kill run of the same moment
    healthy = (0, 1, 5)
    live = np.mean([steps[k]["live"][i] for k in stopped for i in healthy])
    ref = _steps(kill_records)
    ref_live = np.mean([ref[k]["live"][i] for k in stopped if k in ref for i in healthy])
    assert live >= ref_live - 0.05, (live, ref_live)
    # steps without an iteration: at most one per hang more than in the kill run (and 2 % of
    # the steps for what a load does differently in two runs)
    zero = lambda st: sum(1 for k in range(HANG3, STEPS) if k in st and st[k]["iterations"] == 0)
    assert zero(steps) <= zero(ref) + 2 + 0.02 * STEPS, (zero(steps), zero(ref))
    # it answers again after the resume: live in the last steps as often as the healthy ones
    # (a late step there is the load's)
    end = [k for k in range(STEPS - 30, STEPS) if k in steps]
    back = np.mean([steps[k]["live"][4] for k in end])
    others = np.mean([steps[k]["live"][i] for k in end for i in healthy])
    assert end and back >= min(0.8, others - 0.2), (back, others)


def test_an_agent_back_from_a_stop_is_probed_and_rejoins_with_the_others_cost(runs):
    """Agent 5's token, gone with its lease during the stop, comes back after the resume: the
    coordinator probes it without waiting for it (no step of its return waits on a process
    that is relinking and draining its backlog, so it is never late there), and it answers
    only once it holds the others' estimate, so from then on no iteration is a Jacobi step
    because of it (before: waited for at once, late if its answer was slow, else live with its
    stale filter: 2 to 229 Jacobi iterations and healthy agents late at the budget)."""
    s, records, _, events = runs["hang"]
    hung = {h["id"]: h for h in s["hung_agents"]}
    back = [e["k"] for e in events if e["event"] == "agent-alive" and e["agent"] == 5
            and e["k"] >= hung[5]["step"]]
    answered = [e["k"] for e in events if e["event"] == "agent-answered" and e["agent"] == 5
                and back and e["k"] >= back[0]]
    assert back and answered, (back, answered)
    late = [e["k"] for e in events if e["event"] == "agent-late" and e["agent"] == 5
            and back[0] <= e["k"] <= answered[0]]
    assert not late, (back, late, answered)           # never waited for, so never late
    steps = _steps(records)
    assert all(steps[k]["live"][4] == 0 for k in range(back[0], answered[0] + 1) if k in steps)
    fallbacks = {r["k"]: r.get("fallbacks", 0) for r in records if r["kind"] == "iteration"}
    after = [k for k in sorted(fallbacks) if k > answered[0]]
    assert after and fallbacks[after[-1]] == fallbacks[after[0]], (answered, fallbacks[after[0]],
                                                                    fallbacks[after[-1]])


def test_a_hung_agent_in_real_time_costs_no_more_than_a_killed_one(runs):
    s, _, traj, _ = runs["hang"]
    ref, _, ref_traj, _ = runs["kill"]
    assert [h["id"] for h in s["hung_agents"]] == [3, 5]
    assert 3 in [e["id"] for e in s["late_agents"]]
    # at most two deadline misses for the two hangs, beyond what the load gave the kill run
    # from the first drill on (a loaded start-up misses deadlines before any drill: the plant
    # names the step of each miss)
    assert len(s["deadline_miss_steps"]) == s["deadline_misses"]
    since = lambda run: sum(1 for k in run["deadline_miss_steps"] if k >= HANG3 - 1)
    assert since(s) <= since(ref) + 2, (s["deadline_miss_steps"], ref["deadline_miss_steps"])
    # the final RMS, as the mean of the last 20 steps (a deadline miss of the moment moves one
    # sample, not the level the loop holds): within 5 % of the same run with agent 3 killed,
    # in process (clock sim: the level a real-time loop holds on a quiet host, docs/runtime.md;
    # the real-time kill run of a loaded moment lost that level once, 437 µm)
    _, _, sim = execute(RunConfig(steps=STEPS, kill=(DrillEvent(3, HANG3),)))
    last = lambda traj: float(np.mean(traj["rms_m"][-20:]))
    assert last(traj) == pytest.approx(last(sim), rel=0.05), (last(traj), last(sim),
                                                              last(ref_traj))


def test_the_drills_of_a_real_time_run_follow_the_plant_clock():
    """The plant publishes measurement k at t0 + k Ts; a session receives it late, never
    early: the earliest-received measurement fixes t0, and the step of a moment follows."""
    clock = PlantClock(0.02)
    assert clock.step_now(5.0) is None
    clock.saw(10, 100.5)            # received 0.3 s late
    clock.saw(3, 100.06)            # received at once: t0 = 100.0
    clock.saw(20, 101.0)            # 0.6 s late
    assert clock.t0 == pytest.approx(100.0)
    assert clock.step_now(100.0 + 0.02 * 100 + 0.001) == 100
    assert clock.step_now(100.0 + 0.02 * 99.5) == 99


def test_a_resume_needs_a_hang_before_it():
    from launcher.config import ConfigError

    zenoh = dict(steps=10, transport="zenoh")
    RunConfig(**zenoh, hang=(DrillEvent(2, 3),), resume=(DrillEvent(2, 6),))
    for bad in ({"resume": (DrillEvent(2, 6),)},
                {"hang": (DrillEvent(2, 6),), "resume": (DrillEvent(2, 6),)},
                {"hang": (DrillEvent(2, 3),), "resume": (DrillEvent(2, 5), DrillEvent(2, 7))}):
        with pytest.raises(ConfigError, match="--resume 2@"):
            RunConfig(**zenoh, **bad)
    with pytest.raises(ConfigError, match="needs --transport zenoh"):
        RunConfig(steps=10, resume=(DrillEvent(2, 6),))
