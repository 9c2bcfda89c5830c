"""The bus's own floor at S agents: one process per agent on Zenoh, no computation
(docs/performance.md, "What two cores can carry").

What any step of Algorithm 1 must move, with one iteration and nothing else: the
measurement from the plant to every agent, a proposal from every agent to the coordinator,
the accepted trajectories back to every agent (and the command to the plant). This
benchmark runs exactly that, with our codec (every message encoded, and decoded and
validated by its receiver, as the roles do) and our `ZenohTransport`, at the scenario's
real sizes (r observation points in Measurement.y, m actuators, the default Nu blocks):

- a router process on ``tcp/127.0.0.1:<free port>`` (multicast scouting off), as `launch.py
  run` wires its roles;
- S agent processes: on Measurement k publish a Proposal (k, p = 1) of their m_i rows; on
  the Accepted, decode it;
- this process as plant and coordinator in one (one process and one hop fewer than a run:
  a floor): publish Measurement k, wait for the S proposals, publish the Accepted with
  done, and go on to step k + 1 at once.

It reports the step time (Measurement published → the last proposal decoded and the
Accepted published: median, p99) and the CPU seconds per step of every process (agents',
router's, this one's, and their sum), over the measured steps. On this 2-core machine the
sum is what two cores must supply per sampling period: 2 × Ts = 40 ms at Ts = 20 ms.

    python benchmarks/bench_bus_floor.py [--agents 6 12 24] [--steps 300] [--out DIR]

Children are stopped by pid (a stop message, then SIGTERM, then SIGKILL, each with a
timeout).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.bench_bus import (STOP, BusBenchError, _stop, _wait, free_port,  # noqa: E402
                                  messages_until_stop)
from bus_schemas import keys  # noqa: E402
from bus_schemas.messages import Accepted, Limits, Measurement, Proposal, decode  # noqa: E402
from bus_schemas.transport import LivelinessEvent, Message  # noqa: E402
from bus_schemas.zenoh_transport import BusOptions, ZenohTransport  # noqa: E402
from launcher.summary import distribution  # noqa: E402

SCENARIOS = {6: "paper", 12: "paper12", 24: "paper24"}
READY_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 10.0


def sizes(scenario: str) -> dict:
    """The scenario's message sizes: r, m, m_i per agent and Nu (the default blocks)."""
    from controllers.mpc import MPCSettings
    from plant.model import build_model

    model = build_model(scenario)
    per_agent = np.bincount(model.actuator_subsystem)[1:]
    return {"scenario": scenario, "n_obs": int(model.n_obs), "n_inputs": int(model.n_inputs),
            "inputs_per_agent": [int(v) for v in per_agent], "n_moves": MPCSettings().blocks}


def limits_of(sz: dict) -> Limits:
    return Limits.for_partition(sz["n_obs"], tuple(sz["inputs_per_agent"]), sz["n_moves"])


def agent_main(ns: str, endpoint: str, agent_id: int, sizes_json: str, mode: str = "peer",
               lifetime_s: float = 900.0) -> int:
    """An agent without a controller: answer each Measurement with a Proposal, decode each
    Accepted; at the stop message print the CPU seconds since the first measured step."""
    sz = json.loads(sizes_json)
    limits = limits_of(sz)
    U = np.zeros((sz["inputs_per_agent"][agent_id - 1], sz["n_moves"]))
    bus = ZenohTransport(BusOptions(namespace=ns, connect=(endpoint,), mode=mode,
                                    multicast_scouting=False))
    cpu0 = None
    try:
        bus.subscribe(keys.measurement(ns))
        bus.subscribe(keys.accepted(ns))
        bus.declare_token(keys.alive(ns, "agent", agent_id))
        for item in messages_until_stop(bus, lifetime_s):
            if item.key == keys.measurement(ns):
                m = decode(item.payload, limits, Measurement)
                if m.k == 0:
                    cpu0 = time.process_time()
                bus.publish(keys.proposal(ns, agent_id),
                            Proposal(agent_id=agent_id, k=m.k, p=1, U=U, cost=1.0,
                                     status="solved", solver_iterations=1,
                                     solve_time_s=1e-4).encode())
            else:
                decode(item.payload, limits, Accepted)
    finally:
        print(json.dumps({"cpu_s": time.process_time() - (cpu0 or 0.0)}), flush=True)
        bus.close()
    return 0


def router_main(endpoint: str, lifetime_s: float = 900.0) -> int:
    """A router session on ``endpoint`` until stdin closes; then its CPU seconds since
    "go" arrived on stdin."""
    bus = ZenohTransport(BusOptions(listen=(endpoint,), mode="router", multicast_scouting=False))
    try:
        print("ready", flush=True)
        sys.stdin.readline()                       # "go": the measured steps begin
        cpu0 = time.process_time()
        sys.stdin.readline()                       # EOF: done
        print(json.dumps({"cpu_s": time.process_time() - cpu0}), flush=True)
    finally:
        bus.close()
    return 0


def _child(args: list[str], **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), *args], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, **kw)


def measure(n_agents: int, steps: int, warmup: int, mode: str = "peer") -> dict:
    """One run at ``n_agents`` (6, 12 or 24: the paper scenarios' sizes), every session in
    Zenoh ``mode`` ("peer": linked to the router and, by gossip, to each other, as a run's
    roles are by default; "client": each linked to the router only, which forwards
    everything); see the module docstring for what it returns."""
    sz = sizes(SCENARIOS[n_agents])
    limits = limits_of(sz)
    ns = f"bench/{uuid.uuid4().hex[:12]}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = _child(["--router", ep], stdin=subprocess.PIPE)
    agents: list[subprocess.Popen] = []
    bus = None
    try:
        if router.stdout.readline().strip() != "ready":
            raise BusBenchError("bench_bus_floor: the router process did not start")
        bus = ZenohTransport(BusOptions(namespace=ns, connect=(ep,), mode=mode,
                                        multicast_scouting=False))
        bus.subscribe(keys.proposals(ns))
        tokens = {keys.alive(ns, "agent", i) for i in range(1, n_agents + 1)}
        for t in tokens:
            bus.watch_liveliness(t)
        for i in range(1, n_agents + 1):
            agents.append(_child(["--agent", ns, ep, str(i), json.dumps(sz), mode]))
        up: set[str] = set()
        while up != tokens:
            ev = _wait(bus, lambda it: isinstance(it, LivelinessEvent) and it.alive,
                       READY_TIMEOUT_S, "the agents' liveliness tokens")
            up.add(ev.key)
        rng = np.random.default_rng(0)
        y, u = rng.normal(0, 1e-5, sz["n_obs"]), np.zeros(sz["n_inputs"])
        U, live = np.zeros((sz["n_inputs"], sz["n_moves"])), np.ones(n_agents, dtype=bool)
        times, cpu0 = [], None
        for k in range(-warmup, steps):
            if k == 0:
                router.stdin.write("go\n")
                router.stdin.flush()
                cpu0 = time.process_time()
            t0 = time.perf_counter()
            first = time.monotonic() + (READY_TIMEOUT_S if k == -warmup else 0.0)
            # negative k are warm-up steps, published as k + warmup + steps (> every
            # measured k) so that the agents' CPU clock starts at measured k = 0
            kk = k if k >= 0 else steps + warmup + k
            bus.publish(keys.measurement(ns), Measurement(k=kk, t=0.02 * kk, y=y, u=u).encode())
            got: set[int] = set()
            while len(got) < n_agents:
                item = bus.receive(timeout=0.2)
                if isinstance(item, Message) and item.key.startswith(f"{ns}/agent/"):
                    prop = decode(item.payload, limits, Proposal)
                    if prop.k == kk:
                        got.add(prop.agent_id)
                elif item is None and time.monotonic() > first + STEP_TIMEOUT_S:
                    if k == -warmup and not got:     # subscriptions still propagating
                        bus.publish(keys.measurement(ns),
                                    Measurement(k=kk, t=0.02 * kk, y=y, u=u).encode())
                        first = time.monotonic()
                        continue
                    raise BusBenchError(f"bench_bus_floor: step {k}: {len(got)} of "
                                        f"{n_agents} proposals")
            bus.publish(keys.accepted(ns), Accepted(k=kk, p=1, U=U, live=live,
                                                    done=True).encode())
            if k >= 0:
                times.append(time.perf_counter() - t0)
        own_cpu = time.process_time() - cpu0
        time.sleep(0.2)                              # the last Accepted reaches the agents
    finally:
        cpus = []
        for p in agents:
            if p.poll() is None and bus is not None:
                bus.publish(keys.accepted(ns), STOP)
        for p in agents:
            try:
                out, _ = p.communicate(timeout=5.0)
                cpus.append(json.loads(out.strip().splitlines()[-1])["cpu_s"])
            except (subprocess.TimeoutExpired, ValueError, IndexError):
                _stop(p)
        router_cpu = None
        if router.poll() is None:
            try:
                out, _ = router.communicate(timeout=5.0)     # closes its stdin: done
                router_cpu = json.loads(out.strip().splitlines()[-1])["cpu_s"]
            except (subprocess.TimeoutExpired, ValueError, IndexError, OSError):
                _stop(router)
        if bus is not None:
            bus.close()
    if len(cpus) != n_agents or router_cpu is None:
        raise BusBenchError("bench_bus_floor: a child did not report its CPU")
    per = 1e3 / steps
    agents_ms = float(np.sum(cpus)) * per
    return {"agents": n_agents, "mode": mode, **sz, "steps": steps,
            "step_ms": distribution(times, ("median", "p99"), scale=1e3),
            "cpu_ms_per_step": {"per_agent": agents_ms / n_agents, "agents": agents_ms,
                                "router": router_cpu * per, "plant_coordinator": own_cpu * per,
                                "all": agents_ms + (router_cpu + own_cpu) * per}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[6, 12, 24],
                    choices=sorted(SCENARIOS), help="agent counts (default 6 12 24)")
    ap.add_argument("--steps", type=int, default=300, help="measured steps (default 300)")
    ap.add_argument("--warmup", type=int, default=30, help="unmeasured steps first (default 30)")
    ap.add_argument("--mode", choices=("peer", "client"), default="peer",
                    help="Zenoh mode of every session (default peer: linked to each other "
                         "by gossip, as a run's roles are)")
    ap.add_argument("--out", type=Path, help="write bus_floor.json here")
    ap.add_argument("--agent", nargs=5, metavar=("NS", "EP", "I", "SIZES", "MODE"),
                    help=argparse.SUPPRESS)
    ap.add_argument("--router", metavar="EP", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.agent:
        return agent_main(a.agent[0], a.agent[1], int(a.agent[2]), a.agent[3], a.agent[4])
    if a.router:
        return router_main(a.router)
    if a.steps < 1 or a.warmup < 1:
        ap.error("--steps and --warmup must be >= 1")
    rows = []
    for n in a.agents:
        print(f"bench_bus_floor: {n} agents ({SCENARIOS[n]}), {a.mode} mode, {a.steps} steps ...",
              flush=True)
        try:
            rows.append(measure(n, a.steps, a.warmup, a.mode))
        except BusBenchError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        r = rows[-1]
        c = r["cpu_ms_per_step"]
        print(f"  step median {r['step_ms']['median']:.2f} ms (p99 {r['step_ms']['p99']:.2f}); "
              f"CPU per step: all {c['all']:.1f} ms = agents {c['agents']:.1f} "
              f"({c['per_agent']:.2f} each) + router {c['router']:.1f} + plant/coordinator "
              f"{c['plant_coordinator']:.1f}", flush=True)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "bus_floor.json").write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
