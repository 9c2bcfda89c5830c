"""The coordinator's relay of the agents' slices (coordinator/relay.py, docs/design.md section 7):
one message per agent and step, sent once every live agent's slice is in or at the measurement
with what arrived; what it cannot relay is refused with a reason; in a closed loop every agent
uses the relayed slices, and a relay that alters them moves no estimate."""
from __future__ import annotations

import numpy as np
import pytest

from bus_schemas import keys
from controllers.state_slices import SliceLayout
from coordinator.node import CoordinatorNode
from coordinator.relay import SliceRelay
from launcher.config import RunConfig
from launcher.inproc import run_inproc_loop
from launcher.system import build_system

LAYOUT = SliceLayout.even(10, [1, 2, 3])       # rows [0, 3), [3, 6), [6, 10)


def rows(i, k):
    lo, hi = LAYOUT.bounds[i]
    return np.arange(lo, hi, dtype=float) + 100 * k


def test_a_step_is_relayed_once_every_expected_agent_has_sent():
    relay = SliceRelay(LAYOUT, [1, 2, 3])
    assert relay.take(1, 5, rows(1, 5), {1, 2, 3}) is None
    assert relay.take(3, 5, rows(3, 5), {1, 2, 3}) is None
    out = relay.take(2, 5, rows(2, 5), {1, 2, 3})
    assert out.k == 5 and out.have.tolist() == [True, True, True]
    np.testing.assert_array_equal(out.t, np.arange(10.0) + 500)   # each at its rows
    assert (relay.sent_k, relay.relayed, relay.partial) == (5, 1, 0)
    # a dead agent is not waited for: the relay goes when the live ones are in
    assert relay.take(1, 6, rows(1, 6), {1, 3}) is None
    out = relay.take(3, 6, rows(3, 6), {1, 3})
    assert out.have.tolist() == [True, False, True] and not out.t[3:6].any()


def test_at_the_measurement_what_arrived_is_relayed_and_later_slices_are_refused():
    relay = SliceRelay(LAYOUT, [1, 2, 3])
    relay.take(2, 4, rows(2, 4), {1, 2, 3})
    relay.take(1, 5, rows(1, 5), {1, 2, 3})              # a step ahead: kept
    out = relay.at_measurement(4)
    assert out.k == 4 and out.have.tolist() == [False, True, False]
    assert (relay.sent_k, relay.partial) == (4, 1)
    assert "not one ahead" in relay.admissible(3, 3, 4, rows(3, 4), k_now=4)
    assert relay.admissible(3, 3, 5, rows(3, 5), k_now=4) is None
    assert relay.at_measurement(5).have.tolist() == [True, False, False]
    assert relay.at_measurement(6) is None                # nothing arrived: nothing sent


@pytest.mark.parametrize("sender,agent_id,k,t,why", [
    (2, 3, 5, rows(3, 5), "does not match its key"),
    (4, 4, 5, np.zeros(3), "not in this run"),
    (2, 2, 5, np.zeros(4), "agent 2 has 3"),
    (2, 2, 7, rows(2, 7), "not one ahead"),
    (2, 2, 4, rows(2, 4), "not one ahead"),
])
def test_what_the_relay_cannot_carry_is_refused_with_its_reason(sender, agent_id, k, t, why):
    assert why in SliceRelay(LAYOUT, [1, 2, 3]).admissible(sender, agent_id, k, t, k_now=4)


def test_in_a_closed_loop_each_agent_hears_one_relay_per_step_and_uses_every_slice():
    """6 agents in process, 12 steps: the agents' slices reach the coordinator only, it relays
    steps 1..11 (measurement 12 ends the run) each complete, and no agent computes another's."""
    system = build_system(RunConfig(steps=12))
    nodes = run_inproc_loop(system)
    relay = nodes["coordinator"].relay
    assert (relay.relayed, relay.partial) == (11, 0)
    assert nodes["published"][keys.prior_slices_relayed("dmpc")][0] == 11
    assert all(a.slices_computed == 0 and a.slices_refused == 0
               for a in nodes["agents"].values())


def test_a_relay_that_alters_the_slices_moves_no_estimate(monkeypatch):
    """A coordinator whose relay moves every row by 1e-6 of the largest from step 4 on: every
    agent refuses every other agent's slice (steps 4..11) and computes it, and the filters
    equal those of an honest run to 1e-9 (the altered rows would have moved them by ~1e-6)."""
    honest = run_inproc_loop(build_system(RunConfig(steps=12)))
    send = CoordinatorNode._send_relay

    def spoil(self, out):
        if out is not None and out.k >= 4:
            out = out._replace(t=out.t + 1e-6 * np.abs(out.t).max())
        send(self, out)

    monkeypatch.setattr(CoordinatorNode, "_send_relay", spoil)
    nodes = run_inproc_loop(build_system(RunConfig(steps=12)))
    for i, a in nodes["agents"].items():
        assert a.slices_refused == a.slices_computed == 8 * 5
        assert a.rejects.counts == {"slice-check": 8 * 5}
        ref = honest["agents"][i].observer.estimator.snapshot()
        got = a.observer.estimator.snapshot()
        assert np.max(np.abs(got - ref)) <= 1e-9 * np.max(np.abs(ref))
