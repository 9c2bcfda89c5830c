"""Bus messages (docs/design.md section 9) and their validating msgpack codec.

Message types (frozen dataclasses; arrays are float64, read-only; SI units):

- ``Measurement(k, t, y, u, x_true)``: plant -> all. Step k, time t [s], noisy DIC
  displacements y (r,) [m], applied voltages u (m,) [V], optional true state
  x_true (n_true,) (None when the plant does not share it).
- ``Proposal(agent_id, k, p, U, cost, status, solver_iterations, solve_time_s, grad, gd,
  cost_accepted, gshift)``: agent i -> coordinator.
  Agent i's proposed trajectory U_i^{p*} (m_i, Nu) [V] for iteration p of step k, its
  objective value, the QP status string, the solver's iterations (active-set steps, or
  Lemke pivots; the wire key is "pivots") and solve time [s].
- ``Accepted(k, p, U, live, done)``: coordinator -> agents. The accepted trajectories
  U^p (m, Nu) [V] of all agents stacked in agent order, the live mask (S,) and whether the
  iteration of step k has ended. **p = 0 means "start of step k"**: U^0 is the warm start
  (docs/design.md section 6, item 2) and agents answer it with proposals p = 1.
- ``Command(k, u, iterations, converged)``: coordinator -> plant. The first block u (m,) [V]
  of the accepted trajectories; ``iterations`` may be 0 (no live agent: failure policy only).
- ``Telemetry(kind, k, data)``: all -> monitor, ``kind`` in "iteration" | "step" | "event";
  ``data`` maps str -> int | float | str | bool | list of numbers | dict of those
  (nested at most one level), bounded in size.

Wire format: a msgpack map ``{"schema": name, "v": version, <fields>}``; an array is
``{"dtype": "<f8" | "|b1", "shape": [..], "data": bytes}`` (little-endian float64, bools one
byte 0/1). ``decode(payload, limits, expected=None)`` validates everything and raises only
``DecodeError(kind, detail)``; the kinds are the constants ``KINDS`` below, so a process can
count rejections per kind (``RejectCounter``). The order of the checks is: payload size
(before unpacking), msgpack, map, schema, version, field set, scalar fields, then arrays —
each array's dtype and declared shape are compared with the limits and with its byte count
before any array is built. Numbers: steps 0 <= k < 2**40, iterations 1 <= p <= 10 000
(Accepted.p and Command.iterations may be 0), agent ids 1..S, every float finite.

``StaleFilter`` implements "stale and duplicate messages are ignored" (latest (k, p) per
source), ``RejectCounter`` "counted and dropped with a log line" (first one of each kind).
"""
from __future__ import annotations

import logging
import math
import re
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Union

import msgpack
import numpy as np

SCHEMA_VERSION = 2     # 2: Proposal carries grad, gd, cost_accepted (the subspace combination)
MAX_STEP = 2**40  # exclusive bound on step numbers k
MAX_ITERATION = 10_000  # inclusive bound on iteration numbers p
MAX_AGENTS = 4096  # bound on agent ids when Limits.n_agents is not given
MAX_SOLVER_ITERATIONS = 2**31 - 1
DEFAULT_MAX_BYTES = 4 * 1024 * 1024  # 4 MiB

# Telemetry bounds.
TELEMETRY_KINDS = ("iteration", "step", "event")
MAX_TELEMETRY_KEYS = 256  # per level
MAX_TELEMETRY_KEY_LEN = 64
MAX_TELEMETRY_STR_LEN = 1024
MAX_TELEMETRY_LIST_LEN = 4096
MAX_TELEMETRY_ITEMS = 65_536  # scalars + list elements, whole message

_STATUS_RE = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")
_INT64_MIN, _UINT64_MAX = -(2**63), 2**64 - 1

F8 = "<f8"
B1 = "|b1"

# Rejection kinds (DecodeError.kind).
KINDS = (
    "type",  # payload or a field of the wrong Python/msgpack type
    "too-large",  # payload > max_bytes, or telemetry beyond its bounds
    "not-msgpack",  # bytes that msgpack cannot unpack (or with trailing data)
    "not-a-map",  # top level is not a map
    "schema",  # missing/unknown schema name, or not the expected message type
    "version",  # missing or unsupported "v"
    "missing-field",
    "unknown-field",
    "dtype",  # array dtype not the one the field needs
    "shape",  # array shape not the one the limits give, or bytes != shape
    "non-finite",  # NaN or inf, in a scalar or inside an array
    "id-range",  # agent id outside 1..S
    "negative-step",  # k or p < 0
    "step-range",  # k >= 2**40, p above 10 000 or p = 0 where not allowed
    "value",  # any other out-of-range value (status text, telemetry kind, negative time...)
    "internal",  # a bug in this codec (never expected; the tests check it does not occur)
)


class MessageError(ValueError):
    """A message field that is invalid; ``kind`` is one of ``KINDS``."""

    def __init__(self, kind: str, detail: str):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


class DecodeError(MessageError):
    """A payload that cannot be decoded into a valid message (the only error ``decode`` raises)."""


class LimitsError(ValueError):
    """Inconsistent ``Limits``."""


@dataclass(frozen=True)
class Limits:
    """Expected sizes that decoding checks against.

    n_obs: r, observation points in Measurement.y; n_inputs: m, actuators;
    n_agents: S; inputs_per_agent: (m_1, ..., m_S), sum m; n_moves: Nu blocks;
    max_bytes: payloads longer than this are rejected unread; n_state: the length n_true of
    Measurement.x_true. Any size may be None = not checked (a monitor that only reads
    telemetry does not know them); the array's own shape/byte consistency, the finite
    check and max_bytes still apply.
    """

    n_obs: int | None
    n_inputs: int | None
    n_agents: int | None
    inputs_per_agent: tuple[int, ...] | None
    n_moves: int | None
    max_bytes: int = DEFAULT_MAX_BYTES
    n_state: int | None = None

    def __post_init__(self) -> None:
        for name in ("n_obs", "n_inputs", "n_agents", "n_moves", "n_state"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise LimitsError(f"Limits.{name} must be a positive int or None, got {v!r}")
        if isinstance(self.max_bytes, bool) or not isinstance(self.max_bytes, int) \
                or self.max_bytes < 64:
            raise LimitsError(f"Limits.max_bytes must be an int >= 64, got {self.max_bytes!r}")
        if self.n_agents is not None and self.n_agents > MAX_AGENTS:
            raise LimitsError(f"Limits.n_agents {self.n_agents} exceeds {MAX_AGENTS}")
        ipa = self.inputs_per_agent
        if ipa is not None:
            ipa = tuple(ipa)
            if not ipa or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in ipa):
                raise LimitsError(f"Limits.inputs_per_agent must be positive ints, got {ipa!r}")
            if self.n_agents is not None and len(ipa) != self.n_agents:
                raise LimitsError(f"Limits.inputs_per_agent has {len(ipa)} entries, "
                                  f"n_agents is {self.n_agents}")
            if self.n_inputs is not None and sum(ipa) != self.n_inputs:
                raise LimitsError(f"Limits.inputs_per_agent sums to {sum(ipa)}, "
                                  f"n_inputs is {self.n_inputs}")
            object.__setattr__(self, "inputs_per_agent", ipa)

    @classmethod
    def for_partition(cls, n_obs: int, inputs_per_agent: tuple[int, ...] | list[int],
                      n_moves: int, *, max_bytes: int = DEFAULT_MAX_BYTES,
                      n_state: int | None = None) -> "Limits":
        """Limits of a run: r = n_obs, agent i owns inputs_per_agent[i-1] inputs, Nu = n_moves."""
        ipa = tuple(inputs_per_agent)
        return cls(n_obs, sum(ipa), len(ipa), ipa, n_moves, max_bytes=max_bytes, n_state=n_state)

    @classmethod
    def sizes_unknown(cls, max_bytes: int = DEFAULT_MAX_BYTES) -> "Limits":
        """Limits that check no sizes (e.g. for a monitor reading only telemetry)."""
        return cls(None, None, None, None, None, max_bytes=max_bytes)

    def agent_inputs(self, agent_id: int) -> int | None:
        """m_i of agent ``agent_id`` (1..S), or None when not known."""
        if self.inputs_per_agent is None:
            return None
        return self.inputs_per_agent[agent_id - 1]


# --------------------------------------------------------------------------- field checks
# Each raises MessageError(kind, detail); used by the constructors and by decode.

def _check_int(name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise MessageError("type", f"{name} must be an int, got {type(v).__name__}")
    return int(v)


def _check_step(name: str, v: Any) -> int:
    v = _check_int(name, v)
    if v < 0:
        raise MessageError("negative-step", f"{name} = {v} < 0")
    if v >= MAX_STEP:
        raise MessageError("step-range", f"{name} = {v} >= 2**40")
    return v


def _check_iteration(name: str, v: Any, minimum: int) -> int:
    v = _check_int(name, v)
    if v < 0:
        raise MessageError("negative-step", f"{name} = {v} < 0")
    if v < minimum or v > MAX_ITERATION:
        raise MessageError("step-range", f"{name} = {v} outside {minimum}..{MAX_ITERATION}")
    return v


def _check_agent_id(v: Any, n_agents: int | None) -> int:
    v = _check_int("agent_id", v)
    top = n_agents if n_agents is not None else MAX_AGENTS
    if not 1 <= v <= top:
        raise MessageError("id-range", f"agent_id = {v} outside 1..{top}")
    return v


def _check_float(name: str, v: Any, *, nonnegative: bool = False) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise MessageError("type", f"{name} must be a number, got {type(v).__name__}")
    try:
        f = float(v)
    except OverflowError:  # an int too large for float64
        raise MessageError("non-finite", f"{name} = {v} overflows float64") from None
    if not math.isfinite(f):
        raise MessageError("non-finite", f"{name} = {f}")
    if nonnegative and f < 0.0:
        raise MessageError("value", f"{name} = {f} < 0")
    return f


def _check_bool(name: str, v: Any) -> bool:
    if not isinstance(v, (bool, np.bool_)):
        raise MessageError("type", f"{name} must be a bool, got {type(v).__name__}")
    return bool(v)


def _check_status(v: Any) -> str:
    if not isinstance(v, str):
        raise MessageError("type", f"status must be a str, got {type(v).__name__}")
    if not _STATUS_RE.match(v):
        raise MessageError("value", f"status {v[:40]!r} must match {_STATUS_RE.pattern}")
    return v


def _freeze_float_array(name: str, v: Any, ndim: int) -> np.ndarray:
    """Read-only float64 array of ``ndim`` dimensions with finite entries."""
    if isinstance(v, np.ndarray) and v.dtype.kind not in "iuf":
        raise MessageError("type", f"{name} must hold real numbers, got dtype {v.dtype}")
    if isinstance(v, np.ndarray) and v.dtype == np.float64 and not v.flags.writeable:
        arr = v  # already frozen (e.g. a view of decoded bytes): kept without a copy
    else:
        if isinstance(v, (str, bytes, Mapping)) or v is None:
            raise MessageError("type", f"{name} must be an array of numbers")
        try:
            arr = np.array(v, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise MessageError("type", f"{name} is not an array of numbers ({e})") from None
        arr.setflags(write=False)
    if arr.ndim != ndim:
        raise MessageError("shape", f"{name} must have {ndim} dimension(s), has shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise MessageError("non-finite", f"{name} contains NaN or inf")
    return arr


def _freeze_bool_array(name: str, v: Any, ndim: int) -> np.ndarray:
    arr = np.asarray(v)
    if arr.dtype != np.bool_:
        raise MessageError("type", f"{name} must be a bool array, got dtype {arr.dtype}")
    if arr.ndim != ndim:
        raise MessageError("shape", f"{name} must have {ndim} dimension(s), has shape {arr.shape}")
    if arr.flags.writeable:
        arr = arr.copy()
        arr.setflags(write=False)
    return arr


def _array_to_wire(arr: np.ndarray) -> dict[str, Any]:
    dtype = B1 if arr.dtype == np.bool_ else F8
    return {"dtype": dtype, "shape": list(arr.shape),
            "data": np.ascontiguousarray(arr, dtype=dtype).tobytes()}


def _array_from_wire(name: str, obj: Any, dtype: str,
                     expected: tuple[int | None, ...]) -> np.ndarray:
    """Validate a wire array against ``dtype`` and ``expected`` shape (None = any size >= 1)
    and return a read-only view of its bytes. Nothing is allocated before the declared
    shape has matched the limits and the byte count.

    Hot path: a well-formed array passes the same checks in a few flat comparisons; anything
    else goes through `_array_from_wire_checked`, which names the first failing check."""
    if type(obj) is dict and len(obj) == 3:
        dt, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
        if (dt == dtype and type(dt) is str and type(shape) is list
                and len(shape) == len(expected) and type(data) is bytes):
            n = 8 if dtype == F8 else 1
            for d, e in zip(shape, expected):
                if type(d) is not int or (d < 1 if e is None else d != e):
                    break
                n *= d
            else:
                if len(data) == n:
                    if dtype == B1:
                        raw = np.frombuffer(data, dtype=np.uint8)
                        if raw.size and raw.max() > 1:
                            raise MessageError("value", f"{name}: bool bytes must be 0 or 1")
                        return raw.view(np.bool_).reshape(shape)
                    arr = np.frombuffer(data, dtype=np.float64).reshape(shape)
                    if not np.isfinite(arr).all():
                        raise MessageError("non-finite", f"{name} contains NaN or inf")
                    return arr
    return _array_from_wire_checked(name, obj, dtype, expected)


def _array_from_wire_checked(name: str, obj: Any, dtype: str,
                             expected: tuple[int | None, ...]) -> np.ndarray:
    """`_array_from_wire` one check at a time, each with its own error (the reference)."""
    if not isinstance(obj, dict):
        raise MessageError("type", f"{name} must be an array map, got {type(obj).__name__}")
    for f in ("dtype", "shape", "data"):
        if f not in obj:
            raise MessageError("missing-field", f"{name}.{f}")
    if len(obj) != 3:
        extra = sorted(str(k) for k in obj if k not in ("dtype", "shape", "data"))
        raise MessageError("unknown-field", f"{name}: {extra[:5]}")
    if not isinstance(obj["dtype"], str):
        raise MessageError("type", f"{name}.dtype must be a str")
    if obj["dtype"] != dtype:
        raise MessageError("dtype", f"{name}.dtype is {obj['dtype'][:16]!r}, must be {dtype!r}")
    shape = obj["shape"]
    if not isinstance(shape, list) or any(isinstance(d, bool) or not isinstance(d, int)
                                          for d in shape):
        raise MessageError("type", f"{name}.shape must be a list of ints")
    if len(shape) != len(expected):
        raise MessageError("shape", f"{name} has {len(shape)} dimension(s), "
                                    f"must have {len(expected)}")
    for axis, (d, e) in enumerate(zip(shape, expected)):
        if e is None:
            if d < 1:
                raise MessageError("shape", f"{name}.shape[{axis}] = {d} < 1")
        elif d != e:
            raise MessageError("shape", f"{name}.shape[{axis}] = {d}, expected {e}")
    data = obj["data"]
    if not isinstance(data, bytes):
        raise MessageError("type", f"{name}.data must be bytes (msgpack bin)")
    n_bytes = math.prod(shape) * (8 if dtype == F8 else 1)  # Python ints: no overflow
    if len(data) != n_bytes:
        raise MessageError("shape", f"{name}: shape {shape[:4]} needs {n_bytes} bytes, "
                                    f"data has {len(data)}")
    if dtype == B1:
        raw = np.frombuffer(data, dtype=np.uint8)
        if raw.size and raw.max() > 1:
            raise MessageError("value", f"{name}: bool bytes must be 0 or 1")
        return np.frombuffer(data, dtype=np.bool_).reshape(shape)
    arr = np.frombuffer(data, dtype=F8).reshape(shape)
    if not np.isfinite(arr).all():
        raise MessageError("non-finite", f"{name} contains NaN or inf")
    return arr


# ----------------------------------------------------------------------- telemetry data

def _telemetry_scalar(path: str, v: Any) -> int | float | str | bool:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        v = int(v)
        if not _INT64_MIN <= v <= _UINT64_MAX:
            raise MessageError("value", f"telemetry {path} = {v} outside 64-bit range")
        return v
    if isinstance(v, (float, np.floating)):
        return _check_float(f"telemetry {path}", v)
    if isinstance(v, str):
        if len(v) > MAX_TELEMETRY_STR_LEN:
            raise MessageError("too-large", f"telemetry {path}: string of {len(v)} characters")
        return v
    raise MessageError("type", f"telemetry {path} has unsupported type {type(v).__name__}")


def _telemetry_number(path: str, v: Any) -> int | float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise MessageError("type", f"telemetry {path}: list items must be numbers, "
                                   f"got {type(v).__name__}")
    return _telemetry_scalar(path, v)  # type: ignore[return-value]


def _check_telemetry_data(data: Any, depth: int = 0, prefix: str = "",
                          budget: list[int] | None = None) -> dict[str, Any]:
    """Validate and normalise telemetry data (numpy scalars/arrays and tuples become
    Python scalars and lists). Returns a new dict."""
    if budget is None:
        budget = [MAX_TELEMETRY_ITEMS]
    if not isinstance(data, Mapping):
        raise MessageError("type", f"telemetry data{prefix} must be a map, "
                                   f"got {type(data).__name__}")
    if len(data) > MAX_TELEMETRY_KEYS:
        raise MessageError("too-large", f"telemetry data{prefix} has {len(data)} keys "
                                        f"(max {MAX_TELEMETRY_KEYS})")
    out: dict[str, Any] = {}
    for key, v in data.items():
        if not isinstance(key, str):
            raise MessageError("type", f"telemetry key {key!r} must be a str")
        if not 1 <= len(key) <= MAX_TELEMETRY_KEY_LEN:
            raise MessageError("value", f"telemetry key of length {len(key)} "
                                        f"(must be 1..{MAX_TELEMETRY_KEY_LEN})")
        path = f"{prefix}.{key}"
        if isinstance(v, Mapping):
            if depth >= 1:
                raise MessageError("type", f"telemetry {path}: maps nest at most one level")
            out[key] = _check_telemetry_data(v, depth + 1, path, budget)
            continue
        if isinstance(v, np.ndarray):
            if v.ndim != 1:
                raise MessageError("type", f"telemetry {path}: arrays must be 1-D")
            v = v.tolist()
        if isinstance(v, (list, tuple)):
            if len(v) > MAX_TELEMETRY_LIST_LEN:
                raise MessageError("too-large", f"telemetry {path}: list of {len(v)} items "
                                                f"(max {MAX_TELEMETRY_LIST_LEN})")
            budget[0] -= len(v)
            if budget[0] < 0:
                raise MessageError("too-large", f"telemetry data has more than "
                                                f"{MAX_TELEMETRY_ITEMS} items")
            out[key] = [_telemetry_number(path, x) for x in v]
            continue
        budget[0] -= 1
        if budget[0] < 0:
            raise MessageError("too-large", f"telemetry data has more than "
                                            f"{MAX_TELEMETRY_ITEMS} items")
        out[key] = _telemetry_scalar(path, v)
    return out


# ------------------------------------------------------------------------------ messages

def _field_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)
                and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b))
    return bool(a == b)


class _MessageBase:
    """Shared behaviour: field-wise equality (arrays compared exactly) and encode()."""

    SCHEMA: ClassVar[str]
    FIELDS: ClassVar[tuple[str, ...]]

    @classmethod
    def _validated(cls, *values: Any) -> Any:
        """An instance from field values that ``_from_wire`` has already checked one by one
        (every check of ``__post_init__``, in the wire order): the checks are not run twice."""
        obj = object.__new__(cls)
        for name, v in zip(cls.__dataclass_fields__, values):
            object.__setattr__(obj, name, v)
        return obj

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_field_equal(getattr(self, f.name), getattr(other, f.name))
                   for f in fields(self))  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    def _wire_fields(self) -> dict[str, Any]:
        raise NotImplementedError

    def encode(self) -> bytes:
        """msgpack bytes: ``{"schema", "v", <fields>}`` with arrays as dtype/shape/data."""
        wire = {"schema": self.SCHEMA, "v": SCHEMA_VERSION}
        wire.update(self._wire_fields())
        return msgpack.packb(wire, use_bin_type=True)


@dataclass(frozen=True, eq=False)
class Measurement(_MessageBase):
    """Plant -> all: k, t [s], y (r,) [m], u (m,) [V], x_true (n_true,) or None."""

    k: int
    t: float
    y: np.ndarray
    u: np.ndarray
    x_true: np.ndarray | None = None

    SCHEMA: ClassVar[str] = "measurement"
    FIELDS: ClassVar[tuple[str, ...]] = ("k", "t", "y", "u", "x_true")

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "k", _check_step("k", self.k))
        s(self, "t", _check_float("t", self.t, nonnegative=True))
        s(self, "y", _freeze_float_array("y", self.y, 1))
        s(self, "u", _freeze_float_array("u", self.u, 1))
        if self.x_true is not None:
            s(self, "x_true", _freeze_float_array("x_true", self.x_true, 1))

    def _wire_fields(self) -> dict[str, Any]:
        return {"k": self.k, "t": self.t, "y": _array_to_wire(self.y),
                "u": _array_to_wire(self.u),
                "x_true": None if self.x_true is None else _array_to_wire(self.x_true)}

    @classmethod
    def _from_wire(cls, m: dict[str, Any], limits: Limits) -> "Measurement":
        k = _check_step("k", m["k"])
        t = _check_float("t", m["t"], nonnegative=True)
        y = _array_from_wire("y", m["y"], F8, (limits.n_obs,))
        u = _array_from_wire("u", m["u"], F8, (limits.n_inputs,))
        x = m["x_true"]
        x_true = None if x is None else _array_from_wire("x_true", x, F8, (limits.n_state,))
        return cls._validated(k, t, y, u, x_true)


@dataclass(frozen=True, eq=False)
class Proposal(_MessageBase):
    """Agent i -> coordinator: U_i^{p*} (m_i, Nu) [V] for iteration p (1..) of step k, with the
    data of the subspace combination (docs/design.md section 6): ``grad`` (m_i, Nu) the own-block
    gradient ∇_i Φ_i at the accepted U^{p−1}, ``gd`` (m_i, m, Nu) the products G_{:,j} d_j of its
    direction d_i = U_i* − U_i^{p−1} restricted to each own actuator j (global rows), and
    ``cost_accepted`` Φ_i(U^{p−1}); ``grad`` and ``gd`` None: no such data (the coordinator
    then combines that iteration by eq. 34). ``gshift`` (m, Nu), at p = 1 only: G_{:,i} δ_i for
    δ_i = U_i(t_{k−1}) − U_i^0, the previous step's trajectory before the warm start's shift."""

    agent_id: int
    k: int
    p: int
    U: np.ndarray
    cost: float
    status: str
    solver_iterations: int
    solve_time_s: float
    grad: np.ndarray | None = None
    gd: np.ndarray | None = None
    cost_accepted: float = 0.0
    gshift: np.ndarray | None = None

    SCHEMA: ClassVar[str] = "proposal"
    FIELDS: ClassVar[tuple[str, ...]] = ("agent_id", "k", "p", "U", "cost", "status",
                                         "pivots", "solve_time_s", "grad", "gd",
                                         "cost_accepted", "gshift")

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "agent_id", _check_agent_id(self.agent_id, None))
        s(self, "k", _check_step("k", self.k))
        s(self, "p", _check_iteration("p", self.p, 1))
        s(self, "U", _freeze_float_array("U", self.U, 2))
        s(self, "cost", _check_float("cost", self.cost))
        s(self, "status", _check_status(self.status))
        its = _check_int("solver_iterations", self.solver_iterations)
        if not 0 <= its <= MAX_SOLVER_ITERATIONS:
            raise MessageError("value", f"solver_iterations = {its} outside "
                                        f"0..{MAX_SOLVER_ITERATIONS}")
        s(self, "solver_iterations", its)
        s(self, "solve_time_s", _check_float("solve_time_s", self.solve_time_s,
                                             nonnegative=True))
        if (self.grad is None) != (self.gd is None):
            raise MessageError("value", "grad and gd come together or not at all")
        if self.grad is not None:
            s(self, "grad", _freeze_float_array("grad", self.grad, 2))
            if self.grad.shape != self.U.shape:
                raise MessageError("shape", f"grad has shape {self.grad.shape}, U {self.U.shape}")
            s(self, "gd", _freeze_float_array("gd", self.gd, 3))
            if self.gd.shape[0] != self.U.shape[0] or self.gd.shape[2] != self.U.shape[1]:
                raise MessageError("shape", f"gd has shape {self.gd.shape}, U {self.U.shape}")
        s(self, "cost_accepted", _check_float("cost_accepted", self.cost_accepted))
        if self.gshift is not None:
            s(self, "gshift", _freeze_float_array("gshift", self.gshift, 2))
            if self.gd is None or self.gshift.shape != self.gd.shape[1:]:
                raise MessageError("shape", "gshift needs gd and its shape")

    def _wire_fields(self) -> dict[str, Any]:
        return {"agent_id": self.agent_id, "k": self.k, "p": self.p,
                "U": _array_to_wire(self.U), "cost": self.cost, "status": self.status,
                "pivots": self.solver_iterations, "solve_time_s": self.solve_time_s,
                "grad": None if self.grad is None else _array_to_wire(self.grad),
                "gd": None if self.gd is None else _array_to_wire(self.gd),
                "cost_accepted": self.cost_accepted,
                "gshift": None if self.gshift is None else _array_to_wire(self.gshift)}

    @classmethod
    def _from_wire(cls, m: dict[str, Any], limits: Limits) -> "Proposal":
        agent_id = _check_agent_id(m["agent_id"], limits.n_agents)
        k = _check_step("k", m["k"])
        p = _check_iteration("p", m["p"], 1)
        cost = _check_float("cost", m["cost"])
        status = _check_status(m["status"])
        pivots = _check_int("pivots", m["pivots"])
        solve_time_s = _check_float("solve_time_s", m["solve_time_s"], nonnegative=True)
        own = (limits.agent_inputs(agent_id), limits.n_moves)
        U = _array_from_wire("U", m["U"], F8, own)
        grad, gd = m["grad"], m["gd"]
        if (grad is None) != (gd is None):
            raise MessageError("value", "grad and gd come together or not at all")
        if grad is not None:
            grad = _array_from_wire("grad", grad, F8, own)
            gd = _array_from_wire("gd", gd, F8, (limits.agent_inputs(agent_id), limits.n_inputs,
                                                 limits.n_moves))
        cost_accepted = _check_float("cost_accepted", m["cost_accepted"])
        gshift = m["gshift"]
        if gshift is not None:
            if gd is None:
                raise MessageError("value", "gshift needs gd")
            gshift = _array_from_wire("gshift", gshift, F8, (limits.n_inputs, limits.n_moves))
        if not 0 <= pivots <= MAX_SOLVER_ITERATIONS:
            raise MessageError("value", f"pivots = {pivots} outside 0..{MAX_SOLVER_ITERATIONS}")
        return cls._validated(agent_id, k, p, U, cost, status, pivots, solve_time_s, grad, gd,
                              cost_accepted, gshift)


@dataclass(frozen=True, eq=False)
class Accepted(_MessageBase):
    """Coordinator -> agents: accepted U^p (m, Nu) [V], live mask (S,), done flag.
    p = 0 is the start of step k (the warm start U^0); agents answer with proposals p + 1."""

    k: int
    p: int
    U: np.ndarray
    live: np.ndarray
    done: bool

    SCHEMA: ClassVar[str] = "accepted"
    FIELDS: ClassVar[tuple[str, ...]] = ("k", "p", "U", "live", "done")

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "k", _check_step("k", self.k))
        s(self, "p", _check_iteration("p", self.p, 0))
        s(self, "U", _freeze_float_array("U", self.U, 2))
        s(self, "live", _freeze_bool_array("live", self.live, 1))
        s(self, "done", _check_bool("done", self.done))

    def _wire_fields(self) -> dict[str, Any]:
        return {"k": self.k, "p": self.p, "U": _array_to_wire(self.U),
                "live": _array_to_wire(self.live), "done": self.done}

    @classmethod
    def _from_wire(cls, m: dict[str, Any], limits: Limits) -> "Accepted":
        k = _check_step("k", m["k"])
        p = _check_iteration("p", m["p"], 0)
        done = _check_bool("done", m["done"])
        U = _array_from_wire("U", m["U"], F8, (limits.n_inputs, limits.n_moves))
        live = _array_from_wire("live", m["live"], B1, (limits.n_agents,))
        return cls._validated(k, p, U, live, done)


@dataclass(frozen=True, eq=False)
class Command(_MessageBase):
    """Coordinator -> plant: u (m,) [V] for step k, the iterations used (0..) and whether
    the iteration converged (all rho_i <= eps)."""

    k: int
    u: np.ndarray
    iterations: int
    converged: bool

    SCHEMA: ClassVar[str] = "command"
    FIELDS: ClassVar[tuple[str, ...]] = ("k", "u", "iterations", "converged")

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "k", _check_step("k", self.k))
        s(self, "u", _freeze_float_array("u", self.u, 1))
        s(self, "iterations", _check_iteration("iterations", self.iterations, 0))
        s(self, "converged", _check_bool("converged", self.converged))

    def _wire_fields(self) -> dict[str, Any]:
        return {"k": self.k, "u": _array_to_wire(self.u), "iterations": self.iterations,
                "converged": self.converged}

    @classmethod
    def _from_wire(cls, m: dict[str, Any], limits: Limits) -> "Command":
        k = _check_step("k", m["k"])
        iterations = _check_iteration("iterations", m["iterations"], 0)
        converged = _check_bool("converged", m["converged"])
        u = _array_from_wire("u", m["u"], F8, (limits.n_inputs,))
        return cls._validated(k, u, iterations, converged)


@dataclass(frozen=True, eq=False)
class Telemetry(_MessageBase):
    """All -> monitor: kind "iteration" | "step" | "event", step k, bounded data map."""

    kind: str
    k: int
    data: dict[str, Any]

    SCHEMA: ClassVar[str] = "telemetry"
    FIELDS: ClassVar[tuple[str, ...]] = ("kind", "k", "data")

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str):
            raise MessageError("type", f"telemetry kind must be a str, "
                                       f"got {type(self.kind).__name__}")
        if self.kind not in TELEMETRY_KINDS:
            raise MessageError("value", f"telemetry kind {self.kind[:40]!r} not in "
                                        f"{TELEMETRY_KINDS}")
        object.__setattr__(self, "k", _check_step("k", self.k))
        object.__setattr__(self, "data", _check_telemetry_data(self.data))

    def _wire_fields(self) -> dict[str, Any]:
        return {"kind": self.kind, "k": self.k, "data": self.data}

    @classmethod
    def _from_wire(cls, m: dict[str, Any], limits: Limits) -> "Telemetry":
        return cls(m["kind"], m["k"], m["data"])


AnyMessage = Union[Measurement, Proposal, Accepted, Command, Telemetry]
MESSAGE_TYPES: tuple[type, ...] = (Measurement, Proposal, Accepted, Command, Telemetry)
_BY_SCHEMA: dict[str, type] = {cls.SCHEMA: cls for cls in MESSAGE_TYPES}


def decode(payload: bytes, limits: Limits, expected: type | None = None) -> AnyMessage:
    """Decode and validate a payload (docs/design.md section 9).

    ``expected``: a message class; a valid message of another schema is rejected with kind
    "schema". Raises only DecodeError (see the module docstring for the kinds and the
    order of the checks).
    """
    try:
        return _decode(payload, limits, expected)
    except DecodeError:
        raise
    except MessageError as e:
        raise DecodeError(e.kind, e.detail) from None
    except Exception as e:  # a codec bug must not escape into a control loop either
        raise DecodeError("internal", f"{type(e).__name__}: {e}") from None


def _decode(payload: bytes, limits: Limits, expected: type | None) -> AnyMessage:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError("type", f"payload must be bytes, got {type(payload).__name__}")
    n = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if n > limits.max_bytes:
        raise MessageError("too-large", f"payload of {n} bytes > max_bytes {limits.max_bytes}")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises ValueError subclasses, UnicodeDecodeError, ...
        raise MessageError("not-msgpack", f"{type(e).__name__}: {str(e)[:80]}") from None
    if not isinstance(m, dict):
        raise MessageError("not-a-map", f"top level is {type(m).__name__}")
    schema = m.get("schema")
    if not isinstance(schema, str) or schema not in _BY_SCHEMA:
        shown = schema[:40] if isinstance(schema, str) else type(schema).__name__
        raise MessageError("schema", f"unknown schema {shown!r}")
    cls = _BY_SCHEMA[schema]
    if expected is not None and cls is not expected:
        raise MessageError("schema", f"got {schema!r}, expected {expected.SCHEMA!r}")
    v = m.get("v")
    if isinstance(v, bool) or not isinstance(v, int) or v != SCHEMA_VERSION:
        shown = v if isinstance(v, int) else type(v).__name__
        raise MessageError("version", f"{schema} version {shown!r}, supported {SCHEMA_VERSION}")
    for f in cls.FIELDS:
        if f not in m:
            raise MessageError("missing-field", f"{schema}.{f}")
    if len(m) != len(cls.FIELDS) + 2:
        allowed = set(cls.FIELDS) | {"schema", "v"}
        extra = sorted(str(k)[:20] for k in m if k not in allowed)
        raise MessageError("unknown-field", f"{schema}: {extra[:5]}")
    return cls._from_wire(m, limits)


# ------------------------------------------------------------------ rejections, staleness

class RejectCounter:
    """Counts rejected messages per kind and logs the first one of each kind.

    Every process holds one; ``counts`` goes into the run summary as
    ``rejected_messages``. After the first log line of a kind, further rejections of that
    kind are only counted.
    """

    def __init__(self, name: str = "bus", logger: logging.Logger | None = None):
        self.name = name
        self.logger = logger or logging.getLogger("bus_schemas.messages")
        self._counts: dict[str, int] = {}

    def reject(self, error: MessageError, key: str = "") -> None:
        """Count ``error`` (by its kind); log it if it is the first of its kind."""
        kind = error.kind
        first = kind not in self._counts
        self._counts[kind] = self._counts.get(kind, 0) + 1
        if first:
            self.logger.warning("%s: dropped a message on %r (%s): %s; further %r rejections "
                                "are counted silently", self.name, key, kind, error.detail, kind)

    def decode(self, payload: bytes, limits: Limits, expected: type | None = None,
               key: str = "") -> AnyMessage | None:
        """``decode`` that counts and drops instead of raising: the message, or None."""
        try:
            return decode(payload, limits, expected)
        except DecodeError as e:
            self.reject(e, key)
            return None

    @property
    def total(self) -> int:
        """Number of rejected messages, all kinds."""
        return sum(self._counts.values())

    @property
    def counts(self) -> dict[str, int]:
        """Copy of the per-kind counts."""
        return dict(self._counts)

    def __getitem__(self, kind: str) -> int:
        return self._counts.get(kind, 0)


class StaleFilter:
    """Latest (k, p) seen per source; a message is fresh iff its (k, p) is strictly later
    (lexicographically) than the source's latest. Stale (older) and duplicate (equal)
    messages are not fresh. Use p = 0 for sources without iterations (measurements)."""

    def __init__(self) -> None:
        self._latest: dict[Hashable, tuple[int, int]] = {}

    def is_fresh(self, source: Hashable, k: int, p: int = 0) -> bool:
        """Whether (k, p) is later than the latest of ``source`` (does not record it)."""
        last = self._latest.get(source)
        return last is None or (k, p) > last

    def accept(self, source: Hashable, k: int, p: int = 0) -> bool:
        """Record (k, p) for ``source`` and return True if it is fresh; else return False."""
        if not self.is_fresh(source, k, p):
            return False
        self._latest[source] = (k, p)
        return True

    def latest(self, source: Hashable) -> tuple[int, int] | None:
        """The latest (k, p) recorded for ``source``, or None."""
        return self._latest.get(source)

    def forget(self, source: Hashable) -> None:
        """Drop the record of ``source`` (e.g. a restarted process that starts over)."""
        self._latest.pop(source, None)
