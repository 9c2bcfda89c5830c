"""The distributed runtime end to end: real processes, one per role, on Zenoh over
loopback (a free port, multicast scouting off)."""
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from bus_schemas import keys
from bus_schemas.messages import (Accepted, Command, DecodeError, Limits, Measurement, Proposal,
                                  decode)
from bus_schemas.zenoh_transport import BusOptions, ZenohTransport
from harness import alive, children_of, free_port, log_tail, reaped, start_roles, wait_roles
from launcher.config import DrillEvent, RunConfig
from launcher.run import execute

ROOT = Path(__file__).resolve().parent.parent


def bus(ns, listen=()):
    return BusOptions(namespace=ns, listen=tuple(listen), multicast_scouting=False)


@pytest.mark.parametrize("scenario,steps", [("paper", 15),
                                            pytest.param("paper12", 8, marks=pytest.mark.slow)])
def test_zenoh_run_equals_inproc_run(tmp_path, scenario, steps):
    """The default DMPC (subspace combination with its coarse level, 8 uneven blocks) over
    Zenoh, clock sim, one process per role: the same trajectory and iterations as in one
    process; at 12 agents too (slow: the offline build)."""
    cfg = RunConfig(scenario=scenario, steps=steps, seed=3)
    assert cfg.combine == "subspace" and cfg.resolved_block_periods == (1, 1, 1, 1, 2, 2, 4, 4)
    s_in, r_in, t_in = execute(cfg)
    s_z, rec, t_z = execute(RunConfig(**{**cfg.__dict__, "transport": "zenoh"}),
                            run_dir=tmp_path, bus=bus("eq"))
    assert s_z["transport"] == "zenoh" and s_z["steps"] == steps
    np.testing.assert_allclose(t_z["rms_m"], t_in["rms_m"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(t_z["u"], t_in["u"], rtol=0, atol=1e-9)
    iters = lambda records: [r["iterations"] for r in records if r.get("kind") == "step"]
    assert iters(rec) == iters(r_in)
    assert s_z["rejected_messages_total"] == 0
    assert s_z["absent_agent_steps"] == {}              # every agent took part in every step
    # the loop's latency (measurement published → command at the plant) holds the step (the
    # two are read on different processes' clocks: 1 ms of slack)
    assert s_z["command_latency_ms"]["median"] >= s_z["step_time_ms"]["median"] - 1.0
    assert s_z["step_time_ms"]["median"] > 0
    assert (tmp_path / "logs" / "plant.log").exists()
    assert len(list((tmp_path / "logs").glob("agent-*.log"))) == 6
    # the start-up, from the launcher's process start: each phase in order, the processes
    # started before step 0 (the launcher may see the last agent's token after the coordinator,
    # which starts the run, has seen it: "agents joined" is not ordered against step 0)
    st = s_z["startup"]
    phases = [st["phases_s"][p] for p in ("building the FE model", "offline matrices for 6 agents",
                                          "starting the processes", "agents joined 6 of 6")]
    assert phases == sorted(phases) and 0 < phases[0] and phases[2] <= st["first_step_s"]
    # a clean run: no failure anywhere (the end of the run is not an agent's death)
    assert not s_z["failed_agents"] and not s_z["lost_roles"] and not s_z["coordinator_lost"]
    assert {r["event"] for r in rec if r.get("kind") == "event"} <= {"agent-alive"}
    for f in (tmp_path / "roles").glob("*.json"):
        role = json.loads(f.read_text())
        assert role["why"] == "done", (f.name, role["why"])
        assert {e["event"] for e in role.get("events", ())} <= {"agent-alive"}, f.name


def test_kill_and_restart_drill(tmp_path):
    """Kill 1, then 2, then 3 agents (paper Table VI), restart one: every step completes and
    every kill is detected within the step it happened before."""
    cfg = RunConfig(steps=40, estimator="truth", noise=0.0, transport="zenoh",
                    kill=(DrillEvent(1, 6), DrillEvent(2, 12), DrillEvent(4, 18)),
                    restart=(DrillEvent(2, 24),))
    summary, records, traj = execute(cfg, run_dir=tmp_path, bus=bus("drill"))
    assert summary["steps"] == 40 and len(traj["rms_m"]) == 41
    failed = {f["id"]: f for f in summary["failed_agents"]}
    assert set(failed) == {1, 2, 4}
    for i, step in ((1, 6), (2, 12), (4, 18)):
        assert failed[i]["killed_before_step"] == step
        assert failed[i]["detected_at_step"] in (step - 1, step), failed[i]
        assert failed[i]["detection_latency_ms"] < 1000.0
        assert failed[i]["rms_at_kill_m"] > 0 and failed[i]["rms_before_next_event_m"] > 0
    steps = {r["k"]: r for r in records if r["kind"] == "step"}
    assert steps[20]["live"] == [0, 0, 1, 0, 1, 1]
    back = min(k for k in steps if k >= 24 and steps[k]["live"][1])
    assert back <= 24 + 10, back      # agent 2 rejoined within 10 steps of its restart
    assert all(steps[k]["live"] == [0, 1, 1, 0, 1, 1] for k in range(back, 40))
    rows1 = np.flatnonzero(np.repeat(np.arange(1, 7), 5) == 1)
    assert np.all(traj["u"][8:, rows1] == 0.0)              # policy zero on agent 1's actuators
    assert 0.0 <= summary["voltage_min_v"] and summary["voltage_max_v"] <= 150.0
    assert summary["restarted_agents"][0]["id"] == 2
    absent = summary["absent_agent_steps"]
    assert set(absent) == {"1", "2", "4"}
    assert 40 - 6 <= absent["1"] <= 40 - 5 and 12 <= absent["2"] <= 14, absent


def _garbage(ns):
    """Hostile payloads for every key of the namespace: noise, wrong schema, wrong shapes,
    NaN, huge arrays, wrong ids, old steps."""
    rng = np.random.default_rng(7)
    arr = lambda shape, fill=1.0: {"dtype": "<f8", "shape": list(shape),
                                   "data": np.full(shape, fill).tobytes()}
    items = []
    for key in (keys.measurement(ns), keys.command(ns), keys.accepted(ns), keys.telemetry(ns),
                keys.proposal(ns, 1), keys.proposal(ns, 3), f"{ns}/agent/9/proposal"):
        items.append((key, rng.bytes(64)))
        items.append((key, msgpack.packb({"schema": "nope", "v": 1})))
        items.append((key, msgpack.packb({"schema": "command", "v": 1, "k": 1,
                                          "u": arr((7,)), "iterations": 1, "converged": True})))
        items.append((key, msgpack.packb({"schema": "command", "v": 1, "k": 1,
                                          "u": arr((30,), np.nan), "iterations": 1,
                                          "converged": True})))
        items.append((key, msgpack.packb({"schema": "accepted", "v": 1, "k": 1, "p": 1,
                                          "U": {"dtype": "<f8", "shape": [10**9, 10**3],
                                                "data": b"\0" * 64},
                                          "live": arr((6,)), "done": False})))
        items.append((key, b"\xff" * 200_000))
    items.append((keys.proposal(ns, 2), Proposal(agent_id=5, k=1, p=1, U=np.zeros((5, 1)),
                                                 cost=0.0, status="SOLVED", solver_iterations=0,
                                                 solve_time_s=0.0).encode()))   # spoofed id
    return items


def _stale(ns, k_latest):
    """Well-formed messages of steps already over (the plant is at ``k_latest`` or later)."""
    if k_latest < 1:
        return []
    k = k_latest - 1
    return [(keys.command(ns), Command(k=k, u=np.full(30, 150.0), iterations=1,
                                       converged=True).encode()),
            (keys.measurement(ns), Measurement(k=k, t=0.02 * k, y=np.zeros(168),
                                               u=np.zeros(30)).encode()),
            (keys.accepted(ns), Accepted(k=k, p=1, U=np.full((30, 1), 150.0),
                                         live=np.ones(6, bool), done=False).encode()),
            (keys.proposal(ns, 1), Proposal(agent_id=1, k=k, p=1, U=np.full((5, 1), 150.0),
                                            cost=0.0, status="SOLVED", solver_iterations=0,
                                            solve_time_s=0.0).encode())]


_ANY_SIZE = Limits(n_obs=None, n_inputs=None, n_agents=None, inputs_per_agent=None,
                   n_moves=None)


def _k_of(payload) -> int:
    """The step of a valid measurement, else -1. The tool hears its own garbage too (some of
    it carries k = 1 on the measurement key): counting that as the plant's step would make
    its "stale" command the current one."""
    try:
        return decode(payload, _ANY_SIZE, Measurement).k
    except DecodeError:
        return -1


def test_garbage_on_every_key_changes_nothing(tmp_path):
    port = free_port()
    ns = "garbage"
    cfg = RunConfig(steps=25, estimator="truth", noise=0.0)
    _, _, clean = execute(cfg)
    stop = threading.Event()
    sent = {"n": 0}

    def attack():
        tool = ZenohTransport(BusOptions(namespace=ns, connect=(f"tcp/127.0.0.1:{port}",),
                                         multicast_scouting=False))
        tool.subscribe(keys.measurement(ns))
        k_latest = -1
        try:
            while not stop.is_set():          # start once the run is live, then keep going
                item = tool.receive(0.01)
                while item is not None:
                    k_latest = max(k_latest, _k_of(item.payload))
                    item = tool.receive(0)
                if k_latest < 0:
                    continue
                for key, payload in _garbage(ns) + _stale(ns, k_latest):
                    tool.publish(key, payload)
                    sent["n"] += 1
                time.sleep(0.02)
        finally:
            tool.close()

    t = threading.Thread(target=attack, daemon=True)
    t.start()
    try:
        # --insecure: this drill is about the decoders, so the outside peer must get in (with
        # the default keystore it cannot even link: tests/test_security.py)
        summary, _, traj = execute(RunConfig(**{**cfg.__dict__, "transport": "zenoh"}),
                                   run_dir=tmp_path, bus=bus(ns, [f"tcp/127.0.0.1:{port}"]),
                                   insecure=True)
    finally:
        stop.set()
        t.join(timeout=10)
    assert sent["n"] > 0
    np.testing.assert_allclose(traj["rms_m"], clean["rms_m"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj["u"], clean["u"], rtol=0, atol=1e-9)
    assert summary["rejected_messages_total"] > 0
    assert summary["voltage_max_v"] <= 150.0


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_stopping_the_launcher_leaves_no_orphans(tmp_path, sig):
    def ctrl_c_raises():  # a child of a background job (no job control) inherits SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen([sys.executable, "launch.py", "run", "--steps", "100000",
                             "--estimator", "truth", "--out", str(tmp_path), "--no-monitor",
                             "--namespace", f"orphans{int(sig)}", "--no-multicast"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=ctrl_c_raises)
    try:
        deadline = time.monotonic() + 120
        kids = []
        while time.monotonic() < deadline:     # wait for the run to be stepping
            kids = children_of(proc.pid)
            if (tmp_path / "logs" / "plant.log").exists() and len(kids) >= 9 and \
                    "step" in (tmp_path / "logs" / "plant.log").read_text() + "step":
                line = proc.stderr.readline()
                if re.search(r"step\s+\d+/", line):       # a progress line: it is stepping
                    break
            time.sleep(0.2)
        assert len(kids) == 9, kids         # the 8 roles (adopted) and the role server
        proc.send_signal(sig)
        proc.wait(timeout=30)
        t_end = time.monotonic() + 20
        while alive(kids) and time.monotonic() < t_end:
            time.sleep(0.2)
        assert not alive(kids), f"orphans left after {sig!r}: {alive(kids)}"
        if sig == signal.SIGINT:
            assert proc.returncode in (130, 1, 0)
    finally:
        if proc.poll() is None:
            proc.kill()
        for p in alive(children_of(proc.pid)):
            os.kill(p, signal.SIGKILL)


def test_hand_started_role_errors_are_clear():
    proc = subprocess.run([sys.executable, "launch.py", "agent", "--id", "9", "--no-multicast",
                           "--estimator", "truth", "--insecure"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and "--id 9" in proc.stderr
    proc = subprocess.run([sys.executable, "launch.py", "plant", "--connect", "nonsense"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "endpoint" in proc.stderr
    # secure by default: a role needs a keystore (or says --insecure); a bad one is one line
    for extra, words in (([], "--keys DIR"), (["--keys", "/nonexistent/keys"], "does not exist"),
                         (["--keys", "/tmp", "--insecure"], "exclude")):
        proc = subprocess.run([sys.executable, "launch.py", "plant", "--no-multicast",
                               "--estimator", "truth", "--steps", "2", *extra], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and words in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.slow
def test_default_run_over_zenoh_200_steps(tmp_path):
    proc = subprocess.run([sys.executable, "launch.py", "run", "--out", str(tmp_path),
                           "--no-monitor", "--namespace", "default200", "--no-multicast"],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["transport"] == "zenoh" and s["steps"] == 200 and s["agents"] == 6
    assert s["reduction_pct"] >= 70.0
    assert s["rms_final_m"] <= 1.10 * s["bvls_limit_rms_m"]
    assert 0.0 <= s["voltage_min_v"] and s["voltage_max_v"] <= 150.0


@pytest.mark.slow
def test_restart_drill_residual_recovers(tmp_path):
    """A killed agent restarted later rejoins and the residual returns to within 10 % of the
    no-failure run."""
    base, _, _ = execute(RunConfig(steps=200), )
    cfg = RunConfig(steps=200, transport="zenoh", kill=(DrillEvent(3, 40),),
                    restart=(DrillEvent(3, 80),))
    s, records, _ = execute(cfg, run_dir=tmp_path, bus=bus("restart200"))
    steps = {r["k"]: r for r in records if r["kind"] == "step"}
    assert steps[60]["live"][2] == 0 and steps[199]["live"][2] == 1
    assert s["rms_final_m"] <= 1.10 * base["rms_final_m"]


@pytest.mark.slow
def test_realtime_500_steps(tmp_path):
    s, _, traj = execute(RunConfig(steps=500, transport="zenoh", clock="realtime"),
                         run_dir=tmp_path, bus=bus("rt500"))
    assert s["steps"] == 500 and "deadline_misses" in s
    assert traj["u"].min() >= 0.0 and traj["u"].max() <= 150.0


def test_roles_started_by_hand_find_each_other(tmp_path):
    """The multi-host way: each role started on its own with `launch.py ROLE --keys DIR`
    (mutual TLS with its role's certificate, picked by role name, and the run's ACL), meeting
    at the plant's --listen endpoint; the result equals the in-process run."""
    from bus_schemas.keystore import create_keystore

    create_keystore(tmp_path / "keys", 6)
    port = free_port()
    common = ["--steps", "8", "--estimator", "truth", "--no-multicast", "--namespace", "byhand",
              "--out", str(tmp_path), "--idle-timeout", "60", "--keys", str(tmp_path / "keys")]
    procs = start_roles(common, tmp_path / "logs", plant=["--listen", f"tls/127.0.0.1:{port}"],
                        others=["--connect", f"tls/127.0.0.1:{port}", "--listen",
                                "tls/127.0.0.1:0"])
    with reaped(procs):
        wait_roles(procs, 180, 30)
    _, _, ref = execute(RunConfig(steps=8, estimator="truth"))
    traj = np.load(tmp_path / "plant.npz")
    np.testing.assert_allclose(traj["rms_m"], ref["rms_m"], rtol=0, atol=1e-9)
    # the plant's RMS, and the coordinator's run directory as `launch.py run` writes it
    plant = json.loads((tmp_path / "plant.json").read_text())
    assert plant["rms_final_m"] == pytest.approx(ref["rms_m"][-1], rel=0, abs=1e-9)
    assert "RMS" in log_tail(procs[0]) and str(tmp_path) in log_tail(procs[0])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 8 and summary["started_by"] == "hand"
    assert summary["rms_final_m"] == pytest.approx(ref["rms_m"][-1], rel=0, abs=1e-9)
    assert summary["security"]["tls"] and not summary["failed_agents"]
    bus_traj = np.load(tmp_path / "trajectory.npz")
    np.testing.assert_allclose(bus_traj["u"], ref["u"], rtol=0, atol=1e-9)
    assert (tmp_path / "telemetry.jsonl").stat().st_size > 0
    for proc in procs:                    # the links' name check said once, not per link
        text = proc.log_path.read_text(errors="replace")
        assert "Skipping name verification" not in text
        assert text.count("server names not verified") == 1, log_tail(proc)
    assert json.loads((tmp_path / "coordinator.json").read_text())["why"] == "done"


def test_a_crash_after_the_plant_wrote_its_results_loses_nothing(tmp_path):
    """A plant exit code lost while the process went down after ``why: done`` does not fail
    the run (its files are complete); without that file, or before the end, it does."""
    from launcher.zenoh_run import _finished

    f = tmp_path / "plant.json"
    assert not _finished(f)                          # missing
    f.write_text("{ not json")
    assert not _finished(f)
    f.write_text(json.dumps({"why": "parent-died", "k": 17}))
    assert not _finished(f)
    f.write_text(json.dumps([1, 2]))
    assert not _finished(f)
    f.write_text(json.dumps({"why": "done", "k": 200}))
    assert _finished(f)


def test_the_launcher_gives_many_agents_time_to_start(tmp_path):
    """24 agents starting together on 2 cores took 45-75 s (measured), past the coordinator's
    60 s default: the ready timeout scales with the run's agents unless --ready-timeout is
    given (a run option: `run` passes it to the coordinator in run-config.json)."""
    from launch import build_parser
    from launcher.config import config_from_args
    from launcher.roles import ready_timeout, ready_timeout_for

    assert ready_timeout_for(1) == ready_timeout_for(6) == 60.0
    assert ready_timeout_for(24) == 240.0
    assert ready_timeout(RunConfig(scenario="paper24")) == 240.0
    assert ready_timeout(RunConfig()) == 60.0
    for argv in (["run", "--ready-timeout", "90"], ["coordinator", "--ready-timeout", "90"]):
        assert ready_timeout(config_from_args(build_parser().parse_args(argv))) == 90.0
    for bad in ("0", "-3", "nan"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["coordinator", "--ready-timeout", bad])


def test_the_startup_says_what_it_waits_for_at_least_every_two_seconds(monkeypatch):
    """Before step 0 the launcher says something at least every `HEARTBEAT_S`: what it waits
    for (the agents, counted; then the coordinator; then the plant's first measurement)."""
    from launcher import zenoh_run

    now = [100.0]
    monkeypatch.setattr(zenoh_run.time, "monotonic", lambda: now[0])
    said = []
    clock = zenoh_run.StartupClock(lambda text, **info: said.append((text, info)))
    clock.say("starting the processes")
    for t, joined in ((101.0, 0), (102.1, 2), (103.0, 2), (104.2, 6)):
        now[0] = t
        clock.heartbeat(joined, 6)
    assert [s for s, _ in said] == ["starting the processes",
                                    "waiting for the agents (2 of 6 joined)",
                                    "waiting for the coordinator (it goes live once it sees "
                                    "every agent)"]
    assert said[1][1] == {"counted": True} and said[2][1] == {"counted": False}
    clock.token(keys.alive("ns", keys.ROLE_COORDINATOR, 0), "ns")
    now[0] = 106.5
    clock.heartbeat(6, 6)
    assert said[-1][0] == "waiting for the plant's first measurement"
    clock.first_step()
    assert clock.report()["first_step_s"] >= 6.5


def test_a_long_computation_before_the_processes_says_its_phase_again(monkeypatch):
    """While the offline matrices are computed (`StartupClock.ticking`, a thread) the phase
    is said again with its time so far whenever `HEARTBEAT_S` passed without a line; the
    summary keeps the phase's first time, and nothing is said once the body is done."""
    import threading

    from launcher import zenoh_run

    monkeypatch.setattr(zenoh_run.StartupClock, "HEARTBEAT_S", 0.02)
    said, enough = [], threading.Event()

    def record(text, **info):
        said.append(text)
        if len(said) >= 4:
            enough.set()

    clock = zenoh_run.StartupClock(record)
    clock.say("offline matrices for 6 agents")
    first = clock.phases["offline matrices for 6 agents"]
    with clock.ticking():
        assert enough.wait(timeout=30.0)          # the body: a computation that takes long
    n = len(said)
    assert all(t.startswith("offline matrices for 6 agents (still at it: ") for t in said[1:])
    assert clock.phases == {"offline matrices for 6 agents": first}
    enough.clear()
    assert not enough.wait(timeout=0.2) and len(said) == n


def test_the_coordinator_is_said_live_after_the_last_agent_joined(monkeypatch):
    """The coordinator's token can reach the launcher before the last agent's (cross-key
    order): "the coordinator is live (it saw every agent)" is then said once, after "agents
    joined 6 of 6", never before it."""
    from launcher import zenoh_run

    said = []
    clock = zenoh_run.StartupClock(lambda text, **info: said.append(text))
    clock.token(keys.alive("ns", keys.ROLE_COORDINATOR, 0), "ns", all_joined=False)
    assert said == []
    clock.joined(5, 6)
    assert said == []
    clock.joined(6, 6)
    clock.token(keys.alive("ns", keys.ROLE_COORDINATOR, 0), "ns")
    clock.joined(6, 6)
    assert said == [zenoh_run.StartupClock.COORDINATOR_LIVE]


def test_a_run_is_gathered_with_the_same_arguments_however_it_ends(monkeypatch):
    """Done, failed or interrupted by Ctrl-C: the summary is gathered from the same record of
    the run (the bus record, every drill's log: kills, role kills, hangs, restarts, the exit
    codes), so an interrupted run's summary says what a finished one would."""
    from types import SimpleNamespace

    from launcher import zenoh_run
    from launcher.run import Interrupted

    calls = []

    def gather(*args, **kwargs):
        calls.append((args, kwargs))
        return {}, [], {}

    monkeypatch.setattr(zenoh_run, "_gather", gather)
    drills = SimpleNamespace(kill_log=[{"id": 2}], restart_log=[{"id": 2}],
                             hang_log=[{"id": 3}], role_kills=[{"role": "plant"}])
    watch = SimpleNamespace(drills=drills, rejects=object(), seen=object())
    offline = zenoh_run.Offline(system=None, plant_info={"p": 1}, build_s=1.5, bvls_rms_m=2e-6)
    children = SimpleNamespace(procs={"plant": SimpleNamespace(returncode=0)})
    startup = zenoh_run.StartupClock(lambda text, **info: None)
    args = ("cfg", Path("run"), offline, watch, children, "insecure", startup)
    summary = zenoh_run._result(*args, None, False)[0]
    assert summary["hung_agents"] == drills.hang_log and summary["security"]["tls"] is False
    with pytest.raises(zenoh_run.RunFailed) as failed:
        zenoh_run._result(*args, zenoh_run.RunFailed("late"), False)
    assert failed.value.result[0]["failed"] == "late"
    with pytest.raises(Interrupted) as stopped:
        zenoh_run._result(*args, None, True)
    assert stopped.value.result[0]["interrupted"] is True
    assert len(calls) == 3 and calls[0] == calls[1] == calls[2]
    assert calls[0][1]["hang_log"] is drills.hang_log and calls[0][1]["seen"] is watch.seen
    assert calls[0][1]["role_kills"] is drills.role_kills
