"""Telemetry records (bus_schemas/telemetry.py): each kind's data is the wire's, key for key and
in order (the dicts below are what coordinator/node.py and plant/node.py wrote by hand before
the records, so the bytes on the bus are the same); what the nodes keep in memory; parse reads
back every kind, leaves out nothing it was given, shows unknown events and rejects bad fields
with the kinds of the codec."""
from __future__ import annotations

import pytest

from bus_schemas import telemetry as tm
from bus_schemas.messages import Limits, MessageError, Telemetry, decode

AGENT = dict(agent=3, k=41, in_step=True, wall_s=1.7e9 + 0.25)

# (record, its data on the wire as the nodes wrote it by hand, in order)
GOLDEN = [
    (tm.PlantStep(rms_m=4.5e-5, finished=False, max_abs_m=9.0e-5, steps=200),
     {"role": "plant", "rms_m": 4.5e-5, "finished": False, "max_abs_m": 9.0e-5, "steps": 200}),
    (tm.CoordinatorStep(iterations=3, converged=True, step_ms=4.25, rho_max=1e-9,
                        live=[1, 0, 1], late=[2], u_min=0.0, u_max=150.0,
                        t_measurement_s=12.5, t_command_s=12.50425),
     {"role": "coordinator", "iterations": 3, "converged": True, "step_ms": 4.25,
      "rho_max": 1e-9, "live": [1, 0, 1], "late": [2], "u_min": 0.0, "u_max": 150.0,
      "t_measurement_s": 12.5, "t_command_s": 12.50425}),
    (tm.CoordinatorIteration(p=2, rho_max=3e-5, cost={"1": 10.0, "3": 30.0},
                             solve_ms={"1": 0.5, "3": 0.75}, iteration_ms=1.5,
                             stats={"predicted_decrease": 2.5, "fallbacks": 0}),
     {"role": "coordinator", "p": 2, "rho_max": 3e-5, "cost": {"1": 10.0, "3": 30.0},
      "solve_ms": {"1": 0.5, "3": 0.75}, "iteration_ms": 1.5, "predicted_decrease": 2.5,
      "fallbacks": 0}),
    *[(cls(**AGENT), {"event": name, **AGENT}) for name, cls in [
        ("agent-alive", tm.AgentAlive), ("agent-dead", tm.AgentDead),
        ("agent-late", tm.AgentLate), ("agent-answered", tm.AgentAnswered),
        ("agent-missing-at-start", tm.AgentMissingAtStart)]],
    (tm.AgentRefused(**AGENT, why="gradient: too steep"),
     {"event": "agent-refused", **AGENT, "why": "gradient: too steep"}),
    (tm.CoordinatorLost(k=17, policy="ramp"),
     {"role": "plant", "event": "coordinator-lost", "k": 17, "policy": "ramp"}),
    (tm.CoordinatorBack(k=23), {"role": "plant", "event": "coordinator-back", "k": 23}),
    (tm.NotReady(never_joined="agent-1, coordinator"),
     {"role": "plant", "event": "not-ready", "never_joined": "agent-1, coordinator"}),
    (tm.StartedWithoutAgents(agents=[2, 5]),
     {"role": "plant", "event": "started-without-agents", "agents": [2, 5]}),
]
IDS = [type(rec).__name__ for rec, _ in GOLDEN]


def test_every_kind_has_a_golden_case():
    kinds = {type(rec) for rec, _ in GOLDEN}
    assert set(tm.EVENTS.values()) <= kinds and set(tm.RECORDS.values()) <= kinds
    assert len(kinds) == len(GOLDEN)
    assert list(tm.EVENTS) == [cls.name for cls in tm.EVENTS.values()]


@pytest.mark.parametrize("rec, wire", GOLDEN, ids=IDS)
def test_data_and_bytes_are_the_wire_s(rec, wire):
    assert list(rec.to_data().items()) == list(wire.items())      # keys, values, order
    msg = rec.to_message(7)
    assert (msg.kind, msg.k) == (rec.kind, 7)
    assert msg.encode() == Telemetry(kind=rec.kind, k=7, data=wire).encode()


@pytest.mark.parametrize("rec, wire", GOLDEN, ids=IDS)
def test_what_the_nodes_keep(rec, wire):
    own = {k: v for k, v in wire.items() if k != "role"}
    if isinstance(rec, tm.Event):                 # coord.events / plant.events
        assert list(rec.to_record().items()) == list(own.items())
    elif isinstance(rec, tm.StepRecord):          # coord.records
        assert list(rec.to_record(9).items()) == [("kind", rec.kind), ("k", 9), *own.items()]


@pytest.mark.parametrize("rec, wire", GOLDEN, ids=IDS)
def test_parse_reads_back_every_kind(rec, wire):
    msg = decode(rec.to_message(7).encode(), Limits.sizes_unknown(), Telemetry)
    back = tm.parse(msg, max_agents=6)
    assert type(back) is type(rec) and back == rec
    assert list(back.to_data().items()) == list(wire.items())


def test_fields_left_out_are_none_and_not_on_the_wire():
    """Emitters set every field; a reader takes records without those it does not need."""
    rec = tm.parse(Telemetry("step", 0, {"role": "plant", "rms_m": 1e-4}))
    assert rec == tm.PlantStep(rms_m=1e-4, finished=False)
    assert rec.to_data() == {"role": "plant", "rms_m": 1e-4, "finished": False}
    ev = tm.parse(Telemetry("event", 4, {"event": "agent-late", "agent": 2, "k": 4}))
    assert ev == tm.AgentLate(agent=2, k=4) and ev.in_step is None
    it = tm.parse(Telemetry("iteration", 4, {"role": "coordinator", "p": 1, "rho_max": 0.0}))
    assert (it.cost, it.solve_ms, it.iteration_ms, it.stats) == ({}, {}, None, {})


def test_unknown_events_and_other_roles():
    ev = tm.parse(Telemetry("event", 3, {"event": "custom-thing", "role": "tool", "x": 1}))
    assert isinstance(ev, tm.UnknownEvent) and ev.describe() == "custom-thing"
    assert ev.to_data() == {"event": "custom-thing", "role": "tool", "x": 1}
    assert ev.to_record() == {"event": "custom-thing", "x": 1}
    assert tm.parse(Telemetry("step", 3, {"role": "agent", "solve_ms": 1.0})) is None
    assert tm.parse(Telemetry("iteration", 3, {"role": "plant"})) is None


@pytest.mark.parametrize("kind, data, reject", [
    ("event", {"agent": 1}, "missing-field"),
    ("event", {"event": 5}, "type"),
    ("event", {"event": "agent-dead"}, "missing-field"),
    ("event", {"event": "agent-dead", "agent": 7}, "id-range"),
    ("event", {"event": "agent-dead", "agent": True}, "type"),
    ("event", {"event": "agent-dead", "agent": 1, "in_step": 1}, "type"),
    ("event", {"event": "agent-dead", "agent": 1, "k": -2}, "value"),
    ("event", {"event": "coordinator-lost", "policy": 3}, "type"),
    ("event", {"event": "started-without-agents", "agents": [0]}, "id-range"),
    ("step", {"role": 7}, "type"),
    ("step", {"rms_m": 1.0}, "missing-field"),
    ("step", {"role": "plant", "rms_m": 1.0, "max_abs_m": -1.0}, "value"),
    ("step", {"role": "plant", "rms_m": 1.0, "steps": 0}, "value"),
    ("step", {"role": "coordinator", "iterations": 1, "converged": 1, "step_ms": 1.0,
              "rho_max": 0.0, "live": [1]}, "type"),
    ("step", {"role": "coordinator", "iterations": 1, "converged": True, "step_ms": 1.0,
              "rho_max": 0.0, "live": [1] * 7}, "id-range"),
    ("iteration", {"role": "coordinator", "p": 1, "rho_max": 0.0, "cost": {"9": 1.0}},
     "id-range"),
    ("iteration", {"role": "coordinator", "p": 10_001, "rho_max": 0.0}, "value"),
])
def test_bad_fields_raise_the_codec_s_kinds(kind, data, reject):
    with pytest.raises(MessageError) as e:
        tm.parse(Telemetry(kind, 3, data), max_agents=6)
    assert e.value.kind == reject


def test_every_event_says_what_happened():
    texts = {name: cls.from_data({"event": name, "agent": 4, "k": 9, "policy": "hold",
                                  "never_joined": "agent-4", "agents": [4]}).describe()
             for name, cls in tm.EVENTS.items()}
    assert texts == {
        "agent-alive": "agent 4 back", "agent-dead": "agent 4 dead",
        "agent-late": "agent 4 late", "agent-answered": "agent 4 answers again",
        "agent-missing-at-start": "agent 4 missing at the start",
        "agent-refused": "agent 4 refused: failed",
        "coordinator-lost": "coordinator lost (plant: hold)",
        "coordinator-back": "coordinator back",
        "not-ready": "plant not started: agent-4 never joined",
        "started-without-agents": "plant started without agent 4"}
