"""`launch.py experiment` (issue 5): every study in a shortened form writes its table (markdown +
CSV with the paper's column) and figures; the same seed gives the same numbers; and the
directions theory guarantees — top-level cooperative DMPC equals CMPC (Stewart et al. 2010),
more failed controllers never lower the residual (truth estimation, no noise)."""
import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from launcher import paper
from launcher.config import RunConfig
from launcher.experiments import (EXPERIMENTS, ExperimentError, Options, cooperative_iteration_study,
                                  exp_fig7, exp_table6, run_experiments, static_limit)
from launcher.run import execute
from plant.model import build_model
from plant.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
# the studies draw figures with matplotlib, an optional dependency (extras plot, dev)
needs_matplotlib = pytest.mark.skipif(importlib.util.find_spec("matplotlib") is None,
                                      reason="matplotlib is not installed")


@pytest.fixture(scope="module")
def model():
    return build_model(load_scenario("paper"))


@pytest.fixture(scope="module")
def short(model, tmp_path_factory):
    """`all` with 5 steps per closed loop, exact state, no noise, 20 offline iterations."""
    out = tmp_path_factory.mktemp("experiments")
    opt = Options(out=out, steps=5, estimator="truth", noise=0.0, coop_iterations=20)
    results = run_experiments(["all"], opt, model=model)
    return out, {r.name: r for r in results}


ROWS = {"table3": 3, "table4": 5, "table5": 6, "table6": 5, "fig7": 5, "fig8": 30, "fig9": 9,
        "fig10": 4, "moves": 2, "cooperative": 25, "dynamics": 6}


@needs_matplotlib
def test_every_experiment_writes_its_table_and_figures(short):
    out, results = short
    assert set(results) == set(EXPERIMENTS)
    for name, res in results.items():
        with open(out / f"{name}.csv", newline="") as f:
            table = list(csv.reader(f))
        assert table[0] == res.columns, name
        assert len(table) - 1 == ROWS[name] == len(res.rows), name
        assert any(c.startswith("paper") for c in res.columns), f"{name}: no paper column"
        assert all(len(r) == len(res.columns) for r in table), name
        md = (out / f"{name}.md").read_text()
        assert md.startswith(f"# {res.title}") and "| " + " | ".join(res.columns) + " |" in md
        assert res.figures, f"{name}: no figure"
        for fig in res.figures:
            assert Path(fig).parent == out and Path(fig).suffix == ".png"
            assert Path(fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
            assert f"({Path(fig).name})" in md
        assert res.findings, f"{name}: no findings"
    report = (out / "REPORT.md").read_text()
    for res in results.values():
        assert f"## {res.title}" in report


@needs_matplotlib
def test_table_values_are_in_micrometres_beside_the_paper(short):
    _, results = short
    t3 = {r["voltage_v"]: r for r in results["table3"].rows}
    assert t3[70]["paper_rms_um"] == 135.12
    # linear model: RMS ∝ V, so 140 V gives twice the 70 V displacement
    np.testing.assert_allclose(t3[140]["rms_um"], 2 * t3[70]["rms_um"], rtol=1e-12)
    assert 50.0 < t3[70]["rms_um"] < 500.0                       # µm, not m
    t4 = {r["method"]: r for r in results["table4"].rows}
    assert t4["DMPC"]["paper_rms_um"] == 30.32 and t4["PSO"]["paper_cpu_ms"] == 46.50
    assert t4["LS"]["cpu_ms"] > 0 and t4["DMPC"]["cpu_ms"] > 0
    t5 = {r["case"]: r for r in results["table5"].rows}
    assert t5["uncontrolled"]["paper_rms_um"] == 158.37
    assert t5["top"]["model_error_pct"] == pytest.approx(0.0, abs=1e-6)
    mv = {r["case"].split(" (")[0]: r for r in results["moves"].rows}
    assert mv["paper literal"]["replay_check_um"] == pytest.approx(0.0, abs=1e-6)
    # the literal free moves: smallest Hessian eigenvalue = R (docs/design.md section 5)
    np.testing.assert_allclose(mv["paper literal"]["hessian_min_eig"], 0.01, rtol=1e-6)
    assert mv["held blocks"]["hessian_min_eig"] > 10 * 0.01


@needs_matplotlib
def test_same_seed_same_numbers(model, tmp_path):
    rows = []
    for d in ("a", "b"):
        opt = Options(out=tmp_path / d, steps=3, seed=3)        # Kalman + seeded DIC noise
        rows.append(exp_fig7(model, opt).rows)
    assert [r["ours_um"] for r in rows[0]] == [r["ours_um"] for r in rows[1]]


PAPER_MPC = dict(horizon=paper.HORIZON_S, **paper.MPC)   # eq. 34, Nu = 1


def test_top_level_cooperative_dmpc_equals_cmpc(model):
    cfg = RunConfig(estimator="truth", noise=0.0, **PAPER_MPC)
    gaps = cooperative_iteration_study(model, cfg, [1 / 6], 400)[1 / 6]
    assert np.all(gaps >= -1e-9)                 # CMPC is the optimum of the same cost
    assert gaps[-1] <= 5e-5                      # within 0.005 % of the CMPC optimum
    assert np.all(np.diff(gaps) <= 1e-9)         # a convex combination never raises the cost
    steps = 40
    d, _, td = execute(RunConfig(steps=steps, estimator="truth", noise=0.0, pmax=60, **PAPER_MPC),
                       model=model)
    c, _, tc = execute(RunConfig(steps=steps, controller="cmpc", estimator="truth", noise=0.0,
                                 **PAPER_MPC), model=model)
    # p_max = 60 iterations per step (not converged to ε, the warm start carries on): the same
    # closed loop to 1 µm of RMS (exact per-step equality: tests/test_closed_loop.py)
    np.testing.assert_allclose(td["rms_m"], tc["rms_m"], rtol=0, atol=1e-6)


@needs_matplotlib
def test_more_failed_controllers_never_lower_the_residual(model, tmp_path):
    opt = Options(out=tmp_path, steps=30, estimator="truth", noise=0.0)
    res = exp_table6(model, opt)
    body = res.rows[1:]                                # {}, {1}, {1,3}, {1,2,4}
    assert [r["failed"] for r in body] == ["{}", "{1}", "{1, 3}", "{1, 2, 4}"]
    rms = [r["rms_um"] for r in body]
    assert all(b >= a for a, b in zip(rms, rms[1:])), rms
    limits = [r["static_limit_rms_um"] for r in body]
    assert all(b >= a for a, b in zip(limits, limits[1:]))
    assert res.rows[0]["rms_um"] > rms[-1]            # still better than uncontrolled
    assert all(r["detected_at_step"] != "" for r in body[1:])
    # all inputs failed: the static limit is the uncontrolled RMS
    u_rms, _ = static_limit(model, (1, 2, 3, 4, 5, 6))
    np.testing.assert_allclose(u_rms, np.sqrt(np.mean(model.target ** 2)), rtol=1e-12)


@needs_matplotlib
def test_cli_writes_table3(tmp_path):
    out = tmp_path / "t3"
    proc = subprocess.run([sys.executable, "launch.py", "experiment", "table3", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "[table3] done" in proc.stderr
    for f in ("table3.md", "table3.csv", "table3_field_70V.png"):
        assert (out / f).stat().st_size > 0


def test_unknown_experiment_is_a_clear_error(model, tmp_path):
    with pytest.raises(ExperimentError, match="unknown experiment 'table7'"):
        run_experiments(["table7"], Options(out=tmp_path), model=model)
