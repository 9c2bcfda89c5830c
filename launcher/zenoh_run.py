"""`launch.py run --transport zenoh`: plant, coordinator and S agents as separate OS processes
on Zenoh, with fault drills (docs/design.md sections 1, 6, 10).

The launcher opens a Zenoh router session on a free loopback port (plus any ``--listen``
endpoints, so outside processes can join), spawns every role with `launcher/roles.py` connected
to it, watches the bus (commands, measurements, liveliness, telemetry), performs ``--kill I@K``
(SIGKILL before step K) and ``--restart I@K`` (in ``--clock sim`` the plant is paused while
the agent starts, so the restart lands at step K), and finally gathers the roles' files into the
run directory's summary. Children log to ``DIR/logs/``; they die with the launcher (parent-death
signal and parent checks) and stop on Ctrl-C, so no orphan is left behind.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bus_schemas import keys
from bus_schemas.messages import Command, Measurement, RejectCounter
from bus_schemas.transport import LivelinessEvent, Message
from bus_schemas.zenoh_transport import BusOptions, ZenohTransport
from launcher.results import failed_agents_report, summarize
from launcher.roles import ready_timeout_for, write_run_config
from launcher.system import build_system

LAUNCH_PY = Path(__file__).resolve().parent.parent / "launch.py"


class RunFailed(RuntimeError):
    """A role process died or the run did not finish in time; the message says which."""


def free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Children:
    """The spawned role processes, by name; all are stopped by `stop_all`."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: dict = {}
        self._logs = []

    def spawn(self, name: str, argv: list) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "ab")
        self._logs.append(log)
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def kill(self, name: str) -> bool:
        proc = self.procs.get(name)
        if proc is None or proc.poll() is not None:
            return False
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        return True

    def wait(self, name: str, timeout: float) -> int | None:
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop_all(self, grace_s: float = 3.0) -> None:
        alive = [p for p in self.procs.values() if p.poll() is None]
        for p in alive:
            p.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + grace_s
        for p in alive:
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for log in self._logs:
            log.close()


def _role_argv(role: str, run_dir: Path, endpoint: str, bus: BusOptions,
               agent_id: int | None = None, n_agents: int | None = None) -> list:
    argv = [sys.executable, str(LAUNCH_PY), role, "--run-config", str(run_dir / "run-config.json"),
            "--out", str(run_dir / "roles"), "--parent-pid", str(os.getpid()),
            "--offline-cache", str(run_dir / "offline"), "--connect", endpoint,
            "--namespace", bus.namespace, "--no-multicast"]
    if n_agents is not None:
        argv += ["--ready-timeout", str(ready_timeout_for(n_agents))]
    if bus.config_file:
        argv += ["--zenoh-config", bus.config_file]
    if agent_id is not None:
        argv += ["--id", str(agent_id)]
    return argv


def run_zenoh(cfg, run_dir, bus: BusOptions, model=None, progress=None, on_item=None,
              timeout_s: float | None = None):
    """Run ``cfg`` as separate processes; returns (summary, records, trajectory)."""
    from launcher.system import load_run_model
    from plant.statics import bounded_least_squares

    run_dir = Path(run_dir)
    for sub in ("logs", "roles", "offline"):
        (run_dir / sub).mkdir(parents=True, exist_ok=True)
    write_run_config(cfg, run_dir / "run-config.json")
    model = load_run_model(cfg) if model is None else model
    t0 = time.perf_counter()
    system = build_system(cfg, model, cache_dir=run_dir / "offline")
    for i in system.agent_ids:                # validate every agent's model before spawning
        system.reduced[i]
    system.warm_cache()                       # estimator + MPC matrices, once for all agents
    build_s = time.perf_counter() - t0
    bvls = bounded_least_squares(model)

    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = ZenohTransport(BusOptions(namespace=bus.namespace, connect=bus.connect,
                                        listen=(endpoint, *bus.listen), mode="router",
                                        config_file=bus.config_file,
                                        multicast_scouting=False))
    ns = bus.namespace
    session.subscribe(keys.command(ns))
    session.subscribe(keys.measurement(ns))
    session.subscribe(keys.telemetry(ns))
    session.watch_liveliness(keys.alive_all(ns))
    limits = system.limits()
    rejects = RejectCounter("launcher")
    children = Children(run_dir / "logs")
    kill_log, restart_log = [], []
    pending_kills = sorted(cfg.kill, key=lambda e: e.step)
    pending_restarts = sorted(cfg.restart, key=lambda e: e.step)
    agent_pids = {}

    def spawn_agent(i):
        proc = children.spawn(f"agent-{i}", _role_argv("agent", run_dir, endpoint, bus, i))
        agent_pids[i] = proc.pid

    def events_before(step):
        for ev in [e for e in pending_kills if e.step == step]:
            pending_kills.remove(ev)
            t_kill = time.time()
            if children.kill(f"agent-{ev.agent}"):
                kill_log.append({"id": ev.agent, "step": step, "wall_s": t_kill})
        for ev in [e for e in pending_restarts if e.step == step]:
            pending_restarts.remove(ev)
            spawn_agent(ev.agent)
            restart_log.append({"id": ev.agent, "step": step, "wall_s": time.time()})
            if cfg.clock == "sim":
                _hold_plant_until_live(ev.agent)

    def _hold_plant_until_live(i):
        """Sim clock: freeze simulated time (SIGSTOP the plant) while agent i starts, so the
        restart takes effect at the step it was asked for, whatever the start-up costs."""
        plant_proc = children.procs["plant"]
        key = keys.alive(ns, keys.ROLE_AGENT, i)
        plant_proc.send_signal(signal.SIGSTOP)
        try:
            t_end = time.monotonic() + 120.0
            while time.monotonic() < t_end:
                item = session.receive(0.1)
                if item is not None and on_item is not None:
                    on_item(item)
                if isinstance(item, LivelinessEvent) and item.key == key and item.alive:
                    return
                if children.procs[f"agent-{i}"].poll() is not None:
                    return                    # it failed to start: see its log; go on
        finally:
            plant_proc.send_signal(signal.SIGCONT)

    budget = timeout_s if timeout_s is not None else (
        120.0 + ready_timeout_for(len(system.agent_ids))
        + cfg.steps * (1.0 if cfg.clock == "sim" else 2 * cfg.ts))
    t_start = time.monotonic()
    last_k = -1
    try:
        children.spawn("coordinator", _role_argv("coordinator", run_dir, endpoint, bus,
                                                 n_agents=len(system.agent_ids)))
        for i in system.agent_ids:
            spawn_agent(i)
        children.spawn("plant", _role_argv("plant", run_dir, endpoint, bus))
        while children.procs["plant"].poll() is None:
            if time.monotonic() - t_start > budget:
                raise RunFailed(f"the run did not finish within {budget:.0f} s "
                                f"(last step {last_k}); see {run_dir / 'logs'}")
            item = session.receive(0.05)
            if item is None:
                continue
            if on_item is not None:
                on_item(item)
            if isinstance(item, LivelinessEvent) or not isinstance(item, Message):
                continue
            if item.key == keys.command(ns):
                cmd = rejects.decode(item.payload, limits, Command, key=item.key)
                if cmd is not None:
                    events_before(cmd.k + 1)
            elif item.key == keys.measurement(ns):
                meas = rejects.decode(item.payload, limits, Measurement, key=item.key)
                if meas is not None and meas.k > last_k:
                    last_k = meas.k
                    if meas.k == 0:
                        events_before(0)
                    if progress is not None:
                        progress(meas.k, cfg.steps, None)
        plant_rc = children.procs["plant"].returncode
        if plant_rc != 0 and not _finished(run_dir / "roles" / "plant.json"):
            raise RunFailed(f"the plant process exited with {plant_rc}; "
                            f"see {run_dir / 'logs' / 'plant.log'}")
        if plant_rc != 0:
            print(f"launch.py run: warning: the plant process exited with {plant_rc} after "
                  f"writing its results; see {run_dir / 'logs' / 'plant.log'}", file=sys.stderr)
        children.wait("coordinator", 15.0)
        for i in list(agent_pids):
            children.wait(f"agent-{i}", 5.0)
    finally:
        children.stop_all()
        session.close()
    return _gather(cfg, run_dir, bvls.residual_rms_m, kill_log, restart_log, rejects, build_s)


def _finished(role_file: Path) -> bool:
    """True when a role's result file says it ran to the end (``why == "done"``): an exit
    code lost after that (a crash while the process went down) loses nothing of the run."""
    try:
        return json.loads(role_file.read_text()).get("why") == "done"
    except (OSError, ValueError, AttributeError):
        return False


def _read_json(path: Path, what: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RunFailed(f"{what} left no readable {path.name}: {e}") from None


def _gather(cfg, run_dir: Path, bvls_rms_m, kill_log, restart_log, rejects, build_s):
    roles = run_dir / "roles"
    with np.load(roles / "plant.npz") as f:
        traj = {k: f[k] for k in f.files}
    plant = _read_json(roles / "plant.json", "the plant")
    coord = _read_json(roles / "coordinator.json", "the coordinator")
    rejected = dict(rejects.counts)
    role_files = [plant, coord] + [_read_json(p, p.stem) for p in sorted(roles.glob("agent-*.json"))]
    for role in role_files:
        for kind, n in role.get("rejected", {}).items():
            rejected[kind] = rejected.get(kind, 0) + n
    records = coord["records"]
    steps = [r for r in records if r["kind"] == "step"]
    latency = plant.get("command_latency_ms", [])
    summary = summarize(cfg, traj, steps, bvls_rms_m, transport="zenoh",
                        failed_agents=failed_agents_report(kill_log, coord["events"],
                                                             traj["rms_m"]),
                        rejected=rejected, deadline_misses=plant.get("deadline_misses", 0),
                        extra={"build_s": build_s, "restarted_agents": restart_log,
                               "plant_rejected_commands": plant.get("rejected_commands", 0),
                               "coordinator_lost": any(e.get("event") == "coordinator-lost"
                                                       for e in plant.get("events", [])),
                               "late_agent_events": sum(e["event"] == "agent-late"
                                                        for e in coord["events"]),
                               "command_latency_ms": {
                                   "median": float(np.median(latency)) if latency else None,
                                   "p99": float(np.percentile(latency, 99)) if latency else None}})
    events = [dict(e, kind="event") for e in coord["events"]]
    events += [dict(e, kind="event", event="killed") for e in kill_log]
    return summary, records + events, traj
