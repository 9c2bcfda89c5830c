"""The live monitor (launcher/monitor.py): MonitorState folding of telemetry and liveliness
(steps, iterations, events, dead / late / rejoining agents, stale records, a new run, hostile
payloads counted and dropped), the rich rendering (recorded console, exact cells), ``follow``
over the in-process bus, option errors, and one end-to-end run of ``launch.py monitor`` against
a Zenoh peer on loopback (free port, multicast scouting off, readiness by the monitor's own
liveliness token, no sleeps)."""
from __future__ import annotations

import argparse
import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import msgpack
import numpy as np
import pytest
from rich.console import Console

from bus_schemas import keys
from bus_schemas import telemetry as tm
from bus_schemas.messages import SCHEMA_VERSION, Command, Telemetry
from bus_schemas.transport import InProcBus, LivelinessEvent, Message
from launcher.monitor import (AGENT_DEAD, AGENT_EXITED, AGENT_LATE, AGENT_LIVE, AGENT_UNKNOWN,
                                 RATE_WINDOW_S, TELEMETRY_MAX_BYTES, MonitorState, follow,
                                 NOT_CONVERGED_NOTE, monitor, render)

REPO = Path(__file__).resolve().parents[1]
NS = "lab/run7"
TKEY = keys.telemetry(NS)


# ------------------------------------------------------------------------------ helpers

def plant_step(k, rms, finished=False):
    return Message(TKEY, Telemetry("step", k, {"role": "plant", "rms_m": rms,
                                                "finished": finished}).encode())


def coord_step(k, iterations=3, live=(1, 1, 1), late=(), rho=1e-9, converged=True, step_ms=2.5):
    return Message(TKEY, Telemetry("step", k, {
        "role": "coordinator", "iterations": iterations, "converged": converged,
        "step_ms": step_ms, "rho_max": rho, "live": list(live), "late": list(late),
        "u_min": 0.0, "u_max": 150.0}).encode())


def iteration(k, p, solve_ms, cost=None, rho=1e-3):
    cost = cost if cost is not None else {i: 10.0 * i for i in solve_ms}
    return Message(TKEY, Telemetry("iteration", k, {
        "role": "coordinator", "p": p, "rho_max": rho,
        "cost": {str(i): c for i, c in cost.items()},
        "solve_ms": {str(i): s for i, s in solve_ms.items()}, "iteration_ms": 1.0}).encode())


def event(name, agent, k):
    return Message(TKEY, Telemetry("event", k, {"event": name, "agent": agent, "k": k,
                                                 "in_step": True, "wall_s": 1.0}).encode())


def token(role, ident, alive=True):
    return LivelinessEvent(keys.alive(NS, role, ident), alive)


def raw_telemetry(kind, k, data, **extra):
    """A telemetry payload built by hand (so it may break what Telemetry() enforces)."""
    return msgpack.packb({"schema": "telemetry", "v": SCHEMA_VERSION, "kind": kind, "k": k, "data": data,
                          **extra}, use_bin_type=True)


def running_state(n_agents=3):
    """A state after tokens of plant, coordinator and agents 1..S and two full steps."""
    s = MonitorState(NS)
    for item in [token("plant", 0), token("coordinator", 0),
                 *[token("agent", i) for i in range(1, n_agents + 1)]]:
        s.fold(item, 0.0)
    for k in range(2):
        s.fold(plant_step(k, 150e-6 - 50e-6 * k), 0.5 * k)
        s.fold(iteration(k, 1, {i: 0.1 * i + k for i in range(1, n_agents + 1)}), 0.5 * k)
        s.fold(coord_step(k, iterations=1, live=[1] * n_agents), 0.5 * k)
    return s


def text_of(renderable, width=120) -> str:
    console = Console(record=True, width=width, color_system=None)
    console.print(renderable)
    return console.export_text()


def table_cells(text: str) -> list[list[str]]:
    """The cells of every table line of rich's output (rows '│', header rows '┃')."""
    return [[c.strip() for c in line.replace("┃", "│").strip().strip("│").split("│")]
            for line in text.splitlines() if "│" in line or "┃" in line]


def summary(state, now):
    return dict(state.summary_rows(now))


# ------------------------------------------------------------------------------- folding

def test_plant_steps_give_step_rms_and_rate():
    s = MonitorState(NS)
    assert not s.has_data and s.k is None
    # steps 0, 1, 2 at t = 0, 0.5, 1.0 s: 2 steps per second
    for k, (t, rms) in enumerate([(0.0, 150e-6), (0.5, 90e-6), (1.0, 30e-6)]):
        assert s.fold_telemetry(Telemetry("step", k, {"role": "plant", "rms_m": rms,
                                                      "finished": False}), t)
    assert s.k == 2
    assert s.rms_m == pytest.approx(30e-6, rel=0, abs=1e-18)
    assert s.rms_initial_m == pytest.approx(150e-6, rel=0, abs=1e-18)
    assert s.steps_per_second(1.0) == pytest.approx(2.0, rel=1e-12)
    assert s.steps_per_second(1.0 + RATE_WINDOW_S + 0.1) == 0.0   # stalled
    rows = summary(s, 1.0)
    assert rows["step"] == "2"
    assert rows["RMS residual"] == "30.00 µm (initial 150.00 µm, reduction 80.0 %)"
    assert rows["steps/s"] == "2.0"
    s.fold(plant_step(3, 30e-6, finished=True), 1.5)
    assert s.finished and summary(s, 1.5)["step"] == "3 (finished)"
    assert summary(s, 60.0)["steps/s"] == "2.0 (run average)"   # k 0..3 over 1.5 s
    assert s.rejects.total == 0 and s.ignored == 0
    # a gap in k: telemetry is sent droppable, the lost step records are counted
    s2 = MonitorState(NS)
    for k in (0, 1, 4, 5, 9):
        s2.fold(plant_step(k, 1e-4), 0.1 * k)
    assert s2.missed_steps == 5 and summary(s2, 1.0)["missed plant steps"] == "5"
    # attached mid-run: the reduction is against the first step seen, and says so
    s3 = MonitorState(NS)
    s3.fold(plant_step(57, 100e-6), 0.0)
    s3.fold(plant_step(58, 75e-6), 0.1)
    assert summary(s3, 0.1)["RMS residual"] == "75.00 µm (100.00 µm at step 57, reduction 25.0 %)"


def test_iteration_and_coordinator_step():
    s = running_state()
    assert s.coord_k == 1 and s.iterations == 1 and s.converged
    assert s.n_agents == 3
    assert s.agents[2].solve_ms == pytest.approx(1.2, rel=1e-12)
    assert s.agents[3].cost == pytest.approx(30.0, rel=1e-12)
    assert s.agents[1].solve_k == 1 and s.agents[1].in_loop is True
    # iterations of step 2 in progress: p shown beside the last completed step
    s.fold(iteration(2, 1, {1: 0.4, 2: 0.5, 3: 0.6}, rho=2e-4), 1.0)
    s.fold(iteration(2, 2, {1: 0.7, 2: 0.8, 3: 0.9}, rho=3e-5), 1.0)
    rows = summary(s, 1.0)
    assert rows["iterations"] == "1 (converged, step 1); step 2: p = 2"
    assert rows["ρ max"] == "3.000e-05"
    assert s.agents[3].solve_ms == pytest.approx(0.9, rel=1e-12)
    s.fold(coord_step(2, iterations=2, rho=3e-5, converged=False, step_ms=4.25), 1.0)
    rows = summary(s, 1.0)
    assert rows["iterations"] == "2 (not converged*, step 2)"
    assert rows["step time"] == "4.25 ms"
    assert rows["voltages"] == "0.0 .. 150.0 V"
    assert rows["plant"] == "present" and rows["coordinator"] == "present"
    assert [r[:2] for r in s.agent_rows()] == [("1", "live"), ("2", "live"), ("3", "live")]


def test_dead_agent_by_token_and_by_event_then_rejoin():
    s = running_state()
    s.fold(token("agent", 3, alive=False), 1.1)
    assert s.agent_state(3) == AGENT_DEAD
    assert s.agents[3].since_k == 1
    # the coordinator's event agrees; then agent 2 dies by the coordinator's word only
    s.fold(event("agent-dead", 3, 2), 1.1)
    s.fold(event("agent-dead", 2, 2), 1.1)
    assert s.agent_state(2) == AGENT_DEAD and s.agent_state(1) == AGENT_LIVE
    s.fold(coord_step(2, live=[1, 0, 0]), 1.2)
    assert [r[2] for r in s.agent_rows()] == ["yes", "no", "no"]   # in loop
    # agent 3 restarts: its token comes back, the coordinator reports it alive
    s.fold(plant_step(3, 80e-6), 1.3)
    s.fold(token("agent", 3, alive=True), 1.3)
    s.fold(event("agent-alive", 3, 3), 1.3)
    assert s.agent_state(3) == AGENT_LIVE and s.agents[3].since_k == 3
    assert s.agent_state(2) == AGENT_DEAD
    assert list(s.events) == ["step 2: agent 3 dead", "step 2: agent 2 dead", "step 4: agent 3 back"]
    assert s.rejects.total == 0


def test_agents_exit_at_the_end_of_a_finished_run():
    s = running_state()
    s.fold(token("agent", 1, alive=False), 1.0)      # killed mid-run, at step 1
    s.fold(plant_step(2, 60e-6), 1.5)
    s.fold(plant_step(3, 60e-6, finished=True), 2.0)
    s.fold(token("agent", 2, alive=False), 2.0)      # the run's normal end
    s.fold(token("plant", 0, alive=False), 2.0)
    assert [s.agent_state(i) for i in (1, 2, 3)] == [AGENT_DEAD, AGENT_EXITED, AGENT_LIVE]
    assert summary(s, 2.0)["plant"] == "gone"
    assert "namespace 'lab/run7': run finished at step 3" in text_of(render(s, 2.0))


def test_late_agent_until_it_answers_again():
    s = running_state()
    # step 2: agent 2 misses the deadline of iteration 1
    s.fold(plant_step(2, 40e-6), 1.0)
    s.fold(event("agent-late", 2, 2), 1.0)
    assert s.agent_state(2) == AGENT_LATE
    s.fold(iteration(2, 1, {1: 0.5, 3: 0.5}), 1.0)
    assert s.agent_state(2) == AGENT_LATE           # not answering in its late step
    s.fold(coord_step(2, live=[1, 0, 1], late=[2]), 1.0)
    assert s.agent_state(2) == AGENT_LATE
    assert s.agents[2].solve_ms == pytest.approx(1.2, rel=1e-12)   # last one it sent (step 1)
    # step 3: it answers again
    s.fold(iteration(3, 1, {1: 0.5, 2: 0.25, 3: 0.5}), 1.5)
    assert s.agent_state(2) == AGENT_LIVE
    assert s.agents[2].solve_ms == pytest.approx(0.25, rel=1e-12)
    # a late list alone (its event lost: telemetry may be dropped) marks it late too
    s.fold(coord_step(3, live=[1, 1, 0], late=[3]), 1.5)
    assert s.agent_state(3) == AGENT_LATE
    s.fold(coord_step(4, live=[1, 1, 1]), 2.0)
    assert s.agent_state(3) == AGENT_LIVE
    # dead wins over late
    s.fold(event("agent-late", 1, 5), 2.5)
    s.fold(token("agent", 1, alive=False), 2.5)
    assert s.agent_state(1) == AGENT_DEAD


def test_stale_duplicate_and_new_run():
    s = running_state()
    before = (s.k, s.rms_m, s.coord_k, s.iter_k, s.iter_p)
    s.fold(plant_step(1, 1e-3), 2.0)                # duplicate k
    s.fold(plant_step(0, 1e-3), 2.0)                # old k
    s.fold(coord_step(0, iterations=9), 2.0)
    s.fold(iteration(1, 1, {1: 99.0}), 2.0)         # duplicate (k, p)
    assert (s.k, s.rms_m, s.coord_k, s.iter_k, s.iter_p) == before
    assert s.iterations == 1 and s.agents[1].solve_ms == pytest.approx(1.1, rel=1e-12)
    assert s.ignored == 4 and s.rejects.total == 0
    # the run finishes; a new run on the namespace starts over at k = 0
    s.fold(plant_step(2, 50e-6, finished=True), 2.0)
    s.fold(plant_step(0, 160e-6), 3.0)
    assert s.runs == 1 and s.k == 0 and not s.finished
    assert s.rms_initial_m == pytest.approx(160e-6, rel=0, abs=1e-18)
    assert s.coord_k is None and s.agents[1].solve_ms is None
    assert s.agent_state(1) == AGENT_LIVE           # tokens outlive the run
    # a plant process that came back also starts a new run
    s.fold(plant_step(5, 100e-6), 3.0)
    s.fold(token("plant", 0, alive=False), 3.1)
    s.fold(token("plant", 0, alive=True), 3.2)
    s.fold(plant_step(0, 170e-6), 3.3)
    assert s.runs == 2 and s.k == 0


# Hostile telemetry and tokens: each is counted once under its kind and changes no row.
_RNG = np.random.default_rng(20240607)
GARBAGE = [
    ("random bytes", Message(TKEY, _RNG.bytes(64)), "not-msgpack"),
    ("empty payload", Message(TKEY, b""), "not-msgpack"),
    ("not a map", Message(TKEY, msgpack.packb([1, 2, 3])), "not-a-map"),
    ("wrong schema", Message(TKEY, Command(k=1, u=np.zeros(3), iterations=1,
                                           converged=True).encode()), "schema"),
    ("wrong version", Message(TKEY, raw_telemetry("step", 1, {"role": "plant"}).replace(
        b"\xa1v" + bytes([SCHEMA_VERSION]), b"\xa1v\x7f")), "version"),
    ("unknown field", Message(TKEY, raw_telemetry("step", 3, {"role": "plant", "rms_m": 1.0},
                                                  x=1)), "unknown-field"),
    ("NaN rms", Message(TKEY, raw_telemetry("step", 3, {"role": "plant",
                                                        "rms_m": float("nan")})), "non-finite"),
    ("negative k", Message(TKEY, raw_telemetry("step", -1, {"role": "plant", "rms_m": 1.0})),
     "negative-step"),
    ("unknown kind", Message(TKEY, raw_telemetry("bogus", 3, {"role": "plant"})), "value"),
    ("too large", Message(TKEY, b"\x00" * (TELEMETRY_MAX_BYTES + 1)), "too-large"),
    ("no rms", Message(TKEY, raw_telemetry("step", 3, {"role": "plant"})), "missing-field"),
    ("rms a string", Message(TKEY, raw_telemetry("step", 3, {"role": "plant", "rms_m": "x"})),
     "type"),
    ("negative rms", Message(TKEY, raw_telemetry("step", 3, {"role": "plant", "rms_m": -1.0})),
     "value"),
    ("no role", Message(TKEY, raw_telemetry("step", 3, {"rms_m": 1.0})), "missing-field"),
    ("role an int", Message(TKEY, raw_telemetry("step", 3, {"role": 7})), "type"),
    ("live mask of 2s", Message(TKEY, raw_telemetry("step", 3, {
        "role": "coordinator", "iterations": 1, "converged": True, "step_ms": 1.0,
        "rho_max": 0.0, "live": [1, 2, 1], "late": []})), "value"),
    ("live mask too long", Message(TKEY, raw_telemetry("step", 3, {
        "role": "coordinator", "iterations": 1, "converged": True, "step_ms": 1.0,
        "rho_max": 0.0, "live": [1] * 65, "late": []})), "id-range"),
    ("late id 0", Message(TKEY, raw_telemetry("step", 3, {
        "role": "coordinator", "iterations": 1, "converged": True, "step_ms": 1.0,
        "rho_max": 0.0, "live": [1, 1, 1], "late": [0]})), "id-range"),
    ("iterations huge", Message(TKEY, raw_telemetry("step", 3, {
        "role": "coordinator", "iterations": 2**40, "converged": True, "step_ms": 1.0,
        "rho_max": 0.0, "live": [1, 1, 1], "late": []})), "value"),
    ("solve_ms key not an id", Message(TKEY, raw_telemetry("iteration", 3, {
        "role": "coordinator", "p": 1, "rho_max": 0.0, "cost": {},
        "solve_ms": {"abc": 1.0}})), "id-range"),
    ("solve_ms negative", Message(TKEY, raw_telemetry("iteration", 3, {
        "role": "coordinator", "p": 1, "rho_max": 0.0, "cost": {"1": 1.0},
        "solve_ms": {"1": -1.0}})), "value"),
    ("iteration p = 0", Message(TKEY, raw_telemetry("iteration", 3, {
        "role": "coordinator", "p": 0, "rho_max": 0.0})), "value"),
    ("event agent huge", Message(TKEY, raw_telemetry("event", 3, {
        "event": "agent-dead", "agent": 10**6})), "id-range"),
    ("event agent a str", Message(TKEY, raw_telemetry("event", 3, {
        "event": "agent-dead", "agent": "1"})), "type"),
    ("event name an int", Message(TKEY, raw_telemetry("event", 3, {"event": 5})), "type"),
    ("token bad id", LivelinessEvent(f"{NS}/alive/agent/01", True), "value"),
    ("token not alive", LivelinessEvent(f"{NS}/alive/agent", True), "value"),
    ("token agent 0", LivelinessEvent(keys.alive(NS, "agent", 0), False), "id-range"),
    ("token agent 999", LivelinessEvent(keys.alive(NS, "agent", 999), False), "id-range"),
]


@pytest.mark.parametrize("name, item, kind", GARBAGE, ids=[g[0] for g in GARBAGE])
def test_garbage_is_counted_and_dropped(name, item, kind):
    s = running_state()
    before = text_of(render(s, 1.0))
    s.fold(item, 1.0)
    assert s.rejects.counts == {kind: 1}
    after = text_of(render(s, 1.0))
    # every row but the rejected count is as before
    strip = lambda t: [r for r in table_cells(t) if r[0] != "rejected messages"]  # noqa: E731
    assert strip(after) == strip(before)
    assert summary(s, 1.0)["rejected messages"] == f"1 ({kind} 1)"


def test_ignored_items_are_not_rejections():
    s = running_state()
    s.fold(Message(f"{NS}/plant/measurement", b"x"), 1.0)   # not the telemetry key: skipped
    s.fold(Message(TKEY, Telemetry("step", 9, {"role": "agent"}).encode()), 1.0)
    s.fold(LivelinessEvent(keys.alive("other", "plant", 0), False), 1.0)  # another namespace
    s.fold(LivelinessEvent(keys.alive(NS, "tool", 3), True), 1.0)
    s.fold(LivelinessEvent(keys.alive(NS, "monitor", 4242), True), 1.0)  # not even counted
    s.fold(event("custom-thing", 1, 1), 1.0)                      # shown, not rejected
    assert s.ignored == 3 and s.rejects.total == 0
    assert s.plant_token is True and s.k == 1
    assert list(s.events)[-1] == "step 1: custom-thing"


def _example(cls):
    """An event of kind ``cls`` as its emitter sends it (agent 2, within step 1)."""
    if issubclass(cls, tm.AgentEvent):
        return cls(agent=2, k=1, in_step=True, wall_s=1.0)
    return {tm.CoordinatorLost: lambda: tm.CoordinatorLost(k=1, policy="hold"),
            tm.CoordinatorBack: lambda: tm.CoordinatorBack(k=1),
            tm.NotReady: lambda: tm.NotReady(never_joined="agent-2, coordinator"),
            tm.StartedWithoutAgents: lambda: tm.StartedWithoutAgents(agents=[2])}[cls]()


@pytest.mark.parametrize("name", list(tm.EVENTS))
def test_every_event_kind_is_shown(name):
    """Each kind of bus_schemas/telemetry.py, as the coordinator or the plant sends it, is
    in the events line (an agent coming back joins the next step) and rejects nothing."""
    s = running_state()
    ev = _example(tm.EVENTS[name])
    s.fold(Message(TKEY, ev.to_message(1).encode()), 1.0)
    step = 2 if isinstance(ev, tm.AgentAlive) else 1
    assert s.rejects.total == 0 and s.ignored == 0
    assert list(s.events) == [f"step {step}: {ev.describe()}"]
    assert f"events: step {step}: {ev.describe()}" in text_of(render(s, 1.0))
    assert f"events: step {step}: {ev.describe()}" in "\n".join(screen_of(s, 1.0))


def test_agent_events_before_step_0_read_as_step_0():
    s = MonitorState(NS)
    for cls in (tm.AgentMissingAtStart, tm.AgentDead):
        s.fold(Message(TKEY, cls(agent=4, k=-1, in_step=False, wall_s=1.0).to_message(0)
                       .encode()), 0.0)
    assert list(s.events) == ["step 0: agent 4 missing at the start", "step 0: agent 4 dead"]


def test_a_bug_in_folding_is_counted_not_raised(monkeypatch):
    s = running_state()

    def broken(k, rec, now):
        raise KeyError("rms")
    monkeypatch.setattr(s, "_on_plant_step", broken)
    s.fold(plant_step(2, 1e-5), 1.0)
    assert s.rejects.counts == {"internal": 1} and s.k == 1


def test_state_validates_its_arguments():
    with pytest.raises(ValueError, match="max_agents"):
        MonitorState(NS, max_agents=0)
    with pytest.raises(ValueError, match="namespace"):
        MonitorState("bad/*/ns")


# -------------------------------------------------------------------------------- render

def test_render_waiting_names_namespace_and_endpoints():
    s = MonitorState("dmpc", where="connect tcp/127.0.0.1:7447; multicast scouting off")
    text = text_of(render(s, 0.0))
    assert "waiting for a run on namespace 'dmpc' (connect tcp/127.0.0.1:7447; " \
           "multicast scouting off)" in text
    assert "│" not in text                       # no empty tables
    s.fold(Message(keys.telemetry("dmpc"), b"\xc1"), 0.0)
    assert "rejected messages: 1" in text_of(render(s, 0.0))


def test_render_shows_the_rows():
    s = running_state()
    s.fold(plant_step(2, 42.5e-6), 1.0)
    s.fold(token("agent", 3, alive=False), 1.0)
    s.fold(event("agent-late", 2, 2), 1.0)
    s.fold(Message(TKEY, b"junk"), 1.0)
    text = text_of(render(s, 1.0))
    assert "namespace 'lab/run7': run in progress" in text
    cells = table_cells(text)
    assert ["step", "2"] in cells
    assert ["iterations", "1 (converged, step 1)"] in cells
    assert ["ρ max", "1.000e-09"] in cells
    assert ["RMS residual", "42.50 µm (initial 150.00 µm, reduction 71.7 %)"] in cells
    assert ["step time", "2.50 ms"] in cells
    assert ["steps/s", "2.0"] in cells                         # k 0..2 over 1 s
    assert ["plant", "present"] in cells and ["coordinator", "present"] in cells
    assert ["rejected messages", "1 (not-msgpack 1)"] in cells
    assert ["agent", "state", "in loop", "solve ms", "cost", "since k"] in cells
    assert ["1", "live", "yes", "1.100", "10", "—"] in cells
    assert ["2", "late", "yes", "1.200", "20", "—"] in cells
    assert ["3", "dead", "yes", "1.300", "30", "2"] in cells
    assert "events: step 2: agent 2 late" in text


def test_agent_rows_cover_unknown_ids():
    s = MonitorState(NS)
    s.fold(coord_step(0, live=[1, 1, 1, 1]), 0.0)
    s.fold(token("agent", 6), 0.0)
    rows = s.agent_rows()
    assert [r[0] for r in rows] == ["1", "2", "3", "4", "5", "6"]
    assert [r[1] for r in rows] == [AGENT_UNKNOWN] * 5 + [AGENT_LIVE]


# ------------------------------------------------------------------------ follow, options

def test_follow_drains_an_inproc_bus():
    bus = InProcBus()
    mon, run = bus.endpoint("monitor"), bus.endpoint("run")
    mon.subscribe(TKEY)
    mon.watch_liveliness(keys.alive_all(NS))
    run.declare_token(keys.alive(NS, "plant", 0))
    for k in range(5):
        run.publish(TKEY, plant_step(k, 1e-4 / (k + 1)).payload)
    run.publish(TKEY, b"garbage")
    s = MonitorState(NS)
    refreshes = []
    follow(mon, s, duration=0.05, on_refresh=lambda: refreshes.append(1))
    assert s.k == 4 and s.plant_token is True and s.rejects.total == 1
    assert s.rms_m == pytest.approx(2e-5, rel=1e-12)
    assert len(refreshes) >= 1
    assert mon.pending() == 0


def _args(**kw):
    base = dict(connect=[], listen=[], zenoh_config=None, namespace=NS, no_multicast=True,
                duration=None, once=False)
    base.update(kw)
    return argparse.Namespace(**base)


@pytest.mark.parametrize("duration", [0.0, -1.0, float("nan"), float("inf")])
def test_monitor_rejects_bad_duration(duration, capsys):
    assert monitor(_args(duration=duration)) == 2
    assert "--duration must be a positive number" in capsys.readouterr().err


# ---------------------------------------------------------------------------- end to end

def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def monitored_run(*monitor_args, preexec_fn=None):
    """A Zenoh peer listening on a free loopback port (the "run"), and ``launch.py monitor``
    connected to it; yields (run transport, telemetry publisher, namespace, process) once the
    monitor's liveliness token is seen (it is declared after the subscriptions)."""
    import zenoh

    from bus_schemas.zenoh_transport import BusOptions, ZenohTransport

    ns = f"test/{uuid.uuid4().hex[:12]}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, COLUMNS="160", PYTHONPATH=str(REPO))
    with ZenohTransport(BusOptions(namespace=ns, listen=(ep,), multicast_scouting=False)) as run:
        run.watch_liveliness(keys.alive_all(ns))
        proc = subprocess.Popen(
            [sys.executable, "launch.py", "monitor", "--connect", ep, "--no-multicast",
             "--namespace", ns, *monitor_args],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            preexec_fn=preexec_fn)
        try:
            deadline = time.monotonic() + 15.0
            while True:
                assert time.monotonic() < deadline, "the monitor's token never appeared"
                item = run.receive(timeout=0.2)
                if item is not None and item.alive and \
                        keys.parse_alive(item.key)[0] == keys.ROLE_MONITOR:
                    break
                assert proc.poll() is None, proc.communicate()
            # The transport sends telemetry with congestion control DROP (a slow monitor must
            # not hold up a run; bursts do lose messages): this test's bursts must all arrive.
            publisher = run.session.declare_publisher(
                keys.telemetry(ns), express=True,
                congestion_control=zenoh.CongestionControl.BLOCK)
            yield run, publisher, ns, proc
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


def test_monitor_cli_end_to_end():
    """A Zenoh peer plays the run; ``launch.py monitor --duration 3`` shows what it sent."""
    with monitored_run("--duration", "3") as (run, publisher, ns, proc):
        tokens = [run.declare_token(keys.alive(ns, role, i)) for role, i in
                  [("plant", 0), ("coordinator", 0), ("agent", 1), ("agent", 2),
                   ("agent", 3)]]
        for k in range(5):
            publisher.put(Telemetry("step", k, {"role": "plant", "rms_m": 150e-6 - 25e-6 * k,
                                                "finished": False}).encode())
            publisher.put(Telemetry("iteration", k, {
                "role": "coordinator", "p": 2, "rho_max": 5e-7,
                "cost": {"1": 1.5, "2": 2.5, "3": 3.5},
                "solve_ms": {"1": 0.125, "2": 0.25, "3": 0.5},
                "iteration_ms": 1.0}).encode())
            publisher.put(Telemetry("step", k, {
                "role": "coordinator", "iterations": 2, "converged": True,
                "step_ms": 3.75, "rho_max": 5e-7, "live": [1, 1, 1], "late": [],
                "u_min": 0.0, "u_max": 150.0}).encode())
        publisher.put(Telemetry("event", 4, {"event": "agent-late", "agent": 2,
                                             "k": 4}).encode())
        tokens[4].undeclare()                                   # agent 3 dies
        publisher.put(b"\x93random garbage")                    # not-msgpack
        publisher.put(raw_telemetry("step", 5, {"role": "plant", "rms_m": float("nan")}))
        publisher.put(raw_telemetry("event", 5, {"event": "agent-dead", "agent": 10**6}))
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    cells = table_cells(out)
    assert re.search(rf"namespace '{re.escape(ns)}' at tcp/\S+: run in progress", out), out
    assert ["step", "4"] in cells
    assert ["iterations", "2 (converged, step 4)"] in cells
    assert ["RMS residual", "50.00 µm (initial 150.00 µm, reduction 66.7 %)"] in cells
    assert ["step time", "3.75 ms"] in cells
    assert ["plant", "present"] in cells and ["coordinator", "present"] in cells
    assert ["rejected messages", "3 (id-range 1, non-finite 1, not-msgpack 1)"] in cells
    agents = {r[0]: r for r in cells if r[0] in ("1", "2", "3")}
    assert agents["1"][1:4] == ["live", "yes", "0.125"]
    assert agents["2"][1:4] == ["late", "yes", "0.250"]
    assert agents["3"][1:4] == ["dead", "yes", "0.500"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_monitor_cli_stops_cleanly_on_signal(sig):
    """Without --duration the monitor runs until Ctrl-C (or SIGTERM): exit code 0, final table."""
    def ctrl_c_raises():  # a child of a background job may inherit SIGINT ignored
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    with monitored_run(preexec_fn=ctrl_c_raises) as (run, publisher, ns, proc):
        run.declare_token(keys.alive(ns, "plant", 0))
        publisher.put(Telemetry("step", 7, {"role": "plant", "rms_m": 31e-6,
                                            "finished": False}).encode())
        # A put has no delivery receipt and the monitor publishes nothing back, so give the
        # loopback delivery 1 s (it takes ~1 ms) before stopping the monitor.
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            assert proc.poll() is None
            run.receive(timeout=0.1)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    cells = table_cells(out)
    assert ["step", "7"] in cells and ["plant", "present"] in cells
    assert "Traceback" not in err


# ------------------------------------------------------------------- the live view

def screen_of(state, now, width=80, height=24) -> list[str]:
    console = Console(record=True, width=width, height=height, color_system=None)
    console.print(render(state, now, width=width, height=height))
    return console.export_text().rstrip("\n").split("\n")


@pytest.mark.parametrize("n_agents", [6, 24])
def test_live_view_fits_80x24_with_every_agent_the_events_and_the_eta(n_agents):
    s = running_state(n_agents)
    for k in range(2, 40):
        s.fold(Message(TKEY, Telemetry("step", k, {"role": "plant", "rms_m": 40e-6,
                                                    "finished": False, "steps": 200}).encode()),
               0.5 * k)
    s.fold(coord_step(39, iterations=15, live=[1] * n_agents, converged=False), 19.5)
    s.fold(event("agent-dead", 2, 39), 19.5)
    lines = screen_of(s, 19.5)
    text = "\n".join(lines)
    assert len(lines) <= 23 and max(len(line) for line in lines) <= 80   # one line spare
    assert "step 39 of 200" in text
    assert "ETA 1 min 20 s" in text                 # 161 steps at 2 steps/s: 80.5 s
    assert "2.0 steps/s" in text
    for i in range(1, n_agents + 1):                # every agent on the screen
        assert re.search(rf"(^|\s){i} (live|dead)\b", text, re.M), (i, text)
    assert "events: step 39: agent 2 dead" in text
    assert "not converged*" in text and lines[-1] == NOT_CONVERGED_NOTE
    assert s.eta(19.5) == pytest.approx(161 / 2.0, rel=1e-9)


def test_live_view_degrades_legibly_in_a_small_terminal():
    s = running_state(24)
    lines = screen_of(s, 1.0, width=80, height=12)
    assert len(lines) <= 11 and max(len(line) for line in lines) <= 80
    assert lines[-1].startswith("events: ")
    assert any("lines of agents: a taller terminal shows them" in line for line in lines)


def test_a_restart_reads_as_the_step_it_joins():
    """`--restart 1@120`: the coordinator sees the token between steps 119 and 120 (k = 119,
    not in a step) and the agent takes part from step 120, so the event says step 120."""
    s = running_state()
    s.fold(Message(TKEY, Telemetry("event", 119, {"event": "agent-alive", "agent": 1,
                                                   "k": 119, "in_step": False,
                                                   "wall_s": 1.0}).encode()), 1.0)
    s.fold(Message(TKEY, Telemetry("event", 49, {"event": "agent-dead", "agent": 3, "k": 49,
                                                  "in_step": False, "wall_s": 1.0}).encode()), 1.0)
    assert list(s.events) == ["step 120: agent 1 back", "step 50: agent 3 dead"]
    # the agents joining before step 0 (k = -1) are the start-up, not events
    s2 = MonitorState(NS)
    s2.set_startup("starting the processes", 0.0, steps=200, agents=6)
    for i in (1, 2, 3):
        s2.fold(Message(TKEY, Telemetry("event", 0, {"event": "agent-alive", "agent": i,
                                                      "k": -1, "in_step": False,
                                                      "wall_s": 1.0}).encode()), 2.0)
    assert not s2.events
    assert s2.startup_text(4.0) == ("starting: starting the processes (4 s); "
                                    "agents joined 3 of 6")
    text = "\n".join(screen_of(s2, 4.0))
    assert "starting: starting the processes (4 s); agents joined 3 of 6" in text
    s2.fold(plant_step(0, 150e-6), 5.0)
    assert s2.startup_text(5.0) is None              # the run has begun


# ------------------------------------------------------- which local run a bare monitor shows

ROOT = Path(__file__).resolve().parents[1]


def _record(pid, sid, run_dir, started, ns="dmpc", tty=None):
    return {"pid": pid, "sid": sid, "tty": tty, "run_dir": run_dir, "started": started,
            "namespace": ns, "steps": 200, "endpoint": "tcp/127.0.0.1:1"}


def test_choose_run_prefers_this_terminal_then_the_only_one_then_asks():
    from launcher.local_runs import choose_run

    me = {"sid": 10, "tty": "/dev/pts/3"}
    theirs = _record(101, 99, "/r/b", 2.0)                     # newest, another session
    mine = _record(100, 10, "/r/a", 1.0)
    assert choose_run([theirs, mine], me) == (mine, "started from this terminal")
    same_tty = _record(102, 77, "/r/c", 3.0, tty="/dev/pts/3")  # e.g. started under setsid
    assert choose_run([same_tty, theirs], me)[0] is same_tty
    assert choose_run([theirs], me) == (theirs, "the only run on this machine")
    record, why = choose_run([theirs, _record(103, 98, "/r/d", 0.5)], me)
    assert record is None and "2 runs" in why and "none started from this terminal" in why
    assert choose_run([theirs, mine], me, want="101")[0] is theirs
    assert choose_run([theirs, mine], me, want="/r/a/")[0] is mine      # a directory
    assert choose_run([theirs, mine], me, want="555") == (None, "no run with pid or directory 555")
    assert choose_run([], me) == (None, "0 runs on this machine, none started from this terminal")


def test_bare_monitor_chooses_between_two_runs_or_lists_them(tmp_path):
    """Two live runs recorded on this machine (their launchers stand in as `sleep` processes):
    the monitor shows the one started from its own session and says so; when neither is, it
    lists both (pid, start time, directory, namespace, steps) and asks for --run; --run picks."""
    import json
    import subprocess

    reg = tmp_path / "reg"
    reg.mkdir(mode=0o700)
    env = dict(os.environ, REFLECTOR_RUNS_DIR=str(reg))
    sleepers = [subprocess.Popen(["sleep", "120"]) for _ in range(2)]
    try:
        a, b = (p.pid for p in sleepers)

        def write(pid, sid, name, started):
            (reg / f"run-{pid}.json").write_text(json.dumps(
                _record(pid, sid, str(tmp_path / name), started, ns=f"ns/{name}")))

        def monitor(*extra):
            return subprocess.run([sys.executable, "launch.py", "monitor", "--once",
                                   "--connect-timeout", "1", *extra], cwd=ROOT, env=env,
                                  capture_output=True, text=True, timeout=120)

        write(a, os.getsid(0), "mine", 1.0)            # the monitor's session is this test's
        write(b, -1, "theirs", 2.0)                    # newer, from another session
        proc = monitor()
        assert f"showing the run of pid {a} (started from this terminal): {tmp_path / 'mine'}" \
            in proc.stderr, proc.stderr
        assert "1 other local run(s)" in proc.stderr
        assert "cannot reach" in proc.stderr and proc.returncode == 2   # its endpoint is shut
        write(a, -2, "mine", 1.0)                      # now neither is this session's
        proc = monitor()
        assert proc.returncode == 1, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert "2 runs on this machine, none started from this terminal" in lines[0]
        assert "--run PID or --run DIR" in lines[0]
        assert lines[1].strip().startswith(f"pid {b}") and f"{tmp_path / 'theirs'}" in lines[1]
        assert "namespace ns/theirs" in lines[1] and "200 steps" in lines[1]
        assert lines[2].strip().startswith(f"pid {a}")
        proc = monitor("--run", str(tmp_path / "mine"))
        assert f"showing the run of pid {a} (--run {tmp_path / 'mine'})" in proc.stderr
        proc = monitor("--run", "1", "--connect", "tcp/127.0.0.1:1")
        assert proc.returncode == 2 and "--run picks a run of this machine" in proc.stderr
    finally:
        for p in sleepers:
            p.kill()
            p.wait()


def test_a_monitor_joining_mid_run_measures_from_the_runs_own_step_0():
    from bus_schemas.telemetry import PlantStep

    state = MonitorState("dmpc")
    state.fold(Message(keys.telemetry("dmpc"), PlantStep(
        rms_m=30e-6, finished=False, steps=200, rms_initial_m=150e-6).to_message(57).encode()), 0.0)
    rows = dict(state.summary_rows(0.0))
    assert "initial 150.00 µm, reduction 80.0 %" in rows["RMS residual"]
