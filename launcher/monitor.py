"""The live monitor of a run: ``python launch.py monitor`` (docs/design.md sections 9-10).

- ``MonitorState``: a pure fold (no bus, no clock of its own: every update takes ``now``, a
  monotonic time in seconds) of the ``<ns>/telemetry`` messages and the ``<ns>/alive/**``
  liveliness events into the rows of the table: step, iterations, ρ, true RMS residual [m],
  step time [ms], steps per second, plant / coordinator presence, per-agent state
  (live / late / dead, or exited at the run's end) with its last solve time [ms] and cost,
  rejected and ignored messages, missed plant step records (telemetry is sent droppable, so
  a busy bus may lose some), and the latest events.
- ``render(state, now)``: the table as a rich renderable (rich tables; no escape codes).
- ``follow(transport, state, ...)``: feeds a transport's inbox into a state, refreshing a rich
  ``Live`` display a few times per second.
- ``monitor(args)``: the CLI handler. It opens the process bus from the bus options,
  subscribes, then declares its own token ``<ns>/alive/monitor/<pid>`` (so a tool or test
  knows it is listening), and shows a live table (on a terminal) until Ctrl-C / SIGTERM;
  ``--duration S`` stops after S s, ``--once`` gathers for 1 s (or S) without a live display;
  the final table is printed in every case. Exit code 0, or 2 for bad options.

What the run publishes (coordinator/node.py, plant/node.py) is the records of
bus_schemas/telemetry.py, one ``Telemetry(kind, k, data)`` each: the plant's and the
coordinator's step records, the coordinator's iteration records, and every event kind of
``telemetry.EVENTS`` (each shown in the events line as its ``describe()`` says; an event of
another name by its name). ``telemetry.parse`` reads and checks them.

Hostile input is expected: a payload that does not decode, or whose data lacks a field the
table uses or holds one of the wrong type or range (agent ids outside 1..``max_agents``), is
counted per kind (``RejectCounter``) and dropped; nothing raises out of ``fold``. Stale and
duplicate step / iteration records (an old k, or an old (k, p)) are ignored and counted apart,
except that a plant step that goes back in k after the run finished, or after the plant's
liveliness token came back, starts a new run on the namespace.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from bus_schemas import keys
from bus_schemas.messages import (Limits, MessageError, RejectCounter, StaleFilter, Telemetry)
from bus_schemas.telemetry import (AgentAlive, AgentDead, AgentEvent, AgentLate,
                                   CoordinatorIteration, CoordinatorStep, Event, PlantStep,
                                   parse)
from bus_schemas.transport import LivelinessEvent, Message

AGENT_LIVE = "live"
AGENT_LATE = "late"
AGENT_DEAD = "dead"
AGENT_EXITED = "exited"    # token withdrawn as the run finished (in its last step or after)
AGENT_UNKNOWN = "unknown"  # named by telemetry but no liveliness news of it yet

DEFAULT_MAX_AGENTS = 64            # agent ids accepted: 1..max_agents (the paper has S <= 30)
TELEMETRY_MAX_BYTES = 1024 * 1024  # the run's telemetry is a few hundred bytes per message
RATE_WINDOW_S = 5.0                # steps per second: over the arrivals of the last 5 s
MAX_EVENTS_SHOWN = 6
REFRESH_S = 0.25                   # display refresh period (4 per second)
ONCE_DEFAULT_S = 1.0               # --once without --duration: gather this long, then print

NOT_CONVERGED = "not converged*"
NOT_CONVERGED_NOTE = "* not converged: p_max came before the stop test; the command sent is feasible"


class MonitorArgumentError(ValueError):
    """An invalid monitor option (e.g. a non-positive --duration)."""


# ------------------------------------------------------------------------------- state

@dataclass
class AgentRow:
    """What the monitor knows of agent ``agent`` (1..S).

    token: its liveliness token is present (True), gone (False) or never seen (None), as the
    latest of the monitor's own liveliness events and the coordinator's agent-alive/-dead
    events says; late_k: the last step the coordinator dropped it for missing a deadline;
    in_loop: it was live in the coordinator's last completed step; solve_ms / cost / solve_k:
    its last reported LCP solve time [ms], cost Φ_i and the step they came from; since_k: the
    step at which ``token`` last changed.
    """

    agent: int
    token: bool | None = None
    late_k: int | None = None
    in_loop: bool | None = None
    solve_ms: float | None = None
    cost: float | None = None
    solve_k: int | None = None
    since_k: int | None = None


class MonitorState:
    """Pure fold of telemetry and liveliness into the monitor's rows (see the module docstring).

    ``namespace``: the run's namespace (keys outside it are ignored); ``where``: how the
    monitor reaches the bus, shown while it waits; ``shows``: which run this is (e.g. "pid 12,
    runs/20261221-150000"), at the head of the status line; ``max_agents``: agent ids beyond
    this are rejected (bounds the table whatever a hostile peer sends).
    """

    def __init__(self, namespace: str = keys.DEFAULT_NAMESPACE, *, where: str = "",
                 shows: str = "", max_agents: int = DEFAULT_MAX_AGENTS):
        self.namespace = keys.validate_namespace(namespace)
        if isinstance(max_agents, bool) or not isinstance(max_agents, int) or max_agents < 1:
            raise ValueError(f"max_agents must be a positive int, got {max_agents!r}")
        self.where = where
        self.shows = shows
        self.max_agents = max_agents
        self.limits = Limits.sizes_unknown(TELEMETRY_MAX_BYTES)
        self.rejects = RejectCounter("monitor")
        self._key_telemetry = keys.telemetry(namespace)
        self.plant_token: bool | None = None
        self.coordinator_token: bool | None = None
        self.ignored = 0            # stale/duplicate records, other roles' figures and tokens
        self.received = 0           # telemetry messages accepted
        self.runs = 0               # new runs seen after the first one
        self.version = 0            # bumped by every folded item (redraw only on change)
        self.expected_agents: int | None = None   # S, when the run's launcher says so
        self.startup: str | None = None           # what the run is doing before step 0
        self.startup_since: float | None = None   # ... since this monotonic time
        self._plant_returned = False
        self._reset_run()

    def set_startup(self, text: str | None, now: float, *, steps: int | None = None,
                    agents: int | None = None) -> None:
        """What the run does before its first step (building the model, the offline
        matrices, starting the processes), as its launcher reports it, with the run's step
        total and number of agents when known."""
        if text != self.startup:
            self.startup, self.startup_since = text, now
        if steps is not None:
            self.total_steps = steps
        if agents is not None:
            self.expected_agents = agents
        self.version += 1

    def _reset_run(self) -> None:
        self.fresh = StaleFilter()
        self.agents: dict[int, AgentRow] = {
            i: AgentRow(i, token=row.token) for i, row in getattr(self, "agents", {}).items()}
        self.k: int | None = None               # plant's latest step
        self.total_steps: int | None = None     # K, from the plant's step records
        self.rms_m: float | None = None
        self.rms_initial_m: float | None = None  # RMS of the run's step 0 (or the first seen, k0)
        self.rms_initial_k: int | None = None
        self.finished = False
        self.coord_k: int | None = None         # coordinator's last completed step
        self.iterations: int | None = None
        self.converged: bool | None = None
        self.step_ms: float | None = None
        self.u_range: tuple[float, float] | None = None
        self.iter_k: int | None = None          # last iteration record: step, p, ρ
        self.iter_p: int | None = None
        self.rho_max: float | None = None
        self.n_agents: int | None = None        # S, from the coordinator's live mask
        self.events: deque[str] = deque(maxlen=MAX_EVENTS_SHOWN)
        self._arrivals: deque[tuple[float, int]] = deque()
        self._last_step_at: float | None = None
        self._first_step: tuple[float, int] | None = None
        self.missed_steps = 0                   # plant step records never received (gaps in k)

    # -- input ---------------------------------------------------------------------------------
    def fold(self, item: Message | LivelinessEvent, now: float) -> None:
        """Fold one inbox item at time ``now`` [s]: a Message on the telemetry key or a
        LivelinessEvent. Messages on other keys are skipped (so a session that also carries
        the run's other keys, like the launcher's, can feed every item here)."""
        self.version += 1
        try:
            if isinstance(item, LivelinessEvent):
                self.fold_liveliness(item.key, item.alive, now)
            elif isinstance(item, Message):
                if item.key != self._key_telemetry:  # a shared session's other keys: not ours
                    return
                msg = self.rejects.decode(item.payload, self.limits, Telemetry, key=item.key)
                if msg is not None:
                    self.fold_telemetry(msg, now, key=item.key)
            else:
                self.ignored += 1
        except Exception as e:  # a bug here must not take the display down with it
            self.rejects.reject(MessageError("internal", f"{type(e).__name__}: {e}"),
                                getattr(item, "key", ""))

    def fold_telemetry(self, msg: Telemetry, now: float, key: str = "") -> bool:
        """Fold one decoded Telemetry; returns whether it changed the rows. Data that lacks
        a field its record needs, or holds one of the wrong type or range
        (`bus_schemas.telemetry.parse`), is counted in ``rejects`` and dropped."""
        try:
            rec = parse(msg, self.max_agents)   # bus_schemas/telemetry.py checks each field
            if isinstance(rec, Event):
                return self._on_event(msg.k, rec)
            if isinstance(rec, PlantStep):
                return self._on_plant_step(msg.k, rec, now)
            if isinstance(rec, CoordinatorStep):
                return self._on_coordinator_step(msg.k, rec)
            if isinstance(rec, CoordinatorIteration):
                return self._on_iteration(msg.k, rec)
            self.ignored += 1                   # another role's or kind's figures
            return False
        except MessageError as e:
            self.rejects.reject(e, key or self._key_telemetry)
            return False

    def fold_liveliness(self, key: str, alive: bool, now: float) -> bool:
        """Fold a liveliness token appearing (alive) or disappearing at ``key``. Keys of this
        namespace that are not ``<ns>/alive/<role>/<id>`` are counted as rejected."""
        try:
            role, ident = keys.parse_alive(key)
        except keys.InvalidKey as e:
            self.rejects.reject(MessageError("value", str(e)), key)
            return False
        if key != keys.alive(self.namespace, role, ident):   # another namespace
            self.ignored += 1
            return False
        if role == keys.ROLE_PLANT:
            if alive and self.plant_token is False:
                self._plant_returned = True     # a new plant process: maybe a new run
            self.plant_token = alive
        elif role == keys.ROLE_COORDINATOR:
            self.coordinator_token = alive
        elif role == keys.ROLE_AGENT:
            if not 1 <= ident <= self.max_agents:
                self.rejects.reject(MessageError(
                    "id-range", f"agent token id {ident} outside 1..{self.max_agents}"), key)
                return False
            self._set_token(ident, alive)
        elif role == keys.ROLE_MONITOR:         # this monitor and any other
            return False
        else:                                   # other tools' tokens
            self.ignored += 1
            return False
        return True

    # -- telemetry kinds -------------------------------------------------------------------------
    def _agent(self, i: int) -> AgentRow:
        row = self.agents.get(i)
        if row is None:
            row = self.agents[i] = AgentRow(i)
        return row

    def _set_token(self, i: int, alive: bool) -> None:
        row = self._agent(i)
        if row.token is not alive:
            row.token = alive
            row.since_k = self.k

    def _on_plant_step(self, k: int, rec: PlantStep, now: float) -> bool:
        rms, finished, total = rec.rms_m, rec.finished, rec.steps
        if not self.fresh.is_fresh("plant", k):
            if self.k is not None and k < self.k and (self.finished or self._plant_returned):
                self._reset_run()               # a new run on the same namespace
                self.runs += 1
            else:
                self.ignored += 1
                return False
        self._plant_returned = False
        if self.k is not None and k > self.k + 1:
            self.missed_steps += k - self.k - 1  # telemetry is sent droppable
        self.fresh.accept("plant", k)
        self.received += 1
        if rec.rms_initial_m is not None:          # the run's own step 0, whenever we joined
            self.rms_initial_m, self.rms_initial_k = rec.rms_initial_m, 0
        elif self.rms_initial_m is None:           # an older plant: the first step seen
            self.rms_initial_m, self.rms_initial_k = rms, k
        self.k, self.rms_m, self.finished = k, rms, finished
        if total is not None:
            self.total_steps = total
        self._arrivals.append((now, k))
        self._last_step_at = now
        if self._first_step is None:
            self._first_step = (now, k)
        while self._arrivals and self._arrivals[0][0] < now - RATE_WINDOW_S:
            self._arrivals.popleft()
        return True

    def _on_coordinator_step(self, k: int, rec: CoordinatorStep) -> bool:
        iterations, converged, step_ms = rec.iterations, rec.converged, rec.step_ms
        rho, live, late, u_min, u_max = rec.rho_max, rec.live, rec.late, rec.u_min, rec.u_max
        if not self.fresh.accept(("coordinator", "step"), k):
            self.ignored += 1
            return False
        self.received += 1
        self.coord_k, self.iterations = k, iterations
        self.converged, self.step_ms = converged, step_ms
        if self.iter_k is None or (self.iter_k, self.iter_p or 0) <= (k, iterations):
            self.rho_max = rho
        self.u_range = None if u_min is None or u_max is None else (u_min, u_max)
        self.n_agents = len(live)
        for i, flag in enumerate(live, start=1):
            self._agent(i).in_loop = flag == 1
        for i in late:
            row = self._agent(i)
            row.late_k = k if row.late_k is None else max(row.late_k, k)
        return True

    def _on_iteration(self, k: int, rec: CoordinatorIteration) -> bool:
        p, rho = rec.p, rec.rho_max
        costs = {int(i): c for i, c in rec.cost.items()}
        solve = {int(i): s for i, s in rec.solve_ms.items()}
        if not self.fresh.accept(("coordinator", "iteration"), k, p):
            self.ignored += 1
            return False
        self.received += 1
        self.iter_k, self.iter_p, self.rho_max = k, p, rho
        for i in costs.keys() | solve.keys():
            row = self._agent(i)
            row.cost = costs.get(i, row.cost)
            row.solve_ms = solve.get(i, row.solve_ms)
            row.solve_k = k
            if row.late_k is not None and k > row.late_k:
                row.late_k = None               # answering again after a late step
        return True

    def _on_event(self, k: int, ev: Event) -> bool:
        """An event of step ``k``, as ``ev.describe()`` says it in the events line; an agent
        event also updates its row (alive / dead: the token, late: the late step)."""
        self.received += 1
        step = k
        if isinstance(ev, AgentEvent):
            row = self._agent(ev.agent)
            before_start = ev.k is not None and ev.k < 0
            if isinstance(ev, AgentAlive) and before_start:
                self._set_token(ev.agent, True)  # joining before step 0: startup, not an event
                return True
            # The coordinator's k is its last measurement (-1 before step 0); between steps
            # (in_step false) what it saw takes effect at the next step, and a (re)joining
            # agent's token is shown at the next one: `--restart 1@120` reads "step 120: agent
            # 1 back" (it is live in the iteration from the step after its first answer).
            at = -1 if before_start else k
            step = at + 1 if isinstance(ev, AgentAlive) or ev.in_step is False else at
            if isinstance(ev, AgentLate):
                row.late_k = k if row.late_k is None else max(row.late_k, k)
            elif isinstance(ev, (AgentAlive, AgentDead)):
                self._set_token(ev.agent, isinstance(ev, AgentAlive))
        self.events.append(f"step {step}: {ev.describe()}")
        return True

    # -- output --------------------------------------------------------------------------------
    @property
    def has_data(self) -> bool:
        """Whether any telemetry or any token of the run arrived."""
        return (self.received > 0 or self.plant_token is not None
                or self.coordinator_token is not None or bool(self.agents))

    def agent_state(self, i: int) -> str:
        """live / late / dead / exited / unknown for agent ``i``. Dead wins over late; late
        holds for the step the coordinator dropped the agent in, until it answers in a later
        step; a token withdrawn in the last step of a finished run or after it is "exited"
        (the run's normal end; the last step, since cross-key order is not guaranteed)."""
        row = self.agents.get(i)
        if row is None:
            return AGENT_UNKNOWN
        if row.token is False:
            at_end = (self.finished and self.k is not None and row.since_k is not None
                      and row.since_k >= self.k - 1)
            return AGENT_EXITED if at_end else AGENT_DEAD
        if row.late_k is not None and (self.coord_k is None or row.late_k >= self.coord_k):
            return AGENT_LATE
        if row.token is True:
            return AGENT_LIVE
        return AGENT_UNKNOWN

    def steps_per_second(self, now: float) -> float | None:
        """Plant steps per second over the last ``RATE_WINDOW_S`` seconds before ``now``
        (0 when no step arrived in that window; None before two steps were seen)."""
        if self._last_step_at is None:
            return None
        window = [(t, k) for t, k in self._arrivals if t >= now - RATE_WINDOW_S]
        if not window:
            return 0.0
        (t0, k0), (t1, k1) = window[0], window[-1]
        if len(window) < 2 or t1 <= t0:
            return None
        return (k1 - k0) / (t1 - t0)

    def run_steps_per_second(self) -> float | None:
        """Plant steps per second from the first to the last step seen (None before two)."""
        if self._first_step is None or self._last_step_at is None:
            return None
        (t0, k0), t1 = self._first_step, self._last_step_at
        return None if t1 <= t0 else (self.k - k0) / (t1 - t0)

    def summary_rows(self, now: float) -> list[tuple[str, str]]:
        """The run table as (label, text) rows."""
        def pres(tok: bool | None) -> str:
            return {True: "present", False: "gone", None: "not seen"}[tok]

        step = "—" if self.k is None else f"{self.k}"
        if self.k is not None and self.total_steps is not None:
            step += f" of {self.total_steps}"
        step += " (finished)" if self.finished else ""
        if self.iterations is None:
            iters = "—"
        else:
            iters = (f"{self.iterations} ({'converged' if self.converged else NOT_CONVERGED}"
                     f", step {self.coord_k})")
        if self.iter_k is not None and (self.coord_k is None or self.iter_k > self.coord_k):
            iters += f"; step {self.iter_k}: p = {self.iter_p}"
        rho = "—" if self.rho_max is None else f"{self.rho_max:.3e}"
        if self.rms_m is None:
            rms = "—"
        else:
            rms = f"{self.rms_m * 1e6:.2f} µm"
            if self.rms_initial_m:
                first = (f"initial {self.rms_initial_m * 1e6:.2f} µm" if self.rms_initial_k == 0
                         else f"{self.rms_initial_m * 1e6:.2f} µm at step {self.rms_initial_k}")
                rms += (f" ({first}, "
                        f"reduction {100.0 * (1.0 - self.rms_m / self.rms_initial_m):.1f} %)")
        step_ms = "—" if self.step_ms is None else f"{self.step_ms:.2f} ms"
        if self.finished:
            rate = self.run_steps_per_second()
            rate_text = "—" if rate is None else f"{rate:.1f} (run average)"
        else:
            rate = self.steps_per_second(now)
            rate_text = "—" if rate is None else f"{rate:.1f}"
        volts = ("—" if self.u_range is None
                 else f"{self.u_range[0]:.1f} .. {self.u_range[1]:.1f} V")
        rej = str(self.rejects.total)
        if self.rejects.total:
            per_kind = sorted(self.rejects.counts.items())
            rej += " (" + ", ".join(f"{kind} {n}" for kind, n in per_kind) + ")"
        return [("step", step), ("ETA", self.eta_text(now)), ("iterations", iters),
                ("ρ max", rho), ("RMS residual", rms),
                ("step time", step_ms), ("steps/s", rate_text), ("voltages", volts),
                ("plant", pres(self.plant_token)), ("coordinator", pres(self.coordinator_token)),
                ("rejected messages", rej), ("ignored (stale/other)", str(self.ignored)),
                ("missed plant steps", str(self.missed_steps))]

    def eta(self, now: float) -> float | None:
        """Seconds until the last step at the current rate (None: total or rate unknown)."""
        if self.k is None or self.total_steps is None or self.finished:
            return None
        rate = self.steps_per_second(now)
        if not rate:
            return None
        return max(0.0, (self.total_steps - self.k) / rate)

    def eta_text(self, now: float) -> str:
        if self.finished:
            return "done"
        eta = self.eta(now)
        if eta is None:
            return "—"
        minutes, seconds = divmod(int(round(eta)), 60)
        return f"{minutes} min {seconds:02d} s" if minutes else f"{seconds} s"

    def startup_text(self, now: float) -> str | None:
        """Before the first step: what the run is doing (and since when), and how many
        agents have joined (k of S)."""
        if self.k is not None:
            return None
        parts = []
        if self.startup:
            since = "" if self.startup_since is None else f" ({now - self.startup_since:.0f} s)"
            parts.append(self.startup + since)
        expected = self.expected_agents or self.n_agents
        joined = sum(1 for r in self.agents.values() if r.token)
        if expected and (joined or self.startup):
            parts.append(f"agents joined {joined} of {expected}")
        return "starting: " + "; ".join(parts) if parts else None

    def agent_rows(self) -> list[tuple[str, ...]]:
        """One row per agent 1..max(S, known ids): id, state, in loop, solve [ms], cost, since."""
        top = max([self.n_agents or self.expected_agents or 0, *self.agents])
        rows = []
        for i in range(1, top + 1):
            row = self.agents.get(i) or AgentRow(i)
            solve = "—" if row.solve_ms is None else f"{row.solve_ms:.3f}"
            cost = "—" if row.cost is None else f"{row.cost:.4g}"
            loop = {True: "yes", False: "no", None: "—"}[row.in_loop]
            since = "—" if row.since_k is None else str(row.since_k)
            rows.append((str(i), self.agent_state(i), loop, solve, cost, since))
        return rows

    def status_line(self) -> str:
        """One line: which run (``shows``, else the namespace), then waiting for it (and
        where), or its state."""
        head = self.shows or f"namespace {self.namespace!r}"
        if not self.has_data and self.startup:
            return f"{head}: run starting" + (f" ({self.where})" if self.where else "")
        if not self.has_data:
            return (f"{self.shows}: waiting for the run" if self.shows
                    else f"waiting for a run on namespace {self.namespace!r}") + (
                f" ({self.where})" if self.where else "")
        if self.received == 0:
            return f"{head}: processes present, waiting for telemetry"
        state = f"finished at step {self.k}" if self.finished else "in progress"
        return f"{head}: run {state}"


# ------------------------------------------------------------------------------ render

_STATE_STYLE = {AGENT_LIVE: "green", AGENT_LATE: "yellow", AGENT_DEAD: "bold red",
                AGENT_EXITED: "dim", AGENT_UNKNOWN: "dim"}


def render(state: MonitorState, now: float | None = None, *, width: int | None = None,
           height: int | None = None):
    """The monitor's display for ``state`` at ``now`` (default: time.monotonic()), as a rich
    Group: a status line, the run figures, one row per agent, the latest events (always) and
    the footnote of "not converged". With a terminal ``height`` (and ``width``) the compact
    layout that fits it (`render_compact`); without, the full tables (a final printout)."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    now = time.monotonic() if now is None else now
    if height is not None:
        return render_compact(state, now, width or 80, height)
    parts: list = [Text(state.status_line(), style="bold")]
    startup = state.startup_text(now)
    if startup:
        parts.append(Text(startup))
    if not state.has_data:
        if state.rejects.total:
            parts.append(Text(f"rejected messages: {state.rejects.total}"))
        return Group(*parts)
    run = Table(title="run", show_header=False, title_justify="left")
    run.add_column("", style="cyan", no_wrap=True)
    run.add_column("")
    rows = state.summary_rows(now)
    for label, text in rows:
        run.add_row(label, text)
    parts.append(run)
    agent_rows = state.agent_rows()
    if agent_rows:
        agents = Table(title="agents", title_justify="left")
        for name, justify in zip(AGENT_COLUMNS, ("right", "left", "left", "right", "right",
                                                 "right")):
            agents.add_column(name, justify=justify, no_wrap=True)
        for r in agent_rows:
            agents.add_row(r[0], Text(r[1], style=_STATE_STYLE[r[1]]), *r[2:])
        parts.append(agents)
    parts.append(Text(events_line(state), style="dim"))
    if any(NOT_CONVERGED in text for _, text in rows):
        parts.append(Text(NOT_CONVERGED_NOTE, style="dim"))
    return Group(*parts)


AGENT_COLUMNS = ("agent", "state", "in loop", "solve ms", "cost", "since k")
_AGENT_WIDTHS = (5, 8, 8, 9, 10, 8)


def events_line(state: MonitorState) -> str:
    return "events: " + ("; ".join(state.events) if state.events else "none")


def render_compact(state: MonitorState, now: float, width: int, height: int):
    """The live view in ``width`` × ``height`` cells: every line cut to the width; the run
    figures in four lines; one line per agent when they fit, else several agents per line
    (id, state, solve ms; for many, id and state); the events line and the footnote always
    there. Fits 80 × 24 with the paper's 6 agents, and with 24."""
    from rich.console import Group
    from rich.text import Text

    def line(text, style=""):
        t = text if isinstance(text, Text) else Text(text, style=style)
        t.truncate(width, overflow="ellipsis")
        t.no_wrap = True
        return t

    top = [line(state.status_line(), "bold")]
    startup = state.startup_text(now)
    if startup:
        top.append(line(startup))
    bottom = []
    if state.has_data:
        r = dict(state.summary_rows(now))
        top += [line(f"step {r['step']}   ETA {r['ETA']}   {r['steps/s']} steps/s   "
                     f"step time {r['step time']}"),
                line(f"RMS residual {r['RMS residual']}"),
                line(f"iterations {r['iterations']}   ρ max {r['ρ max']}   "
                     f"voltages {r['voltages']}"),
                line(f"plant {r['plant']}   coordinator {r['coordinator']}   rejected "
                     f"{r['rejected messages']}   ignored {r['ignored (stale/other)']}   "
                     f"missed steps {r['missed plant steps']}")]
        bottom.append(line(events_line(state), "dim"))
        if NOT_CONVERGED in r["iterations"]:
            bottom.append(line(NOT_CONVERGED_NOTE, "dim"))
    elif state.rejects.total:
        top.append(line(f"rejected messages: {state.rejects.total}"))
    rows = state.agent_rows() if state.has_data else []
    room = max(1, height - 1 - len(top) - len(bottom) - 1)   # 1: Live's cursor line
    body = []
    if rows:
        counts: dict[str, int] = {}
        for row in rows:
            counts[row[1]] = counts.get(row[1], 0) + 1
        body.append(line("agents: " + ", ".join(f"{n} {st}" for st, n in counts.items())
                         + f" (of {len(rows)})", "bold"))
        if len(rows) <= room - 1:               # one line per agent, every column
            head = Text()
            for name, w in zip(AGENT_COLUMNS, _AGENT_WIDTHS):
                head.append(name.rjust(w) if name != "state" and name != "in loop"
                            else " " + name.ljust(w - 1))
            body.append(line(head, "cyan"))
            for row in rows:
                t = Text(row[0].rjust(_AGENT_WIDTHS[0]))
                t.append(" " + row[1].ljust(_AGENT_WIDTHS[1] - 1), _STATE_STYLE[row[1]])
                t.append(" " + row[2].ljust(_AGENT_WIDTHS[2] - 1))
                for cell, w in zip(row[3:], _AGENT_WIDTHS[3:]):
                    t.append(cell.rjust(w))
                body.append(line(t))
        else:                                   # several agents per line
            lines_left = max(1, room - 1)
            wide = 22
            per_line = max(1, width // wide)
            if math.ceil(len(rows) / per_line) > lines_left:
                wide, per_line = 12, max(1, width // 12)
            grid = []
            for start in range(0, len(rows), per_line):
                t = Text()
                for row in rows[start:start + per_line]:
                    t.append(row[0].rjust(4) + " ")
                    t.append(row[1].ljust(7), _STATE_STYLE[row[1]])
                    if wide > 12:
                        t.append(row[3].rjust(8) + "ms" if row[3] != "—" else " " * 10)
                    t.append(" ")
                grid.append(line(t))
            if len(grid) > lines_left:
                hidden = len(grid) - (lines_left - 1)
                grid = grid[:lines_left - 1] + [line(f"(+{hidden} lines of agents: a taller "
                                                     "terminal shows them)", "dim")]
            body += grid
    return Group(*top, *body, *bottom)


# --------------------------------------------------------------------------------- CLI

def follow(transport, state: MonitorState, *, duration: float | None = None,
           on_refresh=None, clock=time.monotonic) -> MonitorState:
    """Fold ``transport``'s inbox into ``state`` until ``duration`` seconds have passed (None:
    until KeyboardInterrupt, which propagates), calling ``on_refresh()`` every ``REFRESH_S``.
    The transport must already subscribe to the telemetry and watch the liveliness keys.
    A refresh with nothing new since the last one is skipped, but at least one a second is
    made (the steps/s figure ages)."""
    end = None if duration is None else clock() + duration
    next_refresh = clock()
    shown, shown_at = None, -math.inf
    while True:
        now = clock()
        if end is not None and now >= end:
            return state
        if on_refresh is not None and now >= next_refresh:
            if state.version != shown or now - shown_at >= 1.0:
                on_refresh()
                shown, shown_at = state.version, now
            next_refresh = now + REFRESH_S
        wait = next_refresh - now if on_refresh is not None else REFRESH_S
        if end is not None:
            wait = min(wait, end - now)
        item = transport.receive(timeout=max(wait, 1e-3))
        while item is not None:
            state.fold(item, clock())
            if clock() >= next_refresh:         # a flood must not freeze the display
                break
            item = transport.receive(timeout=0.0)


def _check_duration(duration: float | None) -> float | None:
    if duration is not None and not (math.isfinite(duration) and duration > 0.0):
        raise MonitorArgumentError(f"--duration must be a positive number of seconds, "
                                   f"got {duration}")
    return duration


def no_run_text(namespace: str | None) -> str:
    from launcher.local_runs import runs_dir
    from launcher.prog import INVOCATION

    ns = "" if namespace is None else f" on namespace {namespace!r}"
    return (f"no run{ns} on this machine (none recorded in {runs_dir()}): start one with "
            f"`{INVOCATION} run` (in another terminal), or attach to a run elsewhere with "
            "`monitor --connect tcp/HOST:PORT` (that run started with --listen tcp/0.0.0.0:PORT)")


def _find_local_run(namespace, until, show, want: str | None = None):
    """The local run to show (launcher/local_runs.py `choose_run`) once its bus endpoint is
    up: (record, why), or (None, why) with why the reason there is none (``runs`` in it: the
    runs to choose from with --run). A chosen run that is still starting is waited for (its
    start-up is bounded by its launcher; the record goes when the launcher does); with no run
    at all it waits until ``until`` (monotonic; None: until Ctrl-C), calling ``show(text)``
    with what it waits for."""
    from launcher.local_runs import choose_run, local_runs, this_session

    me, shown = this_session(), None
    while True:
        runs = local_runs(namespace)
        record, why = choose_run(runs, me, want)
        if record is not None and isinstance(record.get("endpoint"), str):
            return dict(record, _others=len(runs) - 1), why
        if record is None and runs:             # several, none ours; or --run names none
            return None, dict(why=why, runs=runs)
        text = (f"waiting for run pid {record['pid']} ({why}): "
                f"{record.get('phase') or 'starting'}" if record is not None
                else no_run_text(namespace))
        if text != shown:
            show(text)
            shown = text
        if record is None and until is not None and time.monotonic() >= until:
            return None, dict(why=no_run_text(namespace), runs=[])
        time.sleep(0.25)


def choose_text(why: str, runs: list) -> str:
    """What a monitor that cannot choose says: why, each run on a line, what to give."""
    from launcher.local_runs import describe

    return "\n".join([f"monitor: {why}; choose one with --run PID or --run DIR:",
                      *(f"  {describe(r)}" for r in runs)])


def monitor(args) -> int:
    """``launch.py monitor``: attach to a run and show the live table until Ctrl-C (exit code
    0); with ``--duration S`` stop after S seconds, with ``--once`` show no live display; both
    print the final table. With no --connect / --listen / --zenoh-config it attaches to a run
    on this machine (launcher/local_runs.py `choose_run`: ``--run PID|DIR``, else the one
    started from this terminal, else the only one; ``--namespace`` other than the default
    narrows the choice; loopback, multicast scouting off, the run's keys), saying on stderr
    which run and why; among several runs none of which is this terminal's it lists them and
    asks for --run (exit code 1); with none it waits, saying what to do (exit code 1 if none
    came within --duration / --once).
    Exit code 2 for bad options or a bus that cannot be opened."""
    from rich.console import Console
    from rich.live import Live
    from rich.text import Text

    from bus_schemas.transport import (PROCESS_TRANSPORT, TransportConfigError, open_transport,
                                       process_transport)
    from launcher.cli_args import process_options
    from launcher.local_runs import read_record

    console = Console()
    try:
        duration = _check_duration(getattr(args, "duration", None))
        once = bool(getattr(args, "once", False))
        if once and duration is None:
            duration = ONCE_DEFAULT_S
        options = process_options(args)
    except (MonitorArgumentError, TransportConfigError) as e:
        print(f"monitor: error: {e}", file=sys.stderr)
        return 2
    process_bus = process_transport()
    previous = None
    if threading.current_thread() is threading.main_thread():
        def _terminate(signum, frame):
            raise KeyboardInterrupt
        previous = signal.signal(signal.SIGTERM, _terminate)
    live_display = console.is_terminal and not once
    t_end = None if duration is None else time.monotonic() + duration
    record = None
    want = getattr(args, "run", None)
    shows = ""
    try:
        if want is not None and process_bus.names_the_bus(options):
            print("monitor: error: --run picks a run of this machine; it cannot be combined "
                  "with --connect, --listen or --zenoh-config", file=sys.stderr)
            return 2
        if not process_bus.names_the_bus(options):
            namespace = None if options.namespace == keys.DEFAULT_NAMESPACE else options.namespace
            if live_display:
                with Live(console=console, auto_refresh=False, transient=True) as live:
                    record, why = _find_local_run(namespace, t_end, lambda text: live.update(
                        Text(text), refresh=True), want)
            else:
                record, why = _find_local_run(
                    namespace, t_end, lambda text: print(f"monitor: {text}", file=sys.stderr),
                    want)
            if record is None:
                print(choose_text(why["why"], why["runs"]) if why["runs"]
                      else f"monitor: {why['why']}", file=sys.stderr)
                return 1
            keystore = cert = None
            if isinstance(record.get("keys"), str):       # a TLS run: its keystore's monitor
                from bus_schemas.keystore import cert_name_for

                keystore, cert = record["keys"], cert_name_for("monitor")
            options = process_bus.join_options(options, record["namespace"],
                                               record["endpoint"], keystore, cert)
            shows = f"pid {record['pid']}, {record.get('run_dir') or 'run'}"
            where = f"the run of pid {record['pid']} on this machine, {record['endpoint']}"
            text = (f"monitor: showing the run of pid {record['pid']} ({why}): "
                    f"{record.get('run_dir')}, namespace {record['namespace']}, "
                    f"{record['endpoint']}"
                    + (f"; {record['_others']} other local run(s): --run PID|DIR picks one"
                       if record["_others"] else ""))
            if sys.stderr.isatty():               # wrapped to the terminal's width
                Console(stderr=True).print(text, markup=False, highlight=False)
            else:
                print(text, file=sys.stderr)
        else:
            where = process_bus.describe(options)
            eps = ", ".join(process_bus.endpoints(options))
            shows = f"namespace {options.namespace!r}" + (f" at {eps}" if eps else "")
        state = MonitorState(options.namespace, where=where, shows=shows)
        try:
            transport = open_transport(PROCESS_TRANSPORT, options)
        except TransportConfigError as e:
            print(f"monitor: error: {e}", file=sys.stderr)
            return 2
        except Exception as e:  # zenoh.ZError and the like: the session did not open
            print(f"monitor: error: cannot open the Zenoh session: {e}", file=sys.stderr)
            return 2
    except KeyboardInterrupt:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        return 0

    def startup_from_record():
        """Before step 0: the launcher's phase, step total and agents (from its record)."""
        if record is None or state.k is not None:
            return
        rec = read_record(Path(record["_path"])) or {}
        state.set_startup(rec.get("phase"), time.monotonic(),
                          steps=_positive_or_none(rec.get("steps")),
                          agents=_positive_or_none(rec.get("agents")))

    def view():
        startup_from_record()
        return render(state, width=console.width, height=console.height)

    try:
        if record is not None:
            startup_from_record()
            state.total_steps = _positive_or_none(record.get("steps"))
        ns = options.namespace
        transport.subscribe(keys.telemetry(ns))
        transport.watch_liveliness(keys.alive_all(ns))
        transport.declare_token(keys.alive(ns, keys.ROLE_MONITOR, os.getpid()))
        remaining = None if t_end is None else max(0.1, t_end - time.monotonic())
        if live_display:
            with Live(view(), console=console, auto_refresh=False,
                      redirect_stderr=True) as live:
                try:
                    follow(transport, state, duration=remaining,
                           on_refresh=lambda: live.update(view(), refresh=True))
                finally:
                    live.update(view(), refresh=True)
        else:
            try:
                follow(transport, state, duration=remaining)
            finally:
                console.print(render(state))
    except KeyboardInterrupt:
        pass
    finally:
        transport.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


def _positive_or_none(v) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) and v > 0 else None
