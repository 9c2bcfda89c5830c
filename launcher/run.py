"""`launch.py run`: one closed-loop run, its run directory and its summary table.

`execute(cfg)` runs and returns (summary, records, trajectory) without touching the disk, so
experiments and tests can call it; `run(args)` is the CLI handler.
"""
from __future__ import annotations

import sys
import time

import numpy as np

from controllers.baselines import least_squares_command, pso_command
from launcher.config import ConfigError, RunConfig, config_from_args
from launcher.results import default_run_dir, failed_agents_report, summarize, write_run
from plant.statics import bounded_least_squares, static_influence_matrix

PAPER_FIG7_REDUCTION_PCT = 80.8


def _progress_printer(stream=sys.stderr, every=None):
    start = time.perf_counter()

    def show(k, total, rms):
        step = every or max(1, total // 10)
        if k % step == 0 or k == total:
            rms_text = "" if rms is None else f"  RMS {rms * 1e6:8.2f} µm"
            stream.write(f"  step {k:4d}/{total}{rms_text}  ({time.perf_counter() - start:5.1f} s)\n")
            stream.flush()
    return show


def execute(cfg: RunConfig, model=None, progress=None, run_dir=None, bus=None, on_item=None):
    """Run ``cfg`` and return (summary, records, trajectory).

    In-process runs touch no files; Zenoh runs keep their role logs and files in ``run_dir``
    (default: a fresh runs/<timestamp>) and use ``bus`` (a BusOptions: namespace, --listen,
    --connect, --zenoh-config) for the launcher's router session.
    """
    from launcher.system import load_run_model

    model = load_run_model(cfg) if model is None else model
    if cfg.controller in ("ls", "pso"):
        return _execute_static(cfg, model, bounded_least_squares(model), progress)
    if cfg.transport == "zenoh":
        from bus_schemas.zenoh_transport import BusOptions
        from launcher.zenoh_run import run_zenoh

        return run_zenoh(cfg, run_dir or default_run_dir(), bus or BusOptions(), model=model,
                         progress=progress, on_item=on_item)
    bvls = bounded_least_squares(model)
    from launcher.inproc import run_inproc_loop
    from launcher.system import build_system

    t0 = time.perf_counter()
    system = build_system(cfg, model)
    build_s = time.perf_counter() - t0
    nodes = run_inproc_loop(system, progress)
    plant, coord = nodes["plant"], nodes["coordinator"]
    steps = [r for r in coord.records if r["kind"] == "step"]
    failed = failed_agents_report(nodes["kills"], coord.events, plant.trajectory()["rms_m"])
    rejected = {}
    for node in [plant, coord, *nodes["agents"].values()]:
        for kind, n in node.rejects.counts.items():
            rejected[kind] = rejected.get(kind, 0) + n
    traj = plant.trajectory()
    summary = summarize(cfg, traj, steps, bvls.residual_rms_m, transport="inproc",
                        failed_agents=failed, rejected=rejected,
                        extra={"build_s": build_s,
                               "plant_rejected_commands": plant.plant.rejected_commands})
    return summary, coord.records + [dict(e, kind="event") for e in coord.events], traj


def _execute_static(cfg, model, bvls, progress):
    """LS / PSO baselines: one static command computed once, applied as a step (section 8)."""
    from plant.simulator import Plant

    G = static_influence_matrix(model)
    t0 = time.perf_counter()
    if cfg.controller == "ls":
        res = least_squares_command(G, model.target, model.u_min, model.u_max)
    else:
        res = pso_command(G, model.target, model.u_min, model.u_max, seed=cfg.seed)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    plant = Plant(model, ts=cfg.ts, substeps=cfg.plant_substeps, integrator=cfg.plant_integrator,
                  noise_sigma=cfg.noise, seed=cfg.seed)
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
    summary = summarize(cfg, traj, steps, bvls.residual_rms_m, transport="none",
                        extra={"static_residual_rms_m": res.residual_rms_m,
                               "online_cpu_ms": solve_ms})
    return summary, steps, traj


def print_summary(summary: dict, out_dir, stream=sys.stdout) -> None:
    from rich.console import Console
    from rich.table import Table

    s = summary
    table = Table(title=f"{s['controller'].upper()} run, {s['agents']} agents, {s['steps']} steps "
                        f"({s['transport']})")
    table.add_column("figure")
    table.add_column("ours", justify="right")
    table.add_column("paper", justify="right")
    um = 1e6
    table.add_row("initial RMS residual", f"{s['rms_initial_m'] * um:.2f} µm", "158.37 µm")
    table.add_row("final RMS residual", f"{s['rms_final_m'] * um:.2f} µm", "30.32 µm (DMPC)")
    table.add_row("reduction", f"{s['reduction_pct']:.1f} %", f"{PAPER_FIG7_REDUCTION_PCT} %")
    table.add_row("bounded least-squares limit", f"{s['bvls_limit_rms_m'] * um:.2f} µm", "")
    table.add_row("final max |residual|", f"{s['max_abs_final_m'] * um:.2f} µm", "")
    st = s["step_time_ms"]
    if st["median"] is not None:
        table.add_row("step time median / p99", f"{st['median']:.2f} / {st['p99']:.2f} ms", "8.20 ms")
    table.add_row("iterations mean / max", f"{s['iterations']['mean']:.2f} / {s['iterations']['max']}", "")
    table.add_row("voltages", f"{s['voltage_min_v']:.1f} … {s['voltage_max_v']:.1f} V", "0 … 150 V")
    table.add_row("failed agents", ", ".join(str(f["id"]) for f in s["failed_agents"]) or "none", "")
    absent = s.get("absent_agent_steps") or {}
    table.add_row("agents absent (steps)",
                  ", ".join(f"{i} ({n})" for i, n in sorted(absent.items(), key=lambda x: int(x[0])))
                  or "none", "")
    table.add_row("rejected messages", str(s["rejected_messages_total"]), "")
    console = Console(file=stream)
    console.print(table)
    console.print(f"run directory: {out_dir}")


def _live_monitor(namespace: str):
    """A rich Live view of the run, fed with the launcher's own bus items (coordinator/monitor.py)."""
    from rich.console import Console
    from rich.live import Live

    from coordinator.monitor import MonitorState, render

    state = MonitorState(namespace, where="this run")
    live = Live(render(state), console=Console(file=sys.stderr), refresh_per_second=4,
                transient=False)
    live.start()
    last = [0.0]

    def on_item(item):
        now = time.monotonic()
        state.fold(item, now)
        if now - last[0] > 0.2:
            last[0] = now
            live.update(render(state, now))
    return live, on_item


def run(args) -> int:
    """CLI handler of `launch.py run`."""
    from bus_schemas.zenoh_transport import BusConfigError, bus_options_from_args
    from launcher.zenoh_run import RunFailed

    out_dir = args.out or default_run_dir()
    live = None
    try:
        cfg = config_from_args(args)
        bus = bus_options_from_args(args)
        progress = None if args.quiet else _progress_printer()
        on_item = None
        if (cfg.transport == "zenoh" and not args.no_monitor and not args.quiet
                and sys.stderr.isatty()):
            live, on_item = _live_monitor(bus.namespace)
            progress = None
        summary, records, traj = execute(cfg, progress=progress, run_dir=out_dir, bus=bus,
                                         on_item=on_item)
    except (ConfigError, BusConfigError) as e:
        print(f"launch.py run: error: {e}", file=sys.stderr)
        return 2
    except RunFailed as e:
        print(f"launch.py run: the run failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("launch.py run: interrupted; every role process was stopped", file=sys.stderr)
        return 130
    finally:
        if live is not None:
            live.stop()
    out = write_run(out_dir, summary, records, traj)
    print_summary(summary, out)
    return 0
