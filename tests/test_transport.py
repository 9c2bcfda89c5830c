"""Key builders (bus_schemas/keys.py), key-expression matching and the in-process bus
(bus_schemas/transport.py): delivery order, liveliness events, closing."""
from __future__ import annotations

import threading

import pytest
import zenoh

from bus_schemas import keys
from bus_schemas.transport import (
    PROCESS_TRANSPORT,
    TRANSPORTS,
    InProcBus,
    InProcOptions,
    InvalidKeyExpr,
    LivelinessEvent,
    Message,
    Transport,
    TransportClosed,
    TransportError,
    key_matches,
    open_transport,
)

# ----------------------------------------------------------------------------------- keys


def test_key_builders():
    assert keys.measurement("dmpc") == "dmpc/plant/measurement"
    assert keys.proposal("dmpc", 3) == "dmpc/agent/3/proposal"
    assert keys.proposals("dmpc") == "dmpc/agent/*/proposal"
    assert keys.accepted("dmpc") == "dmpc/coordinator/accepted"
    assert keys.command("dmpc") == "dmpc/plant/command"
    assert keys.telemetry("dmpc") == "dmpc/telemetry"
    assert keys.alive("dmpc", "agent", 6) == "dmpc/alive/agent/6"
    assert keys.alive_all("dmpc") == "dmpc/alive/**"
    assert keys.measurement() == "dmpc/plant/measurement"  # default namespace
    assert keys.proposal("lab/run7", 12) == "lab/run7/agent/12/proposal"


def test_key_kind_reads_back_every_builder():
    for ns in ("dmpc", "lab/run7", "x/telemetry", "a/plant", "alive/agent"):
        assert keys.key_kind(keys.measurement(ns)) == keys.KIND_MEASUREMENT
        assert keys.key_kind(keys.proposal(ns, 12)) == keys.KIND_PROPOSAL
        assert keys.key_kind(keys.estimate(ns, 12)) == keys.KIND_ESTIMATE
        assert keys.key_kind(keys.prior_slice(ns, 12)) == keys.KIND_SLICE
        assert keys.key_kind(keys.prior_slices_relayed(ns)) == keys.KIND_SLICES
        assert keys.key_kind(keys.accepted(ns)) == keys.KIND_ACCEPTED
        assert keys.key_kind(keys.command(ns)) == keys.KIND_COMMAND
        assert keys.key_kind(keys.telemetry(ns)) == keys.KIND_TELEMETRY
        assert keys.key_kind(keys.alive(ns, "agent", 3)) == keys.KIND_ALIVE
    for key in ("ns/test/x", "telemetry", "plant/measurement", "ns/bench/ping/pong"):
        assert keys.key_kind(key) == keys.KIND_OTHER, key
    assert len(set(keys.KINDS)) == len(keys.KINDS) == 10


def test_parse_alive_and_proposal():
    assert keys.parse_alive("dmpc/alive/agent/3") == ("agent", 3)
    assert keys.parse_alive("lab/run7/alive/plant/0") == ("plant", 0)
    assert keys.parse_alive(keys.alive("x", "monitor", 4242)) == ("monitor", 4242)
    assert keys.parse_proposal(keys.proposal("lab/r", 5)) == 5
    for bad in ["dmpc/alive/agent", "alive/agent/1", "dmpc/alive/agent/x", "dmpc/alive/agent/-1",
                "dmpc/alive/agent/01", "dmpc/live/agent/1", "dmpc/alive/Agent/1",
                "dmpc/alive/agent/1/2", "/alive/agent/1", "d*/alive/agent/1", 5]:
        with pytest.raises(keys.InvalidKey):
            keys.parse_alive(bad)  # type: ignore[arg-type]
    for bad in ["dmpc/agent/0/proposal", "dmpc/agent/x/proposal", "dmpc/agent/1/proposals",
                "agent/1/proposal"]:
        with pytest.raises(keys.InvalidKey):
            keys.parse_proposal(bad)


@pytest.mark.parametrize("ns,fragment", [
    ("", "empty"), ("a/*", "forbidden"), ("a$b", "forbidden"), ("a#", "forbidden"),
    ("a?b", "forbidden"), ("/a", "start or end"), ("a/", "start or end"),
    ("a//b", "empty chunk"), ("a b", "whitespace"), (None, "str")])
def test_invalid_namespaces(ns, fragment):
    with pytest.raises(keys.InvalidKey, match=fragment):
        keys.validate_namespace(ns)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        keys.measurement(ns)  # type: ignore[arg-type]


def test_invalid_roles_and_ids():
    for role in ["", "Agent", "a/b", "*", "9lives"]:
        with pytest.raises(keys.InvalidKey):
            keys.alive("dmpc", role, 1)
    for bad in [0, -1, 1.0, True]:
        with pytest.raises(keys.InvalidKey):
            keys.proposal("dmpc", bad)  # type: ignore[arg-type]
    with pytest.raises(keys.InvalidKey):
        keys.alive("dmpc", "agent", -1)


# --------------------------------------------------------------------------- key matching

MATCH_TABLE = [
    ("a/b", "a/b", True), ("a/b", "a/bc", False), ("a/b", "a", False), ("a", "a/b", False),
    ("a/*", "a/b", True), ("a/*", "a", False), ("a/*", "a/b/c", False), ("*", "a", True),
    ("*", "a/b", False), ("*/*", "a", False), ("*/b", "a/b", True),
    ("a/**", "a", True), ("a/**", "a/b", True), ("a/**", "a/b/c/d", True), ("a/**", "ab", False),
    ("**", "a", True), ("**", "a/b/c", True), ("**/c", "c", True), ("**/c", "a/b/c", True),
    ("**/c", "a/c/d", False), ("a/**/c", "a/c", True), ("a/**/c", "a/b/d/c", True),
    ("a/**/c", "a/b/d", False), ("a/*/**", "a", False), ("a/*/**", "a/b", True),
    ("a/*/**", "a/b/c", True), ("**/b/**", "b", True), ("**/b/**", "x/b/y/z", True),
    ("**/b/**", "x/y", False),
    ("dmpc/agent/*/proposal", "dmpc/agent/3/proposal", True),
    ("dmpc/agent/*/proposal", "dmpc/agent/3/4/proposal", False),
    ("dmpc/agent/*/proposal", "dmpcx/agent/3/proposal", False),
    ("dmpc/alive/**", "dmpc/alive/agent/1", True),
    ("dmpc/alive/**", "other/alive/agent/1", False),
    ("dmpc/**", "dmpc/telemetry", True),
]


@pytest.mark.parametrize("expr,key,expected", MATCH_TABLE)
def test_key_matches_table_agrees_with_zenoh(expr, key, expected):
    assert key_matches(expr, key) is expected
    assert zenoh.KeyExpr(expr).includes(zenoh.KeyExpr(key)) is expected


@pytest.mark.parametrize("expr", ["", "a//b", "/a", "a/", "a/b*", "a/$*", "a/**/**", "a/**/*",
                                  "a#b", "a?b"])
def test_invalid_key_expressions(expr):
    with pytest.raises(InvalidKeyExpr):
        key_matches(expr, "a/b")


# ------------------------------------------------------------------------ in-process bus

def drain(ep) -> list:
    out = []
    while (item := ep.receive()) is not None:
        out.append(item)
    return out


def test_endpoint_implements_transport():
    bus = InProcBus()
    ep = bus.endpoint("plant")
    assert isinstance(ep, Transport)
    with pytest.raises(TransportError):
        bus.endpoint("plant")  # names are unique among open endpoints
    ep.close()
    bus.endpoint("plant")  # a restarted role may reuse its name


def test_transports_are_opened_by_kind():
    """The one place to choose a transport: `open_transport(kind, options)` over `TRANSPORTS`."""
    assert {"inproc", "zenoh"} <= set(TRANSPORTS) and PROCESS_TRANSPORT in TRANSPORTS
    bus = InProcBus()
    ep = open_transport("inproc", InProcOptions(bus, "agent-1"))
    assert isinstance(ep, Transport) and bus.endpoints() == ["agent-1"] and not ep.closed
    ep.close()
    assert ep.closed
    with pytest.raises(TransportError, match="unknown transport 'shm'"):
        open_transport("shm", None)


def test_the_inproc_loop_uses_only_transport_members():
    """The in-process runner touches its nodes' endpoints only through `Transport`."""
    import ast
    import inspect

    import launcher.inproc

    used = {n.attr for n in ast.walk(ast.parse(inspect.getsource(launcher.inproc)))
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Attribute)
            and n.value.attr == "bus"}
    declared = {name for name in dir(Transport) if not name.startswith("_")}
    assert used and used <= declared, f"uses {sorted(used - declared)} outside Transport"


def test_delivery_order_and_fan_out():
    bus = InProcBus()
    plant, coord, a1, a2 = (bus.endpoint(n) for n in ("plant", "coordinator", "agent1", "agent2"))
    ns = "dmpc"
    coord.subscribe(keys.proposals(ns))
    coord.subscribe(keys.measurement(ns))
    for a in (a1, a2):
        a.subscribe(keys.measurement(ns))
        a.subscribe(keys.accepted(ns))
    plant.subscribe(keys.command(ns))

    plant.publish(keys.measurement(ns), b"m0")
    a2.publish(keys.proposal(ns, 2), b"p2")
    a1.publish(keys.proposal(ns, 1), b"p1")
    coord.publish(keys.accepted(ns), b"acc")
    coord.publish(keys.command(ns), b"cmd")
    coord.publish(keys.telemetry(ns), b"nobody listens")

    assert bus.pending()
    assert drain(coord) == [Message("dmpc/plant/measurement", b"m0"),
                            Message("dmpc/agent/2/proposal", b"p2"),
                            Message("dmpc/agent/1/proposal", b"p1")]
    expected_agent = [Message("dmpc/plant/measurement", b"m0"),
                      Message("dmpc/coordinator/accepted", b"acc")]
    assert drain(a1) == expected_agent and drain(a2) == expected_agent
    assert drain(plant) == [Message("dmpc/plant/command", b"cmd")]
    assert not bus.pending()
    assert plant.receive(timeout=0.01) is None


def test_own_publications_and_overlapping_subscriptions():
    bus = InProcBus()
    ep = bus.endpoint("x")
    ep.subscribe("dmpc/**")
    ep.subscribe("dmpc/**")  # the same expression twice: one subscription
    ep.subscribe("dmpc/telemetry")  # overlapping: one copy per subscription, like zenoh
    ep.publish("dmpc/telemetry", b"t")
    ep.publish("dmpc/plant/command", b"c")
    assert drain(ep) == [Message("dmpc/telemetry", b"t"), Message("dmpc/telemetry", b"t"),
                         Message("dmpc/plant/command", b"c")]


def test_publish_rejects_wildcards_and_non_bytes():
    ep = InProcBus().endpoint("x")
    with pytest.raises(InvalidKeyExpr):
        ep.publish("dmpc/*/x", b"")
    with pytest.raises(InvalidKeyExpr):
        ep.declare_token("dmpc/alive/**")
    with pytest.raises(InvalidKeyExpr):
        ep.advertise("dmpc/*/x")           # a publisher is declared on a concrete key only
    with pytest.raises(TypeError):
        ep.publish("dmpc/x", "text")  # type: ignore[arg-type]
    ep.advertise("dmpc/x")
    ep.close()
    with pytest.raises(TransportClosed):
        ep.advertise("dmpc/x")


def test_liveliness_declare_undeclare_close():
    bus = InProcBus()
    coord, a1, a2 = bus.endpoint("coord"), bus.endpoint("a1"), bus.endpoint("a2")
    coord.watch_liveliness(keys.alive_all("dmpc"))
    t1 = a1.declare_token(keys.alive("dmpc", "agent", 1))
    a2.declare_token(keys.alive("dmpc", "agent", 2))
    a2.declare_token("other/alive/agent/2")  # another namespace: not watched
    assert drain(coord) == [LivelinessEvent("dmpc/alive/agent/1", True),
                            LivelinessEvent("dmpc/alive/agent/2", True)]
    t1.undeclare()
    t1.undeclare()  # idempotent
    assert drain(coord) == [LivelinessEvent("dmpc/alive/agent/1", False)]
    a2.close()  # like a dead process: its tokens vanish
    assert drain(coord) == [LivelinessEvent("dmpc/alive/agent/2", False)]
    assert bus.tokens() == []
    a2.close()  # idempotent
    with pytest.raises(TransportClosed):
        a2.publish("dmpc/x", b"")
    with pytest.raises(TransportClosed):
        a2.receive()


def test_watch_after_declare_reports_existing_tokens():
    bus = InProcBus()
    plant, a3, mon = bus.endpoint("plant"), bus.endpoint("a3"), bus.endpoint("monitor")
    plant.declare_token(keys.alive("dmpc", "plant", 0))
    a3.declare_token(keys.alive("dmpc", "agent", 3))
    plant.watch_liveliness("dmpc/alive/agent/*")  # its own plant token does not match
    mon.watch_liveliness(keys.alive_all("dmpc"))
    mon.watch_liveliness(keys.alive_all("dmpc"))  # no duplicate events
    assert drain(plant) == [LivelinessEvent("dmpc/alive/agent/3", True)]
    assert drain(mon) == [LivelinessEvent("dmpc/alive/plant/0", True),
                          LivelinessEvent("dmpc/alive/agent/3", True)]


def test_closed_endpoint_drops_inbox_and_subscriptions():
    bus = InProcBus()
    a, b = bus.endpoint("a"), bus.endpoint("b")
    b.subscribe("dmpc/**")
    a.publish("dmpc/x", b"1")
    b.close()
    assert not bus.pending()
    a.publish("dmpc/x", b"2")  # nobody left: not an error
    assert bus.endpoints() == ["a"]


def test_receive_waits_for_another_thread():
    bus = InProcBus()
    rx, tx = bus.endpoint("rx"), bus.endpoint("tx")
    rx.subscribe("dmpc/x")
    timer = threading.Timer(0.05, tx.publish, args=("dmpc/x", b"late"))
    timer.start()
    try:
        assert rx.receive(timeout=5.0) == Message("dmpc/x", b"late")
    finally:
        timer.join()


def test_close_wakes_a_waiting_receive():
    ep = InProcBus().endpoint("rx")
    timer = threading.Timer(0.05, ep.close)
    timer.start()
    try:
        assert ep.receive(timeout=5.0) is None
    finally:
        timer.join()
    assert ep.closed


def test_non_positive_timeouts_do_not_wait():
    ep = InProcBus().endpoint("x")
    assert ep.receive(0) is None and ep.receive(-1.0) is None and ep.receive(0.0) is None
