"""The plant role on the bus: publishes measurement k, applies command k (DESIGN.md sections 6, 9).

`PlantNode` is transport-agnostic: it reacts to items from a `bus_schemas.transport.Transport`
inbox (`handle`) and to time (`tick`). In ``clock="sim"`` the plant advances when the command
for the current step arrives (deterministic, faster than real time). The same object runs in
one process over the in-process bus and as its own OS process over Zenoh.

Readiness handshake: measurement 0 is published once the coordinator and every expected agent
have declared their liveliness tokens (no sleeps).
"""
from __future__ import annotations

import numpy as np

from bus_schemas import keys
from bus_schemas.messages import Command, Limits, Measurement, RejectCounter, Telemetry
from bus_schemas.transport import LivelinessEvent, Message
from plant.simulator import Plant


class PlantNode:
    """Plant process logic: ``start()`` once, then feed every inbox item to ``handle``.

    ``steps``: the run's number of commands; ``publish_state``: include the true state
    (x, ẋ) (2n,) in every measurement (for ``--estimator truth``); ``agents``: the agent ids the
    readiness handshake waits for.
    """

    def __init__(self, transport, plant: Plant, limits: Limits, *, steps: int,
                 agents=(), namespace: str = keys.DEFAULT_NAMESPACE,
                 publish_state: bool = False):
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
        self._token = None

    # -- wiring ------------------------------------------------------------------------------
    def start(self) -> None:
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
        """Nothing is timed in ``clock="sim"``."""

    # -- logic -------------------------------------------------------------------------------
    def _on_liveliness(self, ev: LivelinessEvent) -> None:
        try:
            who = keys.parse_alive(ev.key)
        except ValueError:
            return
        (self.alive.add if ev.alive else self.alive.discard)(who)
        self._maybe_begin()

    def _maybe_begin(self) -> None:
        if not self.started and self.waiting_for <= self.alive:
            self.started = True
            self._publish(self.plant.measure())

    def _on_command(self, cmd: Command) -> None:
        if not self.started or self.finished or cmd.k != self.plant.k:
            self.ignored_commands += 1        # stale, duplicate or early: never applied
            return
        meas = self.plant.step(cmd.u)
        self.finished = self.plant.k >= self.steps
        self._publish(meas)

    def _publish(self, meas) -> None:
        state = np.concatenate([meas.x, meas.v]) if self.publish_state else None
        msg = Measurement(k=meas.k, t=meas.t, y=meas.y, u=meas.u, x_true=state)
        rms = self.plant.true_rms()
        self.history.append({"k": meas.k, "t": meas.t, "rms_m": rms,
                             "max_abs_m": self.plant.max_abs_residual(),
                             "u": meas.u, "y": meas.y})
        self.bus.publish(keys.measurement(self.ns), msg.encode())
        self.bus.publish(keys.telemetry(self.ns), Telemetry(
            kind="step", k=meas.k,
            data={"role": "plant", "rms_m": rms, "finished": self.finished}).encode())

    def trajectory(self) -> dict:
        """Arrays of DESIGN.md section 10 over the published steps k = 0..K."""
        h = self.history
        return {"t": np.array([r["t"] for r in h]), "rms_m": np.array([r["rms_m"] for r in h]),
                "max_abs_m": np.array([r["max_abs_m"] for r in h]),
                "u": np.array([r["u"] for r in h]), "y": np.array([r["y"] for r in h])}

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
