"""The closed loop in one process over the in-process bus (docs/design.md sections 2, 6).

Plant, coordinator and agents are the very node objects the Zenoh processes run; here they
share an `InProcBus` (each its own endpoint, `open_transport("inproc", ...)`) and are driven
round-robin until the bus has nothing pending, which makes the run deterministic. Of an
endpoint the loop uses only `Transport` members (`receive`, `close`, `closed`). ``--kill I@K``
closes agent I's endpoint before step K (its liveliness token disappears, exactly what a
killed process looks like on the bus); ``--restart I@K`` creates it afresh (a new estimator,
as a restarted process would have).
"""
from __future__ import annotations

import time

from bus_schemas.transport import InProcBus, InProcOptions, open_transport
from controllers.node import AgentNode
from coordinator.node import CoordinatorNode
from launcher.system import System
from plant.node import PlantNode


class StallError(RuntimeError):
    """The in-process loop ran out of messages before the last step (a logic error)."""


def run_inproc_loop(system: System, progress=None) -> dict:
    """Run ``system.cfg.steps`` steps; returns the nodes' records (see `launcher.results`),
    with ``interrupted`` true when Ctrl-C ended the loop early (the nodes hold the steps done)."""
    cfg = system.cfg
    bus = InProcBus()
    limits = system.limits()
    layout = system.slice_layout()
    agents = {}

    def endpoint(name):
        return open_transport("inproc", InProcOptions(bus, name))

    def spawn(i):
        node = AgentNode(endpoint(f"agent-{i}"), i, system.make_mpc(i),
                         system.make_observer(i), limits, lie_from=cfg.lie_from(i),
                         layout=layout, steps=cfg.steps)
        node.start()
        agents[i] = node

    for i in system.agent_ids:
        spawn(i)
    coord = CoordinatorNode(endpoint("coordinator"), system.make_combiner(), limits,
                            steps=cfg.steps, admission=system.make_admission(), layout=layout)
    coord.start()
    plant = PlantNode(endpoint("plant"), system.make_plant(), limits, steps=cfg.steps,
                      agents=system.agent_ids, publish_state=cfg.estimator == "truth")

    kills = sorted(cfg.kill, key=lambda e: e.step)
    restarts = sorted(cfg.restart, key=lambda e: e.step)
    kill_log = []
    last_k = -1

    def apply_events(k):
        for ev in [e for e in kills if e.step == k]:
            node = agents.pop(ev.agent, None)
            if node is not None:
                node.bus.close()
                kill_log.append({"id": ev.agent, "step": k, "wall_s": time.time()})
        for ev in [e for e in restarts if e.step == k]:
            if ev.agent not in agents:
                spawn(ev.agent)

    published = 0

    def after_publish():
        """Each new measurement K: progress, then the drills of step K (as over Zenoh, where
        the launcher acts when it sees measurement K: the agents are all live at step 0)."""
        nonlocal published, last_k
        if len(plant.history) == published:
            return
        published = len(plant.history)
        k = plant.history[-1]["k"]
        if k != last_k and k > 0 and progress is not None:
            progress(k, cfg.steps, plant.history[-1]["rms_m"])
        last_k = k
        if not plant.finished:
            apply_events(k)

    plant.start()
    after_publish()
    interrupted = False
    try:
        while True:
            progressed = False
            for node in [plant, coord, *agents.values()]:
                item = None if node.bus.closed else node.bus.receive(0)
                while item is not None:
                    node.handle(item)
                    progressed = True
                    after_publish()
                    item = None if node.bus.closed else node.bus.receive(0)
            if plant.finished and not bus.pending():
                break
            if not progressed:
                raise StallError(f"in-process loop stalled at step {plant.plant.k} of {cfg.steps}")
    except KeyboardInterrupt:             # Ctrl-C: the steps done so far are the result
        interrupted = True
    return {"plant": plant, "coordinator": coord, "agents": agents, "kills": kill_log,
            "published": bus.published,
            "interrupted": interrupted}
