"""Key expressions of the bus (docs/design.md section 9), all under one namespace.

Every key the processes use is built here and nowhere else:

| builder                     | key                               | from -> to               |
| --------------------------- | --------------------------------- | ------------------------ |
| ``measurement(ns)``         | ``<ns>/plant/measurement``        | plant -> all             |
| ``proposal(ns, i)``         | ``<ns>/agent/<i>/proposal``       | agent i -> coordinator   |
| ``proposals(ns)``           | ``<ns>/agent/*/proposal``         | (subscription of all i)  |
| ``estimate(ns, i)``         | ``<ns>/agent/<i>/estimate``       | agent i -> agents        |
| ``estimates(ns)``           | ``<ns>/agent/*/estimate``         | (subscription of all i)  |
| ``prior_slice(ns, i)``      | ``<ns>/agent/<i>/slice``          | agent i -> coordinator   |
| ``prior_slices(ns)``        | ``<ns>/agent/*/slice``            | (subscription of all i)  |
| ``prior_slices_relayed(ns)``| ``<ns>/coordinator/slices``       | coordinator -> agents    |
| ``accepted(ns)``            | ``<ns>/coordinator/accepted``     | coordinator -> agents    |
| ``command(ns)``             | ``<ns>/plant/command``            | coordinator -> plant     |
| ``telemetry(ns)``           | ``<ns>/telemetry``                | all -> monitor           |
| ``alive(ns, role, id)``     | ``<ns>/alive/<role>/<id>``        | liveliness tokens        |
| ``alive_all(ns)``           | ``<ns>/alive/**``                 | (liveliness watch)       |

A namespace is one or more '/'-separated chunks (so "lab/run7" is allowed, and several
runs can share one Zenoh network); it may not contain the Zenoh wildcard or special
characters ``* $ # ?``, start or end with '/', or contain an empty chunk. Agent ids are
1..S as the paper numbers its controllers; other roles use id 0 by convention
(``alive(ns, "plant", 0)``); a monitor may use any id >= 0 (e.g. its pid).

``key_kind(key)`` tells which of these keys a concrete key is (``KIND_MEASUREMENT`` ...
``KIND_ALIVE``, ``KIND_OTHER`` for a key of no builder here): what a transport's per-key policy
is keyed by (the delivery table of bus_schemas/zenoh_transport.py).
"""
from __future__ import annotations

import re

DEFAULT_NAMESPACE = "dmpc"

ROLE_PLANT = "plant"
ROLE_COORDINATOR = "coordinator"
ROLE_AGENT = "agent"
ROLE_MONITOR = "monitor"

# The kinds of key (one per builder below; ``key_kind`` reads them back).
KIND_MEASUREMENT = "measurement"
KIND_PROPOSAL = "proposal"
KIND_ESTIMATE = "estimate"
KIND_SLICE = "slice"
KIND_SLICES = "slices"
KIND_ACCEPTED = "accepted"
KIND_COMMAND = "command"
KIND_TELEMETRY = "telemetry"
KIND_ALIVE = "alive"
KIND_OTHER = "other"          # a key no builder here makes (a test's, a benchmark's)
KINDS = (KIND_MEASUREMENT, KIND_PROPOSAL, KIND_ESTIMATE, KIND_SLICE, KIND_SLICES, KIND_ACCEPTED,
         KIND_COMMAND,
         KIND_TELEMETRY, KIND_ALIVE, KIND_OTHER)

_FORBIDDEN_NS_CHARS = frozenset("*$#?")
_ROLE_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")
_MAX_NAMESPACE_LEN = 200


class InvalidKey(ValueError):
    """A namespace, role, id or key that is not valid for this bus."""


def validate_namespace(ns: str) -> str:
    """Return ``ns`` unchanged if it is a valid namespace, else raise InvalidKey."""
    if not isinstance(ns, str):
        raise InvalidKey(f"namespace must be a str, got {type(ns).__name__}")
    if not ns:
        raise InvalidKey("namespace must not be empty")
    if len(ns) > _MAX_NAMESPACE_LEN:
        raise InvalidKey(f"namespace longer than {_MAX_NAMESPACE_LEN} characters")
    bad = sorted(set(ns) & _FORBIDDEN_NS_CHARS)
    if bad:
        raise InvalidKey(f"namespace {ns!r} contains forbidden character(s) {' '.join(bad)} "
                         "(Zenoh wildcards/special characters)")
    if any(c.isspace() for c in ns):
        raise InvalidKey(f"namespace {ns!r} contains whitespace")
    if ns.startswith("/") or ns.endswith("/"):
        raise InvalidKey(f"namespace {ns!r} must not start or end with '/'")
    if "" in ns.split("/"):
        raise InvalidKey(f"namespace {ns!r} contains an empty chunk ('//')")
    return ns


def _validate_role(role: str) -> str:
    if not isinstance(role, str) or not _ROLE_RE.match(role):
        raise InvalidKey(f"role {role!r} must match {_ROLE_RE.pattern} "
                         "(lower-case letter, then letters, digits, '_' or '-')")
    return role


def _validate_id(ident: int, *, minimum: int) -> int:
    if isinstance(ident, bool) or not isinstance(ident, int):
        raise InvalidKey(f"id must be an int, got {type(ident).__name__}")
    if ident < minimum:
        raise InvalidKey(f"id {ident} must be >= {minimum}")
    return ident


def measurement(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key of the plant's measurement of each step."""
    return f"{validate_namespace(ns)}/plant/measurement"


def proposal(ns: str, i: int) -> str:
    """Key on which agent ``i`` (1..S) publishes its proposals."""
    return f"{validate_namespace(ns)}/agent/{_validate_id(i, minimum=1)}/proposal"


def proposals(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key expression matching every agent's proposal key."""
    return f"{validate_namespace(ns)}/agent/*/proposal"


def estimate(ns: str, i: int) -> str:
    """Key on which agent ``i`` hands its state estimate to an agent that (re)joined."""
    return f"{validate_namespace(ns)}/agent/{_validate_id(i, minimum=1)}/estimate"


def estimates(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key expression matching every agent's estimate key."""
    return f"{validate_namespace(ns)}/agent/*/estimate"


def prior_slice(ns: str, i: int) -> str:
    """Key on which agent ``i`` publishes its rows of the shared prior once per step (to the
    coordinator, which relays them: `prior_slices_relayed`)."""
    return f"{validate_namespace(ns)}/agent/{_validate_id(i, minimum=1)}/slice"


def prior_slices(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key expression matching every agent's slice key."""
    return f"{validate_namespace(ns)}/agent/*/slice"


def prior_slices_relayed(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key of the coordinator's relay of a step's slices to the agents, as one message."""
    return f"{validate_namespace(ns)}/coordinator/slices"


def accepted(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key of the coordinator's accepted trajectories (one per iteration)."""
    return f"{validate_namespace(ns)}/coordinator/accepted"


def command(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key of the command the coordinator sends to the plant at the end of a step."""
    return f"{validate_namespace(ns)}/plant/command"


def telemetry(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key of the per-iteration / per-step telemetry (all -> monitor)."""
    return f"{validate_namespace(ns)}/telemetry"


def alive(ns: str, role: str, id: int) -> str:  # noqa: A002 - the spec's name
    """Liveliness token key of process ``role``/``id`` (id >= 0; agents 1..S)."""
    return f"{validate_namespace(ns)}/alive/{_validate_role(role)}/{_validate_id(id, minimum=0)}"


def alive_all(ns: str = DEFAULT_NAMESPACE) -> str:
    """Key expression matching every liveliness token of the namespace."""
    return f"{validate_namespace(ns)}/alive/**"


def parse_alive(key: str) -> tuple[str, int]:
    """Split a liveliness key ``<ns>/alive/<role>/<id>`` into ``(role, id)``.

    The namespace may have several chunks; the last three chunks are read.
    Raises InvalidKey for anything else.
    """
    if not isinstance(key, str):
        raise InvalidKey(f"liveliness key must be a str, got {type(key).__name__}")
    chunks = key.split("/")
    if len(chunks) < 4 or chunks[-3] != "alive":
        raise InvalidKey(f"{key!r} is not a liveliness key '<ns>/alive/<role>/<id>'")
    validate_namespace("/".join(chunks[:-3]))
    role = _validate_role(chunks[-2])
    text = chunks[-1]
    if not text.isdigit() or not text.isascii() or (len(text) > 1 and text[0] == "0"):
        raise InvalidKey(f"{key!r}: id {text!r} is not a non-negative decimal integer")
    return role, int(text)


def parse_proposal(key: str) -> int:
    """Agent id ``i`` of a proposal key ``<ns>/agent/<i>/proposal``; raises InvalidKey."""
    if not isinstance(key, str):
        raise InvalidKey(f"proposal key must be a str, got {type(key).__name__}")
    chunks = key.split("/")
    if len(chunks) < 4 or chunks[-3] != "agent" or chunks[-1] != "proposal":
        raise InvalidKey(f"{key!r} is not a proposal key '<ns>/agent/<i>/proposal'")
    validate_namespace("/".join(chunks[:-3]))
    text = chunks[-2]
    if not text.isdigit() or not text.isascii() or text[0] == "0":
        raise InvalidKey(f"{key!r}: agent id {text!r} is not a positive decimal integer")
    return int(text)


def key_kind(key: str) -> str:
    """The kind of the concrete ``key``: one of ``KINDS``, read from the chunks after the
    namespace as the builders lay them out (the namespace, one chunk or more, is not checked:
    this sorts keys, it does not validate them). A key of no builder here is ``KIND_OTHER``."""
    c = key.split("/")
    n = len(c)
    if n >= 2 and c[-1] == "telemetry":
        return KIND_TELEMETRY
    if n >= 3 and c[-2] == "plant" and c[-1] in ("measurement", "command"):
        return KIND_MEASUREMENT if c[-1] == "measurement" else KIND_COMMAND
    if n >= 3 and c[-2] == "coordinator" and c[-1] == "accepted":
        return KIND_ACCEPTED
    if n >= 3 and c[-2] == "coordinator" and c[-1] == "slices":
        return KIND_SLICES
    if n >= 4 and c[-3] == "agent" and c[-1] == "proposal":
        return KIND_PROPOSAL
    if n >= 4 and c[-3] == "agent" and c[-1] == "estimate":
        return KIND_ESTIMATE
    if n >= 4 and c[-3] == "agent" and c[-1] == "slice":
        return KIND_SLICE
    if n >= 4 and c[-3] == "alive":
        return KIND_ALIVE
    return KIND_OTHER
