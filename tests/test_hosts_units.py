"""The multi-host pieces that need no network namespaces: --mode auto, QoS per key, the link
settings, the connect timeout (loopback, a free port where nothing listens), the coordinator
that will not start without its agents and the plant that resumes when the coordinator is back."""
import json
import socket
import time

import numpy as np
import pytest
import zenoh

from bus_schemas import keys
from bus_schemas.messages import Command, Limits
from bus_schemas.transport import InProcBus
from bus_schemas.zenoh_transport import (DELIVERY, BusConfigError, BusOptions, ZenohTransport,
                                         is_link_local_endpoint, publisher_qos, resolve_mode)
from coordinator.node import CoordinatorNode
from launcher.config import RunConfig
from launcher.system import build_system


def test_mode_auto_router_client_peer():
    assert resolve_mode("auto", [], ["tcp/0.0.0.0:7447"]) == "router"
    assert resolve_mode("auto", ["tcp/a:7447"], []) == "client"
    assert resolve_mode("auto", ["tcp/a:7447"], ["tcp/0.0.0.0:0"]) == "peer"
    assert resolve_mode("auto", [], []) == "peer"
    assert resolve_mode("auto", [], ["tcp/0.0.0.0:7447"], "file.json5") == "peer"  # the file's
    assert resolve_mode("router", ["tcp/a:7447"], []) == "router"


def test_qos_per_key():
    tel = publisher_qos("ns/telemetry", realtime=False)
    assert tel == {"congestion_control": zenoh.CongestionControl.DROP,
                   "priority": zenoh.Priority.DATA_LOW}
    for key in ("ns/plant/measurement", "ns/coordinator/accepted", "ns/agent/3/proposal",
                "ns/plant/command"):
        assert publisher_qos(key, False)["congestion_control"] == zenoh.CongestionControl.BLOCK
        assert publisher_qos(key, True)["congestion_control"] == zenoh.CongestionControl.DROP
        assert publisher_qos(key, True)["priority"] == zenoh.Priority.INTERACTIVE_HIGH
    assert set(DELIVERY) == set(keys.KINDS)          # an explicit entry for every kind of key
    assert publisher_qos("lab/run7/telemetry", True) == tel
    assert publisher_qos("ns/test/x", False) == publisher_qos("ns/plant/command", False)


def _get(conf, key):
    return json.loads(conf.get_json(key))


def test_link_settings(tmp_path):
    ep = ("tcp/10.0.0.1:7447",)
    client = BusOptions(connect=ep, mode="client", connect_timeout_s=7).to_zenoh_config()
    assert _get(client, "connect/timeout_ms") == 7000 and _get(client, "connect/exit_on_failure")
    peer = BusOptions(connect=ep, mode="peer").to_zenoh_config()
    assert _get(peer, "connect/timeout_ms") == -1 and not _get(peer, "connect/exit_on_failure")
    assert _get(peer, "connect/retry")["period_max_ms"] == 1000
    assert _get(peer, "transport/link/tx/lease") == 10000                # sim: Zenoh's lease
    assert _get(peer, "transport/link/tx/queue/size/interactive_high") == 16
    rt = BusOptions(connect=ep, realtime=True).to_zenoh_config()
    assert _get(rt, "transport/link/tx/lease") == 1000
    f = tmp_path / "z.json5"
    f.write_text('{connect: {timeout_ms: 1234, exit_on_failure: true}, '
                 'transport: {link: {tx: {lease: 3000}}}}')
    mine = BusOptions(connect=ep, config_file=str(f), realtime=True).to_zenoh_config()
    assert _get(mine, "connect/timeout_ms") == 1234                     # a user's file wins
    assert _get(mine, "transport/link/tx/lease") == 3000
    with pytest.raises(BusConfigError):
        BusOptions(connect_timeout_s=-1)


def test_shared_memory_is_off_unless_the_users_file_says(tmp_path):
    """Zenoh's shared-memory transport (a 16 MiB pool each process locks at its first large
    put: step 0's first iterations took 40–60 ms) is off; every message goes over the links."""
    ep = ("tcp/10.0.0.1:7447",)
    assert _get(zenoh.Config(), "transport/shared_memory/enabled")       # Zenoh's default
    for opts in (BusOptions(connect=ep), BusOptions(connect=ep, realtime=True),
                 BusOptions(listen=ep, mode="router")):
        assert _get(opts.to_zenoh_config(), "transport/shared_memory/enabled") is False
    f = tmp_path / "z.json5"
    f.write_text("{transport: {link: {tx: {lease: 3000}}}}")
    other = BusOptions(connect=ep, config_file=str(f)).to_zenoh_config()
    assert _get(other, "transport/shared_memory/enabled") is False
    f.write_text("{transport: {shared_memory: {enabled: true}}}")
    mine = BusOptions(connect=ep, config_file=str(f)).to_zenoh_config()
    assert _get(mine, "transport/shared_memory/enabled") is True         # a user's file wins


def test_without_multicast_a_session_opens_without_the_scouting_delay(tmp_path):
    """Without multicast scouting a session opens at once (``scouting/delay`` 0, no wait for
    scouted peers or their declarations; Zenoh's 500 ms delay was in every role's start);
    with multicast the delay stays Zenoh's; a user's file wins."""
    ep = ("tcp/10.0.0.1:7447",)
    for opts in (BusOptions(connect=ep, multicast_scouting=False),
                 BusOptions(listen=ep, mode="router", multicast_scouting=False)):
        conf = opts.to_zenoh_config()
        assert _get(conf, "scouting/delay") == 0
        assert _get(conf, "open/return_conditions/connect_scouted") is False
        assert _get(conf, "open/return_conditions/declares") is False
    assert _get(BusOptions(connect=ep).to_zenoh_config(), "scouting/delay") is None
    f = tmp_path / "z.json5"
    f.write_text("{scouting: {delay: 200}}")
    mine = BusOptions(connect=ep, multicast_scouting=False, config_file=str(f)).to_zenoh_config()
    assert _get(mine, "scouting/delay") == 200


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("mode", ["peer", "client"])
def test_nothing_to_connect_to_is_one_clear_error_within_the_timeout(mode):
    ep = f"tcp/127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    with pytest.raises(BusConfigError) as e:
        ZenohTransport(BusOptions(connect=(ep,), mode=mode, multicast_scouting=False,
                                  connect_timeout_s=1.0))
    assert time.monotonic() - t0 < 5.0
    assert f"cannot reach any of the --connect endpoints ({ep}) within 1 s" in str(e.value)


def test_link_local_endpoints_are_recognized():
    assert is_link_local_endpoint("tcp/169.254.1.2:7447")
    assert is_link_local_endpoint("tcp/[fe80::1]:7447")
    assert not is_link_local_endpoint("tcp/10.77.1.1:7447")
    assert not is_link_local_endpoint("tcp/[::1]:7447")


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_a_coordinator_without_its_agents_does_not_start_unless_allowed():
    system = build_system(RunConfig())
    for allow in (False, True):
        bus, clock = InProcBus(), FakeClock()
        node = CoordinatorNode(bus.endpoint("coordinator"), system.make_combiner(),
                               system.limits(), now=clock, ready_timeout_s=5.0)
        node.allow_missing = allow
        node.start()
        bus.endpoint("agent").declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "agent", 2))
        item = node.bus.receive(0)
        while item is not None:
            node.handle(item)
            item = node.bus.receive(0)
        clock.t = 6.0
        node.tick(clock())
        if allow:
            assert node._token is not None and node.not_ready is None and not node.finished
        else:
            assert node._token is None and node.finished
            assert node.not_ready == [1, 3, 4, 5, 6]


def test_the_plant_resumes_when_the_coordinator_is_back():
    from plant.model import build_model
    from plant.node import PlantNode
    from plant.scenario import load_scenario
    from plant.simulator import Plant

    model = build_model(load_scenario("paper"))
    bus = InProcBus()
    limits = Limits.for_partition(model.n_obs, [5] * 6, 1)
    node = PlantNode(bus.endpoint("plant"), Plant(model, noise_sigma=0.0), limits, steps=50,
                     agents=())
    coord = bus.endpoint("coordinator")
    node.start()

    def pump():
        item = node.bus.receive(0)
        while item is not None:
            node.handle(item)
            item = node.bus.receive(0)

    token = coord.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "coordinator", 0))
    pump()
    assert node.started
    u = np.full(model.n_inputs, 40.0)
    coord.publish(keys.command(), Command(k=0, u=u, iterations=1, converged=True).encode())
    pump()
    assert node.plant.k == 1
    token.undeclare()
    pump()
    assert node.coordinator_lost and node.events[-1]["event"] == "coordinator-lost"
    node.tick(0.0)                                   # sim: the policy steps on its own
    k_lost = node.plant.k
    assert k_lost == 2
    coord.declare_token(keys.alive(keys.DEFAULT_NAMESPACE, "coordinator", 0))
    pump()
    assert not node.coordinator_lost and node.events[-1] == {"event": "coordinator-back",
                                                             "k": k_lost}
    coord.publish(keys.command(), Command(k=k_lost, u=2 * u, iterations=1,
                                          converged=True).encode())
    pump()
    assert node.plant.k == k_lost + 1 and np.allclose(node.history[-1]["u"], 2 * u)
