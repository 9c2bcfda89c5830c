"""The closed loop in one process: DMPC at the top level equals CMPC, the cost never
rises over iterations, voltages stay in the box, kills and the run directory."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from launcher.config import DrillEvent, ConfigError, RunConfig
from launcher.run import execute
from launcher.system import build_system
from plant.model import build_model
from plant.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def model():
    return build_model(load_scenario("paper"))


def _state(meas, rm):
    return np.concatenate([meas.x[rm.retained], meas.v[rm.retained]])


PAPER_MPC = dict(horizon=0.16, points=10, blocks=1)     # one held block: eq. 34 converges


@pytest.mark.parametrize("combine,tol,mpc,steps,atol_v", [
    ("jacobi", {"eps": 1e-8}, PAPER_MPC, 4, 1.5e-4),       # ~2 500 iterations a step
    ("subspace", {"tol": 1e-9}, PAPER_MPC, 50, 1.5e-4),
    ("subspace", {"tol": 1e-9}, {}, 8, 0.05)])       # 240 moves: 0.05 V of the 150 V range
def test_dmpc_top_level_equals_cmpc_every_step(model, combine, tol, mpc, steps, atol_v):
    """Cooperative cost, top-level models, iterated to its tolerance by either rule (and the
    default MPC, 8 uneven blocks, by the subspace rule): u_DMPC == u_CMPC (Stewart 2010), Φ never
    rises, every iterate in the box."""
    cfg = RunConfig(estimator="truth", noise=0.0, pmax=20000, combine=combine, **tol, **mpc)
    dist = build_system(cfg, model)
    cent = build_system(RunConfig(controller="cmpc", estimator="truth", noise=0.0, **mpc), model)
    mpcs = {i: dist.make_mpc(i) for i in dist.agent_ids}
    cmpc = cent.make_mpc(1)
    it = dist.make_combiner()
    assert it.name == combine
    plant = dist.make_plant()
    iterations = []
    for k in range(steps):
        meas = plant.measure()
        for m in mpcs.values():
            m.set_state(_state(meas, m.model))
        cmpc.set_state(_state(meas, cmpc.model))
        u_c = cmpc.solve(np.zeros((model.n_inputs, dist.settings.n_moves))).U[:, 0]
        U = it.start_step(k, {i: True for i in mpcs})
        cost = [mpcs[1].cost(mpcs[1].predicted_vector(U))]
        done = False
        while not done:
            U, rho, done = it.combine({i: m.solve(U) for i, m in mpcs.items()})
            assert U.min() >= 0.0 and U.max() <= 150.0
            cost.append(mpcs[1].cost(mpcs[1].predicted_vector(U)))
        assert it.converged, f"step {k} did not converge in {it.p} iterations"
        assert np.all(np.diff(cost) <= 1e-12 * abs(cost[0])), f"Φ rose at step {k}"
        iterations.append(it.p)
        u = it.command()
        np.testing.assert_allclose(u, u_c, rtol=0, atol=atol_v, err_msg=f"step {k}")
        plant.step(u)
    print(combine, "iterations per step", iterations)


def test_inproc_run_directory_and_summary(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "launch.py", "run", "--transport", "inproc",
                           "--steps", "6", "--estimator", "truth", "--out", str(out), "--quiet"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    for key in ("controller", "agents", "steps", "config", "rms_initial_m", "rms_final_m",
                "max_abs_final_m", "reduction_pct", "bvls_limit_rms_m", "step_time_ms",
                "iterations", "deadline_misses", "failed_agents", "voltage_min_v",
                "voltage_max_v", "rejected_messages", "transport"):
        assert key in summary, key
    assert summary["transport"] == "inproc" and summary["agents"] == 6 and summary["steps"] == 6
    assert set(summary["step_time_ms"]) == {"median", "p99", "max"}
    traj = np.load(out / "trajectory.npz")
    assert traj["u"].shape == (7, 30) and traj["y"].shape[0] == 7
    assert traj["rms_m"].shape == (7,) and traj["t"][-1] == pytest.approx(6 * 0.02)
    lines = [json.loads(s) for s in (out / "telemetry.jsonl").read_text().splitlines()]
    assert sum(r["kind"] == "step" for r in lines) == 6
    assert any(r["kind"] == "iteration" for r in lines)
    assert "final RMS residual" in proc.stdout


def test_killed_agent_is_detected_and_loop_continues(model):
    cfg = RunConfig(steps=12, estimator="truth", noise=0.0, kill=(DrillEvent(1, 4), DrillEvent(3, 8)))
    summary, records, traj = execute(cfg, model)
    assert summary["steps"] == 12
    killed = {f["id"]: f for f in summary["failed_agents"]}
    assert set(killed) == {1, 3}
    assert killed[1]["detected_at_step"] == 4 and killed[3]["detected_at_step"] == 8
    steps = [r for r in records if r["kind"] == "step"]
    assert steps[5]["live"] == [0, 1, 1, 1, 1, 1] and steps[10]["live"] == [0, 1, 0, 1, 1, 1]
    # the failed agents' actuators sit at 0 V (policy zero) once they are dead
    rows = np.flatnonzero(model.actuator_subsystem == 1)
    assert np.all(traj["u"][6:, rows] == 0.0)
    assert 0.0 <= summary["voltage_min_v"] and summary["voltage_max_v"] <= 150.0


def test_restarted_agent_rejoins(model):
    cfg = RunConfig(steps=10, estimator="truth", noise=0.0, kill=(DrillEvent(2, 3),),
                    restart=(DrillEvent(2, 6),))
    summary, records, traj = execute(cfg, model)
    steps = [r for r in records if r["kind"] == "step"]
    # its token appears during step 6: probed at 7, where it answers, live from 8
    assert steps[4]["live"][1] == 0 and steps[7]["live"][1] == 0 and steps[8]["live"][1] == 1


def test_an_agent_killed_before_step_0_is_a_failed_agent_in_process(model):
    """--kill I@0 in one process as over Zenoh: the run starts with every agent (the plant
    waits for them all), agent I dies before step 0's proposals and the run goes on without
    it to the last step."""
    cfg = RunConfig(steps=4, estimator="truth", noise=0.0, kill=(DrillEvent(3, 0),))
    summary, records, traj = execute(cfg, model)
    assert summary["steps"] == 4 and len(traj["rms_m"]) == 5
    assert [f["id"] for f in summary["failed_agents"]] == [3]
    steps = [r for r in records if r["kind"] == "step"]
    assert len(steps) == 4 and all(r["live"] == [1, 1, 0, 1, 1, 1] for r in steps)


def test_a_restart_needs_a_kill_before_it():
    with pytest.raises(ConfigError, match=r"--restart 3@2: agent 3 is running then"):
        RunConfig(steps=5, restart=(DrillEvent(3, 2),))
    with pytest.raises(ConfigError, match=r"--restart 3@2"):      # killed after the restart
        RunConfig(steps=5, kill=(DrillEvent(3, 4),), restart=(DrillEvent(3, 2),))
    with pytest.raises(ConfigError, match=r"--restart 3@4"):      # restarted twice
        RunConfig(steps=5, kill=(DrillEvent(3, 1),), restart=(DrillEvent(3, 2), DrillEvent(3, 4)))
    RunConfig(steps=5, kill=(DrillEvent(3, 2),), restart=(DrillEvent(3, 2),))   # kill, restart
    RunConfig(steps=5, kill=(DrillEvent(3, 1), DrillEvent(3, 3)),
              restart=(DrillEvent(3, 2), DrillEvent(3, 4)))
    proc = subprocess.run([sys.executable, "launch.py", "--steps", "5", "--restart", "3@2",
                           "--transport", "inproc"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--restart 3@2: agent 3 is running then" in proc.stderr


@pytest.mark.parametrize("controller", ["ls", "pso"])
def test_static_baselines(model, controller):
    summary, _, traj = execute(RunConfig(controller=controller, steps=40, noise=0.0), model)
    assert 0.0 <= summary["voltage_min_v"] and summary["voltage_max_v"] <= 150.0
    assert summary["rms_final_m"] < summary["rms_initial_m"]
    if controller == "ls":   # the static optimum, reached once the plate has settled
        assert summary["static_residual_rms_m"] == pytest.approx(summary["bvls_limit_rms_m"], rel=1e-6)


def test_bad_options_get_clear_errors():
    with pytest.raises(ConfigError, match="--kill"):
        RunConfig(kill=(DrillEvent(9, 3),))
    with pytest.raises(ConfigError, match="--steps"):
        RunConfig(steps=0)
    with pytest.raises(ConfigError, match="expected I@K"):
        DrillEvent.parse("one@two", "--kill")
    proc = subprocess.run([sys.executable, "launch.py", "run", "--agents", "4", "--steps", "2",
                           "--transport", "inproc", "--quiet", "--estimator", "truth"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--agents 4" in proc.stderr


def test_default_closed_loop_with_kalman_and_dic_noise(model):
    """The acceptance run: top level, condensed, cooperative, all, Kalman, DIC noise, 200
    steps: ≥ 70 % reduction, within 10 % of the bounded least-squares limit, voltages in box."""
    summary, _, traj = execute(RunConfig(steps=200), model)
    assert summary["reduction_pct"] >= 70.0
    assert summary["rms_final_m"] <= 1.10 * summary["bvls_limit_rms_m"]
    assert traj["u"].min() >= 0.0 and traj["u"].max() <= 150.0


def test_kalman_estimate_converges_to_truth_without_noise(model):
    """Top-level model, no DIC noise, a constant command: the offset-free estimate converges
    to the true outputs and to the true state of the retained DOFs (docs/design.md section 7);
    the default's slow gain (state-model share 0.01) takes ~500 periods to 1e-5 of the state."""
    from bus_schemas.messages import Measurement

    system = build_system(RunConfig(noise=0.0), model)
    obs, rm, plant = system.make_observer(1), system.reduced[1], system.make_plant()
    u = np.full(model.n_inputs, 60.0)
    meas = plant.measure()
    for k in range(500):
        z, d = obs.observe(Measurement(k=meas.k, t=meas.t, y=meas.y, u=meas.u))
        if k < 499:
            meas = plant.step(u)
    n = rm.n_retained
    x_true = meas.x[rm.retained]
    scale = np.abs(x_true).max()
    assert scale > 1e-4                          # the plate is deflected, the test is not void
    np.testing.assert_allclose(z[:n][rm.obs_local] + d, meas.y_true[rm.obs_rows],
                               rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(z[:n], x_true, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(d, 0.0, atol=1e-6 * scale)


def test_default_dmpc_follows_the_cmpc_in_the_transient(model):
    """The real-time match on a short run: the default DMPC (subspace rule, ``--stop gap``) keeps
    its RMS history within 1 % of the CMPC's (same settings and seed) at every step from step
    10, and stops by the tolerance in most steps (seed 1: the relative decrease at 1.2e-3
    deviated 1.6 % at step 14; the gap stop 0.7 %)."""
    steps = 30
    dmpc, drec, dtraj = execute(RunConfig(steps=steps, seed=1), model)
    _, _, ctraj = execute(RunConfig(steps=steps, seed=1, controller="cmpc"), model)
    dev = np.abs(np.asarray(dtraj["rms_m"]) / np.asarray(ctraj["rms_m"]) - 1.0)
    assert dev[10:].max() <= 0.01, f"step {10 + int(np.argmax(dev[10:]))}: {dev[10:].max():.2%}"
    iters = [r["iterations"] for r in drec if r.get("kind") == "step"]
    assert np.mean(iters) <= 15
    assert dmpc["converged_steps"] >= steps - 5    # the saturated first steps may reach p_max


def test_agents_send_an_extended_direction_only_where_the_subspace_rule_uses_it(model):
    """--overlap K: the agents add the K most coupled foreign actuators (an extended block, its
    best response sent as `ext`; with ``--coarse none`` with G ext, otherwise the coordinator
    forms it); with jacobi, or at the default --overlap 0, none."""
    for kw, ext_size in (({"overlap": 15}, 20), ({"overlap": 3, "coarse": "none"}, 8),
                         ({"combine": "jacobi", "overlap": 15}, 5), ({}, 5)):
        system = build_system(RunConfig(estimator="truth", noise=0.0, **kw), model)
        mpc = system.make_mpc(1)
        assert mpc.ext_ids.size == ext_size and set(mpc.own_ids) <= set(mpc.ext_ids)
        mpc.set_state(np.zeros(mpc.F.shape[1]))
        prop = mpc.solve(np.full((model.n_inputs, system.settings.n_moves), 75.0))
        assert (prop.ext is None) == (ext_size == 5)
        assert (prop.gext is None) == (prop.ext is None or system.settings.products is False)
        if prop.ext is not None:               # zero outside the block, G ext consistent
            outside = np.setdiff1d(np.arange(model.n_inputs), mpc.ext_ids)
            assert np.all(prop.ext[outside] == 0.0)
        if prop.gext is not None:
            np.testing.assert_allclose(prop.gext.ravel(), mpc.G @ prop.ext.ravel(),
                                       rtol=1e-9, atol=1e-9 * np.abs(prop.gext).max())
