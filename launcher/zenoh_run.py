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

import contextlib
import dataclasses
import functools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bus_schemas import keys
from bus_schemas.messages import Command, Measurement, RejectCounter
from bus_schemas.transport import (PROCESS_TRANSPORT, LivelinessEvent, Message, ProcessOptions,
                                   open_transport, process_transport)
from launcher.results import write_text_atomic
from launcher.summary import collect_summary, distribution, plant_report
from launcher.config import write_run_config
from launcher.roles import _realtime_request, ready_timeout
from launcher import role_server
from launcher.prog import PROG

LAUNCH_PY = Path(__file__).resolve().parent.parent / "launch.py"


class RunFailed(RuntimeError):
    """A role process died or the run did not finish in time; the message says which."""


def free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Children:
    """The spawned role processes, by name; all are stopped by `stop_all`. Each is forked
    from ``server`` (launcher/role_server.py) when it can serve, else started with
    subprocess; either way its own process, the launcher's child, logging to
    ``log_dir/<name>.log``."""

    def __init__(self, log_dir: Path, server=None):
        self.log_dir = log_dir
        self.server = server
        self.procs: dict = {}
        self._logs = []

    def spawn(self, name: str, argv: list, proc=None):
        """Start role ``name`` with ``argv`` ([python, launch.py, role, ...]): forked from the
        server, else with subprocess (``proc``: already forked)."""
        path = self.log_dir / f"{name}.log"
        if proc is None and self.server is not None:
            proc = self.server.spawn(argv[2:], path)
        if proc is None:
            log = open(path, "ab")
            self._logs.append(log)
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def spawn_all(self, roles: list) -> list:
        """`spawn` of every (name, argv) of ``roles``, forked together when the server can."""
        forked = None
        if self.server is not None:
            forked = self.server.spawn_many([(argv[2:], self.log_dir / f"{name}.log")
                                             for name, argv in roles])
        return [self.spawn(name, argv, proc) for (name, argv), proc
                in zip(roles, forked or [None] * len(roles))]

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


def offline_cache_dir(run_dir: Path) -> Path:
    """Where a run keeps its offline matrices: the cache kept between runs
    (`launcher.system.default_cache_dir`), or ``run_dir/offline`` when that cannot be made."""
    from launcher.system import default_cache_dir

    d = default_cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        if os.access(d, os.W_OK | os.X_OK):
            return d
    except OSError:
        pass
    (run_dir / "offline").mkdir(parents=True, exist_ok=True)
    return run_dir / "offline"


def _role_argv(role: str, run_dir: Path, endpoint: str, bus: ProcessOptions,
               agent_id: int | None = None, keystore: str | None = None) -> list:
    """A role's command line: the run's files, then the bus options with which it joins the
    launcher's session at ``endpoint`` (`ProcessTransport.role_arguments`; with ``keystore``
    on TLS with its role's certificate and the run's ACL, else plain TCP, ``--insecure``)."""
    argv = [sys.executable, str(LAUNCH_PY), role, "--run-config", str(run_dir / "run-config.json"),
            "--out", str(run_dir / "roles"), "--parent-pid", str(os.getpid()),
            "--offline-cache", str(offline_cache_dir(run_dir)),
            *process_transport().role_arguments(bus, endpoint, keystore)]
    if agent_id is not None:
        argv += ["--id", str(agent_id)]
    return argv


def run_keystore(cfg, bus: ProcessOptions, insecure: bool):
    """(keystore directory or None, description, temporary directory to remove or None) of a
    run: ``--insecure`` → none; ``--keys DIR`` → that keystore (checked: a certificate for every
    role of the run); otherwise an ephemeral keystore made for this run alone in a private
    temporary directory (its CA key is never written: nothing more can be issued by it), removed
    when the run ends."""
    import tempfile

    from bus_schemas.keystore import (Keystore, KeystoreError, cert_name_for, create_keystore,
                                      role_names)
    from launcher.config import ConfigError

    if insecure:
        if bus.keys is not None:
            raise ConfigError("--keys and --insecure exclude each other")
        return None, "insecure", None
    if bus.keys is not None:
        try:
            ks = Keystore(bus.keys, open_keys_ok=bus.open_keys_ok)
            for name in role_names(cfg.n_agents):
                if name != cert_name_for("monitor"):
                    ks.files(name)
        except KeystoreError as e:
            raise ConfigError(f"--keys: {e}") from None
        return str(ks.path), str(ks.path), None
    tmp = tempfile.mkdtemp(prefix="reflector-keys-")
    create_keystore(tmp, cfg.n_agents, days=2, keep_ca_key=False, overwrite=True)
    return tmp, "ephemeral", tmp


def run_zenoh(cfg, run_dir, bus: ProcessOptions, model=None, progress=None, on_item=None,
              timeout_s: float | None = None, insecure: bool = False, on_phase=None):
    """Run ``cfg`` as separate processes; returns (summary, records, trajectory).

    Secure by default: mutual TLS on every link and the run's ACL (bus_schemas/zenoh_config.py)
    with ``bus.keys`` or an ephemeral keystore (`run_keystore`); ``insecure`` = plain TCP."""
    import shutil

    startup = StartupClock(on_phase or (lambda text, **info: None))
    if not bus.connect:       # (with --connect the bus opens first: a dead one is one line)
        startup.say(OPENING_THE_BUS if insecure else OPENING_THE_BUS + " (this run's TLS keys)")
    keystore, security, tmp_keys = run_keystore(cfg, bus, insecure)
    try:
        return _run_zenoh(cfg, run_dir, bus, model, progress, on_item, timeout_s, keystore,
                          security, startup)
    finally:
        if tmp_keys is not None:
            shutil.rmtree(tmp_keys, ignore_errors=True)


#: the first start-up phase of a run without --connect
OPENING_THE_BUS = "opening the bus"


def _run_zenoh(cfg, run_dir, bus: ProcessOptions, model, progress, on_item, timeout_s, keystore,
               security, startup):
    """`run_zenoh`'s body; ``startup`` (a `StartupClock`) says the start-up phases
    (``endpoint``: where the launcher's bus listens on loopback; ``keys``: its keystore).
    Ctrl-C (SIGINT) stops every role, which writes its files; the steps done are then
    gathered and raised as launcher.run.Interrupted."""
    run_dir = Path(run_dir)
    # the bus first: an unreachable --connect is one line, with nothing computed or written
    session, endpoint = _open_launcher_bus(cfg, bus, keystore)
    server = None
    try:
        _write_run_dir(cfg, run_dir)
        server = role_server.take()           # it imports while the launcher computes
        with startup.ticking():
            offline = _prepare_offline(cfg, run_dir, model, startup.say, server)
            _watch_the_bus(session, bus.namespace)
            _load_role_server(server, run_dir, startup.say)
    except BaseException:
        if server is not None:
            server.release()
        session.close()
        raise
    startup.say("starting the processes", endpoint=endpoint, keys=keystore)
    children = Children(run_dir / "logs", server)
    argv = functools.partial(_role_argv, run_dir=run_dir, endpoint=endpoint, bus=bus,
                             keystore=keystore)
    drills = Drills(cfg, bus.namespace, children, argv, session, on_item)
    watch = RunWatch(cfg, session, bus.namespace, offline.system, startup, drills, progress,
                     on_item)
    budget_s, t_start = _run_budget(cfg, timeout_s), time.monotonic()
    interrupted, failed = False, None
    stack = contextlib.ExitStack()
    try:
        _spawn_roles(children, argv, offline.system.agent_ids)
        if watch.plant_clock is not None:
            stack.enter_context(drill_priority())
        watch.until_the_plant_exits(children, t_start, budget_s, run_dir)
        _end_the_run(run_dir, children, watch)
    except KeyboardInterrupt:
        interrupted = True
        signal.signal(signal.SIGINT, signal.SIG_IGN)       # a second Ctrl-C: let them finish
    except RunFailed as e:
        failed = e
    finally:
        stack.close()
        children.stop_all()
        server.release()
        session.close()
    return _result(cfg, run_dir, offline, watch, children, security, startup, failed,
                   interrupted)


def _result(cfg, run_dir: Path, offline: "Offline", watch: "RunWatch", children, security: str,
            startup: "StartupClock", failed: "RunFailed | None", interrupted: bool):
    """(summary, records, trajectory) of a run that went to its end; a failed run raises its
    `RunFailed` with that result (``failed.result``, None when no step can be summarized), an
    interrupted one `launcher.run.Interrupted`. Each gathers with the same arguments
    (`_gather_run`)."""
    if failed is not None:
        # nothing lost: the steps done, from the roles' files or what the bus showed, go with
        # the failure (launch.py run writes them into the run directory and exits 1)
        try:
            failed.result = _gather_run(cfg, run_dir, offline, watch, children, security)
            failed.result[0]["failed"] = str(failed)
        except (RunFailed, OSError, KeyError, ValueError, IndexError):
            failed.result = None                 # nothing of the steps to summarize
        raise failed
    if interrupted:
        from launcher.run import Interrupted

        try:
            result = _gather_run(cfg, run_dir, offline, watch, children, security)
        except (RunFailed, OSError, KeyError, ValueError, IndexError):
            raise KeyboardInterrupt from None    # nothing of the steps to summarize
        finally:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        result[0]["interrupted"] = True
        raise Interrupted(result)
    summary, records, traj = _gather_run(cfg, run_dir, offline, watch, children, security)
    summary["hung_agents"] = watch.drills.hang_log
    summary["startup"] = startup.report()
    return summary, records, traj


def _open_launcher_bus(cfg, bus: ProcessOptions, keystore):
    """(session, endpoint): the launcher's session of the process transport, the run's meeting
    point (`ProcessTransport.launcher_options`: on a free loopback port, ``endpoint``, where
    the roles join, and where the user asked), with the launcher's certificate when there is
    a keystore."""
    options, endpoint = process_transport().launcher_options(
        bus, free_loopback_port(), keystore, realtime=cfg.clock == "realtime")
    return open_transport(PROCESS_TRANSPORT, options), endpoint


def _write_run_dir(cfg, run_dir: Path) -> None:
    """The run directory's ``logs/``, ``roles/`` and ``run-config.json`` (the roles read it)."""
    for sub in ("logs", "roles"):
        (run_dir / sub).mkdir(parents=True, exist_ok=True)
    write_run_config(cfg, run_dir / "run-config.json")


@dataclasses.dataclass(frozen=True)
class Offline:
    """The launcher's offline part of a run: the `System` (every agent's model validated, the
    shared matrices in the cache before any role starts), the summary's ``plant`` and the
    build time [s], and the bounded least-squares floor's residual RMS [m] (`floor_rms_m`)."""
    system: object
    plant_info: dict | None
    build_s: float
    bvls_rms_m: float | None = None     # None: computed when the run is gathered (`floor_rms_m`)

    def floor_rms_m(self) -> float:
        """`bvls_rms_m`, computed the first time it is asked for (when the run is gathered:
        its scipy.optimize import and solve are not on the way to step 0)."""
        if self.bvls_rms_m is None:
            from plant.statics import bounded_least_squares

            object.__setattr__(self, "bvls_rms_m",
                               bounded_least_squares(self.system.model).residual_rms_m)
        return self.bvls_rms_m


def _prepare_offline(cfg, run_dir: Path, model, say, server=None) -> Offline:
    """The run's `Offline` part; ``server`` (a role server) is asked to load the run as soon
    as the offline cache holds it (before `warm_cache` when the cache is warm, after it
    otherwise: the server never computes what this process computes), and loads it while
    this process goes on."""
    from launcher.system import build_system, load_run_model

    if model is None:
        say(f"building the FE model ({cfg.scenario})")
        model = load_run_model(cfg, offline_cache_dir(run_dir))
    say(f"offline matrices for {cfg.n_agents} agents")
    t0 = time.perf_counter()
    system = build_system(cfg, model, cache_dir=offline_cache_dir(run_dir))
    for i in system.agent_ids:            # validate every agent's model before spawning
        system.reduced[i]
    serving = server is not None and server.usable
    early = serving and system.cached_for_roles()   # (a warm cache: both read it at once)
    if serving and early:
        server.start_load(run_dir / "run-config.json", offline_cache_dir(run_dir),
                          run_dir / "logs" / "role-server.log")
    system.warm_cache()                   # estimator + MPC matrices, once for all agents
    if serving and not early:             # (what it computed is in the cache now)
        server.start_load(run_dir / "run-config.json", offline_cache_dir(run_dir),
                          run_dir / "logs" / "role-server.log")
    plant_info = plant_report(cfg, model, system.plant_model())
    build_s = time.perf_counter() - t0
    return Offline(system, plant_info, build_s)


def _watch_the_bus(session, ns: str) -> None:
    """What the launcher's session hears: commands, measurements, telemetry, every token."""
    session.subscribe(keys.command(ns))
    session.subscribe(keys.measurement(ns))
    session.subscribe(keys.telemetry(ns))
    session.watch_liveliness(keys.alive_all(ns))



def _load_role_server(server, run_dir: Path, say) -> None:
    """Let the role server (launcher/role_server.py), when it can serve, build the run's
    `System` from the offline cache the launcher just filled (`RoleServer.load`: the load
    `_prepare_offline` started)."""
    if server.usable:
        server.load(run_dir / "run-config.json", offline_cache_dir(run_dir),
                    run_dir / "logs" / "role-server.log", waiting=functools.partial(
                        say, "preparing the role processes (imports, numba's kernels, the "
                        "offline matrices)"))

def _spawn_roles(children, argv, agent_ids) -> None:
    """The coordinator, every agent, then the plant (which waits for them all), forked in one
    request when the role server serves."""
    children.spawn_all([("coordinator", argv("coordinator")),
                        *((f"agent-{i}", argv("agent", agent_id=i)) for i in agent_ids),
                        ("plant", argv("plant"))])


def _run_budget(cfg, timeout_s: float | None) -> float:
    """How long [s] the run may take before it fails: ``timeout_s``, else the roles' ready
    timeout and a margin per step."""
    if timeout_s is not None:
        return timeout_s
    return 120.0 + ready_timeout(cfg) + cfg.steps * (1.0 if cfg.clock == "sim" else 2 * cfg.ts)


def _by_step(events) -> list:
    return sorted(events, key=lambda e: e.step)


class Drills:
    """The run's fault drills (``--kill``, ``--hang``, ``--resume``, ``--restart``), each
    fired before the step it names (or at once when that step has passed: real time drops
    messages for a busy peer), and what each did: ``kill_log`` (agents), ``role_kills``
    (coordinator or plant), ``hang_log``, ``restart_log``."""

    def __init__(self, cfg, ns: str, children, argv, session, on_item):
        self.ns, self.children, self.argv = ns, children, argv
        self.session, self.on_item = session, on_item
        self.hold_plant = cfg.clock == "sim"
        self.kills, self.hangs = _by_step(cfg.kill), _by_step(cfg.hang)
        self.resumes, self.restarts = _by_step(cfg.resume), _by_step(cfg.restart)
        self.kill_log, self.restart_log, self.hang_log, self.role_kills = [], [], [], []

    @staticmethod
    def _due(pending: list, step: int) -> list:
        due = [e for e in pending if e.step <= step]
        for ev in due:
            pending.remove(ev)
        return due

    def _alive(self, name: str):
        proc = self.children.procs.get(name)
        return proc if proc is not None and proc.poll() is None else None

    def fire_before(self, step: int) -> None:
        """The drills due before ``step``, also those of earlier steps not fired yet."""
        for ev in self._due(self.kills, step):
            t_kill = time.time()
            if isinstance(ev.agent, str):         # --kill coordinator@K / plant@K
                if self.children.kill(ev.agent):
                    self.role_kills.append({"role": ev.agent, "step": step, "wall_s": t_kill})
            elif self.children.kill(f"agent-{ev.agent}"):
                self.kill_log.append({"id": ev.agent, "step": step, "wall_s": t_kill})
        for ev in self._due(self.hangs, step):   # --hang I@K: SIGSTOP, resumed after the run
            proc = self._alive(f"agent-{ev.agent}")
            if proc is not None:
                proc.send_signal(signal.SIGSTOP)
                self.hang_log.append({"id": ev.agent, "step": step, "wall_s": time.time()})
        for ev in self._due(self.resumes, step):  # --resume I@K: SIGCONT
            proc = self._alive(f"agent-{ev.agent}")
            hung = [h for h in self.hang_log if h["id"] == ev.agent and "resumed_step" not in h]
            if proc is not None and hung:
                proc.send_signal(signal.SIGCONT)
                hung[-1].update(resumed_step=step, resumed_wall_s=time.time())
        for ev in self._due(self.restarts, step):
            self.children.spawn(f"agent-{ev.agent}", self.argv("agent", agent_id=ev.agent))
            self.restart_log.append({"id": ev.agent, "step": step, "wall_s": time.time()})
            if self.hold_plant:
                self._hold_plant_until_live(ev.agent)

    def _hold_plant_until_live(self, i: int) -> None:
        """Sim clock: freeze simulated time (SIGSTOP the plant) while agent i starts, so the
        restart takes effect at the step it was asked for, whatever the start-up costs."""
        plant_proc = self.children.procs["plant"]
        key = keys.alive(self.ns, keys.ROLE_AGENT, i)
        plant_proc.send_signal(signal.SIGSTOP)
        try:
            t_end = time.monotonic() + 120.0
            while time.monotonic() < t_end:
                item = self.session.receive(0.1)
                if item is not None and self.on_item is not None:
                    self.on_item(item)
                if isinstance(item, LivelinessEvent) and item.key == key and item.alive:
                    return
                if self.children.procs[f"agent-{i}"].poll() is not None:
                    return                    # it failed to start: see its log; go on
        finally:
            plant_proc.send_signal(signal.SIGCONT)

    def resume_hung(self) -> None:
        """The drill is over: every agent still hung is let go, to see the end."""
        for h in self.hang_log:
            if "resumed_step" in h:
                continue
            proc = self._alive(f"agent-{h['id']}")
            if proc is not None:
                proc.send_signal(signal.SIGCONT)


class RunWatch:
    """The launcher's session while the plant runs: every item it receives goes to
    ``on_item`` and into the `BusRecord` (``seen``); the agents' first tokens and the
    coordinator's and plant's count towards the start-up (`StartupClock`); each command seen
    fires the drills due before its next step (in real time the plant's clock,
    `PlantClock`, fires them too: the plant's step, not what this session saw)."""

    def __init__(self, cfg, session, ns: str, system, startup, drills, progress, on_item):
        self.cfg, self.session, self.ns = cfg, session, ns
        self.startup, self.drills, self.progress, self.on_item = startup, drills, progress, on_item
        self.n_agents = len(system.agent_ids)
        self.limits = system.limits()
        self.rejects = RejectCounter("launcher")
        self.seen = BusRecord(ns, self.limits, self.rejects)
        self.plant_clock = PlantClock(cfg.ts) if cfg.clock == "realtime" else None
        self.joined: set = set()
        self.last_k = -1

    def until_the_plant_exits(self, children, t_start: float, budget_s: float,
                              run_dir: Path) -> None:
        """Receive until the plant process ends; `RunFailed` ``budget_s`` after monotonic
        time ``t_start``."""
        while children.procs["plant"].poll() is None:
            if time.monotonic() - t_start > budget_s:
                raise RunFailed(f"the run did not finish within {budget_s:.0f} s "
                                f"(last step {self.last_k}); see {run_dir / 'logs'}")
            self.take(self.session.receive(0.05))

    def take(self, item) -> None:
        """One receive's ``item`` (None: nothing came)."""
        if self.last_k < 0:
            self.startup.heartbeat(len(self.joined), self.n_agents)
        if self.plant_clock is not None and \
                (due := self.plant_clock.step_now(time.monotonic())) is not None:
            self.drills.fire_before(due + 1)
        if item is None:
            return
        if self.on_item is not None:
            self.on_item(item)
        if isinstance(item, LivelinessEvent):
            self._token(item)
        elif isinstance(item, Message):
            self.seen.fold(item)
            self._message(item)

    def _token(self, item) -> None:
        # each agent's first token (its token may reach this session after the plant, which
        # saw them all, has published step 0: cross-key order)
        if item.alive and _is_agent_token(item.key) and item.key not in self.joined:
            self.joined.add(item.key)
            self.startup.say(f"agents joined {len(self.joined)} of {self.n_agents}",
                             counted=True)
            self.startup.joined(len(self.joined), self.n_agents)
        elif item.alive and self.last_k < 0:
            self.startup.token(item.key, self.ns, len(self.joined) == self.n_agents)

    def _message(self, item) -> None:
        if item.key == keys.command(self.ns):
            cmd = self.rejects.decode(item.payload, self.limits, Command, key=item.key)
            if cmd is not None:
                self.drills.fire_before(cmd.k + 1)
        elif item.key == keys.measurement(self.ns):
            meas = self.rejects.decode(item.payload, self.limits, Measurement, key=item.key)
            if meas is not None and self.plant_clock is not None:
                self.plant_clock.saw(meas.k, time.monotonic())
            if meas is not None and meas.k > self.last_k:
                self.last_k = meas.k
                if meas.k == 0:
                    self.startup.first_step()
                    self.drills.fire_before(0)
                if self.progress is not None:
                    self.progress(meas.k, self.cfg.steps, None)

    def drain(self, seconds: float = 2.0) -> None:
        """The last telemetry still on its way, for at most ``seconds`` (an outside peer may
        publish forever)."""
        drain_until = time.monotonic() + seconds
        while self.seen.fold(self.session.receive(0.05)) and time.monotonic() < drain_until:
            pass


def _end_the_run(run_dir: Path, children, watch: RunWatch) -> None:
    """After the plant's exit: hung agents let go, the plant's exit checked (`RunFailed` when
    it ended before its first step or the roles never joined; a warning when it failed after
    writing its results), the coordinator's and agents' ends awaited, the bus drained."""
    watch.drills.resume_hung()
    plant_rc = children.procs["plant"].returncode
    _fail_if_never_joined(run_dir, children)
    if plant_rc != 0 and not _finished(run_dir / "roles" / "plant.json"):
        if not (run_dir / "roles" / "plant.npz").exists() and not watch.seen.steps:
            raise RunFailed(f"the plant process exited with {plant_rc} before its first "
                            f"step; see {run_dir / 'logs' / 'plant.log'}")
    elif plant_rc != 0:
        print(f"{PROG} run: warning: the plant process exited with {plant_rc} after "
              f"writing its results; see {run_dir / 'logs' / 'plant.log'}", file=sys.stderr)
    children.wait("coordinator", 15.0)
    watch.drain()
    for name in [n for n in children.procs if n.startswith("agent-")]:
        children.wait(name, 5.0)


def _gather_run(cfg, run_dir: Path, offline: Offline, watch: RunWatch, children,
                security: str):
    """`_gather` of a run that ended (done, failed or interrupted: the same arguments), the
    summary's ``security`` set."""
    drills = watch.drills
    summary, records, traj = _gather(
        cfg, run_dir, offline.floor_rms_m(), drills.kill_log, drills.restart_log, watch.rejects,
        offline.build_s, seen=watch.seen, role_kills=drills.role_kills,
        exit_codes={n: p.returncode for n, p in children.procs.items()},
        plant_info=offline.plant_info, hang_log=drills.hang_log)
    summary["security"] = security_summary(security)
    return summary, records, traj


class PlantClock:
    """Which step a real-time plant is at, from the measurements this session saw: the plant
    publishes measurement k at t0 + k·Ts, and a busy session receives it late, never early, so
    t0 is at most the smallest (time received − k·Ts) seen. The drills of a real-time run
    fire by this clock: a session that falls behind the bus (telemetry of six agents on a
    loaded host) would otherwise fire them late, or never when the run ends first."""

    def __init__(self, ts: float):
        self.ts = float(ts)
        self.t0: float | None = None

    def saw(self, k: int, t: float) -> None:
        """Measurement ``k`` received at monotonic time ``t`` [s]."""
        t0 = t - k * self.ts
        self.t0 = t0 if self.t0 is None else min(self.t0, t0)

    def step_now(self, t: float) -> int | None:
        """The step whose period contains monotonic time ``t`` [s] (None before any)."""
        if self.t0 is None:
            return None
        return int((t - self.t0) // self.ts)


@contextlib.contextmanager
def drill_priority():
    """Real time: the thread that watches the bus and fires the drills at the roles' SCHED_RR
    priority while the run goes (launcher/roles.py `_realtime_priority`; reset on fork: an
    agent a drill restarts builds its model at normal priority), its policy as before after.
    On a loaded host this thread at normal priority fell behind the bus by 1.5 s and more (a
    drill at step 100 of a 20 ms period fired at step 185; one due in the last steps never). Without the
    privilege it stays as it is."""
    rr, _ = _realtime_request()
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_RR | os.SCHED_RESET_ON_FORK, os.sched_param(rr))
    except (OSError, AttributeError, ValueError):
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, before[0], before[1])


def process_age_s() -> float | None:
    """Seconds since this process started (Linux: /proc), None where that is not known."""
    try:
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


class StartupClock:
    """The start-up of a run as the launcher sees it: each phase said (``say(text, **info)``,
    passed on to the caller's), a line at least every `HEARTBEAT_S` while nothing else is
    said (what the run waits for), and the time of the first step: ``report()`` (the
    summary's ``startup``: seconds since the launcher's process started, the start of Python
    included)."""

    HEARTBEAT_S = 2.0

    def __init__(self, say):
        self._say = say
        self.t0 = time.monotonic()
        self.age0 = process_age_s()
        self.phases: dict = {}
        self.last_said = self.t0
        self.first_step_s = None
        self.last_text = ""
        self.coordinator = self.plant = False
        self._live_unsaid = False

    def _since_start(self) -> float:
        return (self.age0 or 0.0) + time.monotonic() - self.t0

    def say(self, text: str, **info) -> None:
        self.phases.setdefault(text.split(" (")[0], round(self._since_start(), 3))
        self.last_said = time.monotonic()
        self.last_text = text
        self._say(text, **info)

    @contextlib.contextmanager
    def ticking(self):
        """While the body computes (the offline matrices: minutes on a first run at 24
        agents), the phase last said again at least every `HEARTBEAT_S`, with its time so far
        (a thread; the phase keeps its first time)."""
        stop = threading.Event()

        def tick():       # (a margin for the poll and for a call that holds the GIL)
            while not stop.wait(self.HEARTBEAT_S / 10):
                if time.monotonic() - self.last_said >= 0.6 * self.HEARTBEAT_S:
                    base = self.last_text.split(" (")[0]
                    spent = self._since_start() - self.phases.get(base, self._since_start())
                    self.say(f"{base} (still at it: {spent:.0f} s)")

        thread = threading.Thread(target=tick, name="startup-heartbeat", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    COORDINATOR_LIVE = "the coordinator is live (it saw every agent)"

    def token(self, key: str, ns: str, all_joined: bool = True) -> None:
        """The coordinator's or the plant's token before step 0. The coordinator's may reach
        this session before the last agent's (cross-key order): then it is said after that
        agent's "agents joined S of S" (`joined`), not before."""
        if key == keys.alive(ns, keys.ROLE_COORDINATOR, 0) and not self.coordinator:
            self.coordinator = True
            if all_joined:
                self.say(self.COORDINATOR_LIVE)
            else:
                self._live_unsaid = True
        elif key == keys.alive(ns, keys.ROLE_PLANT, 0):
            self.plant = True

    def joined(self, joined: int, agents: int) -> None:
        """After "agents joined ``joined`` of ``agents``": the coordinator's token if it came
        before the last agent's."""
        if self._live_unsaid and joined == agents:
            self._live_unsaid = False
            self.say(self.COORDINATOR_LIVE)

    def heartbeat(self, joined: int, agents: int) -> None:
        if time.monotonic() - self.last_said < self.HEARTBEAT_S:
            return
        if joined < agents:
            what = f"the agents ({joined} of {agents} joined)"
        elif not self.coordinator:
            what = "the coordinator (it goes live once it sees every agent)"
        else:
            what = "the plant's first measurement"
        self.say(f"waiting for {what}", counted=joined < agents)

    def first_step(self) -> None:
        if self.first_step_s is None:
            self.first_step_s = round(self._since_start(), 3)

    def report(self) -> dict:
        return {"first_step_s": self.first_step_s, "process_start_known": self.age0 is not None,
                "phases_s": dict(self.phases)}


class BusRecord:
    """What the launcher saw on the bus: each measurement (k, t, y, u), the plant's true RMS
    per step (its telemetry), the coordinator's step / iteration records and every role's
    events. It stands in for the files of a role that died without writing them (a killed
    coordinator or plant), so the run directory is complete whatever dies."""

    def __init__(self, ns: str, limits, rejects):
        self.ns, self.limits, self.rejects = ns, limits, rejects
        self.steps: dict = {}             # k -> {"t", "y", "u"}
        self.rms: dict = {}               # k -> (rms_m, max_abs_m)
        self.records: list = []           # the coordinator's, as in coordinator.json
        self.events: list = []            # {"role", "event", ...}

    def fold(self, item) -> bool:
        """Record ``item`` if it is one of ours; False for None (nothing came)."""
        from bus_schemas.messages import Telemetry

        if item is None:
            return False
        if not isinstance(item, Message):
            return True
        if item.key == keys.measurement(self.ns):
            m = self.rejects.decode(item.payload, self.limits, Measurement, key=item.key)
            if m is not None:
                self.steps[m.k] = {"t": m.t, "y": np.asarray(m.y), "u": np.asarray(m.u)}
        elif item.key == keys.telemetry(self.ns):
            tel = self.rejects.decode(item.payload, self.limits, Telemetry, key=item.key)
            if tel is None or not isinstance(tel.data, dict):
                return True
            data = dict(tel.data)
            role = data.pop("role", None)
            if tel.kind == "event":
                self.events.append({"role": role, **data})
            elif role == "plant" and tel.kind == "step" and "rms_m" in data:
                self.rms[tel.k] = (float(data["rms_m"]),
                                   float(data.get("max_abs_m", float("nan"))))
            elif role == "coordinator" and tel.kind in ("step", "iteration"):
                self.records.append({"kind": tel.kind, "k": int(tel.k), **data})
        return True

    def trajectory(self) -> dict:
        """The plant's trajectory as far as the bus showed it (steps 0..K without a gap; an
        RMS the droppable telemetry lost is NaN)."""
        ks = []
        while len(ks) in self.steps:
            ks.append(len(ks))
        nan = (float("nan"), float("nan"))
        return {"t": np.array([self.steps[k]["t"] for k in ks]),
                "rms_m": np.array([self.rms.get(k, nan)[0] for k in ks]),
                "max_abs_m": np.array([self.rms.get(k, nan)[1] for k in ks]),
                "u": np.array([self.steps[k]["u"] for k in ks]),
                "y": np.array([self.steps[k]["y"] for k in ks])}


def security_summary(security: str) -> dict:
    """summary.json's ``security``: how the run's links were protected."""
    if security == "insecure":
        return {"tls": False, "acl": False, "keystore": None,
                "note": "INSECURE: plain TCP, no authentication, no access control"}
    return {"tls": True, "mutual": True, "acl": "default-deny by certificate common name",
            "keystore": security}


def _is_agent_token(key: str) -> bool:
    try:
        return keys.parse_alive(key)[0] == keys.ROLE_AGENT
    except ValueError:
        return False


def _fail_if_never_joined(run_dir: Path, children) -> None:
    """The plant did not start because roles never joined (never silently uncontrolled):
    summary.json says which, and the run fails (exit 1)."""
    roles = run_dir / "roles"
    plant = _read_optional(roles / "plant.json") or {}
    if not plant.get("never_joined"):
        return
    children.wait("coordinator", 15.0)        # it stops at its own ready timeout, earlier
    coord = _read_optional(roles / "coordinator.json") or {}
    never = sorted(set(plant["never_joined"]) | set(coord.get("never_joined") or ()))
    msg = (f"roles never joined: {', '.join(never)}; the plant did not start (see "
           f"{run_dir / 'logs'}; --allow-missing to go on without them)")
    write_text_atomic(run_dir / "summary.json", json.dumps(
        {"status": "not-started", "never_joined": never, "steps": 0, "error": msg},
        indent=2) + "\n")
    raise RunFailed(msg)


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


def _read_optional(path: Path):
    """A role's JSON file, or None when the role died without (a complete) one."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


#: The result files of each role process (launcher/roles.py), small before large.
def role_files(name: str) -> tuple:
    return ("plant.json", "plant.npz") if name == "plant" else (f"{name}.json",)


def _results_not_written(roles: Path, exit_codes: dict) -> list:
    """One line for each role that could not write its result files (its exit code
    `EXIT_NOT_WRITTEN`: a full disk, a read-only file system; its log has the errno), naming
    the files that are missing."""
    from launcher.roles import EXIT_NOT_WRITTEN

    out = []
    for name, rc in sorted(exit_codes.items()):
        if rc == EXIT_NOT_WRITTEN:
            missing = [str(roles / f) for f in role_files(name) if not (roles / f).exists()]
            out.append(f"the {name} could not write its results (full disk or read-only file "
                       f"system; exit code {rc}): not written: "
                       f"{', '.join(missing) or 'a newer copy of its files'}")
    return out


def _crashed_roles(roles: Path, exit_codes: dict) -> list:
    """Each role whose loop ended in an unhandled error (``why: crashed`` in its file): its
    name, the error and its exit code."""
    out = []
    for f in sorted(roles.glob("*.json")):
        data = _read_optional(f) or {}
        if data.get("why") == "crashed":
            out.append({"role": f.stem, "error": data.get("error"),
                        "exit_code": exit_codes.get(f.stem)})
    return out


def _rejects_by_role(roles: Path, rejects) -> dict:
    """{role: its rejected-message counts} of every role file and the launcher."""
    out = {"launcher": dict(rejects.counts)}
    for f in sorted(roles.glob("*.json")):
        data = _read_optional(f) or {}
        if isinstance(data.get("rejected"), dict):
            out[f.stem] = data["rejected"]
    return out


def _coordinator_episodes(plant_events) -> dict:
    """The plant's coordinator-lost / coordinator-back events as episodes [{lost_at_step,
    back_at_step (None: not back)}], and the first one's ``back_at_step``."""
    from bus_schemas.telemetry import CoordinatorBack, CoordinatorLost

    episodes = []
    for e in plant_events:
        if e.get("event") == CoordinatorLost.name:
            episodes.append({"lost_at_step": e.get("k"), "back_at_step": None})
        elif e.get("event") == CoordinatorBack.name and episodes \
                and episodes[-1]["back_at_step"] is None:
            episodes[-1]["back_at_step"] = e.get("k")
    return {"back_at_step": episodes[0]["back_at_step"] if episodes else None,
            "episodes": episodes}


def _gather(cfg, run_dir: Path, bvls_rms_m, kill_log, restart_log, rejects, build_s,
            seen: "BusRecord | None" = None, role_kills=(), exit_codes=None, plant_info=None,
            hang_log=()):
    """The summary, records and trajectory from the roles' files; a role that died without
    its files (a killed coordinator or plant) is replaced by what the launcher saw on the bus
    (`BusRecord`), and the summary says which was lost, at which step and whether a drill
    asked for it (``lost_roles``; ``coordinator_lost``, ``plant_lost``); ``plant_info``: the
    summary's ``plant`` (`launcher.summary.plant_report`)."""
    from bus_schemas.telemetry import KILLED, CoordinatorLost

    roles = run_dir / "roles"
    exit_codes = exit_codes or {}
    planned = {k["role"]: k["step"] for k in role_kills}
    lost = []
    traj = None
    if (roles / "plant.npz").exists():
        try:
            with np.load(roles / "plant.npz", allow_pickle=False) as f:
                traj = {k: f[k] for k in f.files}
        except (OSError, ValueError):
            traj = None
    plant = _read_optional(roles / "plant.json")
    started = traj is None or len(traj.get("rms_m", ())) > 0
    if traj is not None and not started:
        traj = None                   # the plant never recorded a state: no step 0
    if traj is None or plant is None:
        if seen is None or not seen.steps:
            if not started:
                raise RunFailed(f"no step was run: the plant recorded no state (see the "
                                f"roles' logs in {run_dir / 'logs'})")
            raise RunFailed(f"the plant left no readable results in {roles}")
        traj = seen.trajectory()
    if plant is None:
        plant = {"events": [e for e in seen.events if e.get("role") == "plant"]}
        lost.append({"role": "plant", "step": int(len(traj["rms_m"]) - 1),
                     "planned": "plant" in planned, "exit_code": exit_codes.get("plant")})
    coord = _read_optional(roles / "coordinator.json")
    if coord is None:
        if seen is None:
            raise RunFailed(f"the coordinator left no readable coordinator.json in {roles}")
        coord = {"records": list(seen.records),
                 "events": [e for e in seen.events if e.get("role") is None
                            or e.get("role") == "coordinator"], "rejected": {}}
        steps_seen = [r["k"] for r in seen.records if r["kind"] == "step"]
        lost.append({"role": "coordinator",
                     "step": planned.get("coordinator",
                                         (max(steps_seen) + 1) if steps_seen else 0),
                     "planned": "coordinator" in planned,
                     "exit_code": exit_codes.get("coordinator")})
    role_files = [plant, coord] + [r for r in (_read_optional(p) for p in
                                               sorted(roles.glob("agent-*.json"))) if r]
    records = coord["records"]
    latency = plant.get("command_latency_ms", [])
    plant_saw_loss = next((e for e in plant.get("events", [])
                           if e.get("event") == CoordinatorLost.name), None)
    coordinator_lost = next((x for x in lost if x["role"] == "coordinator"), None)
    if coordinator_lost is None and plant_saw_loss is not None:
        coordinator_lost = {"role": "coordinator", "step": int(plant_saw_loss.get("k", -1)),
                            "planned": "coordinator" in planned,
                            "exit_code": exit_codes.get("coordinator")}
        lost.append(coordinator_lost)
    if coordinator_lost is not None and plant_saw_loss is not None:
        coordinator_lost["plant_policy"] = plant_saw_loss.get("policy")
        coordinator_lost["plant_detected_at_step"] = plant_saw_loss.get("k")
        coordinator_lost.update(_coordinator_episodes(plant.get("events", [])))
    from launcher.roles import EXIT_NOT_WRITTEN

    for x in lost:            # what the role's own file says of its end (a crash: its error)
        if x.get("exit_code") == EXIT_NOT_WRITTEN:
            x["why"] = "could not write its results"
        own = coord if x["role"] == "coordinator" else plant
        if own.get("why") not in (None, "done"):
            x["why"] = own["why"]
        if own.get("error"):
            x["error"] = own["error"]
    summary = collect_summary(
        cfg, traj, records, bvls_rms_m, transport=PROCESS_TRANSPORT, events=coord["events"],
        kills=kill_log, hangs=hang_log,
        rejected=[rejects.counts] + [r.get("rejected", {}) for r in role_files],
        deadline_misses=plant.get("deadline_misses", 0), build_s=build_s,
        plant_rejected_commands=plant.get("rejected_commands", 0),
        plant=plant_info,
        extra={"restarted_agents": restart_log,
               "coordinator_lost": coordinator_lost,
               "plant_lost": next((x for x in lost if x["role"] == "plant"), None),
               "lost_roles": lost,
               "crashed_roles": _crashed_roles(roles, exit_codes),
               "rejected_messages_by_role": _rejects_by_role(roles, rejects),
               "results_not_written": _results_not_written(roles, exit_codes),
               "command_latency_ms": distribution(latency, ("median", "p99"))})
    events = [dict(e, kind="event") for e in coord["events"]]
    events += [dict(e, kind="event", event=KILLED) for e in kill_log]
    events += [dict(e, kind="event", event=KILLED) for e in role_kills]
    return summary, records + events, traj
