"""Bus floor: Zenoh ping-pong round trip between two of our processes (docs/design.md
section 9).

The parent process listens on loopback ``tcp/127.0.0.1:<free port>`` (multicast scouting
off, a fresh namespace); a child process started with ``subprocess`` connects to it, declares
a liveliness token when its subscription is in place, and answers every ping. Both sides use
our `ZenohTransport` (Zenoh callback → queue → node thread, as the real roles do), so the
figures are what one bus hop costs the loop, nothing less. Three exchanges, each with our
real message sizes of the paper case (one agent's Proposal U_i 5×1, the Accepted
trajectories U 30×1 with a live mask of 6):

  proposal   the encoded Proposal bytes, echoed back unchanged (transport only)
  accepted   the encoded Accepted bytes, echoed back unchanged (transport only)
  iteration  the coordinator → agent → coordinator exchange of one iteration without the
             solve: the parent publishes an Accepted, the child decodes it (validated, as an
             agent does), encodes a Proposal and publishes it, the parent decodes it.
             This is the bus round trip of the figure of merit ``overhead_ratio``.

Topologies: ``direct`` — the parent listens, the child connects (peer ↔ peer); ``routed`` —
as `launch.py run --transport zenoh` wires its roles: a third process opens a Zenoh router
session on the port and both peers connect to it (peers may then find each other by gossip
and link directly, or stay routed: this measures which it costs). The headline ``rtt_us`` is
the iteration exchange of the routed topology, the one the distributed run uses.

Plus the in-process codec cost (encode + decode, µs) of both messages. Each exchange runs
``warmup`` unmeasured round trips, then ``reps`` measured ones, one at a time (the next ping
goes out when the pong is in); median and p99 in µs.

    python benchmarks/bench_bus.py [--quick] [--reps N]

`run(quick) -> dict` is what `launch.py bench` calls. The child is cleaned up by pid: a stop
message, then terminate, then kill, each with a timeout.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bus_schemas import keys  # noqa: E402
from bus_schemas.messages import Accepted, Limits, Proposal, decode  # noqa: E402
from bus_schemas.transport import LivelinessEvent, Message  # noqa: E402
from bus_schemas.zenoh_transport import BusOptions, ZenohTransport  # noqa: E402
from launcher.summary import distribution  # noqa: E402

PAPER_INPUTS = 30          # m
PAPER_AGENTS = 6           # S
PAPER_INPUTS_PER_AGENT = 5  # m_i
PAPER_MOVES = 1            # Nu
EXCHANGES = ("proposal", "accepted", "iteration")
READY_TIMEOUT_S = 30.0
PONG_TIMEOUT_S = 5.0
STOP = b"stop"


class BusBenchError(RuntimeError):
    """The echo process did not come up, answer, or go away in time."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def paper_limits() -> Limits:
    """Decoding limits of the paper case (r is not needed by these two messages)."""
    return Limits(n_obs=None, n_inputs=PAPER_INPUTS, n_agents=PAPER_AGENTS,
                  inputs_per_agent=(PAPER_INPUTS_PER_AGENT,) * PAPER_AGENTS,
                  n_moves=PAPER_MOVES)


def sample_messages(seed: int = 0) -> tuple[Proposal, Accepted]:
    """One agent's Proposal (U_i (5, 1) V) and the Accepted (U (30, 1) V, live (6,)) of the
    paper case, with random voltages in [0, 150] V (seeded)."""
    rng = np.random.default_rng(seed)
    prop = Proposal(agent_id=1, k=123, p=4, U=rng.uniform(0, 150, (PAPER_INPUTS_PER_AGENT, PAPER_MOVES)),
                    cost=1.25e3, status="solved", solver_iterations=7, solve_time_s=1.5e-4)
    acc = Accepted(k=123, p=4, U=rng.uniform(0, 150, (PAPER_INPUTS, PAPER_MOVES)),
                   live=np.ones(PAPER_AGENTS, dtype=bool), done=False)
    return prop, acc


def stats_us(seconds) -> dict:
    """{median, p99, min, n} in µs of a list of durations in s."""
    return distribution(seconds, ("median", "p99", "min", "n"), scale=1e6)


def codec_us(reps: int = 2000) -> dict:
    """Median µs of encode + decode (validated) of each message, in process."""
    prop, acc = sample_messages()
    limits = paper_limits()
    out = {}
    for name, msg, cls in (("proposal", prop, Proposal), ("accepted", acc, Accepted)):
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            decode(msg.encode(), limits, cls)
            times.append(time.perf_counter() - t0)
        out[name] = {"encode_decode_us": stats_us(times)["median"], "bytes": len(msg.encode())}
    return out


# ----------------------------------------------------------------------------------- child

def messages_until_stop(bus: ZenohTransport, lifetime_s: float):
    """The messages ``bus`` delivers, until the stop message or ``lifetime_s`` (a child never
    outlives its parent); liveliness events are skipped."""
    deadline = time.monotonic() + lifetime_s
    while time.monotonic() < deadline:
        item = bus.receive(timeout=0.5)
        if not isinstance(item, Message):
            continue
        if item.payload == STOP:
            return
        yield item


def echo_main(ns: str, endpoint: str, lifetime_s: float = 600.0) -> int:
    """The child: connect, subscribe to ``<ns>/bench/ping/*``, declare the readiness token,
    then answer until the stop message (or ``lifetime_s``, so it never outlives its parent).

    ``ping/proposal`` and ``ping/accepted`` are echoed unchanged; ``ping/iteration`` carries an
    Accepted that is decoded and answered with an encoded Proposal of agent 1."""
    limits = paper_limits()
    prop, _ = sample_messages(1)
    bus = ZenohTransport(BusOptions(namespace=ns, connect=(endpoint,), multicast_scouting=False))
    try:
        bus.subscribe(f"{ns}/bench/ping/*")
        bus.declare_token(keys.alive(ns, "bench", 1))
        pong = {x: f"{ns}/bench/pong/{x}" for x in EXCHANGES}
        for item in messages_until_stop(bus, lifetime_s):
            kind = item.key.rsplit("/", 1)[-1]
            if kind == "iteration":
                acc = decode(item.payload, limits, Accepted)
                reply = Proposal(agent_id=1, k=acc.k, p=acc.p + 1, U=prop.U, cost=prop.cost,
                                 status=prop.status, solver_iterations=prop.solver_iterations,
                                 solve_time_s=prop.solve_time_s).encode()
                bus.publish(pong["iteration"], reply)
            elif kind in pong:
                bus.publish(pong[kind], item.payload)
    finally:
        bus.close()
    return 0


# ---------------------------------------------------------------------------------- parent

def _wait(bus: ZenohTransport, predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise BusBenchError(f"bench_bus: timed out after {timeout:.0f} s waiting for {what}")
        item = bus.receive(timeout=min(left, 0.2))
        if item is not None and predicate(item):
            return item


def _stop_child(proc: subprocess.Popen, bus: ZenohTransport | None, ns: str) -> None:
    """Stop message, then SIGTERM, then SIGKILL, each with a timeout (by pid)."""
    if proc.poll() is None and bus is not None and not bus.closed:
        try:
            bus.publish(f"{ns}/bench/ping/proposal", STOP)
            proc.wait(timeout=3.0)
        except (subprocess.TimeoutExpired, Exception):  # noqa: BLE001 - escalate below
            pass
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=3.0)


def router_main(endpoint: str, lifetime_s: float = 600.0) -> int:
    """The router child of the ``routed`` topology: a router session listening on
    ``endpoint`` until stdin closes (the parent is gone or done) or ``lifetime_s``."""
    import select

    bus = ZenohTransport(BusOptions(listen=(endpoint,), mode="router", multicast_scouting=False))
    try:
        print("ready", flush=True)
        select.select([sys.stdin], [], [], lifetime_s)
    finally:
        bus.close()
    return 0


def _stop(proc: subprocess.Popen, timeout: float = 3.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout)


def measure_round_trips(reps: int, warmup: int, topology: str = "direct") -> dict:
    """Start the echo child (and for ``routed`` the router child), run the three exchanges,
    return {exchange: stats_us}."""
    if topology not in ("direct", "routed"):
        raise ValueError(f"topology must be 'direct' or 'routed', got {topology!r}")
    ns = f"bench/{uuid.uuid4().hex[:12]}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    prop, acc = sample_messages()
    payload = {"proposal": prop.encode(), "accepted": acc.encode(), "iteration": acc.encode()}
    limits = paper_limits()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    router = None
    if topology == "routed":
        router = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--router", ep],
                                  cwd=REPO, env=env, stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = router.stdout.readline()
        if line.strip() != "ready":
            _stop(router)
            raise BusBenchError("bench_bus: the router process did not start")
        opts = BusOptions(namespace=ns, connect=(ep,), multicast_scouting=False)
    else:
        opts = BusOptions(namespace=ns, listen=(ep,), multicast_scouting=False)
    bus = ZenohTransport(opts)
    proc = None
    try:
        for x in EXCHANGES:
            bus.subscribe(f"{ns}/bench/pong/{x}")
        token = keys.alive(ns, "bench", 1)
        bus.watch_liveliness(token)
        proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--echo", ns, ep],
                                cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        _wait(bus, lambda it: isinstance(it, LivelinessEvent) and it.key == token and it.alive,
              READY_TIMEOUT_S, "the echo process's liveliness token")
        out = {}
        for x in EXCHANGES:
            key_ping, key_pong = f"{ns}/bench/ping/{x}", f"{ns}/bench/pong/{x}"
            # the first pong also proves the child's subscription reached us
            first = time.monotonic() + READY_TIMEOUT_S
            while True:
                bus.publish(key_ping, payload[x])
                item = bus.receive(timeout=0.2)
                if isinstance(item, Message) and item.key == key_pong:
                    break
                if time.monotonic() > first:
                    raise BusBenchError(f"bench_bus: no answer on {key_pong}")
            while bus.receive(timeout=0.05) is not None:   # late duplicates of the probes
                pass
            times = []
            for n in range(warmup + reps):
                t0 = time.perf_counter()
                bus.publish(key_ping, payload[x])
                item = _wait(bus, lambda it: isinstance(it, Message) and it.key == key_pong,
                             PONG_TIMEOUT_S, f"pong {n} on {key_pong}")
                if x == "iteration":
                    decode(item.payload, limits, Proposal)
                t1 = time.perf_counter()
                if n >= warmup:
                    times.append(t1 - t0)
            out[x] = stats_us(times)
        return out
    finally:
        if proc is not None:
            _stop_child(proc, bus, ns)
            if proc.stderr is not None:
                err = proc.stderr.read().decode(errors="replace").strip()
                proc.stderr.close()
                if proc.returncode not in (0, None) and err:
                    print(f"bench_bus: echo process stderr:\n{err[-2000:]}", file=sys.stderr)
        bus.close()
        if router is not None:
            router.stdin.close()
            try:
                router.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                _stop(router)
            router.stdout.close()


def run(quick: bool = False, reps: int | None = None) -> dict:
    """Bus floor figures (see the module docstring).

    Returns {"rtt_us": {median, p99} of the routed iteration exchange, "exchanges": {name:
    {median, p99, min, n}} of the routed topology, "direct": the same for peer ↔ peer,
    "codec": {proposal|accepted: {encode_decode_us, bytes}}, "reps", "warmup", "transport":
    description}. ``quick``: 200 round trips per exchange (else 3000)."""
    reps = reps if reps is not None else (200 if quick else 3000)
    warmup = max(20, reps // 10)
    direct = measure_round_trips(reps, warmup, "direct")
    rt = measure_round_trips(reps, warmup, "routed")
    return {"rtt_us": {"median": rt["iteration"]["median"], "p99": rt["iteration"]["p99"]},
            "exchanges": rt, "direct": direct, "codec": codec_us(500 if quick else 5000),
            "reps": reps,
            "warmup": warmup,
            "transport": "ZenohTransport peers on tcp/127.0.0.1 (routed: both connected to a "
                         "router process, as launch.py wires the roles), multicast scouting "
                         "off, express, congestion control BLOCK"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="200 round trips per exchange")
    ap.add_argument("--reps", type=int, default=None, help="round trips per exchange")
    ap.add_argument("--echo", nargs=2, metavar=("NS", "EP"), help=argparse.SUPPRESS)
    ap.add_argument("--router", metavar="EP", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.echo:
        return echo_main(*args.echo)
    if args.router:
        return router_main(args.router)
    res = run(args.quick, args.reps)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
