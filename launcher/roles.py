"""One role per OS process on Zenoh: `launch.py plant|coordinator|agent --id I ...`
(docs/design.md sections 1, 6, 9).

Each process builds the same offline objects as the in-process run (launcher/system.py), opens
the bus between processes (`process_transport().open_role(bus options)`,
bus_schemas/transport.py), starts its node (plant/node.py, coordinator/node.py,
controllers/node.py) and feeds it inbox items and time until its part of the run is over. The
node logic is the very code the in-process run uses; this module is only the loop around it:

- ends: plant after its last step; coordinator after measurement K; agents when the plant or
  the coordinator leaves the bus after the start;
- never hangs: it exits when its parent dies (``--parent-pid``, plus Linux's parent-death
  signal), on SIGTERM/SIGINT, and (``--idle-timeout``) when nothing arrives for that long;
- leaves ``<out>/<role>[-<id>].json`` with its counters (and the plant its trajectory, the
  coordinator its telemetry records) so the launcher loses nothing, each file written
  atomically (launcher/results.py ``write_files``), the small one first;
- never lingers broken: an unhandled error in its loop ends it (``why: crashed`` and the error
  in its files, which are still written, exit code 1), so its token goes and the others'
  failure policies apply at once; a file it cannot write (a full disk, a read-only file
  system) is one line naming it and exit code `EXIT_NOT_WRITTEN`, at once.
"""
from __future__ import annotations

import ctypes
import dataclasses
import gc
import logging
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from bus_schemas import keys
from bus_schemas.transport import (LivelinessEvent, Transport, TransportConfigError,
                                   process_transport)
from launcher.cli_args import add_bus_arguments, process_options
from launcher.config import (ROLES, ConfigError, RunConfig, add_run_arguments,
                             config_from_args, load_run_config, write_run_config)
from launcher.results import ResultsWriteError, json_writer, write_files
from launcher.prog import PROG

EXIT_CRASHED = 1          # an unhandled error in the role's loop (its files are still written)
EXIT_NOT_WRITTEN = 4      # a result file could not be written (full disk, read-only, ...)
POLL_S = 0.05
BATCH_MAX = 64          # items a role takes from its inbox at once (AgentNode.handle_batch)
log = logging.getLogger("reflector-dmpc")


DEFAULT_READY_TIMEOUT_S = 60.0


def ready_timeout(cfg: RunConfig) -> float:
    """The coordinator's ready timeout: ``--ready-timeout``, or `ready_timeout_for` S agents."""
    return cfg.ready_timeout if cfg.ready_timeout is not None else ready_timeout_for(cfg.n_agents)


def ready_timeout_for(n_agents: int) -> float:
    """The coordinator's ready timeout for ``n_agents`` agents started together on one machine:
    each needs ~2 s of CPU to start (imports, model, offline matrices from the cache) and the
    Zenoh mesh grows with them; 24 agents on 2 cores took 45–75 s, measured."""
    return max(DEFAULT_READY_TIMEOUT_S, 10.0 * n_agents)


def add_role_arguments(p, role: str) -> None:
    """Options of a hand-started role: every run option (launcher/config.py's table, the same
    command line as `launch.py run`; or --run-config) plus the bus options and the process's
    own wiring (--id, --run-config, --offline-cache)."""
    add_run_arguments(p, role)
    add_bus_arguments(p)
    if role == "agent":
        p.add_argument("--id", type=int, required=True, help="agent id, 1..S")
    p.add_argument("--run-config", default=None, metavar="FILE",
                   help="run-config.json written by `launch.py run` (overrides the run options)")
    p.add_argument("--parent-pid", type=int, default=None, help=argparse_hidden())
    p.add_argument("--out", default=None, metavar="DIR",
                   help="directory for this role's result files (<role>[-<id>].json ...)")
    p.add_argument("--offline-cache", default=None, metavar="DIR",
                   help="directory of precomputed estimator gains (written by launch.py run)")
    p.set_defaults(handler=f"launcher.roles:{role}_main", role=role)


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


# ---------------------------------------------------------------------------- process hygiene
def _die_with_parent(parent_pid: int | None) -> None:
    """Linux: SIGTERM this process when its parent dies (PR_SET_PDEATHSIG)."""
    if parent_pid is None or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)     # PR_SET_PDEATHSIG = 1
    except OSError:
        pass
    if os.getppid() != parent_pid:        # the parent died before prctl took effect
        sys.exit(3)


class _Stop:
    def __init__(self):
        self.requested = False
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._set)

    def _set(self, *_):
        self.requested = True


def _setup(args, role: str):
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s {role} %(levelname)s %(message)s")
    _die_with_parent(args.parent_pid)
    cfg = load_run_config(args.run_config) if args.run_config else config_from_args(args)
    args.idle_timeout = cfg.idle_timeout          # the serve loop's (_serve_loop)
    if cfg.clock == "realtime":
        _realtime_request()                       # (its settings checked now, applied in _open)
    try:
        bus_opts = process_options(args)
    except TransportConfigError as e:
        raise ConfigError(str(e)) from None
    if bus_opts.keys is None and not getattr(args, "insecure", False):
        raise ConfigError("give --keys DIR (a keystore from `launch.py keys`: mutual TLS and "
                          "the run's access control) or --insecure (plain TCP, anybody on the "
                          "network can drive the actuators)")
    if bus_opts.keys is None:
        log.warning("%s: --insecure: plain TCP, no authentication, no access control", role)
    else:
        _say_name_verification(bus_opts, role)
    process_transport().init_log()
    # real time: never block on a cut-off peer, a short lease (bus_schemas/zenoh_config.py)
    bus_opts = process_transport().with_clock(bus_opts, cfg.clock == "realtime")
    return cfg, bus_opts, _Stop()


def _say_name_verification(bus_opts, role: str) -> None:
    """One line on whether the role's TLS links check server names
    (`ProcessTransport.server_names_verified`)."""
    verified = process_transport().server_names_verified(bus_opts)
    if verified is None:
        return                        # the session's opening says what is wrong with it
    if verified:
        log.info("%s: TLS: server names verified against the keystore's hosts", role)
    else:
        log.info("%s: TLS: server names not verified (the keystore names no hosts: `launch.py "
                 "keys --host NAME`); every link is authenticated by its certificate, whose "
                 "name the access control checks", role)


RT_RR_ENV = "REFLECTOR_RT_RR"
DEFAULT_RT_RR = 10
RT_NICE_ENV = "REFLECTOR_RT_NICE"
DEFAULT_RT_NICE = -10


def _env_int(name: str, default: int, lo: int, hi: int, what: str) -> int:
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = None
    if value is None or not lo <= value <= hi:
        raise ConfigError(f"{name} must be an integer {what} ({lo}..{hi}), got {raw!r}")
    return value


def _realtime_request() -> tuple[int, int]:
    """(SCHED_RR priority, nice) asked for by the environment (`_realtime_priority`); a bad
    value is a ConfigError."""
    return (_env_int(RT_RR_ENV, DEFAULT_RT_RR, 0, 99, "SCHED_RR priority"),
            _env_int(RT_NICE_ENV, DEFAULT_RT_NICE, -20, 19, "nice value"))


def _realtime_priority(role: str) -> None:
    """``--clock realtime``: the role's threads ask for the CPU as a control loop on a shared
    host should. First the real-time round-robin policy (SCHED_RR, priority
    ``REFLECTOR_RT_RR``, default 10; 0: not): a role that wakes for a message then preempts
    ordinary processes at once instead of waiting for the fair scheduler's next slice (round
    10, docs/performance.md: the plant's command latency 8.75 → 8.0 ms median, p99 16.4 →
    14.2 ms in quiet pairs); Linux's default real-time throttling keeps 5 % of every second
    for the others, and the roles block on their inboxes between messages. Else, or without the
    privilege for it, a higher nice (``REFLECTOR_RT_NICE``, default −10; 0 keeps the default).
    Called after the role's offline build (which stays at normal priority: a numba compile or
    the matrices of a big model must not take the host) and before the Zenoh session exists,
    so its threads inherit it. Without any privilege (CAP_SYS_NICE) the role says so once and
    runs at normal priority; the policy taken is logged."""
    rr, nice = _realtime_request()
    refused = ""
    if rr:
        try:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(rr))
            log.info("%s: real-time priority: SCHED_RR %d", role, rr)
            return
        except (OSError, AttributeError) as e:   # (AttributeError: no SCHED_RR on this OS)
            refused = f"SCHED_RR priority {rr} ({getattr(e, 'strerror', None) or e}), "
    if nice == 0:
        if refused:
            log.warning("%s: cannot take %srunning at normal priority", role, refused)
        return
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        log.info("%s: real-time priority: %snice %d", role,
                 f"not {refused}" if refused else "", nice)
    except OSError as e:
        log.warning("%s: cannot take %snice %d (%s); running at normal priority (more deadline "
                    "misses on a busy machine)", role, refused, nice, e.strerror)


def _out_path(args, name: str) -> Path | None:
    if not args.out:
        return None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return out / name


PROFILE_ENV = "REFLECTOR_PROFILE_DIR"


def _start_cpu() -> str:
    """What this role's start cost: its process's CPU seconds so far (a role forked from the
    role server counts from its fork; one started by subprocess from its interpreter's
    start, imports included)."""
    return f"{time.process_time():.2f} CPU-s since the process started"


def _settle_memory() -> None:
    """Collect once and freeze what the offline build left (~50 000 long-lived objects: a full
    collection over them takes 13–17 ms, measured in an agent, most of a sampling period), so
    the collector only ever scans what the loop allocates. Called before a role declares its
    token: a role that says it is ready has done it (`_serve` repeats it for what start-up
    allocated since, which is cheap)."""
    gc.collect()
    gc.freeze()


def _serve(transport, node, stop: _Stop, args, done, on_item=None) -> str:
    """Feed ``node`` until ``done()``; returns why it stopped.

    With the environment variable ``REFLECTOR_PROFILE_DIR`` set (profiling), the loop
    runs under cProfile and leaves ``<dir>/<role>[-<id>].prof`` (pstats format)."""
    _settle_memory()
    t_cpu, t_own, t_wall = time.process_time(), time.thread_time(), time.perf_counter()
    try:
        return _serve_profiled(transport, node, stop, args, done, on_item)
    except Exception as e:           # a bug or a message the node could not take: the role
        log.exception("%s: unhandled error in the loop; writing its files and exiting",
                      args.role)      # ends (its token goes), its files written first
        LOOP_STATS["error"] = f"{type(e).__name__}: {e}"
        return CRASHED
    finally:
        # CPU of the whole process (every thread: Zenoh's too) and of the loop's own thread
        # (the node's work; the rest is Zenoh's threads) while it served
        LOOP_STATS.update(cpu_s=time.process_time() - t_cpu, loop_cpu_s=time.thread_time() - t_own,
                          wall_s=time.perf_counter() - t_wall)


LOOP_STATS: dict = {}          # cpu_s, wall_s of the last `_serve` (into the role's JSON);
CRASHED = "crashed"            # `_serve`'s answer when the loop raised (LOOP_STATS["error"])


def _serve_profiled(transport, node, stop: _Stop, args, done, on_item=None) -> str:
    prof_dir = os.environ.get(PROFILE_ENV)
    if not prof_dir:
        return _serve_loop(transport, node, stop, args, done, on_item)
    import cProfile

    prof = cProfile.Profile()
    try:
        return prof.runcall(_serve_loop, transport, node, stop, args, done, on_item)
    finally:
        name = args.role + (f"-{args.id}" if getattr(args, "id", None) is not None else "")
        Path(prof_dir).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(Path(prof_dir) / f"{name}.prof"))


def _serve_loop(transport, node, stop: _Stop, args, done, on_item=None) -> str:
    parent = args.parent_pid
    idle_timeout = args.idle_timeout
    last_item = time.monotonic()
    while True:
        if done():
            return "done"
        if stop.requested:
            return "signal"
        if parent is not None and os.getppid() != parent:
            return "parent-died"
        if time.monotonic() - last_item > idle_timeout:
            return "idle-timeout"
        now = time.perf_counter()
        timeout = node.next_timeout(now) if hasattr(node, "next_timeout") else None
        timeout = POLL_S if timeout is None else min(timeout, POLL_S)
        item = transport.receive(timeout)
        if item is not None:
            last_item = time.monotonic()
            items = [item]                # and whatever else is already here (a busy host)
            while len(items) < BATCH_MAX and (more := transport.receive(0.0)) is not None:
                items.append(more)
            if on_item is not None:
                for it in items:
                    on_item(it)
            try:
                if len(items) > 1 and hasattr(node, "handle_batch"):
                    node.handle_batch(items)
                else:
                    for it in items:
                        node.handle(it)
            except Exception:             # a logic bug must not kill the role silently
                log.error("error while handling %r", getattr(item, "key", item))
                raise
        node.tick(time.perf_counter())


def _open(bus_opts, role: str) -> Transport:
    if bus_opts.realtime:          # after the offline build, before Zenoh's threads exist
        _realtime_priority(role)
    try:
        return process_transport().open_role(bus_opts)
    except TransportConfigError as e:
        raise ConfigError(str(e)) from None


@dataclasses.dataclass(frozen=True)
class Preloaded:
    """A run's offline objects built before this process was forked from the role server
    (launcher/role_server.py): for the run of ``cfg`` with the offline cache ``cache_dir``."""

    cfg: RunConfig
    cache_dir: str
    system: object


#: `Preloaded`, in a role forked from the role server after it loaded the run; else None
PRELOADED: Preloaded | None = None


def _system(cfg, args):
    """The run's offline objects: the role server's when this role was forked from it for
    this very run (`PRELOADED`), else built from the offline cache."""
    from launcher.system import build_system

    pre = PRELOADED
    if pre is not None and pre.cfg == cfg and pre.cache_dir == args.offline_cache:
        log.info("%s: offline objects from the role server (loaded once for the run from %s)",
                 args.role, pre.cache_dir)
        return pre.system
    return build_system(cfg, cache_dir=args.offline_cache, cached_models=True)


def _offline_counts() -> dict:
    """What this process's offline set-up did (`launcher.system.OFFLINE_COUNTS`), for its
    result file."""
    from launcher.system import OFFLINE_COUNTS

    return dict(OFFLINE_COUNTS)


def _role_entry(fn):
    """The role's main: its return code, 2 for a ConfigError (one line), `EXIT_NOT_WRITTEN`
    for a result file it could not write (one line naming it), `EXIT_CRASHED` for any other
    error (logged with its traceback); in every case the process ends at once (`_exit_now`),
    so its token leaves the bus."""
    def main(args) -> int:
        try:
            rc = fn(args)
        except ConfigError as e:
            _say(f"{PROG} {args.role}: error: {e}")
            rc = 2
        except ResultsWriteError as e:
            _say(f"{PROG} {args.role}: error: {e}")
            rc = EXIT_NOT_WRITTEN
        except Exception:
            log.exception("%s: unhandled error", args.role)
            rc = EXIT_CRASHED
        _exit_now(rc)
    main.__name__ = fn.__name__
    return main


def _say(line: str) -> None:
    """One line on stderr, the role's log, which may be on the disk that is full."""
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _exit_now(rc: int) -> None:
    """End the role process without the interpreter's finalization.

    Zenoh's native threads can still be inside the runtime when Python finalizes; a thread
    that then asks for the GIL is ended by ``pthread_exit``, whose forced unwind through Rust
    frames aborts the process ("FATAL: exception not rethrown", exit −6, seen once in a
    200-step run after the plant had written its files). Everything the role produces is
    written and closed by now, so flush the logs and streams and leave at once."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(rc)


# ------------------------------------------------------------------ who is there
GONE_GRACE_S = 10.0     # a role gone before the run's end is waited for this long
START_MARGIN_S = 30.0   # the plant and agents wait the coordinator's ready timeout plus this


def _start_timeout(cfg) -> float | None:
    """How long the plant and the agents wait for the coordinator before it is an error
    (None with --allow-missing: as long as it takes)."""
    return None if cfg.allow_missing else ready_timeout(cfg) + START_MARGIN_S


def _never_joined(not_ready) -> list:
    return [keys.ROLE_COORDINATOR if role == keys.ROLE_COORDINATOR else f"agent-{i}"
            for role, i in not_ready]


class _Presence:
    """The liveliness of the roles a role depends on (``names``: token key -> role name).

    A role that leaves the bus before the run's end (its token disappears: a crash, or a
    partition whose link lease expired) is not the end of the run: the others wait
    `GONE_GRACE_S` for it to come back (a healed link: Zenoh reconnects and the token
    reappears) before they stop."""

    def __init__(self, role: str, names: dict):
        self.role = role
        self.names = names
        self.seen: set = set()
        self.gone_since: dict = {}

    def watch(self, item) -> None:
        if not (isinstance(item, LivelinessEvent) and item.key in self.names):
            return
        name = self.names[item.key]
        if item.alive:
            if name in self.gone_since:
                log.info("%s: the %s is back after %.1f s", self.role, name,
                         time.monotonic() - self.gone_since.pop(name))
            self.seen.add(name)
        elif name in self.seen and name not in self.gone_since:
            log.warning("%s: the %s left the bus (or its host is cut off); waiting up to %.0f s "
                        "for it to come back", self.role, name, GONE_GRACE_S)
            self.gone_since[name] = time.monotonic()

    def gone_for_good(self) -> bool:
        now = time.monotonic()
        return any(now - t > GONE_GRACE_S for t in self.gone_since.values())


# -------------------------------------------------------------------------------- the roles
@_role_entry
def plant_main(args) -> int:
    from plant.node import PlantNode

    cfg, bus_opts, stop = _setup(args, "plant")
    system = _system(cfg, args)
    transport = _open(bus_opts, "plant")
    node = PlantNode(transport, system.make_plant(), system.limits(), steps=cfg.steps,
                     agents=system.agent_ids, namespace=bus_opts.namespace,
                     publish_state=cfg.estimator == "truth", clock=cfg.clock,
                     on_coordinator_loss=cfg.on_coordinator_loss,
                     start_timeout_s=_start_timeout(cfg))
    _settle_memory()
    node.start()
    log.info("plant ready (%s), waiting for the coordinator and agents %s", _start_cpu(),
             list(system.agent_ids))
    why = _serve(transport, node, stop, args, lambda: node.finished)
    never_joined = _never_joined(node.not_ready) if node.not_ready else []
    if never_joined:
        why = "not-ready"
        log.error("plant: not started after %.0f s: never joined: %s (the coordinator goes live "
                  "only once it has seen every agent: see its log; --allow-missing to go on "
                  "without them)", node.start_timeout_s, ", ".join(never_joined))
    if why == "done":                    # let the last measurement reach the others
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end and transport.receive(0.05) is not None:
            pass
    traj = node.trajectory()
    rms = [float(traj["rms_m"][0]), float(traj["rms_m"][-1])] if len(traj["rms_m"]) else [None] * 2
    if args.parent_pid is None and why != "not-ready":     # started by hand: its own directory
        from launcher.hand_run import run_directory

        args.out = str(run_directory(args.out))
    log.info("plant stops: %s at step %d%s%s", why, node.plant.k,
             "" if rms[0] is None else f"; RMS {1e6 * rms[0]:.2f} → {1e6 * rms[1]:.2f} µm",
             f"; trajectory in {args.out}" if args.out else "")
    out = _out_path(args, "plant.npz")
    if out is not None:
        write_files([(_out_path(args, "plant.json"), json_writer({
            "why": why, "k": node.plant.k, "rms_initial_m": rms[0], "rms_final_m": rms[1],
            "rejected": node.rejects.counts,
            "ignored_commands": node.ignored_commands,
            "rejected_commands": node.plant.rejected_commands,
            "deadline_misses": node.deadline_misses,
            "deadline_miss_steps": node.missed_steps,
            "command_latency_ms": [1e3 * s for s in node.command_latency_s],
            "events": node.events, "never_joined": never_joined,
            "error": LOOP_STATS.get("error"), "loop": dict(LOOP_STATS),
            "offline": _offline_counts()})),
            (out, lambda f: np.savez(f, **traj))])
    node.close()
    transport.close()
    return 0 if why == "done" else 1


def _step_budget(cfg) -> float | None:
    if cfg.clock != "realtime":
        return None
    return cfg.step_budget if cfg.step_budget is not None else REALTIME_STEP_BUDGET * cfg.ts


#: The default step budget in real time, a fraction of Ts (docs/runtime.md): the command must
#: reach the plant before its next tick, and the measurement reaches the coordinator some ms
#: after the plant published it; 0.5·Ts balances deadline misses against iterations per step
#: (the measurements of 0.25–0.6·Ts: docs/performance.md).
REALTIME_STEP_BUDGET = 0.5


@_role_entry
def coordinator_main(args) -> int:
    from coordinator.node import CoordinatorNode

    cfg, bus_opts, stop = _setup(args, "coordinator")
    system = _system(cfg, args)
    deadline = cfg.iteration_deadline
    if deadline is None:
        deadline = 1.0 if cfg.clock == "sim" else 0.5 * cfg.ts   # the whole 0.5·Ts budget
    transport = _open(bus_opts, "coordinator")
    node = CoordinatorNode(transport, system.make_combiner(), system.limits(),
                           namespace=bus_opts.namespace, deadline_s=deadline, steps=cfg.steps,
                           step_budget_s=_step_budget(cfg),
                           ready_timeout_s=ready_timeout(cfg),
                           adaptive_deadline=cfg.clock == "sim" and cfg.iteration_deadline is None,
                           admission=system.make_admission(), layout=system.slice_layout())
    node.allow_missing = cfg.allow_missing
    served, record = node, None
    if args.parent_pid is None:           # started by hand: it writes the run's directory
        from bus_schemas.messages import RejectCounter
        from launcher.hand_run import Watched
        from launcher.zenoh_run import BusRecord

        record = BusRecord(bus_opts.namespace, system.limits(), RejectCounter("coordinator"))
        transport.subscribe(keys.telemetry(bus_opts.namespace))
        served = Watched(node, bus_opts.namespace, record.fold)
    _settle_memory()
    node.start()
    log.info("coordinator ready (%s), waiting for the agents", _start_cpu())
    plant = _Presence("coordinator", {keys.alive(bus_opts.namespace, keys.ROLE_PLANT, 0): "plant"})
    why = _serve(transport, served, stop, args,
                 lambda: node.finished or plant.gone_for_good(), plant.watch)
    if why == "done" and not node.finished:
        why = "plant-gone"
    never_joined = [f"agent-{i}" for i in node.not_ready or ()]
    if never_joined:
        why = "not-ready"
    log.info("coordinator stops: %s at step %d", why, node.k)
    if record is not None and why != "not-ready":
        from launcher.hand_run import await_tail, write_coordinator_run

        await_tail(transport, record, node.k + 1)
        run_dir = write_coordinator_run(cfg, system, node, record, bus_opts, args.out)
        if run_dir is not None:
            args.out = str(run_dir)
            log.info("coordinator: the run's summary is in %s", run_dir)
    _write_json(_out_path(args, "coordinator.json"), {
        "why": why, "records": node.records, "events": node.events,
        "rejected": node.rejects.counts, "never_joined": never_joined,
        "error": LOOP_STATS.get("error"), "loop": dict(LOOP_STATS),
        "offline": _offline_counts()})
    node.close()
    transport.close()
    return 0 if why == "done" else 1


@_role_entry
def agent_main(args) -> int:
    from controllers.node import AgentNode

    cfg, bus_opts, stop = _setup(args, "agent")
    system = _system(cfg, args)
    if args.id not in system.agent_inputs:
        raise ConfigError(f"--id {args.id}: agents of this run are {list(system.agent_ids)}")
    mpc, observer = system.make_mpc(args.id), system.make_observer(args.id)
    transport = _open(bus_opts, "agent")
    node = AgentNode(transport, args.id, mpc, observer, system.limits(),
                     namespace=bus_opts.namespace, lie_from=cfg.lie_from(args.id),
                     layout=system.slice_layout(), steps=cfg.steps)
    _settle_memory()
    node.start()
    others = _Presence(f"agent {args.id}", {
        keys.alive(bus_opts.namespace, keys.ROLE_PLANT, 0): "plant",
        keys.alive(bus_opts.namespace, keys.ROLE_COORDINATOR, 0): "coordinator"})
    start_timeout = _start_timeout(cfg)
    t_start = time.monotonic()

    def never_saw_coordinator() -> bool:
        return (start_timeout is not None and "coordinator" not in others.seen
                and time.monotonic() - t_start > start_timeout)

    log.info("agent %d ready (%s)", args.id, _start_cpu())
    # the end: the run's last measurement, or the plant / coordinator gone and not back
    why = _serve(transport, node, stop, args,
                 lambda: node.k >= cfg.steps or others.gone_for_good()
                 or never_saw_coordinator(), others.watch)
    if why == "done" and never_saw_coordinator():
        why = "not-ready"
        log.error("agent %d: the coordinator never went live within %.0f s (it waits for every "
                  "agent; can this host reach it, directly or through a router?); stopping "
                  "(--allow-missing to keep waiting)", args.id, start_timeout)
    elif why == "done" and node.k < cfg.steps:
        why = "peer-gone"
    log.info("agent %d stops: %s after %d proposals", args.id, why, node.proposals_sent)
    _write_json(_out_path(args, f"agent-{args.id}.json"), {
        "why": why, "proposals": node.proposals_sent, "failed_solves": node.failed_solves,
        "rejected": node.rejects.counts, "error": LOOP_STATS.get("error"),
        "loop": dict(LOOP_STATS), "offline": _offline_counts()})
    node.close()
    transport.close()
    return 0 if why == "done" else 1


def _write_json(path, data) -> None:
    if path is not None:
        write_files([(path, json_writer(data))])
