"""The Transport interface over Eclipse Zenoh (eclipse-zenoh 1.x), and the bus options
every role shares (``BusOptions``: endpoints, Zenoh config file, namespace, multicast
scouting, keystore, mode; docs/design.md sections 9-10). Their command-line form is
``launcher/cli_args.py``.

Zenoh delivers samples on its own threads; the callbacks here only wrap the sample into a
``Message`` / ``LivelinessEvent`` and put it on a ``queue.SimpleQueue``. All work happens
in the node's thread, which takes items with ``receive(timeout)``. Publishers are declared
once per key and reused; publications are sent ``express`` (no batching: lower latency for
the small control messages of the loop). Congestion control and priority per kind of key
(the table `DELIVERY`, keyed by the kinds of bus_schemas/keys.py): control keys BLOCK
with ``--clock sim``, so that a burst is never dropped (measured: with Zenoh's default DROP, a
burst of 300 1-KiB messages lost 214 of them in 1 run out of 15), and DROP in real time, so
that a cut-off peer never holds back the others; telemetry DROP at low priority: a slow monitor
never holds up the loop.
Timeouts, reconnection, lease and queue sizes: `bus_schemas.zenoh_config.link_settings`.

Ordering: Zenoh keeps the order of the messages *of one subscription*; messages matching
different subscriptions of one session may be interleaved differently from the order they
were sent in (measured: a few inversions per 300 messages). Nodes must not rely on
cross-key order (e.g. an Accepted of step k arriving before the Measurement of step k).
The in-process bus is stricter (one global order) and so a special case of this.

Configuration (``BusOptions.to_zenoh_config``): a Zenoh json5 config file, when given, is
loaded first (so TLS, authentication and access control of Zenoh are available), then the
explicit options are inserted: connect/listen endpoints when given, and mode and multicast
scouting when there is no config file or they differ from the defaults ("peer", on). A peer
that connects only to loopback endpoints and is given no listen endpoint (and no config file)
listens on ``tcp/127.0.0.1:0``: a bus on one machine stays on its loopback.
Without any option, peers on one machine find each other by multicast scouting.
"""
from __future__ import annotations

import json
import logging
import os
import queue
import re
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple

import zenoh

from .keys import (DEFAULT_NAMESPACE, KIND_ACCEPTED, KIND_ALIVE, KIND_COMMAND, KIND_ESTIMATE,
                   KIND_MEASUREMENT, KIND_OTHER, KIND_PROPOSAL, KIND_SLICE, KIND_SLICES,
                   KIND_TELEMETRY, InvalidKey, key_kind, validate_namespace)
from .transport import (
    LivelinessEvent,
    Message,
    Transport,
    TransportClosed,
    TransportConfigError,
    validate_key,
    validate_key_expr,
)

MODES = ("peer", "client", "router")

# proto/address[?metadata][#config]; e.g. tcp/127.0.0.1:7447, tcp/[::1]:7447, udp/host:7447,
# tls/host:7447, quic/host:7447, ws/host:7447, unixsock-stream/path
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z][a-z0-9-]*)/(?P<addr>[^\s?#]+)"
                          r"(?:\?[^\s#]*)?(?:#\S*)?$")
_HOST_PORT_PROTOS = frozenset({"tcp", "udp", "tls", "quic", "ws", "wss"})
_HOST_PORT_RE = re.compile(r"^(?:\[(?P<v6>[0-9A-Fa-f:.%\w]+)\]|(?P<host>[^\s:\[\]/]+)):"
                           r"(?P<port>\d{1,5})$")


_CLOSED = object()  # inbox sentinel put by close()

# Zenoh's tokio runtimes (RON, read once per process when the first session starts). Zenoh 1.10
# holds an rx worker while it closes a link whose peer stopped reading: the socket lingers up to
# 10 s, a compile-time setting (eclipse-zenoh/zenoh#1876, PR #1896). A role has links to every
# other role, so with one rx worker a single SIGSTOPped agent stopped the reception of every
# role once its link's lease ended: in real time the coordinator saw no measurement for as long
# as the agent stayed stopped (97 steps of a 3 s stop), in `--clock sim` the healthy agents
# missed the deadline with it; with two workers, two stopped agents did the same (103 steps).
# Four workers, as a router's: up to three peers stuck at once cost nothing but their own
# links. (Every sample ends in a Python callback that needs the GIL, so more workers add
# wake-ups, not parallelism; one worker had measured a step median of 23.5 / 22.9 ms against
# 26.5 / 28.0 ms with two, 60 steps, 2 runs each: docs/performance.md.) A non-blank
# ZENOH_RUNTIME in the environment wins (a bad one makes Zenoh panic; the transport reports it
# as a BusConfigError).
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
DEFAULT_ZENOH_RUNTIME = "(rx: (worker_threads: 4))"
# A router forwards in its rx workers, and Zenoh 1.10 holds one of them while it closes a link
# whose socket is stuck (a host cut off; eclipse-zenoh/zenoh#1876, PR #1896) or while it pushes
# a declaration to such a link: with one worker, everything the router forwarded waited until
# the link came back (measured in namespaces, docs/hosts.md: the coordinator and the agents on
# the router's own host were cut off from each other for the whole partition). Its sessions
# get four; the variable is set only while the session opens (Zenoh reads it then), so the
# processes a router starts (`launch.py run`) choose their own.
ROUTER_ZENOH_RUNTIME = "(rx: (worker_threads: 4))"


# Seconds between two liveliness queries of the reconciler (`ZenohTransport.reconcile_liveliness`);
# a missed token is corrected after two polls, i.e. within 2 periods. 0 turns it off.
RECONCILE_PERIOD_S = 0.5
RECONCILE_QUERY_TIMEOUT_S = 0.5   # how long one liveliness query waits for replies

# A session given --connect endpoints must link to at least one of them within this many
# seconds, else it is a BusConfigError (the role says so in one line and exits 2). 0: wait
# for ever. Zenoh's own connect timeout needs *all* endpoints of a peer (measured, 1.10), so
# peers and routers wait here instead (`ZenohTransport._await_link`); clients use Zenoh's.
DEFAULT_CONNECT_TIMEOUT_S = 30.0


class BusConfigError(TransportConfigError):
    """Invalid bus options (endpoint, mode, namespace, config file)."""


def validate_endpoint(endpoint: str, *, listen: bool = False) -> str:
    """Return ``endpoint`` if it has the form proto/address (e.g. tcp/127.0.0.1:7447);
    ip-based protocols need host:port with port 1..65535 (0 = any, for listen only)."""
    if not isinstance(endpoint, str):
        raise BusConfigError(f"endpoint must be a str, got {type(endpoint).__name__}")
    m = _ENDPOINT_RE.match(endpoint)
    if not m:
        raise BusConfigError(f"endpoint {endpoint!r} must have the form proto/address, "
                             "e.g. tcp/127.0.0.1:7447")
    if m["proto"] in _HOST_PORT_PROTOS:
        hp = _HOST_PORT_RE.match(m["addr"])
        if not hp:
            raise BusConfigError(f"endpoint {endpoint!r}: {m['proto']} needs host:port "
                                 "(IPv6 as [addr]:port), e.g. tcp/127.0.0.1:7447")
        port = int(hp["port"])
        if not (0 if listen else 1) <= port <= 65535:
            raise BusConfigError(f"endpoint {endpoint!r}: port {port} outside "
                                 f"{0 if listen else 1}..65535")
    return endpoint


LOOPBACK_LISTEN = "tcp/127.0.0.1:0"


def tcp_answers(endpoint: str, timeout_s: float = 1.0) -> bool:
    """Whether a TCP connection to a tcp/ or tls/ ``endpoint``'s host:port is accepted within
    ``timeout_s`` (the process is there, whatever it then makes of a Zenoh session)."""
    import socket

    m = _ENDPOINT_RE.match(endpoint)
    if not m or m["proto"] not in ("tcp", "tls"):
        return False
    hp = _HOST_PORT_RE.match(m["addr"])
    if not hp:
        return False
    try:
        with socket.create_connection((hp["v6"] or hp["host"], int(hp["port"])),
                                      timeout=timeout_s):
            return True
    except OSError:
        return False


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for an ip endpoint on this machine's loopback (127.0.0.0/8, ::1, localhost)."""
    m = _ENDPOINT_RE.match(endpoint)
    if not m or m["proto"] not in _HOST_PORT_PROTOS:
        return False
    hp = _HOST_PORT_RE.match(m["addr"])
    if not hp:
        return False
    if hp["v6"] is not None:
        return hp["v6"] == "::1"
    host = hp["host"]
    return host == "localhost" or host.startswith("127.")


@dataclass(frozen=True)
class BusOptions:
    """Zenoh session options shared by every role.

    namespace: key prefix of the run; connect / listen: Zenoh endpoints; config_file: a
    Zenoh json5 configuration loaded first; mode: "peer" | "client" | "router";
    multicast_scouting: discover peers by UDP multicast (turn off on shared networks and
    in tests, then give endpoints).
    """

    namespace: str = DEFAULT_NAMESPACE
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    mode: str = "peer"
    multicast_scouting: bool = True
    keys: str | None = None       # keystore directory: mutual TLS + ACL (bus_schemas/zenoh_config.py)
    cert: str | None = None       # the keystore certificate this session presents (its role)
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S   # link to one --connect EP, or fail
    realtime: bool = False        # --clock realtime: never block on a peer (see `publisher_qos`)
    open_keys_ok: bool = False    # --force: use keystore private keys others can read

    def __post_init__(self) -> None:
        try:
            validate_namespace(self.namespace)
        except InvalidKey as e:
            raise BusConfigError(str(e)) from None
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = (value,)
            value = tuple(value)
            for ep in value:
                validate_endpoint(ep, listen=(name == "listen"))
            object.__setattr__(self, name, value)
        if self.mode not in MODES:
            raise BusConfigError(f"mode {self.mode!r} not in {MODES}")
        if not isinstance(self.multicast_scouting, bool):
            raise BusConfigError("multicast_scouting must be a bool")
        if self.config_file is not None:
            object.__setattr__(self, "config_file", os.fspath(self.config_file))
        if not (isinstance(self.connect_timeout_s, (int, float))
                and 0 <= self.connect_timeout_s < float("inf")):
            raise BusConfigError(f"connect timeout must be a number of seconds ≥ 0, got "
                                 f"{self.connect_timeout_s!r}")
        if self.keys is not None:
            object.__setattr__(self, "keys", os.fspath(self.keys))
            if not self.cert:
                raise BusConfigError("a keystore session needs the certificate it presents (cert)")

    def to_zenoh_config(self) -> zenoh.Config:
        """The zenoh.Config: the config file first (if any), then the explicit options."""
        if self.config_file is not None:
            if not os.path.isfile(self.config_file):
                raise BusConfigError(f"Zenoh config file {self.config_file!r} does not exist")
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except zenoh.ZError as e:
                raise BusConfigError(f"cannot load Zenoh config {self.config_file!r}: {e}") \
                    from None
        else:
            conf = zenoh.Config()
        from_file = self.config_file is not None
        if not from_file or self.mode != "peer":
            conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        elif not from_file and self.mode == "peer" and self.connect and all(
                map(is_loopback_endpoint, self.connect)):
            # a peer that joins a bus on this machine listens on this machine only; Zenoh's
            # default (tcp/[::]:0) would open a port on every interface, and gossip would link
            # the peers over a non-loopback address
            conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_LISTEN]))
        if not from_file or not self.multicast_scouting:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.keys is not None:           # mutual TLS + default-deny ACL over all of the above
            from .zenoh_config import secure_config

            conf = secure_config(conf, self)
        from .zenoh_config import link_settings   # timeouts, reconnection, lease, queues

        return link_settings(conf, self)


def resolve_mode(mode: str, connect, listen, config_file=None) -> str:
    """``--mode auto`` (docs/runtime.md, Topology):

    - listens and connects to nobody: the run's meeting point, a Zenoh **router** (it forwards
      between the roles linked to it, which then need not reach each other: a hub host);
    - connects and does not listen: a **client** of that router (Zenoh 1.9+ routers forward
      between clients, not between peers that cannot link to each other; and only the router
      holds links to other hosts, so a cut-off host never stalls this role: measured, a peer
      with a link to a cut host stopped receiving from the lease expiry until the link came back);
    - both (or neither): a **peer**, linking directly to every role it can reach (full mesh;
      what `launch.py run` gives its children on one machine).

    A Zenoh config file keeps its own mode."""
    if mode != "auto":
        return mode
    if config_file is not None:
        return "peer"
    if listen and not connect:
        return "router"
    if connect and not listen:
        return "client"
    return "peer"


# ---------------------------------------------------------------------------- transport

def is_link_local_endpoint(endpoint: str) -> bool:
    """True for an ip endpoint on a link-local address (169.254/16, fe80::/10)."""
    m = _ENDPOINT_RE.match(endpoint)
    hp = _HOST_PORT_RE.match(m["addr"]) if m and m["proto"] in _HOST_PORT_PROTOS else None
    if not hp:
        return False
    if hp["v6"] is not None:
        return hp["v6"].lower().startswith("fe8")
    return hp["host"].startswith("169.254.")


def _warn_link_local(options: "BusOptions") -> None:
    """Zenoh does not advertise link-local addresses (peers on 169.254/16 never link by
    gossip): say so once per session that uses one."""
    bad = [ep for ep in (*options.connect, *options.listen) if is_link_local_endpoint(ep)]
    if bad:
        import logging

        logging.getLogger("reflector-dmpc").warning(
            "link-local endpoint %s: Zenoh does not advertise link-local addresses, so peers "
            "never learn them by gossip; connect clients to the router's address explicitly "
            "(--mode auto does) or give the hosts ordinary private addresses (docs/hosts.md)",
            ", ".join(bad))


class Delivery(NamedTuple):
    """How the publisher of one kind of key sends: congestion control under ``--clock sim`` and
    under ``--clock realtime``, and the priority of its messages in the link queues."""

    sim: zenoh.CongestionControl
    realtime: zenoh.CongestionControl
    priority: zenoh.Priority


_CONTROL = Delivery(zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP,
                    zenoh.Priority.INTERACTIVE_HIGH)

#: Delivery policy per key kind (bus_schemas/keys.py ``KINDS``). Zenoh queues each
#: link's messages per priority; a publication that finds the queue of one link full BLOCKs the
#: publisher (so every other link waits too) or DROPs the message for that link only. A peer
#: whose link is cut (partition, dead host: the link lives on until its lease expires) fills
#: its queue within a second.
#:
#: - telemetry: DROP at low priority (DATA_LOW): a slow or cut-off monitor never holds back the
#:   loop, and telemetry never queues before a control message;
#: - control messages (measurement, accepted, proposal, estimate, slice, slices, command) at
#:   INTERACTIVE_HIGH: BLOCK with ``--clock sim`` (lossless: every message of the deterministic loop arrives; a burst
#:   is never dropped), DROP with ``--clock realtime``, where a late message is worth nothing
#:   and the plant must publish every period whoever is cut off: a message for a cut-off peer
#:   is dropped for that peer only, and the rest of the loop goes on;
#: - liveliness keys are tokens, never published; keys of no kind (tests, benchmarks) are sent
#:   as control messages.
DELIVERY: dict[str, Delivery] = {
    KIND_MEASUREMENT: _CONTROL,
    KIND_PROPOSAL: _CONTROL,
    KIND_ESTIMATE: _CONTROL,
    KIND_SLICE: _CONTROL,
    KIND_SLICES: _CONTROL,
    KIND_ACCEPTED: _CONTROL,
    KIND_COMMAND: _CONTROL,
    KIND_TELEMETRY: Delivery(zenoh.CongestionControl.DROP, zenoh.CongestionControl.DROP,
                                  zenoh.Priority.DATA_LOW),
    KIND_ALIVE: _CONTROL,
    KIND_OTHER: _CONTROL,
}


def publisher_qos(key: str, realtime: bool) -> dict:
    """Congestion control and priority of the publisher of ``key``: its kind's ``DELIVERY``,
    as keyword arguments of ``declare_publisher``."""
    d = DELIVERY[key_kind(key)]
    return {"congestion_control": d.realtime if realtime else d.sim, "priority": d.priority}


class ZenohToken:
    """A Zenoh liveliness token (``undeclare`` is idempotent)."""

    def __init__(self, token: zenoh.LivelinessToken, key: str, owner: "ZenohTransport"):
        self._token = token
        self.key = key
        self._owner = owner
        self._declared = True

    @property
    def declared(self) -> bool:
        return self._declared

    def undeclare(self) -> None:
        with self._owner._lock:
            if not self._declared:
                return
            self._declared = False
            self._owner._tokens.discard(self)
            if not self._owner._closed:
                self._token.undeclare()


class ZenohTransport:
    """``Transport`` over one Zenoh session (see the module docstring)."""

    def __init__(self, options: BusOptions | None = None):
        self.options = options or BusOptions()
        self._inbox: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._lock = threading.RLock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: dict[str, zenoh.Subscriber] = {}
        self._watchers: dict[str, zenoh.Subscriber] = {}
        self._tokens: set[ZenohToken] = set()
        self._closed = False
        self._told_lock = threading.Lock()
        self._told: set[str] = set()           # token keys the node has had an event for
        self._differs: set[str] = set()        # unknown keys the last poll answered
        self._reconciler: threading.Thread | None = None
        self._stop_reconciler = threading.Event()
        self.liveliness_fixes = 0              # events the reconciler had to supply
        _warn_link_local(self.options)
        conf = self.options.to_zenoh_config()
        ours = not os.environ.get(ZENOH_RUNTIME_ENV, "").strip()     # unset or blank
        if ours:
            os.environ[ZENOH_RUNTIME_ENV] = (ROUTER_ZENOH_RUNTIME if self.options.mode == "router"
                                             else DEFAULT_ZENOH_RUNTIME)
        t_open = time.monotonic()
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise BusConfigError(self._open_error(e)) from None
        except BaseException as e:            # a Rust panic (pyo3 PanicException), e.g. a bad
            if type(e).__name__ != "PanicException":   # ZENOH_RUNTIME, comes as BaseException
                raise
            raise BusConfigError(
                f"cannot open the Zenoh session (Zenoh panicked: {e}); check the "
                f"{ZENOH_RUNTIME_ENV} environment variable "
                f"({os.environ.get(ZENOH_RUNTIME_ENV)!r}), e.g. {DEFAULT_ZENOH_RUNTIME!r}") from None
        finally:
            if ours:
                os.environ.pop(ZENOH_RUNTIME_ENV, None)
        self._await_link(t_open)

    def _unreachable(self) -> str:
        eps = ", ".join(self.options.connect)
        answering = [ep for ep in self.options.connect if tcp_answers(ep)]
        if answering:                    # something listens there: it refused our session
            ep = answering[0]
            if self.options.keys is None:
                how = ("give --keys DIR, the run's keystore" if ep.startswith("tls/") else
                       "connect with tls/HOST:PORT and --keys DIR, the run's keystore")
                return (f"{ep} answers but refused this session within "
                        f"{self.options.connect_timeout_s:g} s: the run there is most likely "
                        f"an authenticated one (mutual TLS): {how} (`monitor` with no options "
                        "reads both from the run's record on its own machine)")
            return (f"{ep} answers but refused this session within "
                    f"{self.options.connect_timeout_s:g} s: the TLS handshake or the access "
                    f"control failed — is --keys {self.options.keys} the keystore of the run "
                    "there, and is the endpoint tls/ (not tcp/)?")
        return (f"cannot reach any of the --connect endpoints ({eps}) within "
                f"{self.options.connect_timeout_s:g} s: is the process that listens there "
                "running, and is its host reachable from this one? (--connect-timeout S)")

    def _open_error(self, e: Exception) -> str:
        if self.options.connect and "Unable to connect" in str(e):   # a client's timeout
            return self._unreachable()
        return f"cannot open the Zenoh session: {e}"

    def _await_link(self, t_open: float) -> None:
        """A session with --connect endpoints returns once it has linked to any Zenoh node, or
        fails ``connect_timeout_s`` (0: no limit) after ``t_open`` (monotonic: when the session
        began to open) with one clear line (BusConfigError). Zenoh keeps retrying in the
        background (also after a partition: reconnection)."""
        opts = self.options
        if not opts.connect or opts.connect_timeout_s == 0 or opts.mode == "client":
            return                        # a client's zenoh.open already waited (Zenoh's timeout)
        t_end = t_open + opts.connect_timeout_s
        while True:
            info = self.session.info
            if any(True for _ in info.routers_zid()) or any(True for _ in info.peers_zid()):
                return
            if time.monotonic() >= t_end:
                self.session.close()
                self._closed = True
                raise BusConfigError(self._unreachable())
            time.sleep(0.05)

    @property
    def namespace(self) -> str:
        return self.options.namespace

    def _check_open(self) -> None:
        if self._closed:
            raise TransportClosed("Zenoh transport is closed")

    # Zenoh threads call these: enqueue only.
    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._inbox.put(Message(str(sample.key_expr), sample.payload.to_bytes()))

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        self._tell(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _tell(self, key: str, alive: bool) -> None:
        with self._told_lock:
            self._told.add(key)
            self._differs.discard(key)
            self._inbox.put(LivelinessEvent(key, alive))

    def reconcile_liveliness(self, timeout: float = RECONCILE_QUERY_TIMEOUT_S) -> int:
        """Ask the network which tokens exist (a liveliness query on every watched expression)
        and supply the appearance events the subscription missed; returns how many.

        Zenoh 1.x peers occasionally miss a token declared while they link to each other
        (seen here in about 1 run of 10 under load: one agent's token never reached the
        coordinator, which then waited for it until its ready timeout). Only keys the node was
        never told about are supplied, and only when two polls in a row answer them: a query
        can come back incomplete while the network forms (so absence proves nothing and no
        withdrawal is ever inferred), and a token that was seen and withdrawn stays withdrawn
        until the subscription itself reports it again."""
        with self._lock:
            if self._closed:
                return 0
            exprs = list(self._watchers)
        present: set[str] = set()
        for expr in exprs:
            try:
                for reply in self.session.liveliness().get(expr, timeout=timeout):
                    if reply.ok is not None:
                        present.add(str(reply.ok.key_expr))
            except zenoh.ZError:
                return 0                          # session closing: nothing to fix
        fixed = 0
        with self._told_lock:
            unknown = {k for k in present if k not in self._told}
            for key in unknown & self._differs:   # second poll in a row: supply it
                self._told.add(key)
                self._inbox.put(LivelinessEvent(key, True))
                fixed += 1
            self._differs = unknown - self._differs
        self.liveliness_fixes += fixed
        return fixed

    def _reconcile_forever(self, period_s: float) -> None:
        while not self._stop_reconciler.wait(period_s):
            try:
                self.reconcile_liveliness()
            except Exception:         # never let the helper thread take the process down
                if self._closed:
                    return

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publisher(key)
        if self._closed:
            raise TransportClosed("Zenoh transport is closed")
        pub.put(bytes(payload))

    def advertise(self, key: str) -> None:
        self._publisher(key)

    def _publisher(self, key: str):
        with self._lock:
            self._check_open()
            pub = self._publishers.get(key)
            if pub is None:
                pub = self.session.declare_publisher(
                    validate_key(key), express=True, **publisher_qos(key, self.options.realtime))
                self._publishers[key] = pub
            return pub

    def subscribe(self, key_expr: str) -> None:
        with self._lock:
            self._check_open()
            if key_expr not in self._subscribers:
                self._subscribers[key_expr] = self.session.declare_subscriber(
                    validate_key_expr(key_expr), self._on_sample)

    def receive(self, timeout: float | None = 0.0) -> Message | LivelinessEvent | None:
        self._check_open()
        try:
            if timeout is not None and timeout <= 0.0:
                item = self._inbox.get_nowait()
            else:
                item = self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        if item is _CLOSED:  # close() from another thread wakes every waiting receive()
            self._inbox.put(_CLOSED)
            return None
        return item

    def declare_token(self, key: str) -> ZenohToken:
        with self._lock:
            self._check_open()
            tok = ZenohToken(self.session.liveliness().declare_token(validate_key(key)),
                             key, self)
            self._tokens.add(tok)
            return tok

    def watch_liveliness(self, key_expr: str) -> None:
        with self._lock:
            self._check_open()
            if key_expr not in self._watchers:
                self._watchers[key_expr] = self.session.liveliness().declare_subscriber(
                    validate_key_expr(key_expr), self._on_liveliness, history=True)
            if self._reconciler is None and RECONCILE_PERIOD_S > 0:
                self._reconciler = threading.Thread(
                    target=self._reconcile_forever, args=(RECONCILE_PERIOD_S,),
                    name="liveliness-reconciler", daemon=True)
                self._reconciler.start()

    def close(self) -> None:
        """Stop the reconciler, undeclare tokens, subscribers and publishers, then close the
        session."""
        self._stop_reconciler.set()
        reconciler = self._reconciler
        if reconciler is not None and reconciler is not threading.current_thread():
            # a query in flight ends within its timeout; the thread must not be inside Zenoh
            # when the session (or the interpreter) goes away
            reconciler.join(timeout=RECONCILE_QUERY_TIMEOUT_S + 1.0)
        with self._lock:
            if self._closed:
                return
            for tok in list(self._tokens):
                tok.undeclare()
            for ent in [*self._watchers.values(), *self._subscribers.values(),
                        *self._publishers.values()]:
                try:
                    ent.undeclare()
                except zenoh.ZError:
                    pass
            self._watchers.clear()
            self._subscribers.clear()
            self._publishers.clear()
            self._closed = True
            self.session.close()
            self._inbox.put(_CLOSED)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "ZenohTransport":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------- between processes

#: Zenoh's log filter of a role: warnings, but not the warning of every TLS link without name
#: verification (a role says that once, `ZenohProcess.server_names_verified`)
ZENOH_LOG_FILTER = "warn,zenoh_link_tls::utils=error"


class ZenohProcess:
    """Zenoh as a run's transport between OS processes (`transport.ProcessTransport`, whose
    docstrings say what each member does): the launcher's session is a router on loopback and
    wherever the user (``--listen``, the Zenoh config file's listen endpoints) wants the run
    reachable; each role connects to it and listens on a loopback port of its own, multicast
    scouting off."""

    def default_options(self) -> BusOptions:
        return BusOptions()

    def launcher_options(self, options: BusOptions, port: int, keys: str | None,
                         realtime: bool) -> tuple[BusOptions, str]:
        from .zenoh_config import file_listen_endpoints

        endpoint = f"{'tcp' if keys is None else 'tls'}/127.0.0.1:{port}"
        listen = tuple(dict.fromkeys((endpoint, *options.listen,
                                      *file_listen_endpoints(options.config_file))))
        return BusOptions(
            namespace=options.namespace, connect=options.connect, listen=listen, mode="router",
            config_file=options.config_file, multicast_scouting=False, keys=keys,
            cert="launcher" if keys is not None else None,
            connect_timeout_s=options.connect_timeout_s, realtime=realtime,
            open_keys_ok=options.open_keys_ok), endpoint

    def role_arguments(self, options: BusOptions, endpoint: str,
                       keys: str | None) -> list[str]:
        """(a user's --zenoh-config is merged under these, never used for its listen
        endpoints: only the launcher listens where the file says)"""
        proto = endpoint.split("/", 1)[0]
        argv = ["--connect", endpoint, "--listen", f"{proto}/127.0.0.1:0",
                "--namespace", options.namespace, "--no-multicast"]
        argv += ["--keys", str(keys)] if keys is not None else ["--insecure"]
        if keys is not None and options.open_keys_ok:
            argv += ["--force"]                   # the launcher was told to accept open keys
        if options.config_file:
            argv += ["--zenoh-config", options.config_file]
        return argv

    def join_options(self, options: BusOptions, namespace: str, endpoint: str,
                     keys: str | None, cert: str | None) -> BusOptions:
        return BusOptions(namespace=namespace, connect=(endpoint,), multicast_scouting=False,
                          connect_timeout_s=options.connect_timeout_s, keys=keys, cert=cert)

    def names_the_bus(self, options: BusOptions) -> bool:
        return bool(options.connect or options.listen or options.config_file)

    def describe(self, options: BusOptions) -> str:
        parts = []
        if options.connect:
            parts.append("connect " + ", ".join(options.connect))
        if options.listen:
            parts.append("listen " + ", ".join(options.listen))
        if options.config_file:
            parts.append(f"config {options.config_file}")
        parts.append("multicast scouting " + ("on" if options.multicast_scouting else "off"))
        return "; ".join(parts)

    def endpoints(self, options: BusOptions) -> tuple[str, ...]:
        return options.connect or options.listen

    def with_clock(self, options: BusOptions, realtime: bool) -> BusOptions:
        import dataclasses

        return dataclasses.replace(options, realtime=realtime)

    def open_role(self, options: BusOptions) -> Transport:
        if options.keys is not None and options.mode == "router":
            return _open_behind_hub(options)
        return ZenohTransport(options)

    def init_log(self) -> None:
        """Zenoh's own log into the process's log (stderr): warnings by default
        (`ZENOH_LOG_FILTER`: a TLS handshake refused, e.g. "peer sent no certificates"), more
        with RUST_LOG (e.g. ``RUST_LOG=zenoh::net::routing::interceptor::access_control=trace``
        shows every message the access control denies, with the sender's certificate name)."""
        try:
            zenoh.init_log_from_env_or(ZENOH_LOG_FILTER)
        except Exception:             # a second init (tests) or no logger: not worth a failure
            pass

    def server_names_verified(self, options: BusOptions) -> bool | None:
        from .keystore import Keystore, KeystoreError
        from .zenoh_config import verifies_server_names

        if options.keys is None:
            return None
        try:
            return verifies_server_names(Keystore(options.keys))
        except KeystoreError:
            return None


def _open_behind_hub(opts: BusOptions) -> Transport:
    """A role that is the run's meeting point (``--mode auto``: it listens and connects to
    nobody, so it is the router) under a keystore. Zenoh's access control judges a message by
    the certificate of the link it came over, so the node that forwards the others' messages
    must present the one certificate they accept forwarded messages from, ``launcher``
    (bus_schemas/zenoh_config.py): this process opens a router session with it on the role's
    --listen endpoints (so this host needs launcher.pem and launcher.key too), and the role's
    own session, with its own certificate and so its own rights, is a peer linked to that
    router over loopback. Both close together."""
    import dataclasses

    from .keystore import LAUNCHER

    proto, addr = opts.listen[0].split("/", 1)
    host, port = addr.rsplit(":", 1)
    if port == "0":
        raise BusConfigError(f"--listen {opts.listen[0]}: the run's meeting point needs a fixed "
                             "port (the others --connect to it)")
    local = f"{proto}/127.0.0.1:{port}" if host in ("0.0.0.0", "[::]", "*") else opts.listen[0]
    hub = ZenohTransport(dataclasses.replace(opts, cert=LAUNCHER))
    try:
        own = ZenohTransport(dataclasses.replace(
            opts, mode="peer", connect=(local,), listen=(f"{proto}/127.0.0.1:0",)))
    except BaseException:
        hub.close()
        raise
    close_own = own.close

    def close() -> None:
        close_own()
        hub.close()
    own.close = close
    logging.getLogger("reflector-dmpc").info(
        "meeting point: router session with the launcher certificate on %s; this role links "
        "to it as a peer with its own", ", ".join(opts.listen))
    return own
