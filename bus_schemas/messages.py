"""Bus messages (docs/design.md section 9) and their validating msgpack codec.

Message types (frozen dataclasses; arrays are float64, read-only; SI units):

- ``Measurement(k, t, y, u, x_true)``: plant -> all. Step k, time t [s], noisy DIC
  displacements y (r,) [m], applied voltages u (m,) [V], optional true state
  x_true (n_true,) (None when the plant does not share it).
- ``Proposal(agent_id, k, p, U, cost, status, solver_iterations, solve_time_s, grad, gd,
  cost_accepted, gshift, ext, gext)``: agent i -> coordinator.
  Agent i's proposed trajectory U_i^{p*} (m_i, Nu) [V] for iteration p of step k, its
  objective value, the QP status string, the solver's iterations (active-set steps, or
  Lemke pivots) and solve time [s].
- ``Estimate(agent_id, k, xi)``: agent i -> agents. Its filter's state, for an agent that
  (re)joined; ``Slice(agent_id, k, t)``: agent i -> coordinator, its rows of the shared prior
  of step k, once per step; ``Slices(k, have, t)``: coordinator -> agents, the slices of step
  k that it received, relayed as one message (every agent checks each one before use).
- ``Accepted(k, p, U, live, done, GU)``: coordinator -> agents. The accepted trajectories
  U^p (m, Nu) [V] of all agents stacked in agent order, the live mask (S,) and whether the
  iteration of step k has ended. **p = 0 means "start of step k"**: U^0 is the warm start
  (docs/design.md section 6, item 2) and agents answer it with proposals p = 1.
- ``Command(k, u, iterations, converged)``: coordinator -> plant. The first block u (m,) [V]
  of the accepted trajectories; ``iterations`` may be 0 (no live agent: failure policy only).
- ``Telemetry(kind, k, data)``: all -> monitor, ``kind`` in "iteration" | "step" | "event";
  ``data`` maps str -> int | float | str | bool | list of numbers | dict of those
  (nested at most one level), bounded in size.

Each message lists its fields once, as dataclass fields with a spec (`_field`, `_Spec`): the
constructor's checks, the encoder, the decoder's checks against the ``Limits`` and ``FIELDS``
(the wire keys) all follow from it. A check that involves several fields (a proposal's
grad, gd, gshift, ext and gext come together, with U's shape) is the class's ``_check_together``, run
by the constructor and by decode.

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
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field, fields
from functools import partial
from operator import attrgetter
from typing import Any, ClassVar, Union

import msgpack
import numpy as np

SCHEMA_VERSION = 9     # 2: Proposal carries grad, gd, cost_accepted (the subspace combination);
#                        3: and ext, gext (the extended block's direction)
#                        4: grad without gd, ext without gext (the coordinator forms them),
#                           ext on the wire as its non-zero rows
#                        5: Slice (an agent's rows of the shared prior, once per step)
#                        6: Accepted carries GU (G U^p from the coordinator's shared G)
#                        7: Proposal's solver iterations under their own name,
#                           "solver_iterations" (was "pivots")
#                        8: Slices (the coordinator relays a step's slices as one message)
#                        9: Estimate.xi ends with the filter's fast-gain steps left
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
    Measurement.x_true; n_estimate: the length of Estimate.xi (None: the receiving agent
    checks it against its own filter); n_slice: the length of Slice.t (None: the receiving
    agent checks it against its slice layout, where lengths differ by one between agents);
    n_prior: the length of Slices.t (None: the receiver checks it against its layout). Any size may be None = not checked (a monitor that only reads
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
    n_estimate: int | None = None
    n_slice: int | None = None
    n_prior: int | None = None

    def __post_init__(self) -> None:
        for name in ("n_obs", "n_inputs", "n_agents", "n_moves", "n_state", "n_estimate",
                     "n_slice", "n_prior"):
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


def _check_agent_id(name: str, v: Any, n_agents: int | None = None) -> int:
    v = _check_int(name, v)
    top = n_agents if n_agents is not None else MAX_AGENTS
    if not 1 <= v <= top:
        raise MessageError("id-range", f"{name} = {v} outside 1..{top}")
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


def _check_status(name: str, v: Any) -> str:
    if not isinstance(v, str):
        raise MessageError("type", f"{name} must be a str, got {type(v).__name__}")
    if not _STATUS_RE.match(v):
        raise MessageError("value", f"{name} {v[:40]!r} must match {_STATUS_RE.pattern}")
    return v


_sum = np.add.reduce
_F8, _U1 = np.dtype(np.float64), np.dtype(np.uint8)


def _all_finite(arr: np.ndarray) -> bool:
    """Whether every entry of a float64 array is finite: its sum is (a NaN or an infinity
    would make it NaN or infinite), or, when it is not (a non-finite entry, or finite
    entries whose sum overflows), each entry is. Faster than ``np.isfinite(arr).all()``."""
    return math.isfinite(_sum(arr, axis=None)) or bool(np.isfinite(arr).all())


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
    if not _all_finite(arr):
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


def _array_to_wire(arr: np.ndarray | None) -> dict[str, Any] | None:
    if arr is None:                   # an optional array that is not there
        return None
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
                        raw = np.frombuffer(data, _U1)
                        if raw.size and raw.max() > 1:
                            raise MessageError("value", f"{name}: bool bytes must be 0 or 1")
                        return raw.view(np.bool_).reshape(shape)
                    arr = np.frombuffer(data, _F8).reshape(shape)   # (dtype objects: faster)
                    if not _all_finite(arr):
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
    if not _all_finite(arr):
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


# ------------------------------------------------------------------------ field specs
# A message lists each field once, as a dataclass field whose metadata holds its spec
# (`_field`): how the constructor checks a local value (`build`), how it goes on the wire
# (`to_wire`; None: as it is) and how decode checks a wire value against the limits and the
# fields read before it (`read`). `_codec` derives the wire keys, the encoder, the decoder and
# the constructor's checks from those fields, in their order.

class _Spec:
    """How one message field is checked and written (see above).

    ``build(name, v)``: the constructor's check, which returns the stored value; ``read(name,
    v, limits, got)``: decode's check, or None when it is ``build``; ``to_wire(v)``: the wire
    value, or None when it is v; ``array``: decode reads every scalar before the arrays (their
    sizes may depend on a scalar: a proposal's U on its agent_id).
    """

    __slots__ = ("build", "read", "to_wire", "array")

    def __init__(self, build: Callable[[str, Any], Any],
                 read: Callable[[str, Any, Limits, dict], Any] | None = None,
                 to_wire: Callable[[Any], Any] | None = None, array: bool = False):
        self.build, self.read, self.to_wire, self.array = build, read, to_wire, array


def _iteration(minimum: int) -> _Spec:
    """An iteration number, ``minimum`` (0 or 1) .. 10 000."""
    return _Spec(partial(_check_iteration, minimum=minimum))


def _count(maximum: int) -> _Spec:
    """An int 0..``maximum``."""
    def build(name: str, v: Any) -> int:
        v = _check_int(name, v)
        if not 0 <= v <= maximum:
            raise MessageError("value", f"{name} = {v} outside 0..{maximum}")
        return v
    return _Spec(build)


def _limit_sizes(names: tuple[str, ...]) -> Callable[[Limits], tuple]:
    """The function limits -> (the Limits attributes ``names``, as a tuple)."""
    get = attrgetter(*names)
    return get if len(names) > 1 else lambda limits: (get(limits),)


def _array(*dims: str, dtype: str = F8, optional: bool = False) -> _Spec:
    """A read-only array of ``dtype`` (float64 or bool) with one axis per entry of ``dims``:
    the name of its size in the limits, or "own" (first axis only) for the sender's m_i (the
    limits' inputs_per_agent at the message's agent_id). ``optional``: None is allowed."""
    freeze = _freeze_bool_array if dtype == B1 else _freeze_float_array
    ndim = len(dims)

    def build(name: str, v: Any) -> np.ndarray | None:
        return None if v is None and optional else freeze(name, v, ndim)

    own = dims[0] == "own"
    sizes = _limit_sizes(dims[1:] if own else dims)

    def read(name: str, v: Any, limits: Limits, got: dict[str, Any]) -> np.ndarray | None:
        if v is None and optional:
            return None
        shape = sizes(limits)
        if own:
            shape = (limits.agent_inputs(got["agent_id"]), *shape)
        return _array_from_wire(name, v, dtype, shape)

    return _Spec(build, read, _array_to_wire, True)


def _rows_array(*dims: str) -> _Spec:
    """A float64 array (``dims`` as for `_array`, optional) whose wire form holds only its
    non-zero rows: {"rows": the bool mask of the rows (first axis), "values": those rows as a
    wire array, "shape": its shape}. A direction that moves a few actuators (an agent's extended block) then costs
    what it moves, not the reflector's size; decode checks the mask's length against the limits
    and the values' rows against the mask before it allocates the dense array."""
    sizes = _limit_sizes(dims)

    def build(name: str, v: Any) -> np.ndarray | None:
        return None if v is None else _freeze_float_array(name, v, len(dims))

    def to_wire(arr: np.ndarray | None) -> dict[str, Any] | None:
        if arr is None:
            return None
        mask = (arr != 0).reshape(arr.shape[0], -1).any(axis=1)
        return {"shape": list(arr.shape), "rows": _array_to_wire(mask),
                "values": _array_to_wire(arr[mask]) if mask.any() else None}

    def read(name: str, v: Any, limits: Limits, got: dict[str, Any]) -> np.ndarray | None:
        if v is None:
            return None
        if type(v) is not dict or set(v) != {"shape", "rows", "values"}:
            raise MessageError("type", f"{name} must be a map of shape, rows and values")
        shape, expected = v["shape"], sizes(limits)
        if (type(shape) is not list or len(shape) != len(expected)
                or any(type(d) is not int or d < 1 or (e is not None and d != e)
                       for d, e in zip(shape, expected))):
            raise MessageError("shape", f"{name} has shape {str(shape)[:40]}, limits {expected}")
        mask = _array_from_wire(f"{name}.rows", v["rows"], B1, tuple(shape[:1]))
        n = int(mask.sum())
        out = np.zeros(shape)
        if n:
            if v["values"] is None:
                raise MessageError("shape", f"{name}: {n} rows marked, no values")
            out[mask] = _array_from_wire(f"{name}.values", v["values"], F8,
                                         (n, *shape[1:]))
        elif v["values"] is not None:
            raise MessageError("shape", f"{name}: values without rows")
        out.setflags(write=False)
        return out

    return _Spec(build, read, to_wire, True)


def _check_telemetry_kind(name: str, v: Any) -> str:
    if not isinstance(v, str):
        raise MessageError("type", f"telemetry kind must be a str, got {type(v).__name__}")
    if v not in TELEMETRY_KINDS:
        raise MessageError("value", f"telemetry kind {v[:40]!r} not in {TELEMETRY_KINDS}")
    return v


_STEP = _Spec(_check_step)
_TIME = _Spec(partial(_check_float, nonnegative=True))
_REAL = _Spec(_check_float)
_FLAG = _Spec(_check_bool)
_STATUS = _Spec(_check_status)
_AGENT_ID = _Spec(_check_agent_id,
                  lambda name, v, limits, got: _check_agent_id(name, v, limits.n_agents))
_TELEMETRY_KIND = _Spec(_check_telemetry_kind)
_TELEMETRY_DATA = _Spec(lambda name, v: _check_telemetry_data(v))


def _field(spec: _Spec, **kwargs: Any) -> Any:
    """A message field checked, written and read as ``spec`` says, on the wire under its own
    name; ``kwargs`` go to ``dataclasses.field``."""
    return field(metadata={"spec": spec}, **kwargs)


def _codec(cls: type) -> type:
    """Derive a message dataclass's codec from its fields' specs (see above): ``FIELDS`` (the
    wire keys, in wire order) and the tables of ``__post_init__``, ``encode`` and ``decode``."""
    specs = [(f.name, f.name, f.metadata["spec"]) for f in fields(cls)]
    cls.FIELDS = tuple(key for _, key, _ in specs)
    cls._KEYS = frozenset(cls.FIELDS)
    cls._BUILD = tuple((name, spec.build) for name, _, spec in specs)
    cls._WRITE = tuple((name, key, spec.to_wire) for name, key, spec in specs)
    cls._READ = tuple((name, key, spec.build, spec.read)
                      for name, key, spec in sorted(specs, key=lambda s: s[2].array))
    return cls


# ------------------------------------------------------------------------------ messages

def _field_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)
                and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b))
    return bool(a == b)


class _MessageBase:
    """Shared behaviour of the messages: the constructor's checks, encode, the decoder's
    field checks (all from the fields' specs, `_codec`) and field-wise equality (arrays
    compared exactly). The attributes are written through ``__dict__``: the messages are
    frozen dataclasses, and this is ``object.__setattr__`` without its cost per field."""

    SCHEMA: ClassVar[str]
    FIELDS: ClassVar[tuple[str, ...]]
    _KEYS: ClassVar[frozenset[str]]
    _BUILD: ClassVar[tuple]
    _WRITE: ClassVar[tuple]
    _READ: ClassVar[tuple]

    def __post_init__(self) -> None:
        d = self.__dict__
        for name, build in self._BUILD:
            d[name] = build(name, d[name])
        self._check_together()

    def _check_together(self) -> None:
        """Checks that involve several fields (after each field passed its own)."""

    def encode(self) -> bytes:
        """msgpack bytes: ``{"schema", "v", <fields>}`` with arrays as dtype/shape/data."""
        wire = {"schema": self.SCHEMA, "v": SCHEMA_VERSION}
        d = self.__dict__
        for name, key, to_wire in self._WRITE:
            wire[key] = d[name] if to_wire is None else to_wire(d[name])
        return msgpack.packb(wire, use_bin_type=True)

    @classmethod
    def _from_wire(cls, m: dict[str, Any], limits: Limits) -> Any:
        """The message of a wire map whose field set ``_decode`` has checked: each field
        checked once (scalars, then arrays against the limits), the constructor not re-run."""
        obj = object.__new__(cls)
        got = obj.__dict__                # the fields read so far (a U's size needs agent_id)
        for name, key, build, read in cls._READ:
            got[name] = build(key, m[key]) if read is None else read(key, m[key], limits, got)
        obj._check_together()
        return obj

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_field_equal(getattr(self, f.name), getattr(other, f.name))
                   for f in fields(self))  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]  # holds arrays


@_codec
@dataclass(frozen=True, eq=False)
class Measurement(_MessageBase):
    """Plant -> all: k, t [s], y (r,) [m], u (m,) [V], x_true (n_true,) or None."""

    k: int = _field(_STEP)
    t: float = _field(_TIME)
    y: np.ndarray = _field(_array("n_obs"))
    u: np.ndarray = _field(_array("n_inputs"))
    x_true: np.ndarray | None = _field(_array("n_state", optional=True), default=None)

    SCHEMA: ClassVar[str] = "measurement"


@_codec
@dataclass(frozen=True, eq=False)
class Proposal(_MessageBase):
    """Agent i -> coordinator: U_i^{p*} (m_i, Nu) [V] for iteration p (1..) of step k, its cost,
    the QP status and solver iterations and the solve time [s], with the
    data of the subspace combination (docs/design.md section 6): ``grad`` (m_i, Nu) the own-block
    gradient ∇_i Φ_i at the accepted U^{p−1}, ``gd`` (m_i, m, Nu) the products G_{:,j} d_j of its
    direction d_i = U_i* − U_i^{p−1} restricted to each own actuator j (global rows), and
    ``cost_accepted`` Φ_i(U^{p−1}); ``grad`` None: no such data (the coordinator then combines
    that iteration by eq. 34); ``gd`` None with ``grad``: the coordinator holds the shared G and
    forms the products itself (the coarse correction's runs: the message does not grow with
    the reflector). ``gshift`` (m, Nu), at p = 1 only: G_{:,i} δ_i for
    δ_i = U_i(t_{k−1}) − U_i^0, the previous step's trajectory before the warm start's shift.
    ``ext`` (m, Nu): the best response of agent i's extended block (its own actuators and the
    others most coupled to them) minus U^{p−1} on its rows, zero elsewhere, ``gext`` = G ext
    (None: formed by the coordinator); ``ext`` None: no extended block."""

    agent_id: int = _field(_AGENT_ID)
    k: int = _field(_STEP)
    p: int = _field(_iteration(1))
    U: np.ndarray = _field(_array("own", "n_moves"))
    cost: float = _field(_REAL)
    status: str = _field(_STATUS)
    solver_iterations: int = _field(_count(MAX_SOLVER_ITERATIONS))
    solve_time_s: float = _field(_TIME)
    grad: np.ndarray | None = _field(_array("own", "n_moves", optional=True), default=None)
    gd: np.ndarray | None = _field(_array("own", "n_inputs", "n_moves", optional=True),
                                   default=None)
    cost_accepted: float = _field(_REAL, default=0.0)
    gshift: np.ndarray | None = _field(_array("n_inputs", "n_moves", optional=True),
                                       default=None)
    ext: np.ndarray | None = _field(_rows_array("n_inputs", "n_moves"), default=None)
    gext: np.ndarray | None = _field(_array("n_inputs", "n_moves", optional=True),
                                     default=None)

    SCHEMA: ClassVar[str] = "proposal"

    def _check_together(self) -> None:
        grad, gd, gshift, ext, gext = self.grad, self.gd, self.gshift, self.ext, self.gext
        if gext is not None and ext is None:
            raise MessageError("value", "gext needs ext")
        if grad is None:
            if gd is not None or gshift is not None or ext is not None:
                raise MessageError("value", "gd, gshift and ext need grad")
            return
        if gd is None and (gshift is not None or gext is not None):
            raise MessageError("value", "gshift and gext need gd")
        u = self.U.shape
        if grad.shape != u:
            raise MessageError("shape", f"grad has shape {grad.shape}, U {u}")
        if gd is not None and (gd.shape[0] != u[0] or gd.shape[2] != u[1]):
            raise MessageError("shape", f"gd has shape {gd.shape}, U {u}")
        wide = [(n, a) for n, a in (("gshift", gshift), ("ext", ext), ("gext", gext))
                if a is not None]
        full = gd.shape[1:] if gd is not None else (wide[0][1].shape if wide else None)
        for name, a in wide:
            if a.shape != full or a.shape[1] != u[1]:
                raise MessageError("shape", f"{name} has shape {a.shape}, U {u}")


@_codec
@dataclass(frozen=True, eq=False)
class Estimate(_MessageBase):
    """Agent i -> agents: its filter's state after step k's measurement, ``xi`` = (z, d,
    u_prev, h) flattened, h the steps of its fast gain left (docs/design.md section 7), for an
    agent that (re)joined after step 0 (with the same model its filter then continues with the
    same numbers and gains)."""

    agent_id: int = _field(_AGENT_ID)
    k: int = _field(_STEP)
    xi: np.ndarray = _field(_array("n_estimate"))

    SCHEMA: ClassVar[str] = "estimate"


@_codec
@dataclass(frozen=True, eq=False)
class Slice(_MessageBase):
    """Agent i -> agents: its rows ``t`` of the agents' shared prior for step k
    (controllers/state_slices.py, docs/design.md section 7), computed when step k − 1 ended
    for the command it expects; every receiver checks them against its own state before use."""

    agent_id: int = _field(_AGENT_ID)
    k: int = _field(_STEP)
    t: np.ndarray = _field(_array("n_slice"))

    SCHEMA: ClassVar[str] = "slice"


@_codec
@dataclass(frozen=True, eq=False)
class Slices(_MessageBase):
    """Coordinator -> agents: the slices of step k it received (``have`` (S,), agent order), the
    rows of the others zero in ``t`` (n_t,): one message per agent and step instead of S − 1
    (controllers/state_slices.py). The coordinator cannot check them; every receiver does."""

    k: int = _field(_STEP)
    have: np.ndarray = _field(_array("n_agents", dtype=B1))
    t: np.ndarray = _field(_array("n_prior"))

    SCHEMA: ClassVar[str] = "slices"


@_codec
@dataclass(frozen=True, eq=False)
class Accepted(_MessageBase):
    """Coordinator -> agents: accepted U^p (m, Nu) [V], live mask (S,), done flag.
    p = 0 is the start of step k (the warm start U^0); agents answer with proposals p + 1.
    ``GU`` (m, Nu), optional: the shared Hessian's product G U^p over the flattened moves (a
    coordinator that holds G sends it with an iteration; the agents check it before use)."""

    k: int = _field(_STEP)
    p: int = _field(_iteration(0))
    U: np.ndarray = _field(_array("n_inputs", "n_moves"))
    live: np.ndarray = _field(_array("n_agents", dtype=B1))
    done: bool = _field(_FLAG)
    GU: np.ndarray | None = _field(_array("n_inputs", "n_moves", optional=True), default=None)

    SCHEMA: ClassVar[str] = "accepted"


@_codec
@dataclass(frozen=True, eq=False)
class Command(_MessageBase):
    """Coordinator -> plant: u (m,) [V] for step k, the iterations used (0..) and whether
    the iteration converged (the combination rule's stop test held before p_max)."""

    k: int = _field(_STEP)
    u: np.ndarray = _field(_array("n_inputs"))
    iterations: int = _field(_iteration(0))
    converged: bool = _field(_FLAG)

    SCHEMA: ClassVar[str] = "command"


@_codec
@dataclass(frozen=True, eq=False)
class Telemetry(_MessageBase):
    """All -> monitor: kind "iteration" | "step" | "event", step k, bounded data map."""

    kind: str = _field(_TELEMETRY_KIND)
    k: int = _field(_STEP)
    data: dict[str, Any] = _field(_TELEMETRY_DATA)

    SCHEMA: ClassVar[str] = "telemetry"


AnyMessage = Union[Measurement, Proposal, Estimate, Slice, Slices, Accepted, Command, Telemetry]
MESSAGE_TYPES: tuple[type, ...] = (Measurement, Proposal, Estimate, Slice, Slices, Accepted,
                                   Command, Telemetry)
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
    if not m.keys() >= cls._KEYS:
        missing = next(f for f in cls.FIELDS if f not in m)
        raise MessageError("missing-field", f"{schema}.{missing}")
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
