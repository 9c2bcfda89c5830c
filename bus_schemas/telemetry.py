"""Telemetry records (docs/design.md section 9): the data of every ``Telemetry(kind, k, data)``
the run publishes, one dataclass per record kind, defined here and nowhere else.

| record                 | kind        | role key      | data (wire keys, in this order)                    |
| ---------------------- | ----------- | ------------- | -------------------------------------------------- |
| `PlantStep`            | "step"      | "plant"       | rms_m [m], finished, max_abs_m [m], steps          |
| `CoordinatorStep`      | "step"      | "coordinator" | iterations, converged, step_ms, rho_max, live      |
|                        |             |               | (S,) 0/1, late [ids], u_min, u_max [V],            |
|                        |             |               | t_measurement_s, t_command_s [s, its clock]        |
| `CoordinatorIteration` | "iteration" | "coordinator" | p, rho_max, cost {"i": Φ_i}, solve_ms {"i": ms},   |
|                        |             |               | iteration_ms, then the rule's ``stats``            |
| events (`EVENTS`)      | "event"     | plant's only  | event (the name), then the event's fields          |

Events: the coordinator's (`AgentEvent`: agent, k its step or -1 before step 0, in_step,
wall_s [s, time.time()]) are agent-alive, agent-dead, agent-late, agent-answered and
agent-missing-at-start; the plant's are coordinator-lost (k, policy), coordinator-back (k),
not-ready (never_joined) and started-without-agents (agents). `KILLED` is the launcher's
record of a kill drill in telemetry.jsonl, never on the bus.

- ``to_data()``: the Telemetry data map exactly as on the wire (msgpack keeps key order); a
  field that is None is left out (emitters set every field; a reader accepts records without
  the fields it does not need).
- ``to_message(k)``: the Telemetry of step k. ``to_record(...)``: the dict a node keeps
  (``coord.records``: kind, k, then the data without role; ``coord.events`` /
  ``plant.events``: the data without role), which the run summary and telemetry.jsonl read.
- `parse(msg, max_agents)`: the typed record of a decoded Telemetry, each field checked by
  the check named beside it; an event name not defined here is an `UnknownEvent` (shown, not
  rejected); another role's or kind's figures are None. A field missing or of the wrong
  type or range raises ``MessageError(kind)`` with the kinds of ``messages.KINDS``.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from functools import partial
from typing import Any, ClassVar

from bus_schemas.keys import ROLE_COORDINATOR, ROLE_PLANT
from bus_schemas.messages import MAX_AGENTS, MAX_ITERATION, MAX_STEP, MessageError, Telemetry

STEP, ITERATION, EVENT = "step", "iteration", "event"     # Telemetry.kind of each record
KILLED = "killed"   # launcher/zenoh_run.py's kill drills in telemetry.jsonl (not on the bus)


# ------------------------------------------------------------------------- field checks
# Each reads field ``name`` of a data map and returns its value (or the default when it is
# absent and not required), raising MessageError(kind, detail) when it is not what it must be.

def _present(data: Mapping, name: str, required: bool) -> bool:
    if name in data:
        return True
    if required:
        raise MessageError("missing-field", f"telemetry data has no {name!r}")
    return False


def require(data: Mapping, name: str) -> Any:
    """``data[name]``, or MessageError("missing-field")."""
    _present(data, name, True)
    return data[name]


def _number(data: Mapping, name: str, max_agents: int, *, minimum: float | None = None,
            required: bool = True) -> float | None:
    if not _present(data, name, required):
        return None
    v = data[name]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError("type", f"telemetry {name} must be a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise MessageError("non-finite", f"telemetry {name} = {f}")
    if minimum is not None and f < minimum:
        raise MessageError("value", f"telemetry {name} = {f} < {minimum}")
    return f


def _integer(data: Mapping, name: str, max_agents: int, *, minimum: int, maximum: int,
             required: bool = True) -> int | None:
    if not _present(data, name, required):
        return None
    v = data[name]
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError("type", f"telemetry {name} must be an int, got {type(v).__name__}")
    if not minimum <= v <= maximum:
        raise MessageError("value", f"telemetry {name} = {v} outside {minimum}..{maximum}")
    return v


def _flag(data: Mapping, name: str, max_agents: int, *, required: bool = True,
          default: bool | None = None) -> bool | None:
    if not _present(data, name, required):
        return default
    v = data[name]
    if not isinstance(v, bool):
        raise MessageError("type", f"telemetry {name} must be a bool, got {type(v).__name__}")
    return v


def _text(data: Mapping, name: str, max_agents: int) -> str | None:
    if not _present(data, name, False):
        return None
    v = data[name]
    if not isinstance(v, str):
        raise MessageError("type", f"telemetry {name} must be a str, got {type(v).__name__}")
    return v


def agent_id(v: Any, max_agents: int, what: str) -> int:
    """``v`` as an agent id 1..max_agents, or MessageError("type" / "id-range")."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError("type", f"telemetry {what}: agent id must be an int, "
                                   f"got {type(v).__name__}")
    if not 1 <= v <= max_agents:
        raise MessageError("id-range", f"telemetry {what}: agent id {v} outside 1..{max_agents}")
    return v


def _agent(data: Mapping, name: str, max_agents: int) -> int:
    return agent_id(require(data, name), max_agents, name)


def _live_mask(data: Mapping, name: str, max_agents: int) -> list[int]:
    v = require(data, name)
    if not isinstance(v, list):
        raise MessageError("type", f"telemetry {name} must be a list, got {type(v).__name__}")
    if len(v) > max_agents:
        raise MessageError("id-range", f"telemetry {name} has {len(v)} entries "
                                       f"(more than {max_agents} agents)")
    if any(isinstance(x, bool) or x not in (0, 1) for x in v):
        raise MessageError("value", f"telemetry {name} entries must be 0 or 1")
    return v


def _id_list(data: Mapping, name: str, max_agents: int) -> list[int]:
    if not _present(data, name, False):
        return []
    v = data[name]
    if not isinstance(v, list):
        raise MessageError("type", f"telemetry {name} must be a list, got {type(v).__name__}")
    return [agent_id(x, max_agents, name) for x in v]


def _per_agent(data: Mapping, name: str, max_agents: int, *,
               minimum: float | None = None) -> dict[str, float]:
    """A map {"i": number} of agent ids 1..max_agents (decimal keys, as the coordinator sends)."""
    if not _present(data, name, False):
        return {}
    v = data[name]
    if not isinstance(v, Mapping):
        raise MessageError("type", f"telemetry {name} must be a map, got {type(v).__name__}")
    out: dict[str, float] = {}
    for key in v:
        if not key.isascii() or not key.isdigit() or len(key) > 6:
            raise MessageError("id-range", f"telemetry {name}: key {key[:16]!r} is not an agent id")
        agent_id(int(key), max_agents, name)
        out[key] = _number(v, key, max_agents, minimum=minimum)
    return out


Check = Callable[[Mapping, str, int], Any]   # (data, field name, max_agents) -> value

NONNEGATIVE = partial(_number, minimum=0.0)
OPTIONAL_NUMBER = partial(_number, required=False)
OPTIONAL_NONNEGATIVE = partial(_number, minimum=0.0, required=False)
STEP_OR_BEFORE = partial(_integer, minimum=-1, maximum=MAX_STEP - 1, required=False)
OPTIONAL_FLAG = partial(_flag, required=False)


def _wire(check: Check, **kw):
    """A field that is a key of the data map, read back by ``check``."""
    return field(metadata={"check": check}, **kw)


# ------------------------------------------------------------------------------ records

class Record:
    """What every telemetry record has: its Telemetry ``kind``, the ``role`` key its data
    carries (None: none), and its wire fields (the dataclass fields made with `_wire`)."""

    __slots__ = ()
    kind: ClassVar[str]
    role: ClassVar[str | None] = None
    _wire_names: ClassVar[tuple[str, ...]] = ()

    def _fields(self) -> dict:
        out = {}
        for name in self._wire_names:
            v = getattr(self, name)
            if v is not None:
                out[name] = v
        return out

    def to_data(self) -> dict:
        """The Telemetry data map, exactly as on the wire."""
        own = self._fields()
        return own if self.role is None else {"role": self.role, **own}

    def to_message(self, k: int) -> Telemetry:
        """The Telemetry of step ``k``."""
        return Telemetry(kind=self.kind, k=k, data=self.to_data())

    @classmethod
    def from_data(cls, data: Mapping, max_agents: int = MAX_AGENTS):
        """The record of a decoded data map, each wire field read by its check."""
        return cls(**cls._checked(data, max_agents))

    @classmethod
    def _checked(cls, data: Mapping, max_agents: int) -> dict:
        return {f.name: f.metadata["check"](data, f.name, max_agents)
                for f in fields(cls) if "check" in f.metadata}


def _record(cls):
    """A record class: a dataclass (keyword fields, slots; not frozen, which would make the
    records of the coordinator's iterations twice as slow to build) that knows its wire
    fields."""
    cls = dataclass(slots=True, kw_only=True)(cls)
    cls._wire_names = tuple(f.name for f in fields(cls) if "check" in f.metadata)
    return cls


class StepRecord(Record):
    """A record kept in ``coord.records``: ``to_record(k)`` is kind, k, then the data."""

    __slots__ = ()

    def to_record(self, k: int) -> dict:
        return {"kind": self.kind, "k": int(k), **self._fields()}


@_record
class PlantStep(Record):
    """The plant after step k: the true RMS residual and max |residual| at the observation
    points [m], whether it was the run's last step, the run's step total, and the RMS of its
    step 0 (what a monitor that joins mid-run measures the reduction from) [m]."""

    kind = STEP
    role = ROLE_PLANT
    rms_m: float = _wire(NONNEGATIVE)
    finished: bool = _wire(partial(_flag, required=False, default=False))
    max_abs_m: float | None = _wire(OPTIONAL_NONNEGATIVE, default=None)
    steps: int | None = _wire(partial(_integer, minimum=1, maximum=10**9, required=False),
                              default=None)
    rms_initial_m: float | None = _wire(OPTIONAL_NONNEGATIVE, default=None)


@_record
class CoordinatorStep(StepRecord):
    """Step k at the coordinator: the iterations used, whether they converged, the time from
    measurement to command [ms], the last ρ_max, the live mask (S,) 0/1 and the agents late
    in the step, the command's range [V], and when the measurement and the command were
    handled [s, the coordinator's clock]."""

    kind = STEP
    role = ROLE_COORDINATOR
    iterations: int = _wire(partial(_integer, minimum=0, maximum=MAX_ITERATION))
    converged: bool = _wire(_flag)
    step_ms: float = _wire(NONNEGATIVE)
    rho_max: float = _wire(NONNEGATIVE)
    live: list[int] = _wire(_live_mask)
    late: list[int] = _wire(_id_list)
    u_min: float | None = _wire(OPTIONAL_NUMBER, default=None)
    u_max: float | None = _wire(OPTIONAL_NUMBER, default=None)
    t_measurement_s: float | None = _wire(OPTIONAL_NUMBER, default=None)
    t_command_s: float | None = _wire(OPTIONAL_NUMBER, default=None)


@_record
class CoordinatorIteration(StepRecord):
    """Iteration p of step k: ρ_max, each agent's cost Φ_i and solve time [ms] (keys "i"),
    the iteration's time [ms], and the combination rule's own numbers (``Combiner.stats``,
    added last under their own keys)."""

    kind = ITERATION
    role = ROLE_COORDINATOR
    p: int = _wire(partial(_integer, minimum=1, maximum=MAX_ITERATION))
    rho_max: float = _wire(NONNEGATIVE)
    cost: dict[str, float] = _wire(_per_agent)
    solve_ms: dict[str, float] = _wire(partial(_per_agent, minimum=0.0))
    iteration_ms: float | None = _wire(OPTIONAL_NONNEGATIVE, default=None)
    stats: dict = field(default_factory=dict)

    def _fields(self) -> dict:
        return {**Record._fields(self), **self.stats}

    @classmethod
    def from_data(cls, data: Mapping, max_agents: int = MAX_AGENTS):
        stats = {k: v for k, v in data.items() if k != "role" and k not in cls._wire_names}
        return cls(**cls._checked(data, max_agents), stats=stats)


# ------------------------------------------------------------------------------- events

class Event(Record):
    """An event: its ``name`` is the data's first key, "event"; ``describe()`` says it in a
    few words (the monitor's events line). ``to_record()``: the data without role."""

    __slots__ = ()
    kind = EVENT
    name: ClassVar[str]

    def _fields(self) -> dict:
        return {"event": self.name, **Record._fields(self)}

    def to_record(self) -> dict:
        return self._fields()

    def describe(self) -> str:
        raise NotImplementedError


@_record
class AgentEvent(Event):
    """The coordinator's news of agent ``agent``: k its step (-1 before step 0), whether it
    came within a step (between steps it takes effect at the next one), wall time [s]."""

    agent: int = _wire(_agent)
    k: int | None = _wire(STEP_OR_BEFORE, default=None)
    in_step: bool | None = _wire(OPTIONAL_FLAG, default=None)
    wall_s: float | None = _wire(OPTIONAL_NUMBER, default=None)

    what: ClassVar[str]

    def describe(self) -> str:
        return f"agent {self.agent} {self.what}"


@_record
class AgentAlive(AgentEvent):
    """Its liveliness token (re)appeared: once the run is under way, probed from the next step
    (never waited for) and live from the step after its first answer."""
    name = "agent-alive"
    what = "back"


@_record
class AgentDead(AgentEvent):
    """Its token disappeared: dropped for the rest of the step (failure policy)."""
    name = "agent-dead"
    what = "dead"


@_record
class AgentLate(AgentEvent):
    """It missed the iteration deadline: dropped for the step, then suspended (probed)."""
    name = "agent-late"
    what = "late"


@_record
class AgentAnswered(AgentEvent):
    """A suspended or rejoining agent answered the probe: live from the next step."""
    name = "agent-answered"
    what = "answers again"


@_record
class AgentRefused(AgentEvent):
    """Its proposal held numbers its model cannot produce or claims that do not check out
    (coordinator/admission.py, ``why``): failed for the rest of the run, like a dead agent."""
    name = "agent-refused"
    what = "refused: failed"
    why: str | None = _wire(_text, default=None)

    def describe(self) -> str:
        return f"agent {self.agent} {self.what}" + (f" ({self.why})" if self.why else "")


@_record
class AgentMissingAtStart(AgentEvent):
    """The ready timeout passed without its token: the run starts without it (or not)."""
    name = "agent-missing-at-start"
    what = "missing at the start"


@_record
class CoordinatorLost(Event):
    """The plant lost the coordinator's token at its step k and applies ``policy``
    (hold / ramp) until it is back or the run ends."""

    name = "coordinator-lost"
    role = ROLE_PLANT
    k: int | None = _wire(STEP_OR_BEFORE, default=None)
    policy: str | None = _wire(_text, default=None)

    def describe(self) -> str:
        return "coordinator lost" + (f" (plant: {self.policy})" if self.policy else "")


@_record
class CoordinatorBack(Event):
    """The coordinator's token is back at the plant's step k: its commands apply again."""

    name = "coordinator-back"
    role = ROLE_PLANT
    k: int | None = _wire(STEP_OR_BEFORE, default=None)

    def describe(self) -> str:
        return "coordinator back"


@_record
class NotReady(Event):
    """The plant never started: ``never_joined`` names the roles it did not see in time."""

    name = "not-ready"
    role = ROLE_PLANT
    never_joined: str | None = _wire(_text, default=None)

    def describe(self) -> str:
        return "plant not started" + (f": {self.never_joined} never joined"
                                      if self.never_joined else "")


@_record
class StartedWithoutAgents(Event):
    """The plant followed the coordinator and started without these agents."""

    name = "started-without-agents"
    role = ROLE_PLANT
    agents: list[int] = _wire(_id_list)

    def describe(self) -> str:
        return "plant started without agent " + ", ".join(map(str, self.agents))


@dataclass(slots=True)
class UnknownEvent(Event):
    """An event of a name not defined here (another tool's, a newer version's): shown by its
    name, never rejected."""

    event: str
    data: Mapping = field(default_factory=dict)

    def to_data(self) -> dict:
        return dict(self.data)

    def to_record(self) -> dict:
        return {k: v for k, v in self.data.items() if k != "role"}

    def describe(self) -> str:
        return self.event[:40]


EVENTS: dict[str, type[Event]] = {cls.name: cls for cls in (
    AgentAlive, AgentDead, AgentLate, AgentAnswered, AgentRefused, AgentMissingAtStart,
    CoordinatorLost, CoordinatorBack, NotReady, StartedWithoutAgents)}
RECORDS: dict[tuple[str, str], type[Record]] = {
    (cls.role, cls.kind): cls for cls in (PlantStep, CoordinatorStep, CoordinatorIteration)}


def parse(msg: Telemetry, max_agents: int = MAX_AGENTS) -> Record | None:
    """The record in ``msg`` (see the module docstring); None for another role's or kind's."""
    data = msg.data
    if msg.kind == EVENT:
        name = require(data, "event")
        if not isinstance(name, str):
            raise MessageError("type", f"telemetry event must be a str, got {type(name).__name__}")
        cls = EVENTS.get(name)
        return UnknownEvent(name, data) if cls is None else cls.from_data(data, max_agents)
    role = require(data, "role")
    if not isinstance(role, str):
        raise MessageError("type", f"telemetry role must be a str, got {type(role).__name__}")
    cls = RECORDS.get((role, msg.kind))
    return None if cls is None else cls.from_data(data, max_agents)
