"""`launch.py bench` (benchmarks/bench.py): the bookkeeping of the figures on hand-made records,
then one real `python launch.py bench --quick` run whose bench.json must hold every key with
sane values. No timing assertions: speed is what bench measures, not what tests check."""
from __future__ import annotations

import copy
import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.bench_solver import library_available
from benchmarks.bench import REQUIRED_KEYS, format_markdown, solver_ratio, step_breakdown

REPO = Path(__file__).resolve().parents[1]
# the scaling figure needs matplotlib, an optional dependency (extras plot, dev)
needs_matplotlib = pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None,
                                      reason="matplotlib is not installed")


def _records():
    """Two steps: k=0 with 2 iterations, k=1 with 1 (times in ms, hand-checkable)."""
    return [
        {"kind": "iteration", "k": 0, "p": 1, "solve_ms": {"1": 1.0, "2": 3.0}, "iteration_ms": 5.0},
        {"kind": "iteration", "k": 0, "p": 2, "solve_ms": {"1": 2.0, "2": 2.0}, "iteration_ms": 4.0},
        {"kind": "step", "k": 0, "iterations": 2, "step_ms": 10.0},
        {"kind": "iteration", "k": 1, "p": 1, "solve_ms": {"1": 0.5, "2": 0.5}, "iteration_ms": 2.0},
        {"kind": "step", "k": 1, "iterations": 1, "step_ms": 3.0},
        {"kind": "event", "event": "agent-alive", "agent": 1},
    ]


def test_step_breakdown_parallel_agents():
    b = step_breakdown(_records(), parallel=True, bus_rtt_ms=0.5, cores=2)
    # critical path per iteration: max(max, sum / 2 cores) = 3, 2, 0.5
    assert b["solve_critical_ms"]["n"] == 3
    assert b["solve_critical_ms"]["median"] == pytest.approx(2.0, abs=1e-12)
    assert b["solve_critical_ms"]["max"] == pytest.approx(3.0, abs=1e-12)
    # bus + agents' other work = iteration_ms − critical: 2, 2, 1.5
    assert b["bus_and_agent_ms"]["median"] == pytest.approx(2.0, abs=1e-12)
    assert b["bus_and_agent_ms"]["max"] == pytest.approx(2.0, abs=1e-12)
    # coordinator per step = step − Σ iteration_ms: 10 − 9 = 1, 3 − 2 = 1
    assert b["coordinator_ms_per_step"]["median"] == pytest.approx(1.0, abs=1e-12)
    # overhead: 10 / (2·0.5 + 5) = 5/3, 3 / (1·0.5 + 0.5) = 3 → median 7/3
    assert b["overhead_ratio"]["median"] == pytest.approx((5 / 3 + 3) / 2, rel=1e-12)


def test_step_breakdown_core_bound_and_single_process():
    recs = [{"kind": "iteration", "k": 0, "p": 1, "solve_ms": {str(i): 1.0 for i in range(1, 7)},
             "iteration_ms": 4.0},
            {"kind": "step", "k": 0, "iterations": 1, "step_ms": 6.0}]
    # six 1-ms solves on 2 cores take at least 3 ms
    par = step_breakdown(recs, parallel=True, bus_rtt_ms=1.0, cores=2)
    assert par["solve_critical_ms"]["median"] == pytest.approx(3.0, abs=1e-12)
    assert par["overhead_ratio"]["median"] == pytest.approx(6.0 / 4.0, rel=1e-12)
    # one process, no bus: the solves add up, the RTT term is 0
    one = step_breakdown(recs, parallel=False, bus_rtt_ms=None)
    assert one["solve_critical_ms"]["median"] == pytest.approx(6.0, abs=1e-12)
    assert one["bus_and_agent_ms"]["median"] == pytest.approx(-2.0, abs=1e-12)
    assert one["overhead_ratio"]["median"] == pytest.approx(1.0, rel=1e-12)


def test_solver_ratio_pairs_rows_at_the_paper_size():
    rows = [
        {"method": "active-set cold", "inputs": 5, "problems": "random", "time_us_median": 10.0, "max_abs_diff": 1e-12},
        {"method": "active-set warm", "inputs": 5, "problems": "sequence", "time_us_median": 2.0, "max_abs_diff": 1e-13},
        {"method": "daqp", "inputs": 5, "problems": "random", "time_us_median": 4.0, "max_abs_diff": 1e-12},
        {"method": "osqp", "inputs": 5, "problems": "random", "time_us_median": 20.0, "max_abs_diff": 1e-6},
        {"method": "daqp", "inputs": 5, "problems": "sequence", "time_us_median": 3.0, "max_abs_diff": 1e-12},
        {"method": "lemke", "inputs": 5, "problems": "random", "time_us_median": 50.0, "max_abs_diff": 1e-12},
        {"method": "daqp", "inputs": 30, "problems": "random", "time_us_median": 0.1, "max_abs_diff": 1e-12},
    ]
    r = solver_ratio(rows)
    assert r["inputs"] == 5
    assert r["random"]["library"] == "daqp"
    assert r["random"]["ratio"] == pytest.approx(0.4, rel=1e-12)
    assert r["sequence"]["ratio"] == pytest.approx(1.5, rel=1e-12)
    assert r["ratio"] == pytest.approx(0.4, rel=1e-12)  # the smaller of the two
    assert solver_ratio([])["ratio"] is None


def _finite_pos(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v) and v > 0


@pytest.mark.slow
def test_bench_quick_writes_every_key(tmp_path):
    out = tmp_path / "bench"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "launch.py", "bench", "--quick", "--out", str(out)],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "[bench" in proc.stderr                       # progress lines on stderr
    res = json.loads((out / "bench.json").read_text())
    for key in REQUIRED_KEYS:
        assert key in res, key
    assert isinstance(res["cores"], int) and res["cores"] >= 1

    rtt = res["bus_rtt_us"]
    assert _finite_pos(rtt["median"]) and rtt["p99"] >= rtt["median"]
    assert "error" not in res["sections"]["distributed"], res["sections"]["distributed"]
    assert _finite_pos(res["step_ms"]["median"]) and res["step_ms"]["p99"] >= res["step_ms"]["median"]
    loop = res["sections"]["distributed"]["loop_latency_ms"]      # published → at the plant
    assert _finite_pos(loop["median"]) and loop["median"] >= res["step_ms"]["median"]
    assert 1.0 <= res["iterations_mean"] <= 15.0              # p_max = 15
    assert _finite_pos(res["overhead_ratio"])
    assert _finite_pos(res["startup_s"]["warm"])              # launch → step 0 (quick: warm)
    warm = res["sections"]["startup"]["warm"]
    assert warm["wall_s"] > warm["first_step_s"] > warm["phases_s"]["starting the processes"]

    methods = {r["method"] for r in res["solver"]}
    assert {"lemke", "active-set cold", "active-set warm"} <= methods, res["sections"]["solver"]
    libs = {lib for lib in ("daqp", "osqp") if library_available(lib)}   # optional (extra bench)
    assert methods & {"daqp", "osqp"} == libs
    for r in res["solver"]:
        assert r["inputs"] >= 1 and _finite_pos(r["time_us_median"])
        assert 0.0 <= r["max_abs_diff"] < 1.0
    if libs:
        assert _finite_pos(res["solver_speed_ratio_vs_library"])

    # --quick leaves the wider sections out, and says so (`bench` runs them)
    assert res["scaling_dofs"] == []
    for name in ("tls", "hosts", "scaling_dofs"):
        assert res["sections"][name]["skipped"] is True, name
    # ... and measures the scaling in agents at 6 and 12 (few steps): the scaling table
    from benchmarks.bench_scaling import SCALING_TABLE_COLUMNS

    table = {r["agents"]: r for r in res["scaling_table"]}
    assert set(table) == {6, 12}, res["sections"]["scaling_agents"]
    for a, r in table.items():
        assert "error" not in r, r
        assert r["steps"] == "5 / 12"
        assert _finite_pos(r["step_ms_median"]) and r["step_ms_p99"] >= r["step_ms_median"]
        assert 1.0 <= r["iterations_mean"] <= 15.0 and 0.0 <= r["converged_fraction"] <= 1.0
        assert 0.0 <= r["off_cmpc_max_pct"] < 100.0           # steps 10–11 of the 12 in process
        for k in ("agent_cpu_ms_per_step", "proposal_bytes_per_agent_iteration",
                  "accepted_bytes_per_iteration", "agent_bytes_per_step", "critical_path_ms",
                  "inproc_step_ms_median"):
            assert _finite_pos(r[k]), (a, k)
    assert table[6]["deadline_misses"] == [res["realtime"]["deadline_misses"], 50]   # (JSON)
    assert table[12]["deadline_misses"] is None                # real time runs 6 agents only
    assert res["scaling_figure"] == "scaling.png"
    assert (out / "scaling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| figure | measured | goal | met |" in proc.stdout          # the table, printed
    assert "step time median" in proc.stdout and str(out / "bench.md") in proc.stdout

    rt = res["realtime"]
    assert rt["steps"] == 50, res["sections"]["realtime"]
    assert isinstance(rt["deadline_misses"], int) and 0 <= rt["deadline_misses"] <= 50
    # the same steps in clock sim beside it: converged, and the same controller
    assert rt["sim_iterations_mean"] >= 1.0 and 0.0 <= rt["iterations_mean"] <= 15.0
    assert 0.5 * rt["sim_rms_final_um"] < rt["rms_final_um"] < 2.0 * rt["sim_rms_final_um"]
    assert 0.5 * rt["sim_rms_last50_um"] < rt["rms_last50_um"] < 2.0 * rt["sim_rms_last50_um"]

    md = (out / "bench.md").read_text()
    assert 0.0 <= res["converged_fraction"] <= 1.0 and isinstance(res["settle_steps"], int)
    for text in ("| figure | measured | goal | met |", "≤ 8.2 ms", "< 20 ms", "≤ 1.5", "≥ 1",
                 "steps stopped by the tolerance", "settling step",
                 "≤ 2×", "deadline misses", "against the same run in sim",
                 "## Scaling", "Not measured: not in --quick",
                 "| " + " | ".join(h for _, h in SCALING_TABLE_COLUMNS) + " |",
                 "(24 are left out)", "](scaling.png)"):
        assert text in md, text
    # the real-time rows judge the goals: 1.5 % off the sim's RMS, 1.5 iterations off, is "no"
    off = copy.deepcopy(res)
    sim_rms, sim_it = off["realtime"]["sim_rms_last50_um"], off["realtime"]["sim_iterations_mean"]
    row = "| real time: final RMS (last 50 steps), against the same run in sim |"
    for rms, it, met in ((sim_rms, sim_it, "yes"), (1.015 * sim_rms, sim_it + 1.5, "**no**")):
        off["realtime"].update(rms_last50_um=rms, iterations_mean=it)
        lines = format_markdown(off).splitlines()
        assert next(l for l in lines if l.startswith(row)).endswith(f"| {met} |")
        it_row = "| real time: iterations per step, against the same run in sim |"
        assert next(l for l in lines if l.startswith(it_row)).endswith(f"| {met} |")


@pytest.mark.slow
def test_scaling_sections_in_agents_and_model_size(tmp_path):
    """The full bench's scaling sections in their short form (benchmarks/bench_scaling.py):
    6, 12 and 24 agents over Zenoh, 5 steps each, and two small meshes."""
    from benchmarks import bench_scaling

    res = bench_scaling.run_agents(True, progress=lambda line: None, run_root=tmp_path)
    assert res["available"], res
    agents = {r["agents"]: r for r in res["rows"]}
    assert set(agents) == {6, 12, 24}
    scen = {6: ("paper", 30), 12: ("paper12", 60), 24: ("paper24", 120)}   # 5 actuators each
    for a, r in agents.items():
        assert "error" not in r, r
        assert (r["scenario"], r["n_inputs"]) == scen[a]
        assert r["transport"] == "zenoh" and r["steps"] == 5
        assert _finite_pos(r["step_ms_median"]) and r["step_ms_p99"] >= r["step_ms_median"]
        assert _finite_pos(r["inproc"]["step_ms_median"])
        assert 1.0 <= r["iterations_mean"] <= 15.0
    assert agents[12]["dofs"] == agents[24]["dofs"] > agents[6]["dofs"]   # the finer mesh
    assert agents[24]["actuators_per_agent"] == [5] and agents[24]["role_processes"] == 26

    rows = bench_scaling.run_dofs(True, progress=lambda line: None)
    assert len(rows) >= 2 and all("error" not in r for r in rows)
    assert [r["dofs"] for r in rows] == sorted(r["dofs"] for r in rows)
    for r in rows:
        for k in ("build_s", "peak_mib", "plant_step_ms", "step_ms_median"):
            assert _finite_pos(r[k]), (k, r)


def test_headline_judges_each_goal_and_leaves_unmeasured_ones_open():
    from benchmarks.bench import GOALS, headline

    res = {"sections": {"solver": {"ratio": {"inputs": 5}}}, "bus_rtt_us": {"median": 90.0, "p99": 200.0},
           "step_ms": {"median": GOALS["step_ms_median"] + 0.1, "p99": 15.0},
           "overhead_ratio": None, "solver_speed_ratio_vs_library": 1.5,
           "solver": [{"method": "active-set cold", "inputs": 5, "max_abs_diff": 1e-9}],
           "scaling_agents": [{"agents": 6, "step_ms_median": 10.0},
                              {"agents": 24, "step_ms_median": 19.0}],
           "realtime": {"deadline_misses": 2, "steps": 50}, "distributed_transport": "zenoh",
           "iterations_mean": 1.2, "converged_fraction": 0.99, "settle_steps": 7}
    met = {figure: ok for figure, _, _, ok in headline(res)}
    assert met["step time median (zenoh)"] is False and met["step time p99 (zenoh)"] is True
    assert met["overhead ratio step / (iter × RTT + critical solve)"] is None   # not measured
    assert met["step time growth 6 → 24 agents"] is True                          # 1.9×
    assert met["real-time deadline misses"] is False
    assert met["real time: iterations per step, against the same run in sim"] is None


@pytest.mark.slow
def test_agent_scaling_in_process_only_with_a_kept_cache(tmp_path):
    """`bench_scaling.py --inproc-only --cache-dir DIR`: no Zenoh run, the in-process figures
    (critical path, converged fraction, iterations) per count; the offline cache is kept."""
    from benchmarks import bench_scaling

    cache = tmp_path / "cache"
    res = bench_scaling.run_agents(counts=(6,), inproc_steps=3, inproc_only=True,
                                   cache_dir=cache, run_root=tmp_path / "runs")
    assert res["available"], res
    (row,) = res["rows"]
    assert row["transport"] == "inproc" and "role_processes" not in row
    assert row["inproc"]["steps"] == 3 and row["actuators_per_agent"] == [5]
    assert _finite_pos(row["inproc"]["critical_path_ms_median"])
    assert 0.0 <= row["inproc"]["converged_fraction"] <= 1.0
    assert row["step_ms_median"] == row["inproc"]["step_ms_median"]
    assert res["actuators_per_agent"] == {6: [5]} and res["scenarios"] == {6: "paper"}
    assert any(cache.iterdir())                      # the offline matrices stay for the next run


def _scaling_rows():
    """Three agent counts as `bench_scaling.run_agents` gives them: 6 over Zenoh, 12 whose Zenoh
    run was not available (its figures in process), 24 failed."""
    inproc = {"steps": 30, "step_ms_median": 4.0, "step_ms_p99": 9.0, "iterations_mean": 1.2,
              "converged_fraction": 1.0, "off_cmpc_max_from_step_10": 0.0004,
              "cmpc_step_ms_median": 3.0, "cmpc_step_ms_p99": 7.5,
              "proposal_bytes_per_agent_iteration": 1475.0, "accepted_bytes_per_iteration": 900.0,
              "agent_bytes_per_step": 5300.0,
              "critical_path_ms_median": 2.5}
    six = {"agents": 6, "scenario": "paper", "transport": "zenoh", "steps": 100,
           "step_ms_median": 5.5, "step_ms_p99": 12.0, "iterations_mean": 1.14,
           "converged_steps": 97, "agent_cpu_ms_per_step": 3.25, "inproc": inproc}
    twelve = {"agents": 12, "scenario": "paper12", "transport": "inproc",
              "step_ms_median": 30.0, "step_ms_p99": 40.0, "iterations_mean": 2.4,
              "note": "Zenoh run not available (no zenoh): in-process figures",
              "inproc": dict(inproc, steps=30, off_cmpc_max_from_step_10=None)}
    return [six, twelve, {"agents": 24, "scenario": "paper24", "step_ms_median": None,
                          "error": "24 agents: child timed out after 900 s"}]


def test_scaling_table_labels_where_each_figure_is_measured():
    from benchmarks.bench_scaling import (SCALING_TABLE_COLUMNS, scaling_table,
                                          scaling_table_markdown)

    rt = {"available": True, "steps": 1000, "deadline_misses": 3}
    t = {r["agents"]: r for r in scaling_table(_scaling_rows(), rt)}
    keys = [k for k, _ in SCALING_TABLE_COLUMNS]
    for k, heading in SCALING_TABLE_COLUMNS:          # every figure says where it was measured
        assert k in ("agents", "scenario", "steps") or "(Zenoh" in heading or "(in process)" in heading, heading
    for k in ("step_ms_median", "step_ms_p99", "iterations_mean", "converged_fraction",
              "off_cmpc_max_pct", "agent_cpu_ms_per_step", "proposal_bytes_per_agent_iteration",
              "critical_path_ms", "deadline_misses"):
        assert k in keys, k
    six = t[6]
    assert set(keys) <= set(six) and six["steps"] == "100 / 30"
    assert six["converged_fraction"] == pytest.approx(0.97, abs=1e-12)       # 97 of 100 steps
    assert six["off_cmpc_max_pct"] == pytest.approx(0.04, abs=1e-12)        # a fraction → %
    assert six["deadline_misses"] == (3, 1000)          # the real-time section runs 6 agents
    assert six["cmpc_step_ms"] == (3.0, 7.5) and six["agent_cpu_ms_per_step"] == 3.25
    # no Zenoh run: its Zenoh cells are empty, not filled with the in-process figures
    twelve = t[12]
    for k in ("step_ms_median", "step_ms_p99", "iterations_mean", "converged_fraction",
              "agent_cpu_ms_per_step", "deadline_misses", "off_cmpc_max_pct"):
        assert twelve[k] is None, k
    assert twelve["inproc_step_ms_median"] == 4.0 and twelve["steps"] == "— / 30"
    assert "error" in t[24] and t[24]["step_ms_median"] is None

    md = scaling_table_markdown(list(t.values()))
    assert md[0] == "| " + " | ".join(h for _, h in SCALING_TABLE_COLUMNS) + " |"
    row6 = next(line for line in md if line.startswith("| 6 | paper |"))
    assert row6.count("|") == len(keys) + 1
    assert "| 97 % |" in row6 and "| 0.04 |" in row6 and "| 3 of 1000 |" in row6
    assert "| 1475 |" in row6 and "| 3.00 / 7.50 |" in row6 and "| 5300 |" in row6
    row12 = next(line for line in md if line.startswith("| 12 | paper12 |"))
    assert row12.startswith("| 12 | paper12 | — / 30 | — | — | 4.00 | — | — | — |")
    assert any(line.startswith("| 24 | paper24 | error: 24 agents: child timed out") for line in md)
    assert any(line.startswith("12 agents: Zenoh run not available") for line in md)
    assert any("loop.cpu_s" in line for line in md)            # the notes say how


@needs_matplotlib
def test_scaling_figure_is_a_png(tmp_path):
    from benchmarks.bench_scaling import scaling_figure, scaling_table

    path = scaling_figure(scaling_table(_scaling_rows()), tmp_path / "scaling.png")
    assert path == tmp_path / "scaling.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_quick_scaling_section_says_what_it_left_out():
    from benchmarks.bench import QUICK_AGENT_COUNTS, QUICK_AGENT_STEPS, _scaling_markdown
    from benchmarks.bench_scaling import scaling_table

    rows = [r for r in _scaling_rows() if r["agents"] in QUICK_AGENT_COUNTS]
    for r in rows:
        r.update(dofs=2430, n_inputs=30, n_obs=100,
                 retained_dofs_per_agent={"min": 300, "max": 300},
                 predicted_inputs_per_agent={"min": 30, "max": 30})
    agents = {"quick": True, "rows": rows,
              "steps": {"zenoh": QUICK_AGENT_STEPS[0], "inproc": QUICK_AGENT_STEPS[1]}}
    res = {"scaling_table": scaling_table(rows), "scaling_figure": "scaling.png",
           "scaling_dofs": [], "sections": {"scaling_dofs": {"skipped": True, "note": "not in --quick"}}}
    md = "\n".join(_scaling_markdown(res, agents))
    assert "`bench --quick`: 6, 12 agents only (24 are left out), 5 steps over Zenoh and 12 in process" in md
    assert "![step time and per-agent CPU against S](scaling.png)" in md
    assert "## Scaling in model size\n\nNot measured: not in --quick." in md
    assert 24 not in QUICK_AGENT_COUNTS and QUICK_AGENT_STEPS[1] > 10   # off-CMPC has a step ≥ 10


def test_scaling_headline_judges_the_scaling_goals():
    from benchmarks.bench import GOALS, scaling_headline
    from benchmarks.bench_scaling import scaling_table

    rows = _scaling_rows()[:1]
    big = copy.deepcopy(rows[0])
    big.update(agents=24, scenario="paper24", step_ms_median=25.0, iterations_mean=2.9,
               converged_steps=99, agent_cpu_ms_per_step=3.25 * 1.6)
    big["inproc"].update(off_cmpc_max_from_step_10=0.012, proposal_bytes_per_agent_iteration=1475.0)
    met = {f: (m, ok) for f, m, _, ok in scaling_headline(scaling_table(rows + [big]))}
    assert met["6 agents: step time median (Zenoh)"] == ("5.50 ms", False)      # goal 4 ms
    assert met["24 agents: step time median (Zenoh)"][1] is False               # 25 > 20 ms
    assert met["24 agents: iterations per step, mean (Zenoh)"] == ("2.90", True)
    assert met["24 agents: steps stopped by the tolerance (Zenoh)"] == ("0.990", True)
    assert met["24 agents: max off the CMPC from step 10 (in process)"] == ("1.20 %", False)
    assert met["CPU per agent per step (Zenoh), 24 / 6 agents"] == ("1.60", False)
    assert met["proposal bytes per agent per iteration (in process), 24 / 6 agents"] == ("1.00", True)
    assert GOALS["scaled_step_ms"] == {6: 4.0, 12: 12.0, 24: 20.0}
    # a count not measured (bench --quick: no 24) gives no rows, the 6-agent one stays
    assert [f for f, *_ in scaling_headline(scaling_table(rows))] == ["6 agents: step time median (Zenoh)"]


def test_quick_scaling_takes_the_offline_matrices_from_the_kept_cache(tmp_path, monkeypatch):
    """`bench --quick`'s agent scaling loads the offline matrices from the cache `launch.py
    run` keeps (`REFLECTOR_CACHE_DIR`); the full bench builds them in each child, as before."""
    from benchmarks import bench, bench_scaling

    calls = []
    monkeypatch.setenv("REFLECTOR_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(bench_scaling, "run_agents",
                        lambda quick, **kw: calls.append((quick, kw)) or {"available": True,
                                                                         "rows": []})
    for quick in (True, False):
        bench._scaling_agents({"sections": {}}, tmp_path, lambda text: None, quick=quick)
    assert calls[0][0] is True and calls[0][1]["cache_dir"] == tmp_path / "cache"
    assert calls[1][0] is False and calls[1][1].get("cache_dir") is None
