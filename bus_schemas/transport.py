"""The transport interface every role talks through, and its in-process implementation.

The same node logic runs over Zenoh (``zenoh_transport.ZenohTransport``, one OS process per
role) and over ``InProcBus`` (all roles in one process, deterministic: tests and fast
experiments; docs/design.md section 2). A transport has one inbox: messages of the key
expressions it subscribed to and liveliness events of the key expressions it watches
arrive there in order, and the node takes them with ``receive(timeout)`` on its own thread.

Key expressions follow Zenoh's: '/'-separated non-empty chunks, ``*`` matches exactly one
chunk, ``**`` any number of chunks (also none); ``key_matches(expr, key)`` implements this
for concrete keys. Like Zenoh, every subscription that matches a publication delivers one
copy (subscribing twice to the *same* expression is a no-op), and an endpoint receives its
own publications and sees its own tokens if it subscribed/watches.

Choosing a transport: ``open_transport(kind, options)`` opens one of ``TRANSPORTS`` ("inproc":
an endpoint of an ``InProcBus``, options ``InProcOptions``; "zenoh": a Zenoh session, options
``zenoh_transport.BusOptions``). Roles, the launcher and the monitor name a kind and never a
class; ``PROCESS_TRANSPORT`` is the kind of the bus between OS processes, and
``process_transport()`` its ``ProcessTransport`` (what a run needs of it beyond a session:
the launcher's meeting point, a role's command line, the monitor's way in). A new transport
(e.g. shared memory) is one class that implements ``Transport`` and one entry in
``TRANSPORTS``; between processes also a ``ProcessTransport`` and its ``PROCESS_TRANSPORTS``
entry.
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Protocol, runtime_checkable


@dataclass(frozen=True)
class Message:
    """A publication: the concrete key it was put on and its payload bytes."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class LivelinessEvent:
    """A liveliness token appeared (alive=True) or disappeared (alive=False)."""

    key: str
    alive: bool


class TransportError(RuntimeError):
    """Misuse of a transport (closed endpoint, duplicate endpoint name, ...)."""


class TransportClosed(TransportError):
    """The transport was closed."""


class InvalidKeyExpr(ValueError):
    """A key or key expression that is not valid."""


class TransportConfigError(ValueError):
    """Options of a transport that cannot work (an endpoint, a mode, a namespace, a config
    file): one line for the user, who gave them."""


@runtime_checkable
class Token(Protocol):
    """A declared liveliness token; ``undeclare()`` withdraws it (idempotent)."""

    def undeclare(self) -> None: ...


@runtime_checkable
class Transport(Protocol):
    """What a node needs from a bus."""

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on the concrete ``key``."""

    def advertise(self, key: str) -> None:
        """Declare now that this endpoint will publish on the concrete ``key``, so that its first
        message does not pay for the declaration (Zenoh: the publisher; idempotent)."""

    def subscribe(self, key_expr: str) -> None:
        """Messages on keys matching ``key_expr`` go to this endpoint's inbox."""

    def receive(self, timeout: float | None = 0.0) -> Message | LivelinessEvent | None:
        """Next inbox item (FIFO); None if nothing arrives within ``timeout`` seconds
        (0 = do not wait, None = wait until something arrives)."""

    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token on the concrete ``key``."""

    def watch_liveliness(self, key_expr: str) -> None:
        """LivelinessEvents of tokens matching ``key_expr`` go to the inbox, starting
        with one alive=True event per token that exists already."""

    def close(self) -> None:
        """Withdraw tokens and subscriptions and release the endpoint (idempotent)."""

    @property
    def closed(self) -> bool:
        """Whether ``close()`` was called (then every other member raises TransportClosed).
        Part of every transport: whoever closes endpoints of others (the in-process runner's
        kill drill) asks it before ``receive``."""


# ------------------------------------------------------------------------ key expressions

def _chunks(expr: str, *, concrete: bool) -> tuple[str, ...]:
    if not isinstance(expr, str) or not expr:
        raise InvalidKeyExpr(f"key expression must be a non-empty str, got {expr!r}")
    chunks = tuple(expr.split("/"))
    for c in chunks:
        if not c:
            raise InvalidKeyExpr(f"{expr!r}: empty chunk (leading/trailing or double '/')")
        if c in ("*", "**"):
            if concrete:
                raise InvalidKeyExpr(f"{expr!r}: a publication/token key must not contain "
                                     "wildcards")
            continue
        if any(ch in c for ch in "*$#?"):
            raise InvalidKeyExpr(f"{expr!r}: chunk {c!r} contains '*', '$', '#' or '?' "
                                 "(only whole-chunk '*' and '**' are supported)")
    for a, b in zip(chunks, chunks[1:]):  # Zenoh accepts only the canonical form
        if a == "**" and b in ("*", "**"):
            canon = "**" if b == "**" else "*/**"
            raise InvalidKeyExpr(f"{expr!r}: '**/{b}' is not canonical, write {canon!r}")
    return chunks


def validate_key(key: str) -> str:
    """Return ``key`` if it is a valid concrete key (no wildcards), else raise."""
    _chunks(key, concrete=True)
    return key


def validate_key_expr(expr: str) -> str:
    """Return ``expr`` if it is a valid key expression (whole-chunk ``*``/``**``)."""
    _chunks(expr, concrete=False)
    return expr


@lru_cache(maxsize=4096)
def key_matches(expr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches the key expression ``expr`` (Zenoh rules:
    ``*`` = exactly one chunk, ``**`` = zero or more chunks)."""
    pattern = _chunks(expr, concrete=False)
    chunks = _chunks(key, concrete=True)
    m = len(chunks)
    # reach[j]: the first i pattern chunks can match the first j key chunks.
    reach = [True] + [False] * m
    for pc in pattern:
        if pc == "**":
            nxt = reach[:]
            for j in range(1, m + 1):
                nxt[j] = nxt[j] or nxt[j - 1]
        else:
            nxt = [False] * (m + 1)
            for j in range(1, m + 1):
                nxt[j] = reach[j - 1] and (pc == "*" or pc == chunks[j - 1])
        reach = nxt
    return reach[m]


# ---------------------------------------------------------------------- in-process bus

class InProcToken:
    """Liveliness token of an ``InProcTransport``."""

    def __init__(self, bus: "InProcBus", owner: "InProcTransport", key: str):
        self._bus = bus
        self._owner = owner
        self.key = key
        self._declared = True

    @property
    def declared(self) -> bool:
        return self._declared

    def undeclare(self) -> None:
        """Withdraw the token: watchers receive LivelinessEvent(key, False). Idempotent."""
        self._bus._undeclare(self)


class InProcBus:
    """An in-process bus: endpoints with inboxes, deterministic delivery.

    ``publish`` appends synchronously to the inbox of every endpoint with a matching
    subscription, in the order the subscriptions were made; nothing is ever dropped or
    reordered. Thread-safe (one lock), so threads may also share a bus.
    """

    def __init__(self) -> None:
        self._lock = threading.Condition()
        self._endpoints: dict[str, InProcTransport] = {}
        self._subs: list[tuple[InProcTransport, str]] = []
        self._watches: list[tuple[InProcTransport, str]] = []
        self._tokens: list[InProcToken] = []
        self.published: dict[str, list[int]] = {}   # {key: [messages, payload bytes]}

    def endpoint(self, name: str) -> "InProcTransport":
        """A new endpoint called ``name`` (unique among open endpoints)."""
        if not isinstance(name, str) or not name:
            raise TransportError(f"endpoint name must be a non-empty str, got {name!r}")
        with self._lock:
            if name in self._endpoints:
                raise TransportError(f"an open endpoint named {name!r} exists already")
            ep = InProcTransport(self, name)
            self._endpoints[name] = ep
            return ep

    def pending(self) -> bool:
        """Whether any open endpoint has items in its inbox."""
        with self._lock:
            return any(ep._inbox for ep in self._endpoints.values())

    def endpoints(self) -> list[str]:
        """Names of the open endpoints, in creation order."""
        with self._lock:
            return list(self._endpoints)

    def tokens(self) -> list[str]:
        """Keys of the declared tokens, in declaration order."""
        with self._lock:
            return [t.key for t in self._tokens]

    # -- internals, called by endpoints (under no lock)
    def _deliver(self, ep: "InProcTransport", item: Message | LivelinessEvent) -> None:
        ep._inbox.append(item)

    def _publish(self, key: str, payload: bytes) -> None:
        msg = Message(key, payload)
        with self._lock:
            count = self.published.setdefault(key, [0, 0])
            count[0] += 1
            count[1] += len(payload)
            for ep, expr in self._subs:
                if key_matches(expr, key):
                    self._deliver(ep, msg)
            self._lock.notify_all()

    def _subscribe(self, ep: "InProcTransport", expr: str) -> None:
        with self._lock:
            if (ep, expr) not in self._subs:
                self._subs.append((ep, expr))

    def _watch(self, ep: "InProcTransport", expr: str) -> None:
        with self._lock:
            if (ep, expr) in self._watches:
                return
            self._watches.append((ep, expr))
            for tok in self._tokens:
                if key_matches(expr, tok.key):
                    self._deliver(ep, LivelinessEvent(tok.key, True))
            self._lock.notify_all()

    def _declare(self, ep: "InProcTransport", key: str) -> InProcToken:
        tok = InProcToken(self, ep, key)
        with self._lock:
            self._tokens.append(tok)
            self._notify_watchers(key, True)
        return tok

    def _undeclare(self, tok: InProcToken) -> None:
        with self._lock:
            if not tok._declared:
                return
            tok._declared = False
            self._tokens.remove(tok)
            self._notify_watchers(tok.key, False)

    def _notify_watchers(self, key: str, alive: bool) -> None:
        event = LivelinessEvent(key, alive)
        for ep, expr in self._watches:
            if key_matches(expr, key):
                self._deliver(ep, event)
        self._lock.notify_all()

    def _close(self, ep: "InProcTransport") -> None:
        with self._lock:
            self._subs = [(e, x) for e, x in self._subs if e is not ep]
            self._watches = [(e, x) for e, x in self._watches if e is not ep]
            for tok in [t for t in self._tokens if t._owner is ep]:
                self._undeclare(tok)  # others learn that ep is gone, like a dead process
            ep._inbox.clear()
            if self._endpoints.get(ep.name) is ep:
                del self._endpoints[ep.name]
            self._lock.notify_all()


class InProcTransport:
    """One endpoint of an ``InProcBus`` (implements ``Transport``)."""

    def __init__(self, bus: InProcBus, name: str):
        self._bus = bus
        self.name = name
        self._inbox: deque[Message | LivelinessEvent] = deque()
        self._closed = False

    def __repr__(self) -> str:
        return f"InProcTransport({self.name!r}{', closed' if self._closed else ''})"

    def _check_open(self) -> None:
        if self._closed:
            raise TransportClosed(f"endpoint {self.name!r} is closed")

    def publish(self, key: str, payload: bytes) -> None:
        self._check_open()
        validate_key(key)
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
        self._bus._publish(key, bytes(payload))

    def advertise(self, key: str) -> None:
        self._check_open()
        validate_key(key)                 # nothing to declare on the in-process bus

    def subscribe(self, key_expr: str) -> None:
        self._check_open()
        self._bus._subscribe(self, validate_key_expr(key_expr))

    def receive(self, timeout: float | None = 0.0) -> Message | LivelinessEvent | None:
        self._check_open()
        cond = self._bus._lock
        with cond:
            if not self._inbox and (timeout is None or timeout > 0.0):
                cond.wait_for(lambda: bool(self._inbox) or self._closed, timeout)
            if self._inbox:
                return self._inbox.popleft()
            return None

    def pending(self) -> int:
        """Number of items in this endpoint's inbox."""
        return len(self._inbox)

    def declare_token(self, key: str) -> InProcToken:
        self._check_open()
        return self._bus._declare(self, validate_key(key))

    def watch_liveliness(self, key_expr: str) -> None:
        self._check_open()
        self._bus._watch(self, validate_key_expr(key_expr))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True  # first, so that a receive() waiting in another thread returns
        self._bus._close(self)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "InProcTransport":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------- choosing a transport

@dataclass(frozen=True)
class InProcOptions:
    """Where an in-process endpoint goes: the shared ``bus`` and the endpoint's ``name``."""

    bus: InProcBus
    name: str


@runtime_checkable
class ProcessOptions(Protocol):
    """What the launcher, the roles and the monitor read of a process transport's session
    options (each transport has its own frozen type; ``ZenohOptions``' is ``BusOptions``)."""

    namespace: str               # the run's key prefix (bus_schemas/keys.py)
    connect: tuple               # where the session links to at its opening (may be none)
    keys: str | None             # keystore directory (mutual TLS + ACL), None: insecure
    open_keys_ok: bool           # keystore private keys others can read are accepted
    realtime: bool               # a real-time run's session (`ProcessTransport.with_clock`)


@runtime_checkable
class ProcessTransport(Protocol):
    """A transport between OS processes as a run uses it, beyond opening a session from its
    options (`TRANSPORTS`): how the launcher's own session becomes the run's meeting point,
    how a role it starts joins that, how the monitor joins a run of this machine, how a role
    opens its session. The launcher, the roles and the monitor use nothing else of it
    (tests/test_seams.py), so a new process transport is one module with a class that
    implements this and its `Transport`, and its entries in `TRANSPORTS` and
    `PROCESS_TRANSPORTS` (plus its command-line meaning, launcher/cli_args.py
    `PROCESS_OPTIONS`)."""

    def default_options(self) -> ProcessOptions:
        """A session's options with every default (the default namespace)."""

    def launcher_options(self, options: ProcessOptions, port: int, keys: str | None,
                         realtime: bool) -> tuple[ProcessOptions, str]:
        """(options of the launcher's session, the endpoint its roles join): the user's
        ``options`` as the run's meeting point, listening on loopback ``port`` and where the
        user asked; with the ``keys`` keystore (and the launcher's certificate) or none;
        ``realtime``: never block on a peer."""

    def role_arguments(self, options: ProcessOptions, endpoint: str,
                       keys: str | None) -> list[str]:
        """The command-line bus options of a role the launcher starts: it joins ``endpoint``,
        in ``options``' namespace, with ``keys`` (None: ``--insecure``)."""

    def join_options(self, options: ProcessOptions, namespace: str, endpoint: str,
                     keys: str | None, cert: str | None) -> ProcessOptions:
        """Options of a session that joins the run at ``endpoint`` in ``namespace`` (the
        monitor, on a run of this machine), as ``cert`` of ``keys`` (None: insecure); the
        rest as in ``options``."""

    def names_the_bus(self, options: ProcessOptions) -> bool:
        """Whether ``options`` say where the bus is (endpoints, a config file), rather than
        leave it to be found (the monitor then looks for a run of this machine)."""

    def describe(self, options: ProcessOptions) -> str:
        """How a session with ``options`` reaches the bus, in words."""

    def endpoints(self, options: ProcessOptions) -> tuple[str, ...]:
        """Where ``options`` connect, else where they listen."""

    def with_clock(self, options: ProcessOptions, realtime: bool) -> ProcessOptions:
        """``options`` for a run on the real-time clock (never block on a peer) or not."""

    def open_role(self, options: ProcessOptions) -> Transport:
        """A role's session (a role that is a run's meeting point under a keystore may need
        more than one session: it is closed with the one returned)."""

    def init_log(self) -> None:
        """The transport's own log into this process's log (stderr), at warnings."""

    def server_names_verified(self, options: ProcessOptions) -> bool | None:
        """Whether the session's TLS links check server names (None: no keystore, or one
        that cannot be read: the session's opening says why)."""


def _open_inproc(options: InProcOptions) -> InProcTransport:
    return options.bus.endpoint(options.name)


def _open_zenoh(options: Any) -> Transport:
    from .zenoh_transport import ZenohTransport   # zenoh is imported only by who uses it

    return ZenohTransport(options)


#: kind -> factory(options) -> Transport: the one place to add a transport (a class that
#: implements ``Transport``, and its entry here; import its library inside the factory, so
#: that only who uses it needs it).
TRANSPORTS: dict[str, Callable[[Any], Transport]] = {
    "inproc": _open_inproc,
    "zenoh": _open_zenoh,
}

def _zenoh_process() -> ProcessTransport:
    from .zenoh_transport import ZenohProcess

    return ZenohProcess()


#: kind -> factory() -> ProcessTransport: the transports between OS processes (each also in
#: ``TRANSPORTS``), with what a run needs of them beyond a session.
PROCESS_TRANSPORTS: dict[str, Callable[[], ProcessTransport]] = {"zenoh": _zenoh_process}

#: The transport between OS processes: the role processes (launcher/roles.py), the launcher's
#: own session of a process run (launcher/zenoh_run.py) and the monitor open this kind.
PROCESS_TRANSPORT = "zenoh"


def process_transport(kind: str = PROCESS_TRANSPORT) -> ProcessTransport:
    """The `ProcessTransport` of ``kind`` (default `PROCESS_TRANSPORT`)."""
    try:
        return PROCESS_TRANSPORTS[kind]()
    except KeyError:
        raise TransportError(f"{kind!r} is no transport between processes: one of "
                             f"{', '.join(sorted(PROCESS_TRANSPORTS))}") from None


def open_transport(kind: str, options: Any) -> Transport:
    """A new endpoint of the transport ``kind`` (a key of ``TRANSPORTS``) opened with
    ``options`` (that transport's own options type); TransportError for an unknown kind."""
    try:
        factory = TRANSPORTS[kind]
    except KeyError:
        raise TransportError(f"unknown transport {kind!r}: one of "
                             f"{', '.join(sorted(TRANSPORTS))}") from None
    return factory(options)
