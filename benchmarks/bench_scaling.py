"""Scaling benchmarks (docs/design.md sections 3–7).

(a) Model size. The paper scenario (scenarios/paper.toml) with ``mesh.divisions`` replaced
    (6 n² DKT triangles; n = 16 is the default 2 430-DOF model, n = 34 has 10 620 DOFs,
    n = 48 21 006), each size in its own child process so that sizes do not pollute each
    other's memory or caches. Per size:
      build_s        offline build: FE assembly (`build_model`), condensation and prediction
                     models (`build_system`), prediction and cost matrices (`make_mpc`) and
                     Kalman gains (`make_observer`) for all 6 agents, wall clock [s]
      peak_mib       the child's peak resident set (VmHWM) after build and run [MiB];
                     ``baseline_mib`` is the same figure right after the imports
      plant_step_ms  median of `Plant.step` (one Ts with all Newmark sub-steps) over random
                     commands in [0, 150] V [ms]
      step_ms_median median on-line step (measurement → command, coordinator clock) of a short
                     in-process DMPC run [ms]; it depends on the agents' retained DOFs
                     (observation and actuator nodes), not on the full DOF count
(b) Agents: 6, 12 and 24 agents of 5 actuators each, the scenarios paper, paper12 and
    paper24 (the paper's sectors split into 1, 2 or 4 subsystems; docs/model.md). Besides
    the agent count these change the mesh (paper12/paper24: 32 divisions, 9 450 DOFs, against
    16 and 2 430 for paper), the actuators (30 / 60 / 120) and so the agents' models; each row
    says so (dofs, n_inputs, n_obs, retained DOFs and predicted inputs per agent). Per count,
    in one child process: the distributed run over Zenoh, clock sim, one OS process per role
    (S + 2 role processes plus the launcher on this machine's cores), and the in-process run
    for reference. 48 agents (scenario paper48: paper24's plate and 120 actuators, 2 or 3 per
    agent) are measured on request, and ``--inproc-only`` leaves out the Zenoh run: its figure
    is the in-process critical path (slowest agent per iteration × iterations + coordinator),
    what S hosts would see; ``--cache-dir`` keeps the offline matrices between runs.

    python benchmarks/bench_scaling.py [--quick] [--divisions 8 16 24 34 48] [--steps 30]
                                       [--agents 6 12 24 48] [--out DIR]
    python benchmarks/bench_scaling.py --agents 6 48 --inproc-only --inproc-steps 30 \
                                       [--cache-dir DIR]

`run_dofs(quick)` and `run_agents(quick)` are what `launch.py bench` calls.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

# agents -> scenario (scenarios/paper*.toml): one definition, beside the scaling study
from launcher.experiments.scaling import AGENT_SCENARIOS  # noqa: E402

FULL_DIVISIONS = (8, 16, 24, 34, 48)
QUICK_DIVISIONS = (8, 12)
AGENT_COUNTS = (6, 12, 24)                  # the default agent counts
AGENT_CHOICES = AGENT_COUNTS + (48,)        # and the ones measured on request
CHILD_TIMEOUT_S = 900.0


class ScalingError(RuntimeError):
    """A child measurement failed or timed out."""


def _rss_mib() -> float:
    """Peak resident set of this process so far [MiB].

    Linux: VmHWM of /proc/self/status, the high-water mark of this process image. Not
    ``ru_maxrss``: Linux carries that over ``exec`` from the parent's image, so a child of a
    big parent would report the parent's peak (measured: 214 MiB for every size)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0          # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure_size(divisions: int, steps: int, plant_steps: int, seed: int = 0) -> dict:
    """All figures of one mesh size, in this process (call it in a fresh child)."""
    baseline = _rss_mib()
    from launcher.config import RunConfig
    from launcher.inproc import run_inproc_loop
    from launcher.summary import distribution
    from launcher.system import build_system
    from plant.model import build_model
    from plant.scenario import MeshSpec, load_scenario

    sc = dataclasses.replace(load_scenario("paper"), mesh=MeshSpec(divisions=divisions))
    cfg = RunConfig(steps=steps, seed=seed)
    t0 = time.perf_counter()
    model = build_model(sc)
    t1 = time.perf_counter()
    system = build_system(cfg, model)
    t2 = time.perf_counter()
    for i in system.agent_ids:
        system.make_mpc(i)
    t3 = time.perf_counter()
    for i in system.agent_ids:
        system.make_observer(i)
    t4 = time.perf_counter()

    plant = system.make_plant()
    rng = np.random.default_rng(seed)
    times = []
    for _ in range(plant_steps):
        u = rng.uniform(model.u_min, model.u_max, model.n_inputs)
        ta = time.perf_counter()
        plant.step(u)
        times.append(time.perf_counter() - ta)

    # the on-line loop; make_mpc reuses the matrices built above (System's shared cache),
    # make_observer copies the filter: the build is not repeated
    nodes = run_inproc_loop(system)
    step_ms = [r["step_ms"] for r in nodes["coordinator"].records if r["kind"] == "step"]
    iters = [r["iterations"] for r in nodes["coordinator"].records if r["kind"] == "step"]
    retained = [int(system.reduced[i].retained.size) for i in system.agent_ids]
    return {
        "divisions": divisions, "dofs": model.n_dof, "n_obs": model.n_obs,
        "n_inputs": model.n_inputs, "retained_dofs_per_agent": max(retained),
        "build_s": t4 - t0,
        "build_split_s": {"fe_model": t1 - t0, "condensation": t2 - t1,
                          "prediction_cost": t3 - t2, "kalman": t4 - t3},
        "peak_mib": _rss_mib(), "baseline_mib": baseline,
        "plant_step_ms": distribution(times, ("median",), scale=1e3)["median"],
        **{f"step_ms_{k}": v for k, v in distribution(step_ms, ("median", "p99")).items()},
        "iterations_mean": float(np.mean(iters)), "steps": steps,
        "rms_final_um": 1e6 * float(nodes["plant"].history[-1]["rms_m"]),
    }


def _run_child(cmd: list, what: str, timeout: float) -> dict:
    """Run a measuring child process (one BLAS thread, as launch.py sets for every role);
    its JSON result is the last line of its stdout."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=30)
        raise ScalingError(f"{what}: child timed out after {timeout:.0f} s") from None
    if proc.returncode != 0:
        raise ScalingError(f"{what}: child exited {proc.returncode}: {err.strip()[-1500:]}")
    return json.loads(out.strip().splitlines()[-1])


def measure_size_in_child(divisions: int, steps: int, plant_steps: int,
                          timeout: float = CHILD_TIMEOUT_S) -> dict:
    """`measure_size` in a fresh Python process; its JSON is the last stdout line."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(divisions),
           "--steps", str(steps), "--plant-steps", str(plant_steps)]
    return _run_child(cmd, f"divisions {divisions}", timeout)


def run_dofs(quick: bool = False, divisions=None, steps: int | None = None,
             progress=None) -> list:
    """Rows of the model-size scaling (see the module docstring), one child per size.

    ``quick``: divisions (8, 12), 5 steps; else (8, 16, 24, 34, 48), 30 steps. A size that
    fails gives a row {divisions, error} instead of figures."""
    divisions = tuple(divisions or (QUICK_DIVISIONS if quick else FULL_DIVISIONS))
    steps = steps or (5 if quick else 30)
    plant_steps = 10 if quick else 50
    rows = []
    for d in divisions:
        if progress is not None:
            progress(f"scaling dofs: divisions {d} ...")
        try:
            row = measure_size_in_child(d, steps, plant_steps)
        except ScalingError as e:
            row = {"divisions": d, "error": str(e)}
        if progress is not None and "error" not in row:
            progress(f"scaling dofs: {row['dofs']} DOFs: build {row['build_s']:.2f} s, "
                     f"peak {row['peak_mib']:.0f} MiB, plant step {row['plant_step_ms']:.2f} ms, "
                     f"on-line step {row['step_ms_median']:.2f} ms")
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- agents

AGENT_STEPS = {"zenoh": (5, 100), "inproc": (3, 30)}     # (quick, full) steps per run


def measure_agents(agents: int, zenoh_steps: int, inproc_steps: int, run_dir,
                   seed: int = 0, cache_dir=None) -> dict:
    """One agent count, in this process (call it in a fresh child: the larger models need
    ~1 GiB): the scenario's model, the in-process DMPC run (reference: the same numerics with
    no bus, the agents solved one after another) and the distributed run over Zenoh in clock
    sim, one OS process per role (S agents + plant + coordinator + the launcher's router);
    ``zenoh_steps`` = 0 leaves the Zenoh run out (the row's figures are the in-process
    ones). ``cache_dir``: the offline cache (model, prediction models, matrices) kept between
    runs; None builds everything here.

    Figures: step time (measurement → command, coordinator clock) median / p99 [ms],
    iterations per step, and what else changes with the scenario: DOFs, actuators m,
    observation points r, the agents' retained DOFs and predicted inputs."""
    from launcher.config import ConfigError, RunConfig
    from launcher.inproc import run_inproc_loop
    from launcher.results import role_cpu
    from launcher.run import execute
    from launcher.summary import distribution, relative_rms_gap
    from launcher.system import build_system, load_run_model

    scenario = AGENT_SCENARIOS[agents]
    base = RunConfig(scenario=scenario, agents=agents, seed=seed)
    t0 = time.perf_counter()
    model = load_run_model(base, cache_dir)
    t_model = time.perf_counter() - t0
    if model.n_subsystems != agents:
        raise ScalingError(f"scenario {scenario!r} has {model.n_subsystems} subsystems, "
                           f"not {agents}")
    ipa = np.bincount(model.actuator_subsystem, minlength=agents + 1)[1:]

    system = build_system(dataclasses.replace(base, steps=inproc_steps), model, cache_dir=cache_dir)
    for i in system.agent_ids:        # the offline build, outside the timed loop (System's
        system.make_mpc(i)            # shared cache: the loop reuses it)
        system.make_observer(i)
    combine_s = _time_combinations()
    t1 = time.perf_counter()
    nodes = run_inproc_loop(system)
    t_inproc = time.perf_counter() - t1
    recs = [r for r in nodes["coordinator"].records if r["kind"] == "step"]
    inproc_extra = _iteration_figures(nodes, combine_s, agents)
    cmpc = run_inproc_loop(build_system(dataclasses.replace(base, steps=inproc_steps,
                                                            controller="cmpc"), model,
                                     cache_dir=cache_dir))
    off = relative_rms_gap([h["rms_m"] for h in nodes["plant"].history],
                           [h["rms_m"] for h in cmpc["plant"].history], 10)
    cmpc_ms = [r["step_ms"] for r in cmpc["coordinator"].records if r["kind"] == "step"]
    inproc_extra.update(
        off_cmpc_max_from_step_10=float(off.max()) if off.size else None,
        **{f"cmpc_step_ms_{k}": v for k, v in distribution(cmpc_ms, ("median", "p99")).items()})
    del cmpc
    retained = [int(system.reduced[i].retained.size) for i in system.agent_ids]
    predicted = [int(system.reduced[i].input_ids.size) for i in system.agent_ids]
    row = {"agents": agents, "scenario": scenario, "dofs": int(model.n_dof),
           "n_inputs": int(model.n_inputs), "n_obs": int(model.n_obs),
           "actuators_per_agent": sorted(set(int(v) for v in ipa)),
           "retained_dofs_per_agent": {"min": min(retained), "max": max(retained)},
           "predicted_inputs_per_agent": {"min": min(predicted), "max": max(predicted)},
           "model_build_s": t_model,
           "inproc": {"steps": inproc_steps,
                      **{f"step_ms_{k}": v for k, v in distribution(
                          [r["step_ms"] for r in recs], ("median", "p99")).items()},
                      "iterations_mean": float(np.mean([r["iterations"] for r in recs])),
                      "converged_fraction": float(np.mean([bool(r["converged"]) for r in recs])),
                      "wall_s": t_inproc, **inproc_extra}}
    del system, nodes
    if zenoh_steps <= 0:
        row.update(transport="inproc", step_ms_median=row["inproc"]["step_ms_median"],
                   step_ms_p99=row["inproc"]["step_ms_p99"],
                   iterations_mean=row["inproc"]["iterations_mean"],
                   note="in process only (--inproc-only)")
        return row

    cfg = dataclasses.replace(base, steps=zenoh_steps, transport="zenoh", clock="sim")
    t2 = time.perf_counter()
    try:
        summary, records, _ = execute(cfg, model=model, run_dir=Path(run_dir))
    except ConfigError as e:
        row.update(transport="inproc", step_ms_median=row["inproc"]["step_ms_median"],
                   step_ms_p99=row["inproc"]["step_ms_p99"],
                   iterations_mean=row["inproc"]["iterations_mean"],
                   note=f"Zenoh run not available ({e}): in-process figures")
        return row
    st = summary["step_time_ms"]
    row.update(transport=summary.get("transport", "zenoh"), steps=summary["steps"],
               role_processes=agents + 2, step_ms_median=st["median"], step_ms_p99=st["p99"],
               step_ms_max=st["max"], iterations_mean=summary["iterations"]["mean"],
               converged_steps=summary.get("converged_steps"),
               rms_final_um=1e6 * summary["rms_final_m"],
               zenoh_build_s=summary.get("build_s"), zenoh_wall_s=time.perf_counter() - t2,
               run_dir=str(run_dir), role_cpu=role_cpu(run_dir, summary["steps"]))
    cpu = (row["role_cpu"] or {}).get("per_role_ms_per_step", {})
    per_agent = [v for k, v in cpu.items() if k.startswith("agent-")]
    row["agent_cpu_ms_per_step"] = float(np.mean(per_agent)) if per_agent else None
    return row


def _time_combinations() -> list:
    """Wall time of every `Combiner.combine` call of this process from now on, as (k, s): the
    coordinator's own work per iteration (the bench's child process only)."""
    from coordinator.iteration import Combiner

    out, combine = [], Combiner.combine

    def timed(self, proposals):
        t = time.perf_counter()
        try:
            return combine(self, proposals)
        finally:
            out.append((self.k, time.perf_counter() - t))

    Combiner.combine = timed
    return out


def _iteration_figures(nodes: dict, combine_s: list, agents: int) -> dict:
    """Per-agent message size and the critical path of an in-process run: proposal bytes per
    agent per iteration (what one agent sends the coordinator each iteration), the accepted
    message's bytes (what the coordinator sends every agent each iteration), all an agent
    publishes per step (proposals, state slices, estimates: the keys <ns>/agent/<i>/…, over
    agents and steps), and per step the slowest agent's solve of every iteration plus the
    coordinator's combinations — what S hosts would see, one agent per host."""
    from launcher.summary import distribution

    prop = [v for k, v in nodes["published"].items() if k.endswith("/proposal")]
    n_msg, n_bytes = sum(v[0] for v in prop), sum(v[1] for v in prop)
    acc = [v for k, v in nodes["published"].items() if k.endswith("/accepted")]
    a_msg, a_bytes = sum(v[0] for v in acc), sum(v[1] for v in acc)
    sent = sum(v[1] for k, v in nodes["published"].items() if k.split("/")[-3:-2] == ["agent"])
    n_steps = sum(1 for r in nodes["coordinator"].records if r["kind"] == "step")
    slowest, coord = {}, {}
    for r in nodes["coordinator"].records:
        if r["kind"] == "iteration" and r.get("solve_ms"):
            slowest[r["k"]] = slowest.get(r["k"], 0.0) + max(r["solve_ms"].values())
    for k, s in combine_s:
        coord[k] = coord.get(k, 0.0) + 1e3 * s
    steps = sorted(set(slowest) & set(coord))
    path = [slowest[k] + coord[k] for k in steps]
    return {"proposal_bytes_per_agent_iteration": n_bytes / n_msg if n_msg else None,
            "accepted_bytes_per_iteration": a_bytes / a_msg if a_msg else None,
            "agent_bytes_per_step": sent / (agents * n_steps) if n_steps else None,
            "critical_path_ms_median": distribution(path, ("median",))["median"],
            "coordinator_ms_per_step_median": distribution([coord[k] for k in steps],
                                                           ("median",))["median"]}


def measure_agents_in_child(agents: int, zenoh_steps: int, inproc_steps: int, run_dir,
                            timeout: float = CHILD_TIMEOUT_S, cache_dir=None) -> dict:
    """`measure_agents` in a fresh Python process; its JSON is the last stdout line."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--agents-child", str(agents),
           "--steps", str(zenoh_steps), "--inproc-steps", str(inproc_steps),
           "--run-dir", str(run_dir)] + (["--cache-dir", str(cache_dir)] if cache_dir else [])
    return _run_child(cmd, f"{agents} agents", timeout)


def run_agents(quick: bool = False, progress=None, run_root=None, counts=None,
               steps: int | None = None, inproc_steps: int | None = None,
               inproc_only: bool = False, cache_dir=None, timeout: float = CHILD_TIMEOUT_S) -> dict:
    """Agent-count scaling: {"available", "rows": [{agents, step_ms_median, ...}], ...}.

    6, 12 and 24 agents (scenarios paper, paper12, paper24), one child process each; per
    count the distributed run over Zenoh in clock sim (``steps``; default 5 quick, 100 full)
    and the in-process reference (3 / 30 steps). Role logs go to ``run_root/agents-<S>``
    (default: a temporary directory). A count that fails gives a row {agents, error}.
    ``inproc_only``: no Zenoh runs; ``inproc_steps`` replaces the in-process steps;
    ``cache_dir`` is the children's offline cache (`measure_agents`)."""
    import tempfile

    counts = tuple(counts or AGENT_COUNTS)
    z_steps = 0 if inproc_only else (steps or AGENT_STEPS["zenoh"][0 if quick else 1])
    i_steps = inproc_steps or AGENT_STEPS["inproc"][0 if quick else 1]
    tmp = None
    if run_root is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-agents-")
        run_root = tmp.name
    rows = []
    try:
        for a in counts:
            if progress is not None:
                progress(f"scaling agents: {a} agents ({AGENT_SCENARIOS[a]}), "
                         f"{z_steps} steps over Zenoh + {i_steps} in process ...")
            try:
                row = measure_agents_in_child(a, z_steps, i_steps, Path(run_root) / f"agents-{a}",
                                              timeout=timeout, cache_dir=cache_dir)
            except ScalingError as e:
                row = {"agents": a, "scenario": AGENT_SCENARIOS[a], "step_ms_median": None,
                       "error": str(e)}
            if progress is not None and "error" not in row:
                progress(f"scaling agents: {a} agents, {row['dofs']} DOFs: step "
                         f"{row['step_ms_median']:.2f} ms ({row['transport']}), "
                         f"{row['iterations_mean']:.2f} iterations; in process "
                         f"{row['inproc']['step_ms_median']:.2f} ms")
            rows.append(row)
    finally:
        if tmp is not None:
            tmp.cleanup()
    ok = [r for r in rows if r.get("step_ms_median") is not None]
    by = {r["agents"]: r["step_ms_median"] for r in ok}
    return {"available": len(ok) == len(rows), "agent_counts": list(counts),
            "steps": {"zenoh": z_steps, "inproc": i_steps},
            "actuators_per_agent": {r["agents"]: r.get("actuators_per_agent") for r in rows},
            "scenarios": {a: AGENT_SCENARIOS[a] for a in counts},
            "growth_6_to_24": (by[24] / by[6]) if 6 in by and 24 in by else None,
            "rows": rows}


# ------------------------------------------------------------------ the scaling table

#: the scaling table's columns in order, (key, heading); each heading says where its figure is
#: measured: "Zenoh" the distributed run of `measure_agents` (one OS process per role, clock
#: sim), "in process" its in-process runs (the same numerics in one process, agents one after
#: another; the messages are the same encoded bytes), "real time" bench's real-time section
SCALING_TABLE_COLUMNS = (
    ("agents", "agents"),
    ("scenario", "scenario"),
    ("steps", "steps: Zenoh / in process"),
    ("step_ms_median", "step median ms (Zenoh)"),
    ("step_ms_p99", "step p99 ms (Zenoh)"),
    ("inproc_step_ms_median", "step median ms (in process)"),
    ("iterations_mean", "iterations per step (Zenoh)"),
    ("converged_fraction", "stopped by the tolerance (Zenoh)"),
    ("off_cmpc_max_pct", "max off the CMPC from step 10 % (in process)"),
    ("cmpc_step_ms", "CMPC step median / p99 ms (in process)"),
    ("agent_cpu_ms_per_step", "CPU per agent per step ms (Zenoh)"),
    ("proposal_bytes_per_agent_iteration", "proposal bytes per agent per iteration (in process)"),
    ("accepted_bytes_per_iteration", "accepted bytes per iteration (in process)"),
    ("agent_bytes_per_step", "bytes an agent sends per step (in process)"),
    ("critical_path_ms", "critical path ms per step (in process)"),
    ("deadline_misses", "real-time deadline misses (Zenoh, clock realtime)"),
)

#: how each column is measured (bench.md's notes under the table)
SCALING_TABLE_NOTES = (
    "Zenoh: `launch.py run --transport zenoh --clock sim` of the scenario, S agents + plant + "
    "coordinator as OS processes on this machine's cores; step = measurement received → "
    "command sent (coordinator clock); CPU per agent per step = the agent processes' "
    "`loop.cpu_s` (all threads, roles/agent-I.json) / steps, their mean.",
    "In process: the same numerics in one process (`--transport inproc`, agents solved one "
    "after another), the default DMPC and then the CMPC of the same scenario, seed and steps; "
    "off the CMPC = max over k ≥ 10 of |RMS_DMPC(k) − RMS_CMPC(k)| / RMS_CMPC(k); message "
    "bytes = the encoded payloads the in-process bus carried (the bytes Zenoh carries too; an "
    "agent's per step: its proposals, state slices and estimates); "
    "critical path per step = Σ over its iterations of the slowest agent's solve + the "
    "coordinator's combinations (what S hosts, one agent each, would wait for), the median "
    "over steps.",
    "Real time: bench's real-time section (`--clock realtime`, Ts = 20 ms) runs the 6-agent "
    "`paper` scenario only; the other counts are not measured in real time (—).",
)


def scaling_table(rows: list, realtime: dict | None = None) -> list:
    """The scaling table (`SCALING_TABLE_COLUMNS`), one dict per agent count, from
    `run_agents`' rows; ``realtime`` (bench's real-time section: steps, deadline_misses,
    available) fills the deadline-miss cell of the 6-agent row, the only count it runs. A cell
    not measured is None: the Zenoh cells of a row whose Zenoh run was not available (its
    figures are in-process then, shown in the in-process column only), the off-CMPC cell of
    runs of ≤ 10 steps. A failed count keeps its ``error``."""
    table = []
    for r in rows:
        out = {key: None for key, _ in SCALING_TABLE_COLUMNS}
        out.update(agents=r.get("agents"), scenario=r.get("scenario"))
        if "error" in r:
            out["error"] = r["error"]
            table.append(out)
            continue
        ip = r.get("inproc", {})
        zenoh = r.get("transport") == "zenoh"
        out["steps"] = f"{r.get('steps') if zenoh else '—'} / {ip.get('steps')}"
        if zenoh:
            steps = r.get("steps") or 0
            out.update(step_ms_median=r.get("step_ms_median"), step_ms_p99=r.get("step_ms_p99"),
                       iterations_mean=r.get("iterations_mean"),
                       converged_fraction=(r["converged_steps"] / steps
                                           if steps and r.get("converged_steps") is not None
                                           else None),
                       agent_cpu_ms_per_step=r.get("agent_cpu_ms_per_step"))
        else:
            out["note"] = r.get("note") or "no Zenoh run"
        off = ip.get("off_cmpc_max_from_step_10")
        out.update(inproc_step_ms_median=ip.get("step_ms_median"),
                   off_cmpc_max_pct=None if off is None else 100.0 * off,
                   cmpc_step_ms=(None if ip.get("cmpc_step_ms_median") is None else
                                 (ip["cmpc_step_ms_median"], ip.get("cmpc_step_ms_p99"))),
                   proposal_bytes_per_agent_iteration=ip.get("proposal_bytes_per_agent_iteration"),
                   accepted_bytes_per_iteration=ip.get("accepted_bytes_per_iteration"),
                   agent_bytes_per_step=ip.get("agent_bytes_per_step"),
                   critical_path_ms=ip.get("critical_path_ms_median"))
        rt = realtime or {}
        if r.get("agents") == 6 and rt.get("available") and rt.get("deadline_misses") is not None:
            out["deadline_misses"] = (rt["deadline_misses"], rt.get("steps"))
        table.append(out)
    return table


def _cell(key: str, v) -> str:
    if v is None:
        return "—"
    if key == "cmpc_step_ms":
        return " / ".join("—" if x is None else f"{x:.2f}" for x in v)
    if key == "deadline_misses":
        return f"{v[0]} of {v[1]}"
    if key == "converged_fraction":
        return f"{100.0 * v:.0f} %"
    if key == "off_cmpc_max_pct":
        return f"{v:.2f}"
    if "bytes" in key:
        return f"{v:.0f}"
    if isinstance(v, float):
        return f"{v:.2f}"
    return str(v)


def scaling_table_markdown(table: list, notes=()) -> list:
    """The scaling table as markdown lines: the heading row, one row per count (a failed
    count: its error), then ``notes`` and `SCALING_TABLE_NOTES`."""
    keys = [k for k, _ in SCALING_TABLE_COLUMNS]
    L = ["| " + " | ".join(h for _, h in SCALING_TABLE_COLUMNS) + " |",
         "|" + "|".join("---" if k == "scenario" else "---:" for k in keys) + "|"]
    for row in table:
        if "error" in row:
            L.append(f"| {row['agents']} | {row.get('scenario')} | error: {row['error'][:160]} |"
                     + " |" * (len(keys) - 3))
            continue
        L.append("| " + " | ".join(_cell(k, row.get(k)) for k in keys) + " |")
    L.append("")
    for row in table:
        if row.get("note"):
            L += [f"{row['agents']} agents: {row['note']}.", ""]
    for n in (*notes, *SCALING_TABLE_NOTES):
        L += [n, ""]
    return L


def scaling_figure(table: list, path, ts_ms: float = 20.0):
    """Step time and per-agent CPU against the agent count S (log–log), one PNG at ``path``:
    left the step median and p99 over Zenoh, the in-process step median and the critical
    path, with one sampling period Ts; right the CPU per agent per step over Zenoh. Rows
    without a figure are left out of its curve; returns the path."""
    from launcher.figures import pyplot, save

    plt = pyplot()
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    rows = [r for r in table if "error" not in r]
    s = [r["agents"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10.0, 4.0))

    def curve(ax, key, label, **kw):
        pts = [(r["agents"], r[key]) for r in rows if r.get(key) is not None]
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, marker="o", label=label, **kw)

    curve(a, "step_ms_median", "step median (Zenoh)", lw=1.6)
    curve(a, "step_ms_p99", "step p99 (Zenoh)", lw=1.0, ls="--")
    curve(a, "inproc_step_ms_median", "step median (in process)", lw=1.2)
    curve(a, "critical_path_ms", "critical path (in process)", lw=1.2, ls=":")
    a.axhline(ts_ms, color="0.3", lw=1.0, ls="-.", label=f"Ts = {ts_ms:g} ms")
    a.set_ylabel("ms per step")
    a.set_title("Step time against the agent count", fontsize=10.5)
    curve(b, "agent_cpu_ms_per_step", "CPU per agent per step (Zenoh)", lw=1.6, color="C4")
    b.set_ylabel("CPU ms per agent per step")
    b.set_title("On-line CPU of one agent", fontsize=10.5)
    for ax in (a, b):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(s or [6, 12, 24])
        ax.set_xticklabels([str(v) for v in (s or [6, 12, 24])])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("agents S")
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    return save(fig, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--divisions", type=int, nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=None, help="closed-loop steps per size")
    ap.add_argument("--plant-steps", type=int, default=50, help=argparse.SUPPRESS)
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--agents-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--inproc-steps", type=int, default=30, help="in-process steps per agent count")
    ap.add_argument("--run-dir", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--agents", type=int, nargs="+", default=None, choices=AGENT_CHOICES,
                    help="agent counts of the agent scaling (default 6 12 24; 48 on request)")
    ap.add_argument("--inproc-only", action="store_true",
                    help="agent scaling in process only (no Zenoh runs, no model-size rows)")
    ap.add_argument("--cache-dir", default=None, help="offline cache kept between runs")
    ap.add_argument("--timeout", type=float, default=CHILD_TIMEOUT_S, help="per child [s]")
    ap.add_argument("--out", default=None, help="directory for the Zenoh runs' role logs")
    args = ap.parse_args(argv)
    if args.agents_child is not None:
        zenoh_steps = args.steps if args.steps is not None else 100
        print(json.dumps(measure_agents(args.agents_child, zenoh_steps, args.inproc_steps,
                                        args.run_dir, cache_dir=args.cache_dir), default=float))
        return 0
    if args.child is not None:
        print(json.dumps(measure_size(args.child, args.steps or 30, args.plant_steps)))
        return 0

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    if args.inproc_only:
        agents = run_agents(args.quick, progress=say, run_root=args.out, counts=args.agents,
                            inproc_steps=args.inproc_steps, inproc_only=True,
                            cache_dir=args.cache_dir, timeout=args.timeout)
        print(json.dumps({"scaling_agents": agents}, indent=2))
        return 0
    rows = run_dofs(args.quick, args.divisions, args.steps, progress=say)
    agents = run_agents(args.quick, progress=say, run_root=args.out, counts=args.agents,
                        cache_dir=args.cache_dir, timeout=args.timeout)
    print(json.dumps({"scaling_dofs": rows, "scaling_agents": agents}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
