"""The plant role on the bus: publishes measurement k, applies command k (docs/design.md sections 6, 9).

`PlantNode` is transport-agnostic: it reacts to items from a `bus_schemas.transport.Transport`
inbox (`handle`) and to time (`tick`). In ``clock="sim"`` the plant advances when the command
for the current step arrives (deterministic, faster than real time). In ``clock="realtime"`` it
advances every Ts of wall time and applies the latest valid command (zero-order hold); a step
whose own command has not arrived by then is a deadline miss, and the newest command received
(at most one step late) is applied instead. An on-time command is integrated over its period as
soon as it arrives and the result published at the next tick, so the simulator's own compute
time lies in the slack of the period, as a physical plant's would not exist at all. The
same object runs in one process over the in-process bus and as its own OS process over Zenoh.

If the coordinator's liveliness token disappears after the start, the plant applies its
``on_coordinator_loss`` policy (``hold`` the last command, or ``ramp`` to 0 V over
``ramp_s``), says so in an event, and keeps stepping until the run's last step: nothing waits
forever for a dead coordinator. When its token comes back (a healed partition), the plant
*resumes*: a ``coordinator-back`` event, and the coordinator's commands are applied again from
the first one for a step published from then on (the coordinator's next step starts from the
newest measurement, warm-started from its last accepted trajectory); until then the policy.

Readiness handshake: measurement 0 is published once the coordinator and every expected agent
have declared their liveliness tokens (no sleeps).
"""
from __future__ import annotations

import numpy as np

from bus_schemas import keys
from bus_schemas.messages import Command, Limits, Measurement, RejectCounter
from bus_schemas.telemetry import (CoordinatorBack, CoordinatorLost, Event, NotReady, PlantStep,
                                   StartedWithoutAgents)
from bus_schemas.transport import LivelinessEvent, Message
from plant.simulator import PlantModel

#: The plant's clocks: ``sim`` steps when the command arrives, ``realtime`` every Ts.
CLOCKS = ("sim", "realtime")
#: What the amplifier does when the coordinator is lost: ``hold`` the last command, or
#: ``ramp`` it to 0 V over ``ramp_s``.
COORDINATOR_LOSS = ("hold", "ramp")

class PlantNode:
    """Plant process logic: ``start()`` once, then feed every inbox item to ``handle``.

    ``steps``: the run's number of commands; ``publish_state``: include the true state
    (x, ẋ) (2n,) in every measurement (for ``--estimator truth``); ``agents``: the agent ids the
    readiness handshake waits for: the plant starts when the coordinator and every agent are
    live, or ``agent_grace_s`` after the coordinator went live (the coordinator declares its
    token only when it sees every agent, or after its own ready timeout: then it has decided
    to go on without the absent ones, and the plant follows; an event names them).
    """

    def __init__(self, transport, plant: PlantModel, limits: Limits, *, steps: int,
                 agents=(), namespace: str = keys.DEFAULT_NAMESPACE,
                 publish_state: bool = False, clock: str = "sim",
                 on_coordinator_loss: str = "hold", ramp_s: float = 1.0, now=None,
                 agent_grace_s: float = 5.0, start_timeout_s: float | None = None):
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, not {clock!r}")
        if on_coordinator_loss not in COORDINATOR_LOSS:
            raise ValueError(f"on_coordinator_loss must be one of {COORDINATOR_LOSS}, not "
                             f"{on_coordinator_loss!r}")
        self.bus = transport
        self.plant = plant
        self.limits = limits
        self.steps = int(steps)
        self.ns = namespace
        self.publish_state = publish_state
        self.waiting_for = {(keys.ROLE_COORDINATOR, 0)} | {(keys.ROLE_AGENT, int(i)) for i in agents}
        self.alive: set = set()
        self.rejects = RejectCounter("plant")
        self.started = False
        self.finished = False
        self.ignored_commands = 0
        self.history: list = []     # one dict per published measurement
        self.events: list = []      # the plant's events (Event.to_record())
        self.clock = clock
        self.on_coordinator_loss = on_coordinator_loss
        self.ramp_s = float(ramp_s)
        self.coordinator_lost = False
        self.deadline_misses = 0
        self.missed_steps: list = []            # the step k of each deadline miss
        self.command_latency_s: list = []    # measurement publish → command arrival
        self._latest_command = np.zeros(plant.n_inputs)   # realtime: newest valid command
        self._latest_k = -1
        self._pub_k = -1                     # step of the last published measurement
        self._ready = None                   # realtime: the next measurement, integrated ahead
        self._held = np.zeros(plant.n_inputs)
        self._t_next = None
        self._t_published_k: dict = {}       # step -> publish time of its measurement (latency)
        self._now = now or __import__("time").perf_counter
        self._token = None
        self.agent_grace_s = float(agent_grace_s)
        if clock == "realtime":
            plant.unit_response()            # offline: the superposition of prepare_period
        self._coordinator_since = None       # when the coordinator's token appeared
        self.start_timeout_s = start_timeout_s   # never started by then: not_ready, finished
        self.not_ready = None                # [(role, id)] never seen, when that ended the run
        self._t_created = self._now()

    # -- wiring ------------------------------------------------------------------------------
    def start(self) -> None:
        self.bus.advertise(keys.measurement(self.ns))
        self.bus.subscribe(keys.command(self.ns))
        self.bus.watch_liveliness(keys.alive_all(self.ns))
        self._token = self.bus.declare_token(keys.alive(self.ns, keys.ROLE_PLANT, 0))
        self._maybe_begin()

    def handle(self, item) -> None:
        if isinstance(item, LivelinessEvent):
            self._on_liveliness(item)
        elif isinstance(item, Message) and item.key == keys.command(self.ns):
            cmd = self.rejects.decode(item.payload, self.limits, Command, key=item.key)
            if cmd is not None:
                self._on_command(cmd)

    def tick(self, now: float) -> None:
        """Realtime: advance every Ts. Sim: step on the loss policy once the coordinator is gone."""
        if not self.started:
            self._maybe_begin()
            return
        if self.finished:
            return
        if self.clock == "realtime":
            if now >= self._t_next:
                self._t_next += self.plant.ts
                if self._ready is not None:           # integrated when its command came
                    meas, self._ready = self._ready, None
                    self.finished = self.plant.k >= self.steps
                    self._publish(meas)
                    return
                if self.coordinator_lost:
                    cmd = self._policy_command()
                else:
                    self.deadline_misses += 1         # step k's command is not here (yet)
                    self.missed_steps.append(int(self.plant.k))
                    cmd = self._latest_command        # the latest valid one, held (ZOH)
                self._advance(cmd)
                self._prepare()
        elif self.coordinator_lost:
            self._advance(self._policy_command())

    def next_timeout(self, now: float) -> float | None:
        """Seconds until the next tick is due (None: nothing timed)."""
        if not self.started:
            if self._coordinator_since is None:
                return None
            return max(0.0, self._coordinator_since + self.agent_grace_s - self._now())
        if self.finished:
            return None
        if self.clock == "realtime":
            return max(0.0, self._t_next - now)
        return 0.0 if self.coordinator_lost else None

    def _policy_command(self) -> np.ndarray:
        if self.on_coordinator_loss == "hold":
            return self._held
        lost_for = (self.plant.k - self._lost_at_k) * self.plant.ts
        return self._held_at_loss * max(0.0, 1.0 - lost_for / self.ramp_s)

    # -- logic -------------------------------------------------------------------------------
    def _on_liveliness(self, ev: LivelinessEvent) -> None:
        try:
            who = keys.parse_alive(ev.key)
        except ValueError:
            return
        (self.alive.add if ev.alive else self.alive.discard)(who)
        if who == (keys.ROLE_COORDINATOR, 0):
            self._coordinator_since = self._now() if ev.alive else None
        if who == (keys.ROLE_COORDINATOR, 0) and ev.alive and self.coordinator_lost \
                and not self.finished:
            # it is back (a healed partition, a restarted coordinator): its commands are
            # applied again from the first one for a step published from now on
            self.coordinator_lost = False
            self._event(CoordinatorBack(k=self.plant.k))
        if (who == (keys.ROLE_COORDINATOR, 0) and not ev.alive and self.started
                and not self.finished and not self.coordinator_lost):
            self.coordinator_lost = True
            self._lost_at_k = self.plant.k
            self._held_at_loss = self._held.copy()
            self._event(CoordinatorLost(k=self.plant.k, policy=self.on_coordinator_loss))
        self._maybe_begin()

    def _event(self, ev: Event) -> None:
        self.events.append(ev.to_record())
        self.bus.publish(keys.telemetry(self.ns), ev.to_message(max(self.plant.k, 0)).encode())

    def _maybe_begin(self) -> None:
        if self.started:
            return
        everyone = self.waiting_for <= self.alive
        coordinator_decided = (self._coordinator_since is not None
                               and self._now() - self._coordinator_since >= self.agent_grace_s)
        if (not everyone and not coordinator_decided and self.start_timeout_s is not None
                and self._now() - self._t_created > self.start_timeout_s):
            self.not_ready = sorted(self.waiting_for - self.alive)
            self._event(NotReady(never_joined=", ".join(
                keys.ROLE_COORDINATOR if role == keys.ROLE_COORDINATOR else f"agent-{i}"
                for role, i in self.not_ready)))
            self.finished = True
            return
        if everyone or coordinator_decided:
            if not everyone:
                missing = sorted(i for role, i in self.waiting_for - self.alive
                                 if role == keys.ROLE_AGENT)
                self._event(StartedWithoutAgents(agents=missing))
            self.started = True
            self._t_next = self._now() + self.plant.ts
            self._publish(self.plant.measure())
            self._prepare()

    def _on_command(self, cmd: Command) -> None:
        if cmd.k in self._t_published_k:
            # latency of every command of a known step, also of those that came too late (both
            # clocks: the loop's latency, measurement published → command here)
            self.command_latency_s.append(self._now() - self._t_published_k.pop(cmd.k))
        on_time = cmd.k == self._pub_k
        late = self.clock == "realtime" and self._pub_k - 2 < cmd.k < self._pub_k
        if not self.started or self.finished or self.coordinator_lost or not (on_time or late):
            self.ignored_commands += 1        # stale, duplicate or early: never applied
            return
        if self.clock == "sim":
            self._advance(cmd.u)
            return
        if cmd.k > self._latest_k:            # newest wins, late ones too
            self._latest_k, self._latest_command = cmd.k, cmd.u
        if on_time and self._ready is None:   # integrate the period now, publish at the tick
            self._ready = self.plant.step(cmd.u)
            self._held = self._ready.u.copy()
            self._prepare()

    def _prepare(self) -> None:
        """Real time: integrate the coming period ahead with the held command, so that its
        command, when it comes, costs one small product (`Plant.prepare_period`; the modal
        plant of plant/modal.py has nothing to prepare)."""
        if self.clock == "realtime" and not self.finished:
            self.plant.prepare_period()

    def _advance(self, u) -> None:
        meas = self.plant.step(u)
        self._held = meas.u.copy()            # what the amplifier applied (clipped, held)
        self.finished = self.plant.k >= self.steps
        self._publish(meas)

    def _publish(self, meas) -> None:
        self._pub_k = meas.k
        state = np.concatenate([meas.x, meas.v]) if self.publish_state else None
        msg = Measurement(k=meas.k, t=meas.t, y=meas.y, u=meas.u, x_true=state)
        rms = self.plant.true_rms()
        t_pub = self._now()
        self.history.append({"k": meas.k, "t": meas.t, "rms_m": rms, "t_pub_s": t_pub,
                             "max_abs_m": self.plant.max_abs_residual(),
                             "u": meas.u, "y": meas.y})
        self._t_published_k = {k: t for k, t in self._t_published_k.items() if k > meas.k - 5}
        self._t_published_k[meas.k] = t_pub
        self.bus.publish(keys.measurement(self.ns), msg.encode())
        self.bus.publish(keys.telemetry(self.ns), PlantStep(
            rms_m=rms, finished=self.finished, max_abs_m=self.history[-1]["max_abs_m"],
            steps=self.steps, rms_initial_m=self.history[0]["rms_m"]).to_message(meas.k).encode())

    def trajectory(self) -> dict:
        """Arrays of docs/design.md section 10 over the published steps k = 0..K."""
        h = self.history
        return {"t": np.array([r["t"] for r in h]), "rms_m": np.array([r["rms_m"] for r in h]),
                "max_abs_m": np.array([r["max_abs_m"] for r in h]),
                "t_published_s": np.array([r["t_pub_s"] for r in h]),
                "u": np.array([r["u"] for r in h]), "y": np.array([r["y"] for r in h])}

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
