"""The Zenoh transport (bus_schemas/zenoh_transport.py): bus options and argparse helpers,
then real Zenoh sessions on loopback (free ports, multicast scouting off, unique
namespaces): exact pub/sub counts, liveliness on undeclare/close, and a second OS process
killed with SIGKILL whose liveliness token disappears."""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from bus_schemas import keys, zenoh_transport
from bus_schemas.transport import (PROCESS_TRANSPORT, LivelinessEvent, Message, Transport,
                                   TransportClosed, open_transport)
from bus_schemas.zenoh_transport import (
    LOOPBACK_LISTEN,
    BusConfigError,
    BusOptions,
    ZenohTransport,
    is_loopback_endpoint,
    validate_endpoint,
)
from harness import free_port, unique_ns
from launcher.cli_args import add_bus_arguments, bus_options_from_args

REPO = Path(__file__).resolve().parents[1]
DEADLINE_S = 10.0


def wait_for(transport, predicate, timeout: float = DEADLINE_S) -> list:
    """Receive items until ``predicate(items)`` holds; fail at the deadline."""
    items: list = []
    deadline = time.monotonic() + timeout
    while not predicate(items):
        left = deadline - time.monotonic()
        if left <= 0:
            shown = [(getattr(x, "key", None), len(getattr(x, "payload", b""))) for x in items[-5:]]
            pytest.fail(f"deadline passed after {len(items)} items; last: {shown}")
        item = transport.receive(timeout=min(left, 0.1))
        if item is not None:
            items.append(item)
    return items


def assert_quiet(transport, seconds: float = 0.3) -> None:
    """Nothing more arrives within ``seconds`` (checks for duplicates / extra messages)."""
    item = transport.receive(timeout=seconds)
    assert item is None, f"unexpected {item!r}"


@pytest.fixture
def pair():
    """Two sessions: ``a`` listens on a free loopback port, ``b`` connects to it (opened by
    kind, as the roles open theirs)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    ns = unique_ns()
    a = open_transport(PROCESS_TRANSPORT, BusOptions(namespace=ns, listen=(ep,),
                                                     multicast_scouting=False))
    b = open_transport(PROCESS_TRANSPORT, BusOptions(namespace=ns, connect=(ep,),
                                                     multicast_scouting=False))
    assert isinstance(a, ZenohTransport) and isinstance(b, ZenohTransport)
    try:
        yield a, b, ns
    finally:
        b.close()
        a.close()


def handshake(watcher, announcer, ns: str, role: str = "test", ident: int = 1):
    """Readiness handshake: ``announcer`` declares a token (after its subscriptions);
    ``watcher`` waits until it sees it. Returns the token."""
    watcher.watch_liveliness(f"{ns}/alive/{role}/*")
    token = announcer.declare_token(keys.alive(ns, role, ident))
    wait_for(watcher, lambda items: LivelinessEvent(keys.alive(ns, role, ident), True) in items)
    return token


# --------------------------------------------------------------------------- bus options

def test_endpoint_validation():
    for ep in ["tcp/127.0.0.1:7447", "tcp/[::1]:7447", "udp/10.0.0.2:7447", "tls/host.example:7447",
               "quic/h:1", "tcp/localhost:7447#iface=lo", "unixsock-stream/tmp/zenoh.sock"]:
        assert validate_endpoint(ep) == ep
    assert validate_endpoint("tcp/0.0.0.0:0", listen=True) == "tcp/0.0.0.0:0"
    for ep, fragment in [("127.0.0.1:7447", "proto/address"), ("tcp/", "proto/address"),
                         ("tcp/127.0.0.1", "host:port"), ("tcp/127.0.0.1:70000", "port"),
                         ("tcp/127.0.0.1:0", "port"), ("tcp 127.0.0.1:1", "proto/address"),
                         ("TCP/127.0.0.1:1", "proto/address")]:
        with pytest.raises(BusConfigError, match=fragment):
            validate_endpoint(ep)


def test_bus_options_to_zenoh_config():
    opts = BusOptions(connect=("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"),
                      listen=("tcp/127.0.0.1:0",), multicast_scouting=False)
    conf = opts.to_zenoh_config()
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("connect/endpoints")) == list(opts.connect)
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert BusOptions(connect="tcp/127.0.0.1:1").connect == ("tcp/127.0.0.1:1",)
    with pytest.raises(BusConfigError, match="mode"):
        BusOptions(mode="server")
    with pytest.raises(BusConfigError, match="namespace"):
        BusOptions(namespace="a/*")
    with pytest.raises(BusConfigError, match="host:port"):
        BusOptions(connect=("tcp/localhost",))


def test_a_peer_joining_a_loopback_bus_listens_on_loopback_only():
    """Zenoh's default listen endpoint (tcp/[::]:0) opens a port on every interface and lets
    gossip link the peers of a local run over a non-loopback address."""
    def listen(**kw):
        conf = BusOptions(multicast_scouting=False, **kw).to_zenoh_config()
        return json.loads(conf.get_json("listen/endpoints"))

    for ep in ("tcp/127.0.0.1:7447", "tcp/127.0.0.2:9", "tcp/localhost:7447", "tcp/[::1]:7447"):
        assert listen(connect=(ep,)) == [LOOPBACK_LISTEN], ep
    assert LOOPBACK_LISTEN == "tcp/127.0.0.1:0"
    assert listen(connect=("tcp/127.0.0.1:1",), listen=("tcp/127.0.0.1:5",)) == ["tcp/127.0.0.1:5"]
    # a bus reaching another host, or a router, keeps Zenoh's default
    assert listen(connect=("tcp/127.0.0.1:1", "tcp/10.0.0.2:7447")) != [LOOPBACK_LISTEN]
    assert listen(connect=("tcp/127.0.0.1:1",), mode="router") != [LOOPBACK_LISTEN]
    assert listen() != [LOOPBACK_LISTEN]
    assert not is_loopback_endpoint("tcp/[fd00::2]:1")
    assert not is_loopback_endpoint("unixsock-stream/tmp/x")


def test_close_waits_for_the_reconciler_thread(pair):
    """The liveliness reconciler must not be inside Zenoh when the session goes away (a native
    thread still in the runtime when Python finalizes can abort the process)."""
    a, b, ns = pair
    b.watch_liveliness(f"{ns}/alive/**")
    thread = b._reconciler
    assert thread is not None and thread.is_alive()
    time.sleep(0.6)                       # let a query be in flight or just done
    b.close()
    assert not thread.is_alive()


def test_config_file_first_then_explicit_options(tmp_path):
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(textwrap.dedent("""\
        { // a user's file: client mode, its own router, scouting on
          mode: "client",
          connect: { endpoints: ["tcp/127.0.0.1:1"] },
          scouting: { multicast: { enabled: true } },
        }"""))
    conf = BusOptions(config_file=str(cfg)).to_zenoh_config()  # nothing explicit: file wins
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True
    conf = BusOptions(config_file=str(cfg), connect=("tcp/127.0.0.1:2",),
                      multicast_scouting=False, mode="router").to_zenoh_config()
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(BusConfigError, match="does not exist"):
        BusOptions(config_file=str(tmp_path / "missing.json5")).to_zenoh_config()
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(BusConfigError, match="cannot load"):
        BusOptions(config_file=str(bad)).to_zenoh_config()


def test_argparse_helpers(tmp_path, capsys):
    parser = add_bus_arguments(argparse.ArgumentParser(prog="role"))
    args = parser.parse_args([])
    assert bus_options_from_args(args) == BusOptions()
    cfg = tmp_path / "z.json5"
    cfg.write_text("{}")
    args = parser.parse_args(["--connect", "tcp/127.0.0.1:7447", "--connect", "tcp/10.0.0.2:7447",
                              "--listen", "tcp/0.0.0.0:0", "--namespace", "lab/run7",
                              "--zenoh-config", str(cfg), "--no-multicast"])
    assert bus_options_from_args(args) == BusOptions(
        namespace="lab/run7", connect=("tcp/127.0.0.1:7447", "tcp/10.0.0.2:7447"),
        listen=("tcp/0.0.0.0:0",), config_file=str(cfg), multicast_scouting=False)
    for argv, fragment in [(["--connect", "127.0.0.1:7447"], "proto/address"),
                           (["--listen", "tcp/1.2.3.4"], "host:port"),
                           (["--namespace", "a//b"], "empty chunk"),
                           (["--zenoh-config", str(tmp_path / "nope")], "does not exist")]:
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        assert fragment in capsys.readouterr().err


# ------------------------------------------------------------------------ zenoh sessions

def test_publish_subscribe_exact_counts(pair):
    a, b, ns = pair
    assert isinstance(a, Transport) and isinstance(b, Transport)
    b.subscribe(f"{ns}/agent/*/proposal")
    b.subscribe(keys.measurement(ns))
    a.subscribe(keys.command(ns))
    handshake(a, b, ns)  # b's subscriptions are known to a once a sees b's token
    a.advertise(keys.measurement(ns))     # declared ahead (a role's readiness): then used
    sent = []
    for i in range(150):
        key = keys.proposal(ns, 1 + i % 3) if i % 5 else keys.measurement(ns)
        payload = i.to_bytes(4, "little") * 256  # 1 KiB
        a.publish(key, payload)
        sent.append(Message(key, payload))
    a.publish(keys.telemetry(ns), b"nobody subscribed")
    got = wait_for(b, lambda items: len(items) >= len(sent))
    assert_quiet(b)
    assert len(got) == len(sent)  # exact count, nothing dropped or duplicated
    # exact bytes; Zenoh keeps the order within each subscription (not across them)
    assert [m for m in got if "proposal" in m.key] == [m for m in sent if "proposal" in m.key]
    assert [m for m in got if "proposal" not in m.key] == [m for m in sent
                                                           if "proposal" not in m.key]
    b.publish(keys.command(ns), b"cmd")
    assert wait_for(a, lambda items: len(items) >= 1) == [Message(keys.command(ns), b"cmd")]
    a.subscribe(keys.telemetry(ns))  # a session receives its own publications
    a.publish(keys.telemetry(ns), b"self")
    assert wait_for(a, lambda items: len(items) >= 1) == [Message(keys.telemetry(ns), b"self")]
    assert_quiet(a, 0.2)


def test_one_subscription_keeps_publication_order(pair):
    a, b, ns = pair
    b.subscribe(f"{ns}/**")
    handshake(a, b, ns)
    sent = [Message(f"{ns}/k/{i % 7}", i.to_bytes(4, "little") * 256) for i in range(300)]
    for m in sent:
        a.publish(m.key, m.payload)
    got = wait_for(b, lambda items: len([x for x in items if isinstance(x, Message)]) >= 300)
    assert_quiet(b)
    assert [x for x in got if isinstance(x, Message)] == sent


def test_liveliness_appears_and_disappears(pair):
    a, b, ns = pair
    a.watch_liveliness(keys.alive_all(ns))
    k1, k2 = keys.alive(ns, "agent", 1), keys.alive(ns, "agent", 2)
    t1 = b.declare_token(k1)
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k1, True)]
    t1.undeclare()
    t1.undeclare()  # idempotent
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k1, False)]
    b.declare_token(k2)
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k2, True)]
    b.close()  # closing the session withdraws its tokens
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k2, False)]
    assert_quiet(a, 0.2)
    with pytest.raises(TransportClosed):
        b.publish(keys.telemetry(ns), b"")


def test_watch_after_declare_reports_existing_tokens(pair):
    a, b, ns = pair
    kp = keys.alive(ns, "plant", 0)
    b.declare_token(kp)
    handshake(b, a, ns)  # the link is up and a's declarations reached b
    a.watch_liveliness(f"{ns}/alive/plant/*")
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(kp, True)]
    assert_quiet(a, 0.2)


ECHO_SCRIPT = textwrap.dedent("""\
    import sys, time
    from bus_schemas import keys
    from bus_schemas.transport import Message
    from bus_schemas.zenoh_transport import BusOptions, ZenohTransport
    ns, ep = sys.argv[1], sys.argv[2]
    bus = ZenohTransport(BusOptions(namespace=ns, connect=(ep,), multicast_scouting=False))
    bus.subscribe(ns + "/ping")
    bus.declare_token(keys.alive(ns, "echo", 1))
    deadline = time.monotonic() + 60.0  # never outlive a broken test run
    while time.monotonic() < deadline:
        item = bus.receive(timeout=0.5)
        if isinstance(item, Message):
            bus.publish(ns + "/pong", item.payload)
    """)


def test_killed_process_loses_its_token():
    ep = f"tcp/127.0.0.1:{free_port()}"
    ns = unique_ns()
    parent = ZenohTransport(BusOptions(namespace=ns, listen=(ep,), multicast_scouting=False))
    proc = None
    try:
        parent.subscribe(f"{ns}/pong")
        parent.watch_liveliness(keys.alive_all(ns))
        env = dict(os.environ, PYTHONPATH=str(REPO))
        proc = subprocess.Popen([sys.executable, "-c", ECHO_SCRIPT, ns, ep], cwd=REPO, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        token = keys.alive(ns, "echo", 1)
        wait_for(parent, lambda items: LivelinessEvent(token, True) in items, timeout=30.0)
        for i in range(20):
            parent.publish(f"{ns}/ping", bytes([i]) * 1000)
        got = wait_for(parent, lambda items: len(items) >= 20)
        assert got == [Message(f"{ns}/pong", bytes([i]) * 1000) for i in range(20)]
        os.kill(proc.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        events = wait_for(parent, lambda items: LivelinessEvent(token, False) in items,
                          timeout=5.0)
        latency = time.monotonic() - t_kill
        assert events == [LivelinessEvent(token, False)]
        assert latency < 5.0
        assert proc.wait(timeout=5.0) == -signal.SIGKILL
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5.0)
        if proc is not None and proc.stderr is not None:
            proc.stderr.close()
        parent.close()


def test_close_wakes_a_waiting_receive():
    bus = ZenohTransport(BusOptions(namespace=unique_ns(), listen=(f"tcp/127.0.0.1:{free_port()}",),
                                    multicast_scouting=False))
    timer = threading.Timer(0.1, bus.close)
    timer.start()
    t0 = time.monotonic()
    try:
        assert bus.receive(timeout=20.0) is None
        assert time.monotonic() - t0 < 10.0  # woken by close, not by the timeout
    finally:
        timer.join()
        bus.close()
    with pytest.raises(TransportClosed):
        bus.receive()


# ------------------------------------------------------------ liveliness reconciliation

def test_reconciler_supplies_a_missed_token_after_two_polls(pair, monkeypatch):
    """What Zenoh's subscription occasionally loses (a token declared while peers link up),
    the reconciler's liveliness queries put back: after two polls that answer it, not one."""
    monkeypatch.setattr(zenoh_transport, "RECONCILE_PERIOD_S", 0)   # polls by hand only
    a, b, ns = pair
    a.watch_liveliness(keys.alive_all(ns))
    k1 = keys.alive(ns, "agent", 1)
    b.declare_token(k1)
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k1, True)]
    assert a.reconcile_liveliness() == 0            # told == network: nothing to fix
    with a._told_lock:                              # as if the PUT had never arrived
        a._told.discard(k1)
    assert a.reconcile_liveliness() == 0            # one poll is not enough
    assert a.reconcile_liveliness() == 1
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k1, True)]
    assert a.liveliness_fixes == 1
    assert a.reconcile_liveliness() == 0 and a.reconcile_liveliness() == 0
    assert_quiet(a, 0.2)


def test_reconciler_never_infers_or_undoes_a_withdrawal(pair, monkeypatch):
    monkeypatch.setattr(zenoh_transport, "RECONCILE_PERIOD_S", 0)
    a, b, ns = pair
    a.watch_liveliness(keys.alive_all(ns))
    k1, ghost = keys.alive(ns, "agent", 1), keys.alive(ns, "agent", 2)
    with a._told_lock:
        a._told.add(ghost)                          # told alive, absent on the network
    tok = b.declare_token(k1)
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k1, True)]
    tok.undeclare()
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k1, False)]
    for _ in range(3):
        assert a.reconcile_liveliness() == 0
    assert a.liveliness_fixes == 0
    assert_quiet(a, 0.2)


def test_reconciler_thread_runs_by_default(pair):
    a, b, ns = pair
    a.watch_liveliness(keys.alive_all(ns))
    k1 = keys.alive(ns, "agent", 1)
    b.declare_token(k1)
    assert wait_for(a, lambda items: len(items) >= 1) == [LivelinessEvent(k1, True)]
    with a._told_lock:
        a._told.discard(k1)                         # "missed"
    got = wait_for(a, lambda items: len(items) >= 1, timeout=5.0)
    assert got == [LivelinessEvent(k1, True)] and a.liveliness_fixes == 1


@pytest.mark.parametrize("value, opens", [("", True), ("   ", True), ("garbage", False)])
def test_zenoh_runtime_variable_blank_is_the_default_and_bad_is_a_clear_error(value, opens):
    """Zenoh reads ZENOH_RUNTIME once per process and panics on a bad value; the transport
    turns that into a BusConfigError naming the variable (so roles exit 2 with one line)."""
    code = textwrap.dedent("""\
        from bus_schemas.zenoh_transport import BusConfigError, BusOptions, ZenohTransport
        try:
            t = ZenohTransport(BusOptions(multicast_scouting=False, listen=("tcp/127.0.0.1:0",)))
        except BusConfigError as e:
            print("ERROR", e)
        else:
            t.close()
            print("OPENED")
        """)
    env = dict(os.environ, ZENOH_RUNTIME=value, RUST_BACKTRACE="0")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    if opens:
        assert out.stdout.strip() == "OPENED"
    else:
        assert out.stdout.startswith("ERROR cannot open the Zenoh session")
        assert "ZENOH_RUNTIME" in out.stdout and "'garbage'" in out.stdout
