"""A restarted agent rejoins a converging iteration (controllers/node.py, the estimate's
handover): after ``--kill 3@15 --restart 3@25`` the others hand it their filter's state, its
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
    p = subprocess.run([sys.executable, "launch.py", "run", "--steps", "45", "--quiet",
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
    drill, fallbacks = _run(tmp_path / "drill", *transport, "--kill", "3@15", "--restart", "3@25")
    after = range(35, 45)                         # within 10 steps of the restart
    assert all(drill[k]["live"][2] == 1 for k in after)
    assert all(drill[k]["converged"] for k in after)
    assert fallbacks[44] == fallbacks[35]         # no Jacobi step since
    mean = lambda steps: sum(steps[k]["iterations"] for k in after) / len(after)
    assert mean(drill) <= mean(clean) + 0.5, (mean(drill), mean(clean))


def test_a_restarted_agent_rejoins_a_converging_iteration_in_process(tmp_path):
    _check(tmp_path, "--transport", "inproc")


@pytest.mark.slow
def test_a_restarted_agent_rejoins_a_converging_iteration_over_zenoh(tmp_path):
    _check(tmp_path, "--transport", "zenoh")


def _newcomer(system):
    """Agent 1 of ``system`` on an in-process bus, joining at step 5, and a plant."""
    from bus_schemas import keys
    from bus_schemas.transport import InProcBus
    from controllers.node import AgentNode

    bus = InProcBus()
    node = AgentNode(bus.endpoint("agent-1"), 1, system.make_mpc(1), system.make_observer(1),
                     system.limits())
    node.start()
    coord = bus.endpoint("coordinator")
    coord.subscribe(keys.proposals(keys.DEFAULT_NAMESPACE))
    return node, coord


def _messages(system, k):
    import numpy as np

    from bus_schemas import keys
    from bus_schemas.messages import Accepted, Measurement
    from bus_schemas.transport import Message

    limits = system.limits()
    ns = keys.DEFAULT_NAMESPACE
    meas = Message(keys.measurement(ns), Measurement(
        k=k, t=0.02 * k, y=np.full(limits.n_obs, 1e-5), u=np.full(limits.n_inputs, 30.0)).encode())
    U = np.full((limits.n_inputs, limits.n_moves), 30.0)
    acc = Message(keys.accepted(ns), Accepted(k=k, p=0, U=U, live=np.ones(limits.n_agents,
                                                                           dtype=bool),
                                              done=False).encode())
    return meas, acc


def _estimate(node, sender, k, xi):
    from bus_schemas import keys
    from bus_schemas.messages import Estimate
    from bus_schemas.transport import Message

    key = keys.estimate(keys.DEFAULT_NAMESPACE, sender)
    return Message(key, Estimate(agent_id=sender, k=k, xi=xi).encode())


@pytest.mark.parametrize("asked_first", [False, True])
def test_a_newcomer_answers_only_once_it_holds_an_estimate_two_agents_sent_alike(asked_first):
    """Its first measurement is step 5: it waits for estimates and answers no iteration until
    it has one (its cost would differ from everyone's and make every iteration a Jacobi
    step). One agent's word is not enough, nor two that differ by more than rounding; two that
    agree to rounding (one unit in the last place: healthy filters differ so once one agent
    computed a slice another received) are taken. The estimate of step 4 comes after
    measurement 5: its filter takes it and measurement 5 again, and the iteration it was asked
    meanwhile is answered then."""
    import numpy as np

    from launcher.config import RunConfig
    from launcher.system import build_system

    # one gain: the update of step 5 then waits for the proposal (the synthetic measurement is
    # far outside the noise, at which a second gain's step commits at once)
    system = build_system(RunConfig(steps=8, kalman_fast=0))
    node, coord = _newcomer(system)
    meas, acc = _messages(system, 5)
    node.handle(meas)
    assert node._needs_estimate
    if asked_first:
        node.handle(acc)
    assert coord.receive(0) is None                       # no answer from a stale filter
    xi = node.observer.estimator.snapshot()
    xi[:-1] += 1e-7                                       # (z, d, u_prev) moved, h kept
    node.handle(_estimate(node, 2, 4, xi))
    assert node._needs_estimate                           # one agent's word is not enough
    node.handle(_estimate(node, 3, 4, xi * (1 + 1e-6)))
    assert node._needs_estimate                           # nor two that differ
    node.handle(_estimate(node, 4, 4, np.r_[np.nextafter(xi[:-1], np.inf), xi[-1]]))
    assert not node._needs_estimate and node.estimates_taken == 1
    assert node._uncommitted is not None                  # step 5's update from the estimate
    if not asked_first:
        node.handle(acc)
    assert coord.receive(0) is not None                   # answered, at the taken estimate


def test_an_estimate_that_came_before_the_measurement_after_a_stop_is_taken_at_once():
    """A stopped process that goes on gets the others' estimates of step K − 1 (handed over
    when its token came back) before its measurement K, the first that shows it was away: it
    takes them at K instead of waiting for the next hand-over."""
    from controllers.node import AWAY_STEPS
    from launcher.config import RunConfig
    from launcher.system import build_system

    system = build_system(RunConfig(steps=80))
    node, _ = _newcomer(system)
    node.handle(_messages(system, 0)[0])
    back = 1 + AWAY_STEPS + 30
    xi = node.observer.estimator.snapshot()
    xi[:-1] += 1e-7
    node.handle(_estimate(node, 2, back - 1, xi))
    node.handle(_estimate(node, 3, back - 1, xi))
    assert not node._needs_estimate and node.estimates_taken == 0
    node.handle(_messages(system, back)[0])
    assert not node._needs_estimate and node.estimates_taken == 1


def test_a_quorums_estimate_with_an_impossible_fast_gain_count_is_refused():
    """Two agents agree on a state whose last entry (the fast gain's steps left) is no count
    the filter can have: each is counted as rejected, the newcomer keeps waiting, and two
    honest ones are taken after."""
    import numpy as np

    from launcher.config import RunConfig
    from launcher.system import build_system

    system = build_system(RunConfig(steps=8))
    node, _ = _newcomer(system)
    node.handle(_messages(system, 5)[0])
    assert node._needs_estimate
    xi = node.observer.estimator.snapshot()
    bad = np.r_[xi[:-1], 0.5]
    node.handle(_estimate(node, 2, 4, bad))
    node.handle(_estimate(node, 3, 4, bad))
    assert node._needs_estimate and node.estimates_taken == 0
    assert node.rejects.counts == {"value": 2}
    node.handle(_estimate(node, 4, 4, xi))
    node.handle(_estimate(node, 5, 4, xi))
    assert not node._needs_estimate and node.estimates_taken == 1


def test_an_agent_that_went_on_after_a_stop_takes_the_others_estimate():
    """A process stopped (SIGSTOP) and continued: its next measurement is 40 steps after its
    last, its filter 40 steps stale. More than `AWAY_STEPS` missed measurements make it take
    the others' estimate like a restarted agent; one missed measurement does not; with no
    estimate handed over it goes on with its own after 3 `HANDOVER_STEPS`."""
    from controllers.node import AWAY_STEPS, HANDOVER_STEPS
    from launcher.config import RunConfig
    from launcher.system import build_system

    system = build_system(RunConfig(steps=80))
    node, _ = _newcomer(system)
    for k in (0, 1, 3):                                  # one measurement missed: not away
        node.handle(_messages(system, k)[0])
        assert not node._needs_estimate
    away = 3 + AWAY_STEPS + 37
    node.handle(_messages(system, away)[0])
    assert node._needs_estimate
    xi = node.observer.estimator.snapshot()
    xi[:-1] += 1e-7
    node.handle(_estimate(node, 2, away, xi))
    node.handle(_estimate(node, 3, away, xi))
    assert not node._needs_estimate and node.estimates_taken == 1
    node.handle(_messages(system, away + 50)[0])         # again away, and nobody answers
    for k in range(away + 51, away + 52 + 3 * HANDOVER_STEPS):
        assert node._needs_estimate
        node.handle(_messages(system, k)[0])
    assert not node._needs_estimate and node.estimates_taken == 1
