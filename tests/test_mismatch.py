"""A plant that is not the model (plant/mismatch.py, the plant options of launcher/config.py,
`System.plant_model`): the perturbed plant differs as configured, the controllers never see it,
and the disturbances do what their options say."""
import dataclasses

import numpy as np
import pytest

from launcher.config import ConfigError, RunConfig
from launcher.summary import settling_step
from plant.mismatch import (STANDARD_MISMATCHES, PlantDisturbance, PlantMismatch,
                            impulse_velocity, initial_state, lag_factor, perturbed_model,
                            thermal_shape)
from plant.simulator import Plant
from plant.statics import natural_frequencies, spd_factor, static_influence_matrix


@pytest.fixture(scope="module")
def model():
    from launcher.system import load_run_model

    return load_run_model(RunConfig(transport="inproc"))


def test_perturbed_plant_frequencies_and_static_gains_follow_the_factors(model):
    mm = PlantMismatch(stiffness=1.10, mass=1.05, damping=0.5, authority=0.9,
                       authority_spread=0.1, seed=3)
    pm = perturbed_model(model, mm)
    f0, f1 = natural_frequencies(model, 4), natural_frequencies(pm, 4)
    np.testing.assert_allclose(f1 / f0, np.sqrt(1.10 / 1.05), rtol=1e-8)
    a = mm.authority_factors(model.n_inputs)
    assert np.all(np.abs(a / 0.9 - 1.0) <= 0.1) and np.ptp(a) > 0.1 * 0.9   # spread drawn
    np.testing.assert_array_equal(a, PlantMismatch(authority=0.9, authority_spread=0.1,
                                                   seed=3).authority_factors(model.n_inputs))
    G0, G1 = static_influence_matrix(model), static_influence_matrix(pm)
    np.testing.assert_allclose(G1, G0 * a[None, :] / 1.10, rtol=1e-9, atol=1e-12 * abs(G0).max())
    # C' = damping·C: the modal damping ratios scale by damping/√(stiffness·mass)
    from plant.statics import modal_damping_ratios

    np.testing.assert_allclose(modal_damping_ratios(pm, 3) / modal_damping_ratios(model, 3),
                               0.5 / np.sqrt(1.10 * 1.05), rtol=1e-6)
    assert perturbed_model(model, PlantMismatch()) is model
    assert perturbed_model(model, PlantMismatch(lag_s=0.002)) is model     # lag: in the Plant


def test_mismatch_options_validate_and_build_the_plant_not_the_controllers(model):
    from launcher.system import build_system

    with pytest.raises(ConfigError, match="--plant-stiffness"):
        RunConfig(plant_stiffness=0.0)
    with pytest.raises(ConfigError, match="--plant-authority-spread"):
        RunConfig(plant_authority_spread=1.5)
    cfg = RunConfig(transport="inproc", controller="cmpc", plant_stiffness=1.1,
                    plant_authority=0.9, plant_authority_spread=0.1)
    sys_mm = build_system(cfg, model)
    sys_nom = build_system(dataclasses.replace(cfg, plant_stiffness=1.0, plant_authority=1.0,
                                               plant_authority_spread=0.0), model)
    assert sys_mm.plant_model() is not model
    assert sys_mm.make_plant().model is sys_mm.plant_model()
    np.testing.assert_allclose(sys_mm.plant_model().K.toarray(), 1.1 * model.K.toarray())
    rm, rn = sys_mm.reduced[1], sys_nom.reduced[1]       # the controller's model: nominal
    for name in ("M", "K", "D"):
        np.testing.assert_array_equal(np.asarray(getattr(rm, name)), np.asarray(getattr(rn, name)))
    assert sys_mm.model is model


def test_lag_slows_the_amplifier_and_zero_lag_is_the_plain_plant(model):
    assert lag_factor(0.0, 1e-3) == 0.0
    assert lag_factor(2e-3, 1e-3) == pytest.approx(np.exp(-0.5))
    u = np.full(model.n_inputs, 100.0)
    plain = Plant(model, noise_sigma=0.0)
    zero = Plant(model, noise_sigma=0.0, lag_s=0.0, disturbance=PlantDisturbance())
    lag = Plant(model, noise_sigma=0.0, lag_s=0.01)
    y0, y1, y2 = (p.step(u).y_true for p in (plain, zero, lag))
    np.testing.assert_array_equal(y0, y1)
    # with τ = Ts/2 the amplifiers reach 1 − e^(−2) = 86 % within the first period
    assert np.linalg.norm(y2) < 0.9 * np.linalg.norm(y0)
    assert lag._u_act == pytest.approx(100.0 * (1 - np.exp(-2.0)), rel=1e-12)


def test_initial_states_thermal_shape_and_impulse(model):
    obs = model.obs_dofs
    x, v = initial_state(model, PlantDisturbance(initial="sag", initial_rms_m=20e-6))
    assert np.sqrt(np.mean(x[obs] ** 2)) == pytest.approx(20e-6, rel=1e-12) and not v.any()
    assert np.all(x[obs] * x[obs].mean() >= 0)                  # a sag: one sign everywhere
    x, v = initial_state(model, PlantDisturbance(initial="mode1", initial_rms_m=20e-6))
    assert not x.any() and np.abs(v).max() > 0
    p = Plant(model, noise_sigma=0.0, disturbance=PlantDisturbance(initial="sag"))
    assert p.true_rms() != Plant(model, noise_sigma=0.0).true_rms()
    # the thermal load's static response is the thermal shape, RMS as given
    xT = thermal_shape(model, 10e-6)
    assert np.sqrt(np.mean(xT[obs] ** 2)) == pytest.approx(10e-6, rel=1e-12)
    np.testing.assert_allclose(spd_factor(model.K).solve(model.K @ xT), xT, rtol=1e-8,
                               atol=1e-12)
    dist = PlantDisturbance(impulse_step=2, impulse_ns=2e-3)
    dv = impulse_velocity(model, dist)
    assert (model.M @ dv).sum() == pytest.approx(2e-3, rel=1e-9)
    hit, calm = Plant(model, noise_sigma=0.0, disturbance=dist), Plant(model, noise_sigma=0.0)
    for k in range(3):
        a, b = hit.step(np.zeros(model.n_inputs)), calm.step(np.zeros(model.n_inputs))
        assert (np.abs(a.y_true - b.y_true).max() > 0) == (k == 2)


def test_target_step_moves_the_plants_target(model):
    p = Plant(model, noise_sigma=0.0,
              disturbance=PlantDisturbance(target_step=2, target_scale=0.9))
    r0 = p.true_rms()
    p.step(np.zeros(model.n_inputs))
    assert p.true_rms() == pytest.approx(r0)
    p.step(np.zeros(model.n_inputs))
    assert p.true_rms() == pytest.approx(0.9 * r0, rel=1e-2)   # at rest: ~0.9 × the target


def test_scenario_noise_is_the_default_of_the_noise_option(tmp_path):
    from plant.scenario import SCENARIO_DIR

    text = (SCENARIO_DIR / "paper.toml").read_text().replace("noise_sigma_m = 1e-5",
                                                             "noise_sigma_m = 3e-5")
    path = tmp_path / "noisy.toml"
    path.write_text(text)
    assert RunConfig(scenario=str(path)).noise == 3e-5
    assert RunConfig(scenario=str(path), noise=1e-6).noise == 1e-6
    assert RunConfig().noise == 1e-5


def test_standard_set_is_named_and_valid():
    assert "nominal" in STANDARD_MISMATCHES and STANDARD_MISMATCHES["nominal"].is_nominal
    assert all(isinstance(m, PlantMismatch) for m in STANDARD_MISMATCHES.values())
    assert len(STANDARD_MISMATCHES) >= 6


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in STANDARD_MISMATCHES if n != "nominal"])
def test_the_default_dmpc_ends_within_1pct_of_each_perturbed_plants_limit(model, name):
    """Offset-free control on a plant that is not the model (200 steps, Kalman, DIC noise)."""
    from launcher.experiments.robustness import mismatch_options
    from launcher.run import execute

    cfg = RunConfig(transport="inproc", **mismatch_options(STANDARD_MISMATCHES[name]))
    summary, _, traj = execute(cfg, model=model)
    limit = summary["plant"]["bvls_limit_rms_m"]
    assert limit != pytest.approx(summary["bvls_limit_rms_m"], rel=1e-6) or "lag" in name \
        or "damping" in name or "mass" in name                  # the static limit moved
    last50 = float(np.mean(traj["rms_m"][-50:]))
    assert 0.995 * limit <= last50 <= 1.01 * limit
    assert settling_step(np.asarray(traj["rms_m"])) <= 10           # the goal (measured: 5–7)


@pytest.mark.slow
def test_the_default_dmpcs_first_second_is_within_2pct_of_the_stiffer_plants_floor(model):
    """The first-second goal on the case of the mismatch set nearest to it, stiffness +10 %
    (docs/results: +1.58 % with the two-gain default, +1.28 % with one gain of 0.1): the mean
    RMS over t ≤ 1 s within 2 % of that plant's floor (launcher/experiments/floor.py; the floor
    takes 0.5–3 min on the 2-core machine, quiet to loaded)."""
    from launcher.experiments.dynamics import first_second_mean
    from launcher.experiments.floor import run_floor
    from launcher.experiments.robustness import mismatch_options
    from launcher.run import execute

    cfg = RunConfig(transport="inproc", steps=60,
                    **mismatch_options(STANDARD_MISMATCHES["stiffness +10 %"]))
    _, _, traj = execute(cfg, model=model)
    floor = run_floor(model, cfg)[1].value
    fs = first_second_mean(traj["t"], traj["rms_m"])
    assert floor < fs <= 1.02 * floor, (fs, floor)


def test_the_kalman_defaults_follow_the_agents_models():
    """The run's Kalman options default to two gains with the top-level condensed models (the
    estimator's own defaults, one source) and to one gain of 0.1 with lower levels or a free
    exterior; an option given is kept."""
    from controllers import estimator

    top = RunConfig()
    assert (top.kalman_disturbance, top.kalman_state, top.kalman_fast, top.kalman_switch) \
        == (1.0, 0.01, 0.3, 2.5)
    assert (top.kalman_state, top.kalman_fast, top.kalman_switch) == (
        estimator.STATE_NOISE_RATIO, estimator.FAST_STATE_NOISE_RATIO, estimator.SWITCH_NIS)
    for kw in (dict(level="1", exterior="free"), dict(exterior="free"), dict(level="2")):
        cfg = RunConfig(**kw)
        assert (cfg.kalman_disturbance, cfg.kalman_state, cfg.kalman_fast) == (0.1, 0.1, 0.0), kw
    assert RunConfig(level="1", kalman_disturbance=0.5).kalman_disturbance == 0.5
    assert RunConfig(level="1", kalman_fast=0.3).kalman_fast == 0.3
    assert (RunConfig(kalman_fast=0).kalman_fast, RunConfig(kalman_state=0.1).kalman_state) \
        == (0.0, 0.1)
    with pytest.raises(ConfigError, match="--kalman-fast"):
        RunConfig(kalman_fast=-0.1)


def test_the_default_filter_has_two_gains(model):
    """The default run's agents (and the CMPC, the same `make_observer`) filter with two gains:
    the slow one of state share 0.01, the fast one of 0.3, switched at 2.5 σ² for 5 steps;
    ``--kalman-fast 0`` leaves one gain, and lower levels have one gain of 0.1."""
    from launcher.system import build_system

    def filt(**kw):
        return build_system(RunConfig(transport="inproc", **kw), model).make_observer(1).estimator

    kf = filt()
    one_slow = filt(kalman_state=0.01, kalman_fast=0)
    one_fast = filt(kalman_state=0.3, kalman_fast=0)
    assert one_slow.fast_gain is None and one_fast.fast_gain is None
    np.testing.assert_array_equal(kf.gain, one_slow.gain)
    np.testing.assert_array_equal(kf.fast_gain, one_fast.gain)
    assert (kf.switch_nis, kf.switch_hold) == (2.5, 5)
    cmpc = filt(controller="cmpc")        # the same rule: its two gains differ as the agents'
    assert cmpc.fast_gain is not None and (cmpc.switch_nis, cmpc.switch_hold) == (2.5, 5)
    nz = cmpc.gain.shape[0] - cmpc.gain.shape[1]
    assert np.linalg.norm(cmpc.fast_gain[:nz]) > 1.5 * np.linalg.norm(cmpc.gain[:nz])
    low = filt(level="1", exterior="free")
    assert low.fast_gain is None
    np.testing.assert_array_equal(low.gain, filt(level="1", exterior="free", kalman_state=0.1,
                                                 kalman_fast=0).gain)


def test_the_state_models_ratio_reaches_the_filter(model):
    """``--kalman-state R``: the random load's share of the state model; a larger one gives
    a filter that trusts the measurements more on the state (a larger state gain)."""
    from launcher.system import build_system

    with pytest.raises(ConfigError, match="--kalman-state"):
        RunConfig(kalman_state=0.0)
    gains = [build_system(RunConfig(transport="inproc", kalman_state=r,
                                    kalman_fast=0), model).make_observer(1).gain
             for r in (0.1, 0.3)]
    nz = gains[0].shape[0] - gains[0].shape[1]
    assert np.linalg.norm(gains[1][:nz]) > 1.5 * np.linalg.norm(gains[0][:nz])
    kf = build_system(RunConfig(transport="inproc", kalman_state=0.1,
                                kalman_fast=0.3, kalman_switch=3.0),
                      model).make_observer(1).estimator
    np.testing.assert_array_equal(kf.gain, gains[0])
    np.testing.assert_array_equal(kf.fast_gain, gains[1])
    assert (kf.switch_nis, kf.switch_hold) == (3.0, 5)
    assert build_system(RunConfig(transport="inproc", kalman_fast=0),
                        model).make_observer(1).estimator.fast_gain is None


@pytest.mark.slow
def test_an_impulse_is_rejected_within_10_steps_with_a_faster_state_model(model):
    """After the 2 mN·s impulse the default DMPC with one Kalman gain (``--kalman-fast 0``) is
    back within 5 % of the static limit in ≤ 10 steps with ``--kalman-state 0.3`` (the truth
    estimator, the floor: ≤ 7), in more with 0.1: the estimator's bandwidth, not the
    actuators, limits the recovery."""
    from launcher.run import execute
    from launcher.summary import recovery_steps
    from plant.statics import bounded_least_squares

    limit = bounded_least_squares(model).residual_rms_m
    rec = {}
    for label, kw in (("0.1", dict(kalman_state=0.1, kalman_fast=0)),
                      ("0.3", dict(kalman_state=0.3, kalman_fast=0)),
                      ("truth", dict(estimator="truth"))):
        _, _, traj = execute(RunConfig(transport="inproc", steps=70, impulse_at=40,
                                       impulse=2e-3, **kw), model=model)
        rec[label] = recovery_steps(np.asarray(traj["rms_m"]), limit, 40, 0.05)
    assert rec["truth"] <= 7 and rec["0.3"] <= 10 < rec["0.1"], rec


def test_a_finer_plant_mesh_is_the_same_reflector_converging(model):
    """``--plant-divisions``: the plant on 32 and 48 divisions (the model's 16): the same
    observation points and actuator ends in the model's order, the same clamped hexagon and
    damping law; the frequencies converge under refinement and the static gains stay within
    1 % of the model's."""
    from launcher.system import run_plant_model

    fine = {n: run_plant_model(RunConfig(plant_divisions=n), model) for n in (32, 48)}
    for n, pm in fine.items():
        assert pm.n_dof > model.n_dof
        np.testing.assert_allclose(pm.nodes[pm.obs_nodes], model.nodes[model.obs_nodes],
                                   atol=1e-12)
        np.testing.assert_allclose(pm.nodes[pm.actuator_nodes], model.nodes[model.actuator_nodes],
                                   atol=1e-12)
        np.testing.assert_allclose(pm.target, model.target, rtol=1e-12, atol=0)
        assert (pm.rayleigh_gamma, pm.rayleigh_beta) == (model.rayleigh_gamma, model.rayleigh_beta)
        clamped = np.setdiff1d(np.arange(pm.nodes.shape[0]), pm.dof_nodes)
        assert np.hypot(*pm.nodes[clamped].T).max() == pytest.approx(0.0236, abs=1e-4)
        assert clamped.size == {32: 19, 48: 37}[n]            # the hexagon's nodes 1 + 3j(j + 1)
        G0, G1 = static_influence_matrix(model), static_influence_matrix(pm)
        assert 1e-3 < np.linalg.norm(G1 - G0) / np.linalg.norm(G0) < 0.01
    f16, f32, f48 = (natural_frequencies(m, 3) for m in (model, fine[32], fine[48]))
    # converging from above: each refinement moves them less (h 1/16 → 1/32 → 1/48 of R: an
    # O(h) rate would give a ratio 1/3, O(h²) 0.19; measured 0.30, 0.32, 0.50)
    assert np.all(f16 > f32) and np.all(f32 > f48)
    assert np.all(np.abs(f48 - f32) < 0.6 * np.abs(f32 - f16))
    assert np.all(np.abs(f32 / f16 - 1) < 0.01)


def test_plant_divisions_are_checked_and_reach_the_plant_only(model, tmp_path):
    from launcher.system import build_system
    from plant.model import save_model

    for n in (24, 16):
        with pytest.raises(ConfigError, match="multiple of the scenario's 16"):
            RunConfig(plant_divisions=n)
    with pytest.raises(ConfigError, match="--estimator truth"):
        RunConfig(plant_divisions=32, estimator="truth")
    save_model(model, tmp_path / "m")
    with pytest.raises(ConfigError, match="model directory"):
        RunConfig(scenario=str(tmp_path / "m"), plant_divisions=32)
    cfg = RunConfig(transport="inproc", controller="cmpc", plant_divisions=32)
    system = build_system(cfg, model)
    assert system.make_plant().model.n_dof == 9450 and system.model is model
    rm = system.reduced[1]
    nominal = build_system(dataclasses.replace(cfg, plant_divisions=None), model).reduced[1]
    np.testing.assert_array_equal(rm.K, nominal.K)
    np.testing.assert_array_equal(rm.D, nominal.D)


@pytest.mark.slow
def test_the_default_dmpc_meets_the_disturbance_goals(model):
    """The default DMPC (two Kalman gains): back within 5 % of the limit ≤ 10 steps after the
    2 mN·s impulse and after a target step ×0.9, and under the thermal drift every step after
    the first second within 2 % of the instantaneous static limit (seed 0), which one gain
    cannot do (docs/model.md; measured: 6 and 2 steps, +1.79 %; one gain of 0.1: 11 steps,
    +4.11 %)."""
    from launcher.experiments.robustness import _scaled_target_limit, thermal_limits
    from launcher.run import execute
    from launcher.summary import recovery_steps
    from plant.statics import bounded_least_squares

    assert RunConfig().kalman_fast > 0                          # the default has two gains
    limit = bounded_least_squares(model).residual_rms_m
    _, _, traj = execute(RunConfig(transport="inproc", steps=70, impulse_at=40, impulse=2e-3),
                         model=model)
    assert recovery_steps(np.asarray(traj["rms_m"]), limit, 40, 0.05) <= 10
    _, _, traj = execute(RunConfig(transport="inproc", steps=70, target_step_at=40,
                                   target_scale=0.9), model=model)
    assert recovery_steps(np.asarray(traj["rms_m"]), _scaled_target_limit(model, 0.9), 40,
                          0.05) <= 10
    cfg = RunConfig(transport="inproc", steps=150, thermal_rms=20e-6, thermal_period=2.0)
    t_lim = None
    for kw in ({}, dict(kalman_state=0.1, kalman_fast=0)):
        _, _, traj = execute(dataclasses.replace(cfg, **kw), model=model)
        t, rms = np.asarray(traj["t"]), np.asarray(traj["rms_m"])
        t_lim = thermal_limits(model, cfg, t) if t_lim is None else t_lim
        late = t > 1.0
        worst = float(np.max(rms[late] / t_lim[late])) - 1.0
        if not kw:
            assert worst <= 0.02, worst
        else:
            assert worst > 0.02, worst                          # one gain of 0.1: +4.11 %
