"""`launch.py bench`: speed and scaling figures, side by side in one run.

Sections, in this order (each one's failure is recorded in the output, not raised):

  bus           Zenoh ping-pong floor between two processes, direct and through a router
                process as the distributed run wires them (benchmarks/bench_bus.py)
  distributed   paper case, 6 agents, 200 steps (quick: 20), clock sim, over Zenoh when the
                build has it (else in-process, labelled so): step time, iterations, the
                per-iteration split into bus / solve / coordinator time and the figure of merit
                overhead_ratio = step_time / (iterations × bus RTT + critical-path solve time)
  solver        the agents' box QP against DAQP / OSQP (benchmarks/bench_solver.py) at 5, 20,
                30 and 80 inputs (`SOLVER_PLAN`; quick: the paper size, 5 inputs, only)
  scaling       agents (6, 12, 24: scenarios paper, paper12, paper24; Zenoh, clock sim, 100
                steps, plus the in-process DMPC and CMPC, 30 steps; quick: 6 and 12 agents, 5
                and 12 steps) and model size (up to 21 006 DOFs; not in quick), one child
                process per size / agent count; the scaling table (`scaling_table`: step
                time, iterations, stops by the tolerance, off the CMPC, CPU and bytes per
                agent, critical path, real-time misses, each labelled with where it is
                measured) and its figure DIR/scaling.png (step time and per-agent CPU
                against S)
  realtime      clock realtime, Ts = 0.02 s, 1000 steps (quick: 50) over Zenoh: deadline
                misses and the measurement → command latency distribution

`bench --quick`, a user's measure of their own machine (a few minutes on a quiet 2-core one):
bus, distributed (20 steps), solver, realtime (50 steps) and the scaling table at 6 and 12
agents (`QUICK_AGENT_COUNTS`, few steps, said so under the table); the TLS cost, across-hosts
and model-size sections are recorded as skipped. The headline table is printed at the end.

Writes ``DIR/bench.json`` (every figure; keys listed in `REQUIRED_KEYS`) and ``DIR/bench.md``
(a table with the goals beside), ``DIR/scaling.png`` (when matplotlib is installed). Progress
lines go to stderr.
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from launcher.prog import INVOCATION
from launcher.results import role_cpu  # the role logs' CPU per step (bench_scaling uses it too)
from launcher.summary import distribution

REQUIRED_KEYS = ("cores", "bus_rtt_us", "step_ms", "iterations_mean", "converged_fraction",
                 "settle_steps", "overhead_ratio", "solver",
                 "solver_speed_ratio_vs_library", "scaling_agents", "scaling_dofs", "realtime",
                 "scaling_table")

GOALS = {  # the figures of merit and their goals (docs/performance.md)
    "step_ms_median": 8.2,          # ms, ≤ (the paper's DMPC step, MATLAB in one process)
    "iterations_mean": 3.0,         # ≤
    "converged_fraction": 0.95,     # ≥ (stopped by the tolerance, not p_max)
    "settle_steps": 10,             # ≤
    "step_ms_p99": 20.0,            # ms, <
    "overhead_ratio": 1.5,          # ≤
    "solver_speed_ratio": 1.0,      # ≥ (library time / default solver time)
    "solver_agreement": 1e-6,       # max |u − u_ref| [V]
    "agent_growth": 2.0,            # step time 24 agents / 6 agents, ≤
    "scaled_step_ms": {6: 4.0, 12: 12.0, 24: 20.0},  # ms, step median over Zenoh at S agents, ≤
    "scaled_off_cmpc_pct": 1.0,     # % max off the CMPC's RMS from step 10 at 12 / 24 agents, ≤
    "per_agent_growth": 1.5,        # CPU per agent per step and proposal bytes, 24 / 6 agents, ≤
    "deadline_misses": 0,
    "realtime_iterations": 1.0,     # |real time − sim| iterations per step, ≤
    "realtime_rms": 0.01,           # |real time − sim| final RMS / sim, ≤
    "startup_warm": 5.0,            # s, launch to step 0 with warm caches, ≤ (quiet machine)
    "startup_cold": 30.0,           # s, the same on a fresh clone, ≤
}
# (inputs, problems per method): paper agent, 4×, the centralized controller's 30, 16×.
# Fewer problems at 80 inputs: OSQP at eps 1e-9 takes ~0.5 s per solve there (measured), so
# bench_solver.run()'s 1000 problems at 80 and 120 inputs would take hours.
SOLVER_PLAN = ((5, 1000), (20, 1000), (30, 300), (80, 40))
SOLVER_PLAN_QUICK = ((5, 200),)
DEFAULT_SOLVER_ROWS = {"random": "active-set cold", "sequence": "active-set warm"}
LIBRARIES = ("daqp", "osqp")
#: agent counts and steps (Zenoh, in process) of the scaling table in `bench --quick`: 24
#: agents are left out (their in-process run alone takes minutes), 12 in-process steps leave
#: two (k = 10, 11) for the off-CMPC figure
QUICK_AGENT_COUNTS = (6, 12)
QUICK_AGENT_STEPS = (5, 12)


def _progress(msg: str) -> None:
    sys.stderr.write(f"[bench {time.strftime('%H:%M:%S')}] {msg}\n")
    sys.stderr.flush()


def _stats(values) -> dict:
    return distribution(values, ("median", "p99", "max", "n"))


def _error(e: BaseException) -> dict:
    return {"error": f"{type(e).__name__}: {e}",
            "traceback": traceback.format_exc(limit=6)}


# ------------------------------------------------------------------------------ sections

def section_bus(quick: bool) -> dict:
    from benchmarks import bench_bus

    return bench_bus.run(quick)


def step_breakdown(records: list, *, parallel: bool, bus_rtt_ms: float | None,
                   cores: int = 1) -> dict:
    """Per-step and per-iteration split of a run's coordinator records.

    ``records``: the "step" records (k, step_ms, iterations) and "iteration" records
    (k, solve_ms {agent: ms}, iteration_ms) of `launcher.run.execute`. Per iteration the
    critical-path solve is, when the agents run as parallel processes (``parallel``), the
    larger of the slowest agent's solve and Σ solves / ``cores`` (S agents cannot solve at
    once on fewer than S cores), else the sum of their solves (one process); bus time is
    iteration_ms − critical-path solve (it holds the bus hops, the codec and the agents'
    other work); coordinator time per step is step_ms − Σ iteration_ms (measurement
    handling, warm start, the convex combinations, the command).
    overhead_ratio (per step, then the median) = step_ms / (iterations × bus RTT +
    Σ critical-path solves); without a bus (in-process) the RTT term is 0."""
    by_k: dict = {}
    for r in records:
        if r.get("kind") == "iteration":
            by_k.setdefault(r["k"], []).append(r)
    crit, bus, coord, ratios = [], [], [], []
    rtt = bus_rtt_ms or 0.0
    for s in (r for r in records if r.get("kind") == "step"):
        its = by_k.get(s["k"], [])
        crit_step = 0.0
        for it in its:
            solves = [float(v) for v in it.get("solve_ms", {}).values()]
            if not solves:
                c = 0.0
            elif parallel:
                c = max(max(solves), sum(solves) / max(1, cores))
            else:
                c = sum(solves)
            crit.append(c)
            bus.append(it["iteration_ms"] - c)
            crit_step += c
        coord.append(s["step_ms"] - sum(it["iteration_ms"] for it in its))
        floor = s["iterations"] * rtt + crit_step
        if floor > 0:
            ratios.append(s["step_ms"] / floor)
    return {"solve_critical_ms": _stats(crit), "bus_and_agent_ms": _stats(bus),
            "coordinator_ms_per_step": _stats(coord), "overhead_ratio": _stats(ratios)}


def section_distributed(quick: bool, model, bus_rtt_us: float | None, run_dir: Path,
                        cores: int) -> dict:
    """Paper case, 6 agents, clock sim: over Zenoh if available, else in-process; the Zenoh
    run's role logs and files go to ``run_dir``."""
    from launcher.config import ConfigError, RunConfig
    from launcher.summary import settling_step
    from launcher.run import execute

    steps = 20 if quick else 200
    note = None
    try:
        cfg = RunConfig(steps=steps, transport="zenoh", clock="sim")
        summary, records, traj = execute(cfg, model=model, run_dir=run_dir)
    except ConfigError as e:
        note = f"Zenoh run not available ({e}); measured in-process instead"
        _progress("distributed: " + note)
        cfg = RunConfig(steps=steps, transport="inproc", clock="sim")
        summary, records, traj = execute(cfg, model=model)
    transport = summary.get("transport", cfg.transport)
    over_bus = transport == "zenoh"
    rtt_ms = bus_rtt_us / 1e3 if (over_bus and bus_rtt_us is not None) else None
    split = step_breakdown(records, parallel=over_bus, bus_rtt_ms=rtt_ms, cores=cores)
    st = summary["step_time_ms"]
    reference = None
    if over_bus and not quick:
        # the same run in one process over the in-process bus: the compute a step needs
        # with no bus, no process wake-ups and no core sharing between roles
        ref_cfg = RunConfig(steps=steps, transport="inproc", clock="sim")
        ref_summary, ref_records, _ = execute(ref_cfg, model=model)
        ref_split = step_breakdown(ref_records, parallel=False, bus_rtt_ms=None)
        reference = {"transport": "inproc", "step_ms": dict(ref_summary["step_time_ms"]),
                     "iterations_mean": ref_summary["iterations"]["mean"],
                     "solve_sum_ms_per_iteration": ref_split["solve_critical_ms"],
                     "other_ms_per_iteration": ref_split["bus_and_agent_ms"],
                     "coordinator_ms_per_step": ref_split["coordinator_ms_per_step"]}
    return {"transport": transport, "clock": "sim", "steps": summary["steps"], "note": note,
            "inproc_reference": reference,
            "step_ms": {"median": st["median"], "p99": st["p99"], "max": st["max"]},
            # the loop's latency: measurement published → command at the plant (the step above
            # starts when the coordinator has the measurement)
            "loop_latency_ms": summary.get("command_latency_ms"),
            "iterations_mean": summary["iterations"]["mean"],
            "iterations_max": summary["iterations"]["max"],
            "converged_steps": summary.get("converged_steps"),
            "converged_fraction": summary.get("converged_steps", 0) / max(summary["steps"], 1),
            "settle_steps": settling_step(np.asarray(traj["rms_m"])),
            "combine": cfg.combine,
            "build_s": summary.get("build_s"),
            "rms_final_um": 1e6 * summary["rms_final_m"],
            "reduction_pct": summary["reduction_pct"],
            "bus_rtt_ms_used": rtt_ms, "cores_used": cores, "split": split,
            "role_cpu": role_cpu(run_dir, summary["steps"]) if over_bus else None,
            "overhead_ratio": split["overhead_ratio"]["median"]}


def solver_ratio(rows: list) -> dict:
    """Library time / default-solver time at the paper size (the smallest ``inputs``).

    Two pairings of bench_solver's rows: independent problems ("random": active-set cold vs
    each library) and the MPC sequence ("sequence": active-set warm-started, as the agents
    run it, vs each library). The fastest library counts. The headline is the smaller of
    the two ratios (≥ 1 means at least as fast in both)."""
    if not rows:
        return {"ratio": None}
    n0 = min(r["inputs"] for r in rows)
    at = [r for r in rows if r["inputs"] == n0]
    out = {"inputs": n0}
    for problems, ours in DEFAULT_SOLVER_ROWS.items():
        mine = next((r for r in at if r["method"] == ours and r.get("problems") == problems), None)
        libs = [r for r in at if r["method"] in LIBRARIES and r.get("problems") == problems]
        if mine is None or not libs:
            continue
        best = min(libs, key=lambda r: r["time_us_median"])
        out[problems] = {"default": ours, "default_us": mine["time_us_median"],
                         "library": best["method"], "library_us": best["time_us_median"],
                         "ratio": best["time_us_median"] / mine["time_us_median"],
                         "default_max_abs_diff": mine["max_abs_diff"]}
    ratios = [out[p]["ratio"] for p in DEFAULT_SOLVER_ROWS if p in out]
    out["ratio"] = min(ratios) if ratios else None
    return out


def startup_run(run_dir: Path, env: dict) -> dict:
    """`launch.py run --steps 1` in a child process: its wall time and the summary's start-up
    (seconds from the process start to step 0, each phase)."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(root / "launch.py"), "run", "--steps", "1",
                           "--quiet", "--out", str(run_dir)], cwd=root, env=env,
                          capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"launch.py run exited {proc.returncode}: {proc.stderr[-500:]}")
    startup = json.loads((run_dir / "summary.json").read_text()).get("startup") or {}
    return {"wall_s": wall, "first_step_s": startup.get("first_step_s"),
            "phases_s": startup.get("phases_s")}


def section_startup(quick: bool, run_dir: Path) -> dict:
    """Seconds from `python launch.py run` to step 0 (6 agents over Zenoh, TLS), ``cold``: no
    offline matrices and no compiled kernels (a fresh clone: both caches empty directories,
    ``REFLECTOR_CACHE_DIR`` and ``NUMBA_CACHE_DIR``), then ``warm``: the same caches again;
    quick: warm only, with this machine's caches."""
    import tempfile

    out: dict = {}
    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="reflector-startup-") as tmp:
        if not quick:
            env.update(REFLECTOR_CACHE_DIR=str(Path(tmp) / "offline"),
                       NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
            out["cold"] = startup_run(run_dir / "cold", env)
        out["warm"] = startup_run(run_dir / "warm", env)
    return out


def section_solver(quick: bool) -> dict:
    from benchmarks import bench_solver

    if not hasattr(bench_solver, "bench_size"):
        rows = bench_solver.run(quick)
        return {"rows": rows, "ratio": solver_ratio(rows), "plan": "bench_solver.run"}
    plan = SOLVER_PLAN_QUICK if quick else SOLVER_PLAN
    rows = []
    for n, count in plan:
        rows.extend(bench_solver.bench_size(n, count))
    return {"rows": rows, "ratio": solver_ratio(rows),
            "plan": [{"inputs": n, "problems_each": c} for n, c in plan]}


def section_realtime(quick: bool, model, run_dir: Path) -> dict:
    """clock realtime, Ts = 0.02 s over Zenoh: deadline misses and command latency.

    Two latency views: the plant's (measurement k published → command k received, as the
    plant records it; commands it could not use are counted as ignored) and the
    coordinator's step time (measurement received → command sent, every step). Beside it the
    same steps in clock sim (in process: equal to a Zenoh run in sim to 1e-9), what real time
    is compared with: its iterations per step and final RMS."""
    from launcher.config import ConfigError, RunConfig
    from launcher.run import execute

    steps = 50 if quick else 1000
    ts = 0.02
    try:
        cfg = RunConfig(steps=steps, transport="zenoh", clock="realtime", ts=ts)
        summary, records, traj = execute(cfg, model=model, run_dir=run_dir)
    except ConfigError as e:
        return {"available": False, "reason": str(e), "steps": 0, "deadline_misses": None,
                "ts_s": ts}
    sim, _, sim_traj = execute(dataclasses.replace(cfg, transport="inproc", clock="sim"),
                               model=model,
                               run_dir=Path(run_dir).with_name(Path(run_dir).name + "-sim"))
    plant = {}
    try:
        plant = json.loads((Path(run_dir) / "roles" / "plant.json").read_text())
    except (OSError, json.JSONDecodeError):
        pass
    plant_lat = plant.get("command_latency_ms", [])
    coord_lat = [r["step_ms"] for r in records if r.get("kind") == "step"]
    edges = [0, 1, 2, 4, 8, 12, 16, 20, 30, 1e9]

    def hist(v):
        return np.histogram(v, bins=edges)[0].tolist() if len(v) else [0] * (len(edges) - 1)

    return {"available": True, "steps": summary["steps"], "ts_s": ts,
            "deadline_misses": summary["deadline_misses"],
            "late_commands": plant.get("ignored_commands"),
            "command_latency_ms": _stats(plant_lat),
            "coordinator_step_ms": _stats(coord_lat),
            "latency_histogram_ms": {"edges": edges[:-1], "plant": hist(plant_lat),
                                     "coordinator": hist(coord_lat)},
            "iterations_mean": summary["iterations"]["mean"],
            "rms_final_um": 1e6 * summary["rms_final_m"],
            "sim_iterations_mean": sim["iterations"]["mean"],
            "sim_rms_final_um": 1e6 * sim["rms_final_m"],
            # the final RMS as the real-time goal measures it: the mean of the last 50 steps
            # (one sample moves by ±1 % with the DIC noise)
            "rms_last50_um": 1e6 * float(np.mean(traj["rms_m"][-50:])),
            "sim_rms_last50_um": 1e6 * float(np.mean(sim_traj["rms_m"][-50:])),
            "transport": summary.get("transport"), "run_dir": str(run_dir)}


# ------------------------------------------------------------------------------- the run

def section_tls(quick: bool, model, run_dir: Path, secure: dict) -> dict:
    """Cost of mutual TLS + the ACL: the distributed run (secure, the default)
    against the same run with --insecure (plain TCP), same steps, run right after it."""
    from launcher.config import RunConfig
    from launcher.run import execute

    if secure.get("transport") != "zenoh":
        return {"available": False, "note": "no Zenoh run to compare"}
    cfg = RunConfig(steps=secure["steps"], transport="zenoh", clock="sim")
    plain, _, _ = execute(cfg, model=model, run_dir=run_dir, insecure=True)
    tls_ms, tcp_ms = secure["step_ms"], plain["step_time_ms"]
    ratio = (tls_ms["median"] / tcp_ms["median"]) if tcp_ms["median"] else None
    return {"available": True, "steps": secure["steps"],
            "tls_step_ms": {"median": tls_ms["median"], "p99": tls_ms["p99"]},
            "insecure_step_ms": {"median": tcp_ms["median"], "p99": tcp_ms["p99"]},
            "tls_iterations_mean": secure["iterations_mean"],
            "insecure_iterations_mean": plain["iterations"]["mean"],
            "cost_pct_median": None if ratio is None else 100.0 * (ratio - 1.0),
            "over_10_pct": None if ratio is None else ratio > 1.10}


def run_bench(quick: bool, out_dir, progress=_progress) -> dict:
    """Run every section, write DIR/bench.json and DIR/bench.md, return the result dict."""
    from launcher.config import RunConfig
    from launcher.system import load_run_model

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    res = _machine(quick)
    _bench_bus(res, quick, progress)
    progress("building the paper model")
    model = load_run_model(RunConfig())
    dist = _bench_distributed(res, quick, model, out, progress)
    _bench_startup(res, quick, out, progress)
    if quick:            # a user's measure of their machine: the headline figures only
        _skip_for_quick(res, out, progress)
    else:
        _run_wider_sections(res, model, dist, out, progress)
    _bench_solver(res, quick, progress)
    _bench_realtime(res, quick, model, out, progress)
    _scaling_table(res, out, progress)
    res["machine"]["load_avg_end"] = list(os.getloadavg())
    res["wall_s"] = time.perf_counter() - t_start
    (out / "bench.json").write_text(json.dumps(res, indent=2, default=_jsonable) + "\n")
    (out / "bench.md").write_text(format_markdown(res))
    progress(f"wrote {out / 'bench.json'} and {out / 'bench.md'} ({res['wall_s']:.0f} s)")
    return res


def _machine(quick: bool) -> dict:
    """The result dict's start: the machine (cores, usable cores, platform, load), the
    command and when it started; ``sections`` empty."""
    return {"quick": quick, "cores": os.cpu_count(), "cores_usable": _usable_cores(),
            "machine": {"platform": platform.platform(), "python": platform.python_version(),
                        "load_avg_start": list(os.getloadavg())},
            "command": f"{INVOCATION} bench" + (" --quick" if quick else ""),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"), "sections": {}}


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count()


def _bench_bus(res: dict, quick: bool, progress) -> None:
    """The bus floor into ``res`` (``bus_rtt_us``; None figures when it failed)."""
    progress("bus floor: Zenoh ping-pong between two processes")
    try:
        bus = section_bus(quick)
        res["bus_rtt_us"] = dict(bus["rtt_us"])
        progress(f"bus floor: round trip median {bus['rtt_us']['median']:.0f} µs, "
                 f"p99 {bus['rtt_us']['p99']:.0f} µs")
    except Exception as e:  # noqa: BLE001 - recorded, the other sections still run
        bus = _error(e)
        res["bus_rtt_us"] = {"median": None, "p99": None}
        progress(f"bus floor failed: {bus['error']}")
    res["sections"]["bus"] = bus


def _bench_distributed(res: dict, quick: bool, model, out: Path, progress) -> dict:
    """The distributed step into ``res`` (its headline figures: step time, iterations, stops
    by the tolerance, settling, overhead ratio, transport); returns the section."""
    progress("distributed step: paper case, 6 agents, clock sim")
    try:
        dist = section_distributed(quick, model, res["bus_rtt_us"]["median"],
                                   out / "distributed-run", res["cores_usable"])
        progress(f"distributed step ({dist['transport']}): median {dist['step_ms']['median']:.2f} ms, "
                 f"p99 {dist['step_ms']['p99']:.2f} ms, {dist['iterations_mean']:.2f} iterations, "
                 f"overhead ratio {dist['overhead_ratio']:.2f}")
    except Exception as e:  # noqa: BLE001
        dist = _error(e)
        progress(f"distributed step failed: {dist['error']}")
    res["sections"]["distributed"] = dist
    res["step_ms"] = {"median": dist.get("step_ms", {}).get("median"),
                      "p99": dist.get("step_ms", {}).get("p99")}
    res["iterations_mean"] = dist.get("iterations_mean")
    res["converged_fraction"] = dist.get("converged_fraction")
    res["settle_steps"] = dist.get("settle_steps")
    res["overhead_ratio"] = dist.get("overhead_ratio")
    res["distributed_transport"] = dist.get("transport")
    return dist


def _bench_startup(res: dict, quick: bool, out: Path, progress) -> None:
    """The start-up runs into ``res`` (``startup_s``: launch to step 0, by kind)."""
    progress("start-up: launch.py run to step 0" + ("" if quick else ", cold and warm"))
    try:
        res["sections"]["startup"] = st = section_startup(quick, out / "startup-runs")
        progress("start-up: " + ", ".join(f"{k} {v['first_step_s']:.1f} s" for k, v in st.items()))
    except Exception as e:  # noqa: BLE001
        res["sections"]["startup"] = _error(e)
        progress(f"start-up failed: {res['sections']['startup']['error']}")
    res["startup_s"] = {k: v.get("first_step_s") for k, v in res["sections"]["startup"].items()
                        if isinstance(v, dict)}


def _bench_solver(res: dict, quick: bool, progress) -> None:
    """The solver section into ``res`` (its rows and the library / default speed ratio)."""
    progress("solver: box QP vs DAQP / OSQP")
    try:
        sol = section_solver(quick)
        r = sol["ratio"]
        progress(f"solver: library / default at {r.get('inputs')} inputs = "
                 + (f"{r['ratio']:.2f}" if r.get("ratio") is not None else "n/a"))
    except Exception as e:  # noqa: BLE001
        sol = {**_error(e), "rows": [], "ratio": {"ratio": None}}
        progress(f"solver failed: {sol['error']}")
    res["sections"]["solver"] = sol
    res["solver"] = [{k: row.get(k) for k in ("method", "inputs", "problems", "time_us_median",
                                              "time_us_p99", "max_abs_diff")}
                     for row in sol["rows"]]
    res["solver_speed_ratio_vs_library"] = sol["ratio"].get("ratio")


def _bench_realtime(res: dict, quick: bool, model, out: Path, progress) -> None:
    """The real-time section into ``res`` (misses, latency, against the same run in sim)."""
    progress(f"real time: clock realtime, Ts = 0.02 s, {50 if quick else 1000} steps")
    try:
        rt = section_realtime(quick, model, out / "realtime-run")
        if rt["available"]:
            progress(f"real time: {rt['deadline_misses']} deadline misses in {rt['steps']} steps, "
                     f"latency median {rt['command_latency_ms']['median']:.2f} ms")
        else:
            progress(f"real time: not available ({rt['reason']})")
    except Exception as e:  # noqa: BLE001
        rt = {**_error(e), "available": False, "steps": 0, "deadline_misses": None}
        progress(f"real time failed: {rt['error']}")
    res["sections"]["realtime"] = rt
    res["realtime"] = {k: rt.get(k) for k in ("available", "steps", "deadline_misses", "ts_s",
                                               "late_commands", "command_latency_ms",
                                               "coordinator_step_ms", "iterations_mean",
                                               "sim_iterations_mean", "rms_final_um",
                                               "sim_rms_final_um", "rms_last50_um",
                                               "sim_rms_last50_um")}


#: the sections `bench --quick` leaves out (a few minutes of Zenoh runs each)
WIDER_SECTIONS = ("tls", "hosts", "scaling_dofs")


def _skip_for_quick(res: dict, out: Path, progress) -> None:
    """`bench --quick`: the wider sections recorded as skipped (their keys empty), the agent
    scaling at `QUICK_AGENT_COUNTS` with `QUICK_AGENT_STEPS`."""
    for name in WIDER_SECTIONS:
        res["sections"][name] = {"skipped": True, "note": "not in --quick (`bench` runs it)"}
    res["scaling_dofs"] = []
    progress("--quick: the TLS cost, across hosts and scaling in model size are left out "
             "(`bench` runs them); scaling in agents at "
             + ", ".join(str(a) for a in QUICK_AGENT_COUNTS) + " agents")
    _scaling_agents(res, out, progress, quick=True)


def _scaling_agents(res: dict, out: Path, progress, quick: bool) -> None:
    """The agent-count scaling (benchmarks/bench_scaling.py `run_agents`) into ``res``: the
    full bench's 6, 12, 24 agents, or quick's `QUICK_AGENT_COUNTS` / `QUICK_AGENT_STEPS`."""
    from benchmarks import bench_scaling

    counts = QUICK_AGENT_COUNTS if quick else bench_scaling.AGENT_COUNTS
    progress(f"scaling in agents: {', '.join(map(str, counts))} agents (one child process each)")
    try:
        if quick:
            # the offline matrices from the cache `launch.py run` keeps (built here once, then
            # loaded): no figure of the table depends on where they came from, and building
            # the filters alone took 40 s of the 12-agent row
            from launcher.zenoh_run import offline_cache_dir

            agents = bench_scaling.run_agents(True, progress=progress, run_root=out,
                                              counts=counts, steps=QUICK_AGENT_STEPS[0],
                                              inproc_steps=QUICK_AGENT_STEPS[1],
                                              cache_dir=offline_cache_dir(out))
        else:
            agents = bench_scaling.run_agents(False, progress=progress, run_root=out)
    except Exception as e:  # noqa: BLE001
        agents = {**_error(e), "available": False, "rows": []}
    agents["quick"] = quick
    res["sections"]["scaling_agents"] = agents
    res["scaling_agents"] = [
        {k: r.get(k) for k in ("agents", "scenario", "step_ms_median", "step_ms_p99",
                               "iterations_mean", "steps", "transport", "dofs", "n_inputs",
                               "n_obs", "error") if k in r}
        | {"inproc_step_ms_median": r.get("inproc", {}).get("step_ms_median")}
        for r in agents["rows"]]
    res["scaling_agents_available"] = agents["available"]


def _scaling_table(res: dict, out: Path, progress) -> None:
    """The scaling table (`bench_scaling.scaling_table`, with the real-time section's misses
    on the 6-agent row) into ``res["scaling_table"]``, and its figure DIR/scaling.png
    (``res["scaling_figure"]``: the file name, or None and ``scaling_figure_note``)."""
    from benchmarks import bench_scaling

    rows = res["sections"].get("scaling_agents", {}).get("rows", [])
    res["scaling_table"] = table = bench_scaling.scaling_table(rows, res["sections"].get("realtime"))
    res["scaling_figure"] = None
    if not any("error" not in r for r in table):
        res["scaling_figure_note"] = "no agent count measured"
        return
    try:
        path = bench_scaling.scaling_figure(table, out / "scaling.png")
        res["scaling_figure"] = path.name
        progress(f"scaling: table of {len(table)} agent counts, figure {path}")
    except Exception as e:  # noqa: BLE001 - matplotlib missing, or a plotting failure
        res["scaling_figure_note"] = f"{type(e).__name__}: {e}"
        progress(f"scaling figure not written: {res['scaling_figure_note']}")


def _run_wider_sections(res: dict, model, dist: dict, out: Path, progress) -> None:
    """The full bench's TLS cost, across-hosts and scaling sections, into ``res``."""
    from benchmarks import bench_scaling

    progress("TLS cost: the same run with --insecure (plain TCP, no ACL)")
    try:
        tls = section_tls(False, model, out / "insecure-run", dist)
        if tls.get("available"):
            progress(f"TLS cost: step median {tls['tls_step_ms']['median']:.2f} ms with TLS, "
                     f"{tls['insecure_step_ms']['median']:.2f} ms without "
                     f"({tls['cost_pct_median']:+.1f} %)")
    except Exception as e:  # noqa: BLE001
        tls = _error(e)
        progress(f"TLS cost failed: {tls['error']}")
    res["sections"]["tls"] = tls

    progress("across hosts: the distributed step with the roles in two network namespaces")
    try:                                  # benchmarks/bench_hosts.py
        from benchmarks import bench_hosts

        res["sections"]["hosts"] = bench_hosts.run(200, out / "hosts-runs")
    except Exception as e:  # noqa: BLE001
        res["sections"]["hosts"] = _error(e)

    _scaling_agents(res, out, progress, quick=False)

    progress("scaling in model size (one child process per mesh)")
    try:
        rows_d = bench_scaling.run_dofs(False, progress=progress)
    except Exception as e:  # noqa: BLE001
        rows_d = [_error(e)]
    res["sections"]["scaling_dofs"] = rows_d
    res["scaling_dofs"] = [{k: r.get(k) for k in ("divisions", "dofs", "build_s", "peak_mib",
                                                  "plant_step_ms", "step_ms_median",
                                                  "retained_dofs_per_agent", "iterations_mean",
                                                  "error") if k in r} for r in rows_d]


def _jsonable(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ----------------------------------------------------------------------------- markdown

def _f(v, fmt="{:.2f}", none="n/a"):
    return none if v is None else fmt.format(v)


def _met(ok) -> str:
    return "–" if ok is None else ("yes" if ok else "**no**")


def headline(res: dict) -> list[tuple[str, str, str, bool | None]]:
    """The headline figures beside their goals (`GOALS`): (figure, measured, goal, met), met
    None where the figure was not measured or has no goal."""
    s = res["sections"]
    sol = s.get("solver", {})
    sm, sp = res["step_ms"]["median"], res["step_ms"]["p99"]
    ratio = res["overhead_ratio"]
    sratio = res["solver_speed_ratio_vs_library"]
    paper_rows = [r for r in res["solver"] if r["method"] in DEFAULT_SOLVER_ROWS.values()
                  and r["inputs"] == sol.get("ratio", {}).get("inputs")]
    agree = max((r["max_abs_diff"] for r in paper_rows), default=None)
    growth = None
    a = {r["agents"]: r.get("step_ms_median") for r in res["scaling_agents"]}
    if a.get(6) and a.get(24):
        growth = a[24] / a[6]
    misses = res["realtime"].get("deadline_misses")
    it_rt, it_sim = res["realtime"].get("iterations_mean"), res["realtime"].get("sim_iterations_mean")
    rms_rt, rms_sim = res["realtime"].get("rms_last50_um"), res["realtime"].get("sim_rms_last50_um")
    transport = res.get("distributed_transport")
    it, conv, settle = res["iterations_mean"], res.get("converged_fraction"), res.get("settle_steps")

    def check(value, ok):
        return None if value is None else ok(value)

    return [
        ("bus round trip (Accepted → Proposal), median / p99",
         f"{_f(res['bus_rtt_us']['median'], '{:.0f}')} / {_f(res['bus_rtt_us']['p99'], '{:.0f}')} µs",
         "floor", None),
        *((f"start-up, launch to step 0 ({k})", f"{_f(v, '{:.1f}')} s",
           f"≤ {GOALS['startup_' + k]:g} s", check(v, lambda v, k=k: v <= GOALS["startup_" + k]))
          for k, v in (res.get("startup_s") or {}).items()),
        (f"step time median ({transport})", f"{_f(sm)} ms", f"≤ {GOALS['step_ms_median']:g} ms",
         check(sm, lambda v: v <= GOALS["step_ms_median"])),
        (f"step time p99 ({transport})", f"{_f(sp)} ms", f"< {GOALS['step_ms_p99']:g} ms",
         check(sp, lambda v: v < GOALS["step_ms_p99"])),
        ("iterations per step, mean", _f(it), f"≤ {GOALS['iterations_mean']:g}",
         check(it, lambda v: v <= GOALS["iterations_mean"])),
        ("steps stopped by the tolerance", _f(conv, "{:.3f}"),
         f"≥ {GOALS['converged_fraction']:g}", check(conv, lambda v: v >= GOALS["converged_fraction"])),
        ("settling step (5 % band)", _f(settle, "{:d}"), f"≤ {GOALS['settle_steps']}",
         check(settle, lambda v: v <= GOALS["settle_steps"])),
        ("overhead ratio step / (iter × RTT + critical solve)", _f(ratio),
         f"≤ {GOALS['overhead_ratio']:g}", check(ratio, lambda v: v <= GOALS["overhead_ratio"])),
        ("solver: library time / default time, paper size", _f(sratio), "≥ 1",
         check(sratio, lambda v: v >= GOALS["solver_speed_ratio"])),
        ("solver: max abs difference to reference, paper size", f"{_f(agree, '{:.1e}')} V",
         "≤ 1e-6", check(agree, lambda v: v <= GOALS["solver_agreement"])),
        ("step time growth 6 → 24 agents", _f(growth), f"≤ {GOALS['agent_growth']:g}×",
         check(growth, lambda v: v <= GOALS["agent_growth"])),
        *scaling_headline(res.get("scaling_table") or []),
        ("real-time deadline misses", f"{_f(misses, '{:d}')} of {res['realtime'].get('steps')}",
         "0", check(misses, lambda v: v == 0)),
        ("real time: iterations per step, against the same run in sim",
         f"{_f(it_rt)} / {_f(it_sim)}", f"within {GOALS['realtime_iterations']:g}",
         None if None in (it_rt, it_sim) else abs(it_rt - it_sim) <= GOALS["realtime_iterations"]),
        ("real time: final RMS (last 50 steps), against the same run in sim",
         f"{_f(rms_rt)} / {_f(rms_sim)} µm", f"within {100 * GOALS['realtime_rms']:g} %",
         None if None in (rms_rt, rms_sim) else abs(rms_rt - rms_sim) <= GOALS["realtime_rms"] * rms_sim),
    ]


def scaling_headline(table: list) -> list:
    """The headline rows of the scaling table (benchmarks/bench_scaling.py `scaling_table`):
    per measured agent count its step median against `GOALS["scaled_step_ms"]`, at 12 and 24
    agents iterations, stops by the tolerance and the distance to the CMPC against the
    6-agent goals, and the growth 6 → 24 of CPU per agent and proposal bytes; a count not in
    the table gives no rows (`bench --quick` has no 24)."""
    by = {r["agents"]: r for r in table if "error" not in r}
    out = []
    for a in sorted(by):
        r, goal = by[a], GOALS["scaled_step_ms"].get(a)
        if goal is not None:
            v = r.get("step_ms_median")
            out.append((f"{a} agents: step time median (Zenoh)", f"{_f(v)} ms", f"≤ {goal:g} ms",
                        None if v is None else v <= goal))
        if a == 6:
            continue
        it, conv, off = r.get("iterations_mean"), r.get("converged_fraction"), r.get("off_cmpc_max_pct")
        out += [(f"{a} agents: iterations per step, mean (Zenoh)", _f(it),
                 f"≤ {GOALS['iterations_mean']:g}", None if it is None else it <= GOALS["iterations_mean"]),
                (f"{a} agents: steps stopped by the tolerance (Zenoh)", _f(conv, "{:.3f}"),
                 f"≥ {GOALS['converged_fraction']:g}",
                 None if conv is None else conv >= GOALS["converged_fraction"]),
                (f"{a} agents: max off the CMPC from step 10 (in process)", f"{_f(off)} %",
                 f"≤ {GOALS['scaled_off_cmpc_pct']:g} %",
                 None if off is None else off <= GOALS["scaled_off_cmpc_pct"])]
    if 6 in by and 24 in by:
        g = GOALS["per_agent_growth"]
        for key, what in (("agent_cpu_ms_per_step", "CPU per agent per step (Zenoh)"),
                          ("proposal_bytes_per_agent_iteration",
                           "proposal bytes per agent per iteration (in process)")):
            a6, a24 = by[6].get(key), by[24].get(key)
            ratio = a24 / a6 if a6 and a24 is not None else None
            out.append((f"{what}, 24 / 6 agents", _f(ratio), f"≤ {g:g}×",
                        None if ratio is None else ratio <= g))
    return out


def format_markdown(res: dict) -> str:
    """bench.md: the headline table with goals (`headline` judges them; this only writes),
    then one section per part of the bench."""
    s = res["sections"]
    dist = s.get("distributed", {})
    L = _headline_markdown(res)
    if dist.get("note"):
        L += [f"Note: {dist['note']}.", ""]
    if "split" in dist:
        L += _distributed_markdown(dist)
    L += _tls_markdown(s.get("tls", {}))
    L += _hosts_markdown(s.get("hosts", {}), dist)
    L += _bus_markdown(s.get("bus", {}))
    if res["solver"]:
        L += _solver_markdown(res["solver"], s.get("solver", {}))
    agents = s.get("scaling_agents", {})
    if agents.get("skipped"):
        L += ["## Scaling", "", f"Not measured: {agents['note']}.", ""]
    else:
        L += _scaling_markdown(res, agents)
    L += _realtime_markdown(s.get("realtime", {}))
    return "\n".join(L) + "\n"


def _headline_markdown(res: dict) -> list:
    """bench.md's title, the machine and the headline table (`headline`'s verdicts)."""
    m = res["machine"]
    return [f"# Benchmarks ({'quick' if res['quick'] else 'full'} run, {res['started']})", "",
            f"Command: `{res['command']}`. Machine: {res['cores']} cores "
            f"({res['cores_usable']} usable), {m['platform']}, Python "
            f"{m['python']}; load average at start "
            f"{m['load_avg_start'][0]:.2f}, at end {m['load_avg_end'][0]:.2f}. "
            f"Wall time {res['wall_s']:.0f} s.", "",
            "| figure | measured | goal | met |", "|---|---:|---:|:---:|",
            *(f"| {figure} | {measured} | {goal} | {_met(met)} |"
              for figure, measured, goal, met in headline(res)),
            ""]


def _median_p99_row(part: str, d: dict, fmt: str = "{:.2f}", unit: str = " ms") -> str:
    """A ``| part | median | p99 |`` row of `distribution` ``d``."""
    return f"| {part} | {_f(d['median'], fmt)}{unit} | {_f(d['p99'], fmt)}{unit} |"


def _distributed_markdown(dist: dict) -> list:
    """The distributed step: its parts' medians and p99s, the roles' CPU, the same steps in
    one process."""
    sp_ = dist["split"]
    L = ["## Distributed step", "",
         f"{dist['steps']} steps, transport {dist['transport']}, clock sim; "
         f"{_f(dist['iterations_mean'])} iterations per step (max {dist['iterations_max']}), "
         f"{dist.get('converged_steps')} steps converged; final RMS "
         f"{_f(dist['rms_final_um'])} µm; build {_f(dist.get('build_s'))} s.", "",
         "| part | median | p99 |", "|---|---:|---:|",
         _median_p99_row("step (measurement → command)", dist["step_ms"]),
         *([_median_p99_row("loop latency (measurement published → command at the plant)",
                            dist["loop_latency_ms"])]
           if (dist.get("loop_latency_ms") or {}).get("median") is not None else []),
         _median_p99_row("per iteration: critical-path solve", sp_["solve_critical_ms"],
                         "{:.3f}"),
         _median_p99_row("per iteration: bus + agents' other work", sp_["bus_and_agent_ms"],
                         "{:.3f}"),
         _median_p99_row("per step: coordinator", sp_["coordinator_ms_per_step"], "{:.3f}"),
         _median_p99_row("overhead ratio", sp_["overhead_ratio"], unit=""), ""]
    rc = dist.get("role_cpu")
    if rc:
        per = rc["per_role_ms_per_step"]
        L += [f"CPU per step of the role processes (all threads, while serving): "
              f"coordinator {_f(per.get('coordinator'))} ms, plant {_f(per.get('plant'))} ms, "
              f"agents {_f(rc['agents_ms_per_step'])} ms in all; total "
              f"{_f(rc['total_ms_per_step'])} ms per step, "
              f"{_f(rc['cores_busy'])} cores busy on average.", ""]
    ref = dist.get("inproc_reference")
    if ref:
        L += [f"The same {dist['steps']} steps in one process (in-process bus, agents solved "
              f"one after another): step median {_f(ref['step_ms']['median'])} ms, p99 "
              f"{_f(ref['step_ms']['p99'])} ms, {_f(ref['iterations_mean'])} iterations; per "
              f"iteration Σ solves {_f(ref['solve_sum_ms_per_iteration']['median'], '{:.3f}')} ms "
              f"and {_f(ref['other_ms_per_iteration']['median'], '{:.3f}')} ms of codec, "
              f"estimation and dispatch; coordinator "
              f"{_f(ref['coordinator_ms_per_step']['median'], '{:.3f}')} ms per step.", ""]
    return L


def _tls_markdown(tls: dict) -> list:
    if not tls.get("available"):
        return []
    return ["## TLS cost", "",
            f"Mutual TLS + ACL (the default) against `--insecure`, {tls['steps']} steps each, "
            f"clock sim: step median {_f(tls['tls_step_ms']['median'])} / "
            f"{_f(tls['insecure_step_ms']['median'])} ms, p99 "
            f"{_f(tls['tls_step_ms']['p99'])} / {_f(tls['insecure_step_ms']['p99'])} ms "
            f"({_f(tls['cost_pct_median'], '{:+.1f}')} % at the median"
            + ("; over 10 % of the step" if tls.get("over_10_pct") else "") + ").", ""]


def _hosts_markdown(hosts: dict, dist: dict) -> list:
    if not hosts:
        return []
    if not hosts.get("available"):
        return ["## Across hosts", "",
                f"Not measured: {hosts.get('note') or hosts.get('error')}.", ""]
    one, two = hosts["one_host"], hosts["two_hosts"]
    return ["## Across hosts", "",
            f"Paper case, {hosts['agents']} agents, clock sim, every role started by hand in "
            f"network namespaces ({hosts['transport']}; benchmarks/bench_hosts.py): step "
            f"median / p99 {_f(one['step_ms']['median'])} / {_f(one['step_ms']['p99'])} ms "
            f"all in one namespace, {_f(two['step_ms']['median'])} / "
            f"{_f(two['step_ms']['p99'])} ms with the plant in one and the rest in another "
            f"(×{_f(hosts['two_over_one_median'])} at the median; one machine, launch.py run: "
            f"{_f(dist.get('step_ms', {}).get('median'))} ms).", ""]


def _bus_markdown(bus: dict) -> list:
    if "exchanges" not in bus:
        return []
    L = ["## Bus floor", "", f"{bus['transport']}; {bus['reps']} round trips each after "
         f"{bus['warmup']} warm-up.", "",
         "| topology | exchange | median µs | p99 µs | min µs |", "|---|---|---:|---:|---:|"]
    for topo, key in (("routed", "exchanges"), ("direct", "direct")):
        for name, st in bus.get(key, {}).items():
            L.append(f"| {topo} | {name} | {st['median']:.0f} | {st['p99']:.0f} | "
                     f"{st['min']:.0f} |")
    return L + ["", "Codec (encode + validated decode, in process): " + ", ".join(
        f"{k} {v['encode_decode_us']:.1f} µs ({v['bytes']} B)" for k, v in bus["codec"].items()), ""]


def _solver_markdown(rows: list, sol: dict) -> list:
    L = ["## Solver", "", "| inputs | method | problems | median µs | p99 µs | max abs diff V |",
         "|---:|---|---|---:|---:|---:|"]
    for r in rows:
        L.append(f"| {r['inputs']} | {r['method']} | {r.get('problems', '')} | "
                 f"{r['time_us_median']:.1f} | {r['time_us_p99']:.1f} | {r['max_abs_diff']:.1e} |")
    rr = sol.get("ratio", {})
    for p in DEFAULT_SOLVER_ROWS:
        if p in rr:
            L.append(f"\n{p} problems at {rr['inputs']} inputs: {rr[p]['library']} "
                     f"{rr[p]['library_us']:.1f} µs / {rr[p]['default']} {rr[p]['default_us']:.1f} µs "
                     f"= {rr[p]['ratio']:.2f}.")
    return L + [""]


def _realtime_markdown(rt: dict) -> list:
    L = ["## Real time", ""]
    if not rt.get("available"):
        return L + [f"Not available: {rt.get('reason') or rt.get('error')}.", ""]
    lat, cl = rt["command_latency_ms"], rt["coordinator_step_ms"]
    h = rt["latency_histogram_ms"]
    return L + [
        f"{rt['steps']} steps at Ts = {rt['ts_s']} s over {rt.get('transport')}: "
        f"{rt['deadline_misses']} deadline misses (steps whose own command was not there "
        f"at the tick), {rt.get('late_commands')} commands ignored by the plant (stale). "
        f"Plant-side latency (measurement published → command of that step received, "
        f"n = {lat['n']}): median {_f(lat['median'])} ms, "
        f"p99 {_f(lat['p99'])} ms. Coordinator step (measurement received → command sent, "
        f"every step): median {_f(cl['median'])} ms, p99 {_f(cl['p99'])} ms, "
        f"max {_f(cl['max'])} ms.", "",
        "| latency ms | " + " | ".join(f"≥ {e:g}" for e in h["edges"]) + " |",
        "|---|" + "---:|" * len(h["edges"]),
        "| plant | " + " | ".join(str(c) for c in h["plant"]) + " |",
        "| coordinator | " + " | ".join(str(c) for c in h["coordinator"]) + " |", ""]


def _scaling_markdown(res: dict, agents: dict) -> list:
    """bench.md's scaling sections: the scaling table and its figure, what changes with the
    agent count, the model size."""
    from benchmarks.bench_scaling import scaling_table_markdown

    L = ["## Scaling in agents", ""]
    if agents.get("error"):
        L += [f"Failed: {agents['error']}.", ""]
    steps = agents.get("steps") or {}
    counts = ", ".join(str(r["agents"]) for r in agents.get("rows", []))
    if agents.get("quick"):
        L += [f"`bench --quick`: {counts} agents only (24 are left out), "
              f"{steps.get('zenoh')} steps over Zenoh and {steps.get('inproc')} in process "
              "(the off-CMPC figure over steps 10–11 only): a short check, not the figures of "
              "the full `bench` (100 and 30 steps, 6, 12 and 24 agents).", ""]
    L += scaling_table_markdown(res.get("scaling_table") or [])
    if res.get("scaling_figure"):
        L += [f"![step time and per-agent CPU against S]({res['scaling_figure']})", ""]
    elif res.get("scaling_figure_note"):
        L += [f"Figure not written: {res['scaling_figure_note']}.", ""]
    L += ["What changes with the agent count: scenarios paper, paper12, paper24 (each sector "
          "split into 1, 2, 4 subsystems of 5 actuators); paper12/paper24 also use the finer "
          "32-division mesh.", "",
          "| agents | scenario | DOFs | actuators | obs. points | retained DOFs / agent | "
          "predicted inputs / agent |", "|---:|---|---:|---:|---:|---:|---:|"]
    for r in agents.get("rows", []):
        if "error" in r:
            L.append(f"| {r['agents']} | {r.get('scenario')} | error: {r['error'][:120]} "
                     "| | | | |")
            continue
        rd, pi = r["retained_dofs_per_agent"], r["predicted_inputs_per_agent"]
        L.append(f"| {r['agents']} | {r['scenario']} | {r['dofs']} | {r['n_inputs']} | "
                 f"{r['n_obs']} | {rd['min']}–{rd['max']} | {pi['min']}–{pi['max']} |")
    L += ["", "## Scaling in model size", ""]
    dofs = res["sections"].get("scaling_dofs", {})
    if isinstance(dofs, dict) and dofs.get("skipped"):
        return L + [f"Not measured: {dofs['note']}.", ""]
    L += ["| divisions | DOFs | retained DOFs / agent | build s | peak MiB | plant step ms | on-line step median ms |",
          "|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["scaling_dofs"]:
        if "error" in r:
            L.append(f"| {r.get('divisions')} | error: {r['error'][:120]} | | | | | |")
        else:
            L.append(f"| {r['divisions']} | {r['dofs']} | {r['retained_dofs_per_agent']} | "
                     f"{r['build_s']:.2f} | {r['peak_mib']:.0f} | {r['plant_step_ms']:.2f} | "
                     f"{r['step_ms_median']:.2f} |")
    return L + [""]


def default_bench_dir() -> Path:
    return Path("runs") / f"bench-{time.strftime('%Y%m%d-%H%M%S')}"


def bench(args) -> int:
    """CLI handler of `launch.py bench [--quick] [--out DIR]`."""
    out = Path(args.out) if args.out else default_bench_dir()
    res = run_bench(bool(args.quick), out)
    from launcher.prog import PROG

    missing = [k for k in REQUIRED_KEYS if k not in res]
    if missing:
        print(f"{PROG} bench: missing keys {missing}", file=sys.stderr)
        return 1
    print(headline_table(format_markdown(res)))
    print(f"\nbench results: {out / 'bench.json'}, {out / 'bench.md'} (every section)")
    return 0


def headline_table(markdown: str) -> str:
    """bench.md's first lines: the title, the machine, and the table of figures with goals."""
    lines = markdown.splitlines()
    end = next((i for i, line in enumerate(lines) if i > 4 and line.startswith("|")
                and not (lines[i + 1:i + 2] or [""])[0].startswith("|")), len(lines) - 1)
    return "\n".join(lines[:end + 1])
