"""Scaling benchmarks (issue 6, items 4 and 5; DESIGN.md sections 3–7).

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
(b) Agents (6, 12, 24 agents of 5 actuators each) needs reflectors with 12 and 24
    subsystems. `agent_scaling_support()` checks the scenario machinery and says exactly what
    is missing; while it is missing the section reports "not available" (no fake figures).

    python benchmarks/bench_scaling.py [--quick] [--divisions 8 16 24 34 48] [--steps 30]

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

FULL_DIVISIONS = (8, 16, 24, 34, 48)
QUICK_DIVISIONS = (8, 12)
AGENT_COUNTS = (6, 12, 24)
ACTUATORS_PER_AGENT = 5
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
        "plant_step_ms": 1e3 * float(np.median(times)),
        "step_ms_median": float(np.median(step_ms)),
        "step_ms_p99": float(np.percentile(step_ms, 99)),
        "iterations_mean": float(np.mean(iters)), "steps": steps,
        "rms_final_um": 1e6 * float(nodes["plant"].history[-1]["rms_m"]),
    }


def measure_size_in_child(divisions: int, steps: int, plant_steps: int,
                          timeout: float = CHILD_TIMEOUT_S) -> dict:
    """`measure_size` in a fresh Python process; its JSON is the last stdout line."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")  # as launch.py sets for every role
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(divisions),
           "--steps", str(steps), "--plant-steps", str(plant_steps)]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate(timeout=10)
        raise ScalingError(f"divisions {divisions}: child timed out after {timeout:.0f} s") from None
    if proc.returncode != 0:
        raise ScalingError(f"divisions {divisions}: child exited {proc.returncode}: "
                           f"{err.strip()[-1500:]}")
    return json.loads(out.strip().splitlines()[-1])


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

# What the scenario machinery lacks for 12 and 24 subsystems of 5 actuators (checked by
# reading plant/scenario.py, plant/mesh.py and plant/model.py; plant/ is another area's).
AGENT_SCALING_MISSING = (
    "plant/scenario.py: N_SECTORS = 6 is fixed and parse_levels checks every subsystem id "
    "against 1..6; there is no scenario key to split a sector into several subsystems "
    "(e.g. [decomposition] sector_split = 2 or 4, by angle or by ring)",
    "plant/mesh.py: hexagon_mesh labels elements by the 6 sectors only (element_sector 1..6)",
    "plant/model.py build_model: K_sub / M_sub are assembled per sector (range(1, N_SECTORS + 1)), "
    "so the level-1 substructures are always the 6 sectors",
    "plant/model.py actuator_layout: frame 'sector' repeats one layout in the 6 sectors, "
    "numbering subsystems 1..6; frame 'global' assigns subsystem = sector of the actuator's "
    "midpoint (1..6): no layout yields 12 or 24 subsystems of 5 actuators (60 / 120 actuators, "
    "which also need a mesh fine enough for distinct snapped end nodes)",
)


def agent_scaling_support() -> dict:
    """Whether reflectors with 12 and 24 subsystems (5 actuators each) can be built.

    Returns {"available": bool, "missing": [...], "note": str}. Available only if the scenario
    module no longer fixes six sectors; the list above says what is missing today."""
    from plant import scenario

    fixed = getattr(scenario, "N_SECTORS", None) == 6
    return {"available": not fixed, "missing": list(AGENT_SCALING_MISSING) if fixed else [],
            "note": "a user model (plant.model.load_model, model.json with n_subsystems) "
                    "accepts any S, so 12- and 24-subsystem reflectors could also come as "
                    "files once something generates them"}


def run_agents(quick: bool = False, progress=None) -> dict:
    """Agent-count scaling: {"available", "missing", "rows": [{agents, step_ms_median, ...}]}.
    Only the 6-agent paper case can be built today (see `agent_scaling_support`)."""
    support = agent_scaling_support()
    if progress is not None:
        progress("scaling agents: " + ("not available: plant/ builds 6 subsystems only"
                                       if not support["available"] else
                                       "plant/ changed; this section is not wired to it yet"))
    if support["available"]:
        support["available"] = False
        support["missing"] = ["benchmarks/bench_scaling.py: wire run_agents to the new "
                              "multi-sector scenarios of plant/"]
    return {**support, "agent_counts": list(AGENT_COUNTS),
            "actuators_per_agent": ACTUATORS_PER_AGENT, "rows": []}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--divisions", type=int, nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=None, help="closed-loop steps per size")
    ap.add_argument("--plant-steps", type=int, default=50, help=argparse.SUPPRESS)
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(measure_size(args.child, args.steps or 30, args.plant_steps)))
        return 0

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    rows = run_dofs(args.quick, args.divisions, args.steps, progress=say)
    agents = run_agents(args.quick, progress=say)
    print(json.dumps({"scaling_dofs": rows, "scaling_agents": agents}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
