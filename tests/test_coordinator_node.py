"""The coordinator's readiness (coordinator/node.py) on the in-process bus: it declares its
token only when every agent is live, or after the ready timeout, and then names the absent."""
from bus_schemas import keys
from bus_schemas.transport import InProcBus
from coordinator.node import CoordinatorNode
from launcher.config import RunConfig
from launcher.system import build_system


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _coordinator(bus, clock, timeout_s):
    system = build_system(RunConfig())
    node = CoordinatorNode(bus.endpoint("coordinator"), system.make_iteration(), system.limits(),
                           clock=clock, ready_timeout_s=timeout_s)
    node.start()
    return node


def _missing(node):
    return [e["agent"] for e in node.events if e["event"] == "agent-missing-at-start"]


def _deliver(bus, ep, node, clock):
    while True:
        item = ep.receive(0)
        if item is None:
            break
        node.handle(item)
    node.tick(clock())


def test_token_waits_for_all_agents_then_times_out_naming_the_absent():
    bus, clock = InProcBus(), FakeClock()
    node = _coordinator(bus, clock, timeout_s=5.0)
    watcher = bus.endpoint("plant")
    watcher.watch_liveliness(keys.alive_all(keys.DEFAULT_NAMESPACE))
    agents = [bus.endpoint(f"agent-{i}") for i in range(1, 6)]
    for i, ep in enumerate(agents, start=1):             # agents 1..5 live, 6 never comes
        ep.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_AGENT, i))
    coord_key = keys.alive(keys.DEFAULT_NAMESPACE, keys.ROLE_COORDINATOR, 0)

    def coordinator_live():
        seen = []
        while (item := watcher.receive(0)) is not None:
            seen.append(item)
        return any(getattr(e, "key", None) == coord_key and e.alive for e in seen)

    clock.t = 4.9
    _deliver(bus, node.bus, node, clock)
    assert not coordinator_live() and not _missing(node)
    clock.t = 5.1
    _deliver(bus, node.bus, node, clock)
    assert coordinator_live()
    assert _missing(node) == [6]


def test_token_at_once_when_every_agent_is_live():
    bus, clock = InProcBus(), FakeClock()
    node = _coordinator(bus, clock, timeout_s=60.0)
    for i in range(1, 7):
        bus.endpoint(f"agent-{i}").declare_token(keys.alive(keys.DEFAULT_NAMESPACE,
                                                            keys.ROLE_AGENT, i))
    _deliver(bus, node.bus, node, clock)
    assert node._token is not None and not _missing(node)
