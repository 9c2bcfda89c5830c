"""`launch.py run`: one closed-loop run, its run directory and its summary table.

`execute(cfg)` runs and returns (summary, records, trajectory) without touching the disk, so
experiments and tests can call it; `run(args)` is the CLI handler.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from bus_schemas.transport import PROCESS_TRANSPORT, TransportConfigError, process_transport
from launcher.config import ConfigError, RunConfig, config_from_args
from launcher.results import (ResultsWriteError, claim_run_dir, default_run_dir,
                              discard_run_dir, write_run)
from launcher.summary import collect_summary, plant_report, print_summary
from launcher.prog import PROG


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run, after which the steps done were gathered: ``result`` is
    (summary, records, trajectory) of those steps, the summary marked ``interrupted``."""

    def __init__(self, result):
        super().__init__("interrupted")
        self.result = result


RUN_FORCE_HELP = ("with --out: replace an older run directory there; with --keys: use private "
                  "keys that others can read (refused otherwise, as ssh does)")


def add_launcher_arguments(p) -> None:
    """The options of `launch.py run` that are not run options: where the run directory
    goes and how the run reports (``--force`` is the bus options', `RUN_FORCE_HELP`)."""
    g = p.add_argument_group("output")
    g.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default: a new runs/<timestamp>); an existing one must "
                        "be empty")
    g.add_argument("--quiet", action="store_true", help="no progress output")
    g.add_argument("--plot", action="store_true",
                   help="when the run ends, draw its PNGs into RUN_DIR/plots (launch.py plot)")
    g.add_argument("--no-monitor", action="store_true",
                   help="progress lines instead of the live monitor")


def _progress_printer(stream=sys.stderr, every=None):
    start = time.perf_counter()

    def show(k, total, rms):
        step = every or max(1, total // 10)
        if k % step == 0 or k == total:
            rms_text = "" if rms is None else f"  RMS {rms * 1e6:8.2f} µm"
            stream.write(f"  step {k:4d}/{total}{rms_text}  ({time.perf_counter() - start:5.1f} s)\n")
            stream.flush()
    return show


def execute(cfg: RunConfig, model=None, progress=None, run_dir=None, bus=None, on_item=None,
            insecure: bool = False, on_phase=None, agent_levels: dict | None = None):
    """Run ``cfg`` and return (summary, records, trajectory).

    In-process runs touch no files; Zenoh runs keep their role logs and files in ``run_dir``
    (default: a fresh runs/<timestamp>) and use ``bus`` (the process transport's options,
    `ProcessOptions`: namespace, --listen, --connect, --zenoh-config) for the launcher's router
    session. ``on_phase(text, **info)`` hears what the run does before its first step. Ctrl-C
    during the steps raises `Interrupted` with the result of the steps done. ``agent_levels``
    {agent id: level (1, 2, … or "top")}: those agents' prediction models at their own level,
    the others at ``cfg.level`` (docs/design.md section 4; the paper's Table V case 2); an in-process DMPC
    only, the per-agent level is not a run option.
    """
    say = on_phase or (lambda text, **info: None)
    if agent_levels and (cfg.controller != "dmpc" or cfg.transport != "inproc"):
        raise ConfigError("per-agent levels need the dmpc controller on the in-process bus")
    if cfg.transport == PROCESS_TRANSPORT and cfg.controller in ("dmpc", "cmpc"):
        from launcher.zenoh_run import run_zenoh

        # (it opens its bus first: an unreachable --connect fails before any work or file)
        bus = bus or process_transport().default_options()
        return run_zenoh(cfg, run_dir or default_run_dir(), bus, model=model,
                         progress=progress, on_item=on_item, insecure=insecure,
                         on_phase=on_phase)
    from launcher import role_server
    from launcher.system import load_run_model
    from plant.statics import bounded_least_squares

    role_server.discard_early()               # (no role processes to fork)
    if model is None:
        say(f"building the FE model ({cfg.scenario})")
        model = load_run_model(cfg)
    if cfg.controller in ("ls", "pso"):
        return _execute_static(cfg, model, bounded_least_squares(model), progress)
    bvls = bounded_least_squares(model)
    from launcher.inproc import run_inproc_loop
    from launcher.system import build_system

    say(f"offline matrices for {cfg.n_agents} agents")
    t0 = time.perf_counter()
    system = build_system(cfg, model)
    if agent_levels:
        _set_agent_levels(system, model, cfg, agent_levels)
    build_s = time.perf_counter() - t0
    nodes = run_inproc_loop(system, progress)
    plant, coord = nodes["plant"], nodes["coordinator"]
    traj = plant.trajectory()
    summary = collect_summary(
        cfg, traj, coord.records, bvls.residual_rms_m, transport="inproc", events=coord.events,
        kills=nodes["kills"],
        rejected=[n.rejects.counts for n in [plant, coord, *nodes["agents"].values()]],
        build_s=build_s, plant_rejected_commands=plant.plant.rejected_commands,
        plant=plant_report(cfg, model, system.plant_model()),
        extra={"agent_levels": {str(k): str(v) for k, v in agent_levels.items()}}
        if agent_levels else None)
    result = summary, coord.records + [dict(e, kind="event") for e in coord.events], traj
    if nodes.get("interrupted"):
        summary["interrupted"] = True
        raise Interrupted(result)
    return result


def _set_agent_levels(system, model, cfg: RunConfig, agent_levels: dict) -> None:
    """Replace the prediction model of each agent in ``agent_levels`` by one at its level."""
    from controllers.reduced_model import PredictionModelCache, build_prediction_model

    cache = PredictionModelCache(model, system.tree)
    for i, lvl in agent_levels.items():
        if int(i) not in system.agent_ids:
            raise ConfigError(f"agent {i} is not one of {system.agent_ids}")
        lvl = lvl if lvl == "top" else int(lvl)
        system.reduced[int(i)] = build_prediction_model(model, system.tree, int(i), lvl,
                                                        cfg.exterior, cfg.interaction, cache)


def _execute_static(cfg, model, bvls, progress):
    """LS / PSO baselines: one static command computed once on the model, applied as a step to
    the run's plant (section 8; a perturbed plant takes it open loop, plant/mismatch.py)."""
    from controllers.baselines import least_squares_command, pso_command
    from launcher.system import make_run_plant, run_plant_model
    from plant.statics import static_influence_matrix

    G = static_influence_matrix(model)
    t0 = time.perf_counter()
    if cfg.controller == "ls":
        res = least_squares_command(G, model.target, model.u_min, model.u_max)
    else:
        res = pso_command(G, model.target, model.u_min, model.u_max, seed=cfg.seed)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    plant_model = run_plant_model(cfg, model)
    plant = make_run_plant(cfg, plant_model)
    hist = [plant.measure()]
    rms, mx = [plant.true_rms()], [plant.max_abs_residual()]
    for k in range(cfg.steps):
        hist.append(plant.step(res.u))
        rms.append(plant.true_rms())
        mx.append(plant.max_abs_residual())
        if progress is not None:
            progress(k + 1, cfg.steps, rms[-1])
    traj = {"t": np.array([m.t for m in hist]), "rms_m": np.array(rms),
            "max_abs_m": np.array(mx), "u": np.array([m.u for m in hist]),
            "y": np.array([m.y for m in hist])}
    steps = [{"kind": "step", "k": 0, "iterations": 0, "converged": True, "step_ms": solve_ms}]
    summary = collect_summary(cfg, traj, steps, bvls.residual_rms_m, transport="none",
                              plant=plant_report(cfg, model, plant_model),
                              extra={"static_residual_rms_m": res.residual_rms_m,
                                     "online_cpu_ms": solve_ms})
    return summary, steps, traj


def _live_monitor(namespace: str, cfg: RunConfig):
    """A rich Live view of the run, fed with the launcher's own bus items (launcher/monitor.py),
    sized to the terminal; returns (live, on_item, on_phase): fold a bus item, show a start-up
    phase. Rich redraws from its own thread (so elapsed times tick while nothing arrives): a
    lock keeps it from rendering the state while it is folded."""
    import threading

    from rich.console import Console
    from rich.live import Live

    from launcher.monitor import MonitorState, render

    console = Console(file=sys.stderr)
    state = MonitorState(namespace, where="this run")
    state.set_startup("starting", time.monotonic(), steps=cfg.steps, agents=cfg.n_agents)
    lock = threading.Lock()

    def view():
        with lock:
            return render(state, width=console.width, height=console.height)

    live = Live(view(), console=console, refresh_per_second=4, transient=False,
                get_renderable=view)         # (started by the run's first phase)

    def on_item(item):
        with lock:
            state.fold(item, time.monotonic())

    def on_phase(text):
        with lock:
            state.set_startup(text, time.monotonic())
    return live, on_item, on_phase


def _phase_reporter(record, show, stream, header: str = "", live=None):
    """``on_phase(text, **info)`` of a CLI run: into the local-run record (the monitor reads
    it; ``endpoint=``: where the run's bus is), the live view (``show(text)``), and progress
    lines on ``stream`` (None: quiet); a phase ``counted`` (agents joined k of S) is a line
    only, the live view and the monitor count the agents themselves. The first phase prints
    ``header`` and starts ``live``:
    a run that fails before its first phase (an unreachable --connect) prints only its
    error."""
    t0 = time.perf_counter()
    first = [True]

    def on_phase(text, counted=False, **info):
        if first[0]:
            first[0] = False
            if stream is not None and header:
                stream.write(header)
            if live is not None:
                live.start()
        if record is not None and not counted:
            record.update(phase=text, **{k: v for k, v in info.items()
                                         if k in ("endpoint", "keys") and v is not None})
        if show is not None and not counted:    # (the live view counts the agents itself)
            show(text)
        if stream is not None:
            stream.write(f"  {text}  ({time.perf_counter() - t0:5.1f} s)\n")
            stream.flush()
    return on_phase


def _discard_if_empty(d) -> None:
    try:
        d.rmdir()
    except OSError:
        pass


def _plot(out) -> None:
    """`run --plot`: the run's PNGs (launcher/plot.py), their directory on stdout; a figure that
    cannot be drawn (matplotlib missing) is one line on stderr, the run itself stands."""
    from launcher.plot import plot_run

    try:
        paths = plot_run(out)
    except ConfigError as e:
        print(f"{PROG} run: no plots: {e}", file=sys.stderr)
        return
    print(f"plots: {', '.join(str(p) for p in paths)}")


def run(args) -> int:
    """CLI handler of `launch.py run`: errors in options, the scenario or the model are one
    line and exit code 2; Ctrl-C writes the summary of the steps done (exit code 130)."""
    from launcher.cli_args import process_options
    from launcher.local_runs import RunRecord
    from launcher.zenoh_run import RunFailed
    from plant.model import ModelFormatError
    from plant.scenario import ScenarioError

    def error(e) -> int:
        print(f"{PROG} run: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2

    try:
        cfg = config_from_args(args)
        bus = process_options(args)
        existed = args.out is not None and Path(args.out).is_dir()
        out_dir = claim_run_dir(args.out, replace=args.force)
    except ValueError as e:          # ConfigError, TransportConfigError, ScenarioError, --out
        return error(e)
    if cfg.combine_note:
        print(f"{PROG} run: note: {cfg.combine_note}", file=sys.stderr)
    live = show = record = None
    progress = None if args.quiet else _progress_printer()
    on_item = None
    if cfg.transport == PROCESS_TRANSPORT and cfg.controller in ("dmpc", "cmpc"):  # a bus to watch
        record = RunRecord(namespace=bus.namespace, run_dir=str(out_dir.resolve()), steps=cfg.steps,
                           agents=cfg.n_agents, scenario=cfg.scenario, phase="starting")
        if not args.no_monitor and not args.quiet and sys.stderr.isatty():
            live, on_item, show = _live_monitor(bus.namespace, cfg)
            progress = None
    stream = None if (args.quiet or live is not None) else sys.stderr
    agents = f"{cfg.n_agents} agents, " if cfg.controller in ("dmpc", "cmpc") else ""
    on_phase = _phase_reporter(record, show, stream, live=live, header=(
        f"{PROG} run: {cfg.controller.upper()}, {agents}{cfg.steps} steps "
        f"({cfg.transport}); run directory {out_dir}\n"))
    interrupted = False
    try:
        summary, records, traj = execute(cfg, progress=progress, run_dir=out_dir, bus=bus,
                                         on_item=on_item, insecure=args.insecure,
                                         on_phase=on_phase)
    except (ConfigError, TransportConfigError, ScenarioError, ModelFormatError) as e:
        if not existed:
            discard_run_dir(out_dir)
            if args.out is None:              # and runs/, when this run made it
                _discard_if_empty(out_dir.parent)
        return error(e)
    except RunFailed as e:
        result = getattr(e, "result", None)
        if result is not None:                # nothing lost: the steps done are written
            try:
                out = write_run(out_dir, *result)
            except ResultsWriteError as w:
                print(f"{PROG} run: the run failed: {e}", file=sys.stderr)
                return error(w)
            print_summary(result[0], out)
        print(f"{PROG} run: the run failed: {e}"
              + (f"; the steps done are in {out_dir}" if result is not None else ""),
              file=sys.stderr)
        return 1
    except Interrupted as e:
        summary, records, traj = e.result
        interrupted = True
    except KeyboardInterrupt:
        print(f"{PROG} run: interrupted before the first step; every role process was "
              "stopped, nothing to summarize", file=sys.stderr)
        if not existed:
            discard_run_dir(out_dir)
        return 130
    finally:
        if live is not None:
            live.stop()
        if record is not None:
            record.remove()
    for line in summary.get("results_not_written") or ():     # a role that found the disk full
        print(f"{PROG} run: error: {line}", file=sys.stderr)
    try:
        out = write_run(out_dir, summary, records, traj)
    except ResultsWriteError as e:       # a full disk or read-only file system: named, exit 2
        return error(e)
    print_summary(summary, out)
    if summary.get("results_not_written"):
        return 2
    if getattr(args, "plot", False):
        _plot(out)
    if interrupted:
        print(f"{PROG} run: interrupted after step {summary['steps']} of {cfg.steps}; the "
              f"summary of the steps done is {out / 'summary.json'}", file=sys.stderr)
        return 130
    unplanned = [x for x in summary.get("lost_roles") or () if not x.get("planned")]
    for x in unplanned:        # a role died that no drill asked for: the run dir is complete
        print(f"{PROG} run: the {x['role']} was lost at step {x['step']} (exit code "
              f"{x.get('exit_code')}), no drill asked for it; see {out / 'logs'}",
              file=sys.stderr)
    lost_names = {x["role"] for x in unplanned}
    crashed = [c for c in summary.get("crashed_roles") or () if c["role"] not in lost_names]
    for c in crashed:          # its loop raised: it wrote its files and exited (the others went on)
        print(f"{PROG} run: the {c['role']} crashed ({c.get('error')}); see "
              f"{out / 'logs' / (c['role'] + '.log')}", file=sys.stderr)
    return 1 if unplanned or crashed else 0
