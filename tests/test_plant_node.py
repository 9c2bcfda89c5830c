"""The plant role's bus logic (plant/node.py): readiness, stale commands, coordinator loss."""
import numpy as np
import pytest

from bus_schemas import keys
from bus_schemas.messages import Command, Limits, Measurement, decode
from bus_schemas.transport import InProcBus
from plant.model import build_model
from plant.node import PlantNode
from plant.scenario import load_scenario
from plant.simulator import Plant


@pytest.fixture(scope="module")
def model():
    return build_model(load_scenario("paper"))


def setup(model, **kw):
    bus = InProcBus()
    limits = Limits.for_partition(model.n_obs, [5] * 6, 1)
    node = PlantNode(bus.endpoint("plant"), Plant(model, noise_sigma=0.0), limits, steps=kw.pop("steps", 6),
                     agents=(1,), **kw)
    coord = bus.endpoint("coordinator")
    agent = bus.endpoint("agent")
    coord.subscribe(keys.measurement())
    node.start()
    return bus, node, coord, agent


def pump(node):
    item = node.bus.receive(0)
    while item is not None:
        node.handle(item)
        item = node.bus.receive(0)


def measurements(ep, limits=Limits.sizes_unknown()):
    """Step numbers of the measurements that reached endpoint ``ep``."""
    out = []
    item = ep.receive(0)
    while item is not None:
        if getattr(item, "key", "") == keys.measurement():
            out.append(decode(item.payload, limits, Measurement).k)
        item = ep.receive(0)
    return out


def test_waits_for_all_roles_then_publishes_step_0(model):
    bus, node, coord, agent = setup(model)
    pump(node)
    assert not node.started
    coord.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "coordinator", 0))
    pump(node)
    assert not node.started                          # agent 1 still missing
    agent.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "agent", 1))
    pump(node)
    assert node.started and measurements(coord) == [0]


@pytest.mark.parametrize("policy", ["hold", "ramp"])
def test_coordinator_loss_policy_finishes_the_run(model, policy):
    bus, node, coord, agent = setup(model, on_coordinator_loss=policy, ramp_s=0.06)
    coord.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "coordinator", 0))
    agent.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "agent", 1))
    pump(node)
    coord.publish(keys.command(), Command(k=0, u=np.full(30, 90.0), iterations=1,
                                          converged=True).encode())
    coord.publish(keys.command(), Command(k=0, u=np.full(30, 10.0), iterations=1,
                                          converged=True).encode())     # duplicate: ignored
    pump(node)
    assert node.plant.k == 1 and node.ignored_commands == 1
    coord.close()                                    # the coordinator dies
    pump(node)
    while not node.finished:                          # nothing hangs: the plant goes on alone
        node.tick(0.0)
        pump(node)
    assert node.coordinator_lost and node.events[0]["event"] == "coordinator-lost"
    u = np.array([h["u"] for h in node.history])
    assert np.all(u[1] == 90.0)
    if policy == "hold":
        assert np.all(u[2:] == 90.0)
    else:                                            # ramp to 0 V over 0.06 s = 3 periods
        np.testing.assert_allclose(u[2:, 0], [90.0, 60.0, 30.0, 0.0, 0.0][:len(u) - 2])


def test_stale_future_and_garbage_commands_never_reach_the_amplifier(model):
    bus, node, coord, agent = setup(model)
    coord.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "coordinator", 0))
    agent.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "agent", 1))
    pump(node)
    coord.publish(keys.command(), Command(k=3, u=np.full(30, 150.0), iterations=1,
                                          converged=True).encode())     # a future step
    coord.publish(keys.command(), b"\x00garbage")
    pump(node)
    assert node.plant.k == 0 and node.ignored_commands == 1 and node.rejects.total == 1


def test_follows_the_coordinator_after_the_grace_when_an_agent_never_shows(model):
    """The coordinator goes live without agent 1 (its ready timeout): the plant starts
    ``agent_grace_s`` later, not never, and says which agent it started without."""
    t = {"now": 100.0}
    bus, node, coord, agent = setup(model, now=lambda: t["now"], agent_grace_s=5.0)
    coord.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "coordinator", 0))
    pump(node)
    t["now"] = 104.9
    node.tick(t["now"])
    assert not node.started and node.next_timeout(t["now"]) == pytest.approx(0.1)
    t["now"] = 105.0
    node.tick(t["now"])
    assert node.started and measurements(coord) == [0]
    assert node.events[-1] == {"event": "started-without-agents", "agents": [1]}
