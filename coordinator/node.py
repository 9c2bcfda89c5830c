"""The coordinator role on the bus: Algorithm 1 across the agents (docs/design.md sections 6, 9).

`CoordinatorNode` is transport-agnostic (see plant/node.py). Per step k:

    measurement k  →  U^0 = warm start, broadcast accepted (k, 0)
    proposals p    →  eq. 34, ρ_i, broadcast accepted (k, p) … until ε or p_max
    done           →  broadcast accepted (k, p, done), command u(k) to the plant, telemetry

Every iteration is kept in ``records``; on the bus the step's telemetry is its last iteration
record and its step record, both published after the command (nothing is encoded or published
for telemetry between two iterations: the hot path carries only Accepted and Proposal).

Liveliness is a claim, a proposal is proof. A token that disappears mid-step, or a proposal
missing at the iteration deadline (``deadline_s``; None = wait, as in the deterministic
in-process run), drops the agent for the rest of the step: its actuators follow the failure
policy and the others go on. An agent that missed a deadline is also *suspended*: it is no
longer waited for, only probed (its bit set in the step's first Accepted, so a responsive
process answers), until a valid proposal of the current or the previous step arrives (live
again from the next step). So a hung agent or a stale token costs at most one deadline per
episode, not one per step; each miss is a WARNING in the log and an ``agent-late`` event. A
token that appears once the run is under way (a restarted process, a stopped one whose links
came back) makes its agent *joining*: probed the same way, never waited for, live from the
step after its first answer, which it sends only once its filter holds the others' estimate
(controllers/node.py); so a rejoining process, busy with its links and its backlog, costs the
others nothing. With ``adaptive_deadline`` (``--clock sim`` without an explicit
``--iteration-deadline``) the deadline follows the measured iteration time
(`_follow_iteration_time`). With ``step_budget_s`` (real time) the iteration also stops once
the step has used that much time: every iterate is box-feasible, so it can be applied. At the
budget an agent is late only when it is missing from the step's first iteration (one that
answered an earlier iteration of the step has proved itself, the budget cut the next), and the
answers to that iteration in hand are combined once before the command goes.
"""
from __future__ import annotations

import logging
import time
from collections import deque

import numpy as np

from bus_schemas import keys
from bus_schemas.messages import (Accepted, Command, Limits, Measurement, MessageError, Proposal,
                                  RejectCounter, Slice, Slices, StaleFilter, decode)
from bus_schemas.telemetry import (AgentAlive, AgentAnswered, AgentDead, AgentEvent, AgentLate,
                                   AgentMissingAtStart, AgentRefused, CoordinatorIteration,
                                   CoordinatorStep, StepRecord)
from bus_schemas.transport import LivelinessEvent, Message
from coordinator.admission import Admission
from coordinator.iteration import Combiner
from coordinator.relay import SliceRelay

log = logging.getLogger(__name__)

# the adaptive iteration deadline of --clock sim (CoordinatorNode._follow_iteration_time)
DEADLINE_FACTOR = 20.0
DEADLINE_FLOOR_S = 1.0      # never tighter than the old fixed deadline: under load (2 cores,
                            # load average 13) single iterations of the paper case took 0.8 s
DEADLINE_WINDOW = 101
DEADLINE_MIN_SAMPLES = 20


class CoordinatorNode:
    """Coordinator process logic: ``start()`` once, then ``handle`` items and ``tick`` time."""

    def __init__(self, transport, combiner: Combiner, limits: Limits, *,
                 namespace: str = keys.DEFAULT_NAMESPACE, deadline_s: float | None = None,
                 now=time.perf_counter, steps: int | None = None,
                 step_budget_s: float | None = None, ready_timeout_s: float = 60.0,
                 adaptive_deadline: bool = False, admission: Admission | None = None,
                 layout=None):
        self.bus = transport
        self.combiner = combiner
        self.limits = limits
        self.ns = namespace
        self.deadline_s = deadline_s
        self._now = now                         # the time function (plant/node.py: the same)
        self.steps = steps                       # measurement `steps` ends the run: no step
        self.step_budget_s = step_budget_s       # realtime: stop iterating after this long
        self.finished = False
        self.rejects = RejectCounter("coordinator")
        self.superseded = 0                      # proposals not decoded: a newer one came
        self._last_payload: dict = {}            # {proposal key: its last payload decoded}
        # an authenticated proposal is checked before the combiner sees it (the box only
        # unless the launcher hands the shared model's bounds); a refused agent has failed
        self.admission = admission if admission is not None else Admission(
            combiner.agent_inputs, combiner.n_moves, combiner.u_min, combiner.u_max)
        self.failed: set = set()                 # agents refused: out for the rest of the run
        self.refusals: dict = {}                 # {agent id: why}
        self.fresh = StaleFilter()
        self.tokens: set = set()                 # agent ids with a live token
        self.k = -1
        self.in_step = False
        self.expected: set = set()
        self.received: dict = {}
        self.costs: dict = {}
        self.solve_times: dict = {}
        self.rho_history: list = []              # max ρ_i of each iteration of the step
        self.t_meas = 0.0
        self.t_iter = 0.0
        self.records: list = []                  # step and iteration records, as dicts
        self.events: list = []                   # agent events (AgentEvent.to_record())
        self.late_agents: set = set()
        # liveliness is a claim, a proposal is proof: an agent that missed a deadline is
        # suspended (not waited for, only probed) until it answers or its token reappears
        self.suspended: set = set()
        self._late_since: dict = {}              # suspended agent id -> the step it missed
        # a token that appeared mid-run: probed, not waited for, live after its first answer
        self.joining: set = set()
        self._probe: set = set()                 # suspended / joining agents asked in U^0
        self.adaptive_deadline = bool(adaptive_deadline) and deadline_s is not None
        self._iteration_s: deque = deque(maxlen=DEADLINE_WINDOW)
        self._late_this_iteration = False
        self.ready_timeout_s = float(ready_timeout_s)
        self._t_start = 0.0
        self._closed = False
        self._token = None
        self._key_meas = keys.measurement(namespace)
        self._key_acc = keys.accepted(namespace)
        self._key_cmd = keys.command(namespace)
        self._key_tel = keys.telemetry(namespace)
        # the proposal key of every agent of the run, parsed once (hot path: 1 lookup per proposal)
        self._proposal_sender = {keys.proposal(namespace, i): i for i in self.combiner.agents}
        self._live_mask = np.ones(len(self.combiner.agents), dtype=bool)
        # the agents' slices of the shared prior, relayed as one message a step (None: the
        # agents compute the whole prior; `layout` is the launcher's `System.slice_layout`)
        self.relay = SliceRelay(layout, self.combiner.agents) if layout is not None else None
        self._key_relay = keys.prior_slices_relayed(namespace)
        self._slice_sender = {keys.prior_slice(namespace, i): i for i in self.combiner.agents}
        self._asked = None                       # the U^{p−1} last broadcast
        self._pending_iteration = None           # (k, the step's last iteration record),
                                                 # published after the command (`_finish`)

    # -- wiring ------------------------------------------------------------------------------
    def start(self) -> None:
        """Subscribe; the liveliness token follows once every agent is seen (readiness)."""
        for key in (self._key_acc, self._key_cmd, self._key_tel):
            self.bus.advertise(key)
        self.bus.subscribe(self._key_meas)
        self.bus.subscribe(keys.proposals(self.ns))
        if self.relay is not None:
            self.bus.advertise(self._key_relay)
            self.bus.subscribe(keys.prior_slices(self.ns))
        self.bus.watch_liveliness(keys.alive_all(self.ns))
        self._t_start = self._now()
        self._maybe_ready()

    allow_missing = True    # launcher/roles.py: only with --allow-missing
    not_ready = None        # the agent ids that never joined, when that stopped the coordinator

    def _maybe_ready(self) -> None:
        """Declare the coordinator's token when all agents are live (or after ``ready_timeout_s``):
        the plant starts step 0 only when it sees it, so every agent is live in step 0.

        At the ready timeout with agents missing and ``allow_missing`` false, the coordinator
        does not start: an ERROR names them, ``not_ready`` lists them and ``finished`` ends
        its loop (a run is never silently uncontrolled)."""
        if self._token is None and not self._closed and self.not_ready is None and (
                set(self.combiner.agents) <= self.tokens
                or self._now() - self._t_start > self.ready_timeout_s):
            missing = sorted(set(self.combiner.agents) - self.tokens)
            if missing and not self.allow_missing:
                for i in missing:
                    self._event(AgentMissingAtStart, i)
                log.error("coordinator: agents %s never joined within the ready timeout "
                          "(%.0f s); not starting (--allow-missing starts without them)",
                          missing, self.ready_timeout_s)
                self.not_ready = missing
                self.finished = True
                return
            for i in missing:                                      # ready timeout: say who
                self._event(AgentMissingAtStart, i)
                log.warning("coordinator: starting after %.0f s without agent %d (never seen)",
                            self.ready_timeout_s, i)
            self._token = self.bus.declare_token(keys.alive(self.ns, keys.ROLE_COORDINATOR, 0))

    def handle(self, item) -> None:
        if isinstance(item, LivelinessEvent):
            self._on_liveliness(item)
        elif isinstance(item, Message):
            if item.key == self._key_meas:
                meas = self.rejects.decode(item.payload, self.limits, Measurement, key=item.key)
                if meas is not None and self.fresh.accept("plant", meas.k):
                    self._on_measurement(meas)
            elif self._is_slice(item.key):
                self._on_slice(item)
            else:
                if self._last_payload.get(item.key) == item.payload:
                    self.superseded += 1          # a copy of the last one: never new
                    return
                self._last_payload[item.key] = item.payload
                prop = self.rejects.decode(item.payload, self.limits, Proposal, key=item.key)
                if prop is not None:
                    self._on_proposal(item.key, prop)

    def tick(self, now: float) -> None:
        """Step budget: send the command now; iteration deadline: drop the missing agents."""
        if self._token is None:
            self._maybe_ready()
        if (self.in_step and self.step_budget_s is not None
                and now - self.t_meas > self.step_budget_s):
            late = self._late_at_budget()
            for i in late:
                self._drop(i, "late")
            if late:                          # the first iteration's answers in hand: combined
                self._maybe_combine()         # once, which ends the step (over its budget)
            if self.in_step:
                self._finish(converged=False)     # U^p is box-feasible: apply what we have
            return
        if self.in_step and self.deadline_s is not None and now - self.t_iter > self.deadline_s:
            for i in sorted(self.expected - set(self.received)):
                self._drop(i, "late")
            self._maybe_combine()

    def _late_at_budget(self) -> list:
        """At the step budget, the agents late for it: those still missing from the step's
        first iteration that the others have answered (the budget is the step's deadline,
        shorter than the iteration deadline in real time). An iteration nobody has answered yet
        is the budget's cut, not anyone's lateness, and so is a later one: every agent asked in
        it answered the iteration before (a step that iterates to its budget would otherwise
        make late whoever answers its last iteration a fraction of a millisecond after the
        others)."""
        if not self.received or self.combiner.p > 0:
            return []
        return sorted(self.expected - set(self.received))

    def handle_batch(self, items) -> None:
        """The items a busy host delivered at once, in order, of each agent's proposal key only
        the newest valid one (and any malformed after it) decoded (an agent sends one proposal per iteration, so an older one in the
        same batch is stale; ``superseded`` counts the others). With `handle`, which decodes no
        payload equal to the last one of its key, a flood of copies costs a byte comparison
        per copy, and one of varied payloads one decode per batch."""
        by_key = {}
        for n, item in enumerate(items):
            if isinstance(item, Message) and item.key != self._key_meas \
                    and not self._is_slice(item.key):
                by_key.setdefault(item.key, []).append(n)
        first = {key: self._newest_valid(items, ns) for key, ns in by_key.items()}
        for n, item in enumerate(items):
            if isinstance(item, Message) and item.key in first and n < first[item.key]:
                self.superseded += 1
                continue
            self.handle(item)

    def _is_slice(self, key: str) -> bool:
        return self.relay is not None and keys.key_kind(key) == keys.KIND_SLICE

    def _on_slice(self, item: Message) -> None:
        """An agent's slice of the prior: kept for the relay (coordinator/relay.py), and the
        relay published once every live agent's slice of that step is in."""
        sender = self._slice_sender.get(item.key)
        msg = self.rejects.decode(item.payload, self.limits, Slice, key=item.key)
        if msg is None:
            return
        why = (self.relay.admissible(sender, msg.agent_id, msg.k, msg.t, self.k)
               if sender is not None else "a slice key of no agent of this run")
        if why is not None:
            self.rejects.reject(MessageError("slice-relay", why), item.key)
            return
        live = ((self.tokens - self.suspended - self.joining - self.failed)
                & set(self.combiner.agents))
        self._send_relay(self.relay.take(msg.agent_id, msg.k, msg.t, live))

    def _send_relay(self, out) -> None:
        if out is not None:
            self.bus.publish(self._key_relay, Slices(k=out.k, have=out.have, t=out.t).encode())

    def _newest_valid(self, items, ns: list) -> int:
        """Of the positions ``ns`` of one key's messages in a batch, the newest whose payload
        decodes as a proposal (a malformed one after it must not hide it; those after it are
        handled, and counted as rejected), or the newest if none does."""
        for n in reversed(ns):
            try:
                decode(items[n].payload, self.limits, Proposal)
            except MessageError:
                continue
            return n
        return ns[-1]

    def next_timeout(self, now: float) -> float | None:
        """Seconds until the current deadline (for a blocking receive), or None."""
        if self._token is None:
            return 0.1
        if not self.in_step:
            return None
        waits = []
        if self.deadline_s is not None:
            waits.append(self.deadline_s - (now - self.t_iter))
        if self.step_budget_s is not None:
            waits.append(self.step_budget_s - (now - self.t_meas))
        return max(0.0, min(waits)) if waits else None

    # -- logic -------------------------------------------------------------------------------
    def _on_liveliness(self, ev: LivelinessEvent) -> None:
        try:
            role, i = keys.parse_alive(ev.key)
        except ValueError:
            return
        if role != keys.ROLE_AGENT or i not in self.combiner.agent_inputs:
            return
        if ev.alive:
            if i not in self.tokens:
                self.tokens.add(i)
                self.suspended.discard(i)
                self._late_since.pop(i, None)
                if self.k >= 0 and i not in self.failed:
                    self.joining.add(i)          # mid-run: probed until it answers
                self._event(AgentAlive, i)
                self._maybe_ready()
        else:
            self.tokens.discard(i)
            self.suspended.discard(i)
            self.joining.discard(i)
            self._late_since.pop(i, None)
            if self._run_is_over():
                # the agents stop at measurement K, which may reach them before it reaches
                # this node (cross-key order): the end of the run, not a failure
                log.info("agent %d left at the end of the run", i)
                return
            self._event(AgentDead, i)
            if self.in_step and i in self.expected:
                self._drop(i, "dead")
                self._maybe_combine()

    def _run_is_over(self) -> bool:
        """The last step's command is sent (or the run finished): nothing an agent does now
        changes the run."""
        return self.finished or (self.steps is not None and self.k >= self.steps - 1
                                 and not self.in_step)

    def _event(self, kind: type[AgentEvent], i: int) -> None:
        ev = kind(agent=int(i), k=int(self.k), in_step=self.in_step, wall_s=time.time())
        self.events.append(ev.to_record())
        self.bus.publish(self._key_tel, ev.to_message(max(self.k, 0)).encode())

    def _drop(self, i: int, why: str) -> None:
        self.expected.discard(i)
        self.combiner.drop_agent(i, keep_plan=why == "late")
        if why == "late":
            self.late_agents.add(i)
            self.suspended.add(i)
            self._late_since.setdefault(i, self.k)
            self._late_this_iteration = True
            self._event(AgentLate, i)
            log.warning("agent %d missed the iteration deadline (%.0f ms) or the step budget "
                        "at step %d, iteration %d: dropped until it answers again (its "
                        "actuators follow its last plan for up to %d steps, then the failure "
                        "policy)", i, 1e3 * (self.deadline_s or self.step_budget_s or 0.0),
                        self.k, self.combiner.p + 1, self.combiner.plan_steps)

    def _refuse(self, i: int, why) -> None:
        """Agent i sent what its model cannot produce (coordinator/admission.py): failed for the
        rest of the run, its actuators at the failure policy at once, like a dead agent's."""
        self.expected.discard(i)
        for kept in (self.received, self.costs, self.solve_times):
            kept.pop(i, None)
        self.failed.add(i)
        self.suspended.discard(i)
        self.joining.discard(i)
        self.refusals[i] = str(why)
        self.combiner.drop_agent(i)
        ev = AgentRefused(agent=int(i), k=int(self.k), in_step=self.in_step, wall_s=time.time(),
                          why=str(why)[:200])
        self.events.append(ev.to_record())
        self.bus.publish(self._key_tel, ev.to_message(max(self.k, 0)).encode())
        log.error("agent %d refused at step %d, iteration %d: %s; failed for the rest of the run "
                  "(its actuators follow the failure policy)", i, self.k, self.combiner.p + 1, why)

    def _following(self) -> set:
        """Suspended agents whose token stays, within ``plan_steps`` of the step they missed:
        their rows keep their last plan (docs/design.md section 6, failures)."""
        return {i for i in (self.suspended & self.tokens) - self.failed
                if self.k - self._late_since.get(i, self.k) < self.combiner.plan_steps}

    def _on_measurement(self, meas: Measurement) -> None:
        if self.steps is not None and meas.k >= self.steps:
            self.finished = True
            return
        self.k = meas.k
        self.t_meas = self._now()
        if self.relay is not None:                 # a slice still missing: relay the rest
            self._send_relay(self.relay.at_measurement(meas.k))
        live = {i: (i in self.tokens and i not in self.suspended and i not in self.joining
                    and i not in self.failed) for i in self.combiner.agents}
        # asked, never waited for
        self._probe = (self.tokens & (self.suspended | self.joining)) - self.failed
        self.admission.new_step()
        U0 = self.combiner.start_step(meas.k, live, self._following())
        self.expected = {i for i, ok in live.items() if ok}
        # a step the budget ended mid-iteration leaves that iteration's proposals: not this one's
        self.received, self.costs, self.solve_times = {}, {}, {}
        self.late_agents = set()
        self.in_step = True
        self.rho_history = []
        self._broadcast(U0, done=False)
        if not self.expected:                # nobody to ask: the failure policy decides
            self._finish(converged=False)

    def _on_proposal(self, key: str, prop: Proposal) -> None:
        sender = self._proposal_sender.get(key)
        if sender is None:
            try:
                sender = keys.parse_proposal(key)
            except ValueError:
                sender = None
        if sender != prop.agent_id:
            self.rejects.reject(_Mismatch(), key)
            return
        if sender in self.failed:
            return                            # refused once: not heard again in this run
        if sender in self.suspended or sender in self.joining:
            # it answered this step's probe, or the previous step's (a busy host: with every
            # agent suspended a step ends at once, before any answer can come): live next step
            if self.k - 1 <= prop.k <= self.k:
                self.suspended.discard(sender)
                self.joining.discard(sender)
                self._late_since.pop(sender, None)
                self._event(AgentAnswered, sender)
                log.info("agent %d answers at step %d: live from the next step",
                         sender, self.k)
            return
        if (not self.in_step or prop.k != self.k or prop.p != self.combiner.p + 1
                or prop.agent_id not in self.expected or prop.agent_id in self.received):
            return                            # stale, duplicate, or from a dropped agent
        self.received[prop.agent_id] = prop
        self.costs[prop.agent_id] = prop.cost
        self.solve_times[prop.agent_id] = prop.solve_time_s
        self._maybe_combine()

    def _maybe_combine(self) -> None:
        if not self.in_step or len(self.received) < len(self.expected) \
                or not self.expected <= self.received.keys():
            return
        for i in sorted(self.received):       # against the U^{p−1} the agents were sent
            why = self.admission.refusal(i, self.received[i], self._asked, self.combiner.previous)
            if why is not None:
                self._refuse(i, why)
        U, rho, done = self.combiner.combine(self.received)
        now = self._now()
        rho_max = max(rho.values(), default=0.0)
        self.rho_history.append(rho_max)
        iteration = (self.combiner.p, rho_max, self.costs, self.solve_times, now - self.t_iter)
        self.received, self.costs, self.solve_times = {}, {}, {}
        over_budget = (self.step_budget_s is not None
                       and now - self.t_meas > self.step_budget_s)
        if done or over_budget or not self.expected:
            self._finish(converged=self.combiner.converged, iteration=iteration)
        else:
            self._broadcast(U, done=False)
            self._keep_iteration(*iteration)     # the bookkeeping: after the broadcast

    def _keep_iteration(self, p, rho_max, costs, solve_times, seconds) -> None:
        """Record an iteration (every one is; only the step's last goes on the bus, after the
        command, `_finish`: no telemetry encoding or publishing between two iterations)."""
        self._follow_iteration_time(seconds)
        self._pending_iteration = self.k, self._record(CoordinatorIteration(
            p=p, rho_max=rho_max,
            cost={str(i): float(c) for i, c in costs.items()},
            solve_ms={str(i): 1e3 * float(s) for i, s in solve_times.items()},
            iteration_ms=1e3 * seconds, stats=self.combiner.stats()), publish=False)

    def _follow_iteration_time(self, seconds: float) -> None:
        """``--clock sim`` without an explicit deadline: the iteration deadline follows the
        measured iteration time, DEADLINE_FACTOR × the running median of the last
        DEADLINE_WINDOW on-time iterations, at least DEADLINE_FLOOR_S (the configured deadline
        until DEADLINE_MIN_SAMPLES are in); a hung agent then costs one such deadline."""
        late, self._late_this_iteration = self._late_this_iteration, False
        if not self.adaptive_deadline or late:
            return
        self._iteration_s.append(seconds)
        if len(self._iteration_s) >= DEADLINE_MIN_SAMPLES:
            if DEADLINE_FACTOR * max(self._iteration_s) <= DEADLINE_FLOOR_S:
                self.deadline_s = DEADLINE_FLOOR_S      # (the median's value; cheaper)
            else:
                self.deadline_s = max(DEADLINE_FLOOR_S,
                                      DEADLINE_FACTOR * float(np.median(self._iteration_s)))

    def _broadcast(self, U: np.ndarray, done: bool) -> None:
        live = self._live_mask
        for j, i in enumerate(self.combiner.agents):
            live[j] = self.combiner.live[i] or (i in self._probe and not done)
        self._probe = set()                      # only the step's first Accepted asks them
        self._asked = U                          # U^{p−1} of the next proposals (admission)
        G = getattr(self.combiner, "hessian", None)  # the shared G: one G U for every agent
        GU = None if done or G is None else (G @ U.ravel()).reshape(U.shape)
        self.bus.publish(self._key_acc, Accepted(k=self.k, p=self.combiner.p, U=U, live=live,
                                                 done=done, GU=GU).encode())
        # the iteration deadline runs from when the agents can have it: a publication that
        # blocked (--clock sim: a hung peer's full queue until its lease ends) is nobody's
        # lateness, and timed from before it every healthy agent would miss the deadline
        self.t_iter = self._now()

    def _finish(self, converged: bool, iteration: tuple | None = None) -> None:
        """Send the command, then the done message, then the bookkeeping (``iteration``: the
        step's last iteration, `_keep_iteration`'s arguments, when it ends the step)."""
        u = self.combiner.command()
        self.in_step = False
        self.bus.publish(self._key_cmd,
                         Command(k=self.k, u=u, iterations=self.combiner.p, converged=converged).encode())
        t_cmd = self._now()
        self._broadcast(self.combiner.U, done=True)     # after the command: off the plant's path
        if iteration is not None:
            self._keep_iteration(*iteration)
        if self._pending_iteration is not None:
            (k, rec), self._pending_iteration = self._pending_iteration, None
            self._publish_record(k, rec)
        step_ms = 1e3 * (t_cmd - self.t_meas)
        self._record(CoordinatorStep(
            iterations=self.combiner.p, converged=converged, step_ms=step_ms,
            rho_max=self.rho_history[-1] if self.rho_history else 0.0,
            live=[int(self.combiner.live[i]) for i in self.combiner.agents],
            late=sorted(int(i) for i in self.late_agents),
            u_min=float(u.min()), u_max=float(u.max()),
            t_measurement_s=self.t_meas, t_command_s=t_cmd))

    def _record(self, rec: StepRecord, publish: bool = True) -> StepRecord:
        """Keep ``rec`` of step k in ``records`` (as its dict) and, unless told not to,
        publish it (the step's last iteration waits for the command: `_finish`)."""
        self.records.append(rec.to_record(self.k))
        if publish:
            self._publish_record(self.k, rec)
        return rec

    def _publish_record(self, k: int, rec: StepRecord) -> None:
        self.bus.publish(self._key_tel, rec.to_message(int(k)).encode())

    def close(self) -> None:
        self._closed = True
        if self._token is not None:
            self._token.undeclare()
            self._token = None


class _Mismatch(Exception):
    """A proposal whose agent_id differs from the agent of its key (a spoofed message)."""

    kind = "id-mismatch"
    detail = "proposal agent_id does not match its key"
