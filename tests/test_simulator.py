"""Plant simulator (plant/simulator.py, docs/design.md section 3): saturation, bad
commands, zero-order hold over Newmark sub-steps, DIC noise and seeding, the
initial measurement, and the dissipative default's damping of stiff modes."""
import dataclasses

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg

from plant.model import THETA_X, W, ReflectorModel
from plant.newmark import DISSIPATIVE, PAPER, NewmarkIntegrator
from plant.simulator import DEFAULT_SUBSTEPS, Plant, PlantError


def chain_model(gamma=0.5, beta=1e-6):
    """A three-DOF stand-in for the reflector: two masses (1 kg, 0.5 kg) in a
    chain on springs (1 kN/m to ground, 2 kN/m between), and a light
    'rotational' DOF (inertia 1e-6) on a 1 kN/m spring to the second mass:
    modes ≈ 4 Hz, 12 Hz and ≈ 5 kHz (the stiff one, far beyond Δt = 2 ms).
    Actuator 1 pushes mass 1 (1 mN/V); actuator 2 loads the light DOF (1 µN·m/V)
    like the PZT end moments. Observed: the two masses, target 5 and 8 cm."""
    M = sp.diags([1.0, 0.5, 1e-6]).tocsr()
    K = sp.csr_matrix(np.array([
        [3e3, -2e3, 0.0],
        [-2e3, 3e3, -1e3],
        [0.0, -1e3, 1e3],
    ]))
    D = np.array([[1e-3, 0.0], [0.0, 0.0], [0.0, 1e-6]])
    return ReflectorModel(
        name="chain",
        nodes=np.array([[0.0, 0.0], [1.0, 0.0]]),
        triangles=np.zeros((0, 3), dtype=int),
        element_subsystem=np.zeros(0, dtype=int),
        dof_nodes=np.array([0, 1, 1]),
        dof_kinds=np.array([W, W, THETA_X]),
        M=M,
        K=K,
        K_sub=(K,),
        M_sub=(M,),
        rayleigh_gamma=gamma,
        rayleigh_beta=beta,
        D=D,
        actuator_nodes=np.array([[0, 1], [1, 0]]),
        actuator_subsystem=np.array([1, 1]),
        obs_nodes=np.array([0, 1]),
        obs_dofs=np.array([0, 1]),
        obs_subsystem=np.array([1, 1]),
        target=np.array([0.05, 0.08]),
    )


@pytest.fixture(scope="module")
def model():
    return chain_model()


# ------------------------------------------------------------ construction
def test_initial_measurement_is_the_rest_state(model):
    plant = Plant(model, noise_sigma=0.0)
    meas = plant.measure()
    assert meas.k == 0 and meas.t == 0.0
    np.testing.assert_array_equal(meas.u, np.zeros(2))
    for arr in (meas.y, meas.y_true):
        np.testing.assert_array_equal(arr, np.zeros(2))
    for arr in (meas.x, meas.v, meas.a):
        np.testing.assert_array_equal(arr, np.zeros(3))
    assert plant.true_rms() == pytest.approx(np.sqrt((0.05**2 + 0.08**2) / 2), rel=1e-14)
    assert plant.max_abs_residual() == pytest.approx(0.08, rel=1e-14)
    assert plant.integrator_name == "dissipative" and plant.setting == DISSIPATIVE
    assert plant.substeps == DEFAULT_SUBSTEPS


def test_measure_is_stable_within_a_step_and_read_only(model):
    plant = Plant(model, seed=3)
    m1 = plant.step([10.0, 20.0])
    assert plant.measure() is m1
    with pytest.raises(ValueError):
        m1.y[0] = 1.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(ts=0.0), "sampling period"),
    (dict(ts=float("inf")), "sampling period"),
    (dict(substeps=0), "substeps"),
    (dict(substeps=2.5), "substeps"),
    (dict(substeps=True), "substeps"),
    (dict(noise_sigma=-1e-5), "noise_sigma"),
    (dict(noise_sigma=float("nan")), "noise_sigma"),
    (dict(noise_sigma=None), "noise_sigma"),
    (dict(ts="fast"), "ts must be a number"),
    (dict(integrator="euler"), "unknown Newmark setting"),
])
def test_bad_configuration_is_rejected(model, kwargs, match):
    with pytest.raises(PlantError, match=match):
        Plant(model, **kwargs)


def test_model_type_is_checked():
    with pytest.raises(PlantError, match="ReflectorModel"):
        Plant({"M": np.eye(2)})


# --------------------------------------------------------- amplifier input
def test_saturation_clips_every_command(model):
    plant = Plant(model, noise_sigma=0.0)
    meas = plant.step([-50.0, 1e6])
    np.testing.assert_array_equal(meas.u, [0.0, 150.0])
    assert plant.clipped_commands == 1 and plant.rejected_commands == 0
    assert plant.last_command_status == "clipped"
    meas = plant.step([75.0, 150.0])  # on the bound: not counted as clipped
    np.testing.assert_array_equal(meas.u, [75.0, 150.0])
    assert plant.clipped_commands == 1
    meas = plant.step(np.array([-np.finfo(float).max, 150.0 + 1e-9]))
    np.testing.assert_array_equal(meas.u, [0.0, 150.0])
    assert plant.clipped_commands == 2


@pytest.mark.parametrize("bad", [
    None,
    [np.nan, 10.0],
    [10.0, np.inf],
    [10.0],
    [10.0, 20.0, 30.0],
    [[10.0, 20.0]],
    "abc",
    ["a", "b"],
], ids=["none", "nan", "inf", "short", "long", "2d", "string", "strings"])
def test_bad_commands_hold_the_last_valid_one(model, bad):
    plant = Plant(model, noise_sigma=0.0)
    plant.step([40.0, 200.0])  # valid, clipped to [40, 150]
    meas = plant.step(bad)
    np.testing.assert_array_equal(meas.u, [40.0, 150.0])
    assert plant.rejected_commands == 1
    assert plant.clipped_commands == 1
    assert plant.last_command_status.startswith("rejected")
    # the held command is really applied: same state as a plant given it twice
    ref = Plant(model, noise_sigma=0.0)
    ref.step([40.0, 150.0])
    ref_meas = ref.step([40.0, 150.0])
    np.testing.assert_array_equal(meas.x, ref_meas.x)


def test_bad_command_before_any_valid_one_holds_zero(model):
    plant = Plant(model, noise_sigma=0.0)
    meas = plant.step(None)
    np.testing.assert_array_equal(meas.u, [0.0, 0.0])
    np.testing.assert_array_equal(meas.x, np.zeros(3))
    meas = plant.step([np.nan, np.nan])
    assert plant.rejected_commands == 2 and meas.k == 2


# ------------------------------------------------------ zero-order hold
@pytest.mark.parametrize("integrator, setting", [("dissipative", DISSIPATIVE), ("paper", PAPER)])
def test_zero_order_hold_equals_manual_newmark_substeps(model, integrator, setting):
    ts, s = 0.02, 4
    plant = Plant(model, ts=ts, substeps=s, integrator=integrator, noise_sigma=0.0)
    integ = NewmarkIntegrator(model.M, model.C, model.K, ts / s, *setting)
    x, v, a = np.zeros(3), np.zeros(3), np.zeros(3)
    for k, u in enumerate([[100.0, 50.0], [0.0, 150.0], [20.0, 20.0]], start=1):
        meas = plant.step(u)
        f = model.D @ np.asarray(u)
        for _ in range(s):
            x, v, a = integ.step(x, v, a, f)
        np.testing.assert_allclose(meas.x, x, rtol=1e-14, atol=0.0)
        np.testing.assert_allclose(meas.v, v, rtol=1e-14, atol=0.0)
        np.testing.assert_allclose(meas.a, a, rtol=1e-14, atol=0.0)
        assert meas.k == k and meas.t == pytest.approx(k * ts, rel=1e-15)
        np.testing.assert_array_equal(meas.y_true, x[model.obs_dofs])


def test_constant_command_settles_to_the_static_deflection():
    model = chain_model(gamma=10.0)  # heavy damping: settles within a few seconds
    plant = Plant(model, noise_sigma=0.0)
    u = np.array([120.0, 80.0])
    for _ in range(400):
        meas = plant.step(u)
    x_static = np.linalg.solve(model.K.toarray(), model.D @ u)
    np.testing.assert_allclose(meas.x, x_static, rtol=1e-6, atol=1e-12)
    e = x_static[:2] - model.target
    assert plant.true_rms() == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-6)
    assert plant.max_abs_residual() == pytest.approx(np.max(np.abs(e)), rel=1e-6)


# ---------------------------------------------------------- DIC noise
def test_zero_noise_measures_the_true_displacement(model):
    plant = Plant(model, noise_sigma=0.0)
    for u in ([100.0, 0.0], [0.0, 100.0]):
        meas = plant.step(u)
        np.testing.assert_array_equal(meas.y, meas.y_true)


def test_same_seed_same_numbers_different_seed_different_noise(model):
    commands = [[30.0, 60.0], None, [200.0, -3.0], [10.0, 10.0]]

    def run(seed):
        plant = Plant(model, seed=seed)
        return np.array([plant.step(u).y for u in commands])

    np.testing.assert_array_equal(run(7), run(7))
    assert np.max(np.abs(run(7) - run(8))) > 1e-7


def test_noise_has_the_requested_standard_deviation(model):
    sigma = 2e-5
    plant = Plant(model, noise_sigma=sigma, seed=11)
    resid = [plant.measure().y - plant.measure().y_true]
    for _ in range(999):
        meas = plant.step([50.0, 50.0])
        resid.append(meas.y - meas.y_true)
    resid = np.concatenate(resid)  # 2000 samples: std within ≈ 3 % (1σ = 1.6 %)
    assert np.std(resid) == pytest.approx(sigma, rel=0.06)
    assert abs(np.mean(resid)) < 4 * sigma / np.sqrt(resid.size)


# ------------------------------------------- stiff-mode ringing (default)
def stiff_mode_velocity_history(model, integrator, steps=6):
    """|modal velocity| of the stiffest mode at each sampling step after the
    command steps from 0 to (100, 100) V at k = 1; 10 sub-steps (Δt = 2 ms,
    ω_stiff Δt ≈ 63) whatever the default, so that only the rule differs."""
    _, phi = scipy.linalg.eigh(model.K.toarray(), model.M.toarray())
    phi_h = phi[:, -1]
    kwargs = {} if integrator is None else {"integrator": integrator}
    plant = Plant(model, substeps=10, noise_sigma=0.0, **kwargs)
    plant.step([0.0, 0.0])
    return np.array([abs(phi_h @ (model.M @ plant.step([100.0, 100.0]).v)) for _ in range(steps)])


def test_default_plant_damps_stiff_mode_ringing_after_a_command_step(model):
    """Fails if the plant defaulted to the paper's rule: there the stiff mode's
    velocity after a command step never decays (docs/design.md section 3)."""
    default = stiff_mode_velocity_history(model, None)
    paper = stiff_mode_velocity_history(model, "paper")
    assert default[0] > 1e-9 and paper[0] > 1e-9  # the command step excites it
    # default: falls by more than two orders of magnitude within 3 Ts
    assert default[3] < 1e-2 * default[0]
    assert default[-1] < 1e-4 * default[0]
    # paper: still ringing at full amplitude 6 Ts later
    assert paper[3:].max() > 0.3 * paper[0]
    # the slow modes are the same in both settings (the ringing is numerical)
    p_def = Plant(model, noise_sigma=0.0)
    p_pap = Plant(model, noise_sigma=0.0, integrator="paper")
    y_def = np.array([p_def.step([100.0, 100.0]).y_true for _ in range(25)])
    y_pap = np.array([p_pap.step([100.0, 100.0]).y_true for _ in range(25)])
    # δ = 0.6 is first order: ≈ (δ − ½) ω Δt / 2 extra damping of the 12 Hz mode
    assert np.max(np.abs(y_def - y_pap)) < 0.03 * np.max(np.abs(y_pap))


# ------------------------------------------------------ the paper model
@pytest.fixture(scope="module")
def paper_model():
    from plant.model import build_model
    from plant.scenario import load_scenario

    return build_model(load_scenario("paper"))


def test_paper_model_step_response_matches_fine_reference(paper_model):
    """Default plant (dissipative, 20 sub-steps) against the paper rule with
    200 sub-steps per Ts and the acceleration consistent with the 100 V step
    (second order; its own error ≈ 1e-4 of the peak): within the first-order
    error measured by benchmarks/bench_plant.py (≈ 1.3 % over these 8 Ts)."""
    m = paper_model
    u = np.full(m.n_inputs, 100.0)
    plant = Plant(m, noise_sigma=0.0)
    y = np.array([plant.step(u).y_true for _ in range(8)])
    integ = NewmarkIntegrator(m.M, m.C, m.K, 0.02 / 200, *PAPER)
    f = m.D @ u
    x, v = np.zeros(m.n_dof), np.zeros(m.n_dof)
    a = scipy.sparse.linalg.spsolve(m.M.tocsc(), f)
    ref = []
    for _ in range(8):
        x, v, a = integ.run(x, v, a, f, 200)
        ref.append(x[m.obs_dofs])
    ref = np.array(ref)
    assert np.max(np.abs(ref)) > 1e-4  # a real deflection (100 V: ~0.1 mm)
    assert np.max(np.abs(y - ref)) < 0.03 * np.max(np.abs(ref))


def test_paper_model_step_response_settles_to_static_deflection(paper_model):
    """With heavy mass-proportional damping (γ = 50 1/s: first mode overdamped)
    the plant reaches K⁻¹ D u at the observation points within 50 Ts
    (slow root ≈ 12 1/s: e^(−12 t) ≈ 6e-6 at t = 1 s)."""
    m = dataclasses.replace(paper_model, rayleigh_gamma=50.0)
    u = np.linspace(0.0, 150.0, m.n_inputs)
    plant = Plant(m, noise_sigma=0.0)
    for _ in range(50):
        meas = plant.step(u)
    x_static = scipy.sparse.linalg.spsolve(m.K.tocsc(), m.D @ u)
    y_static = x_static[m.obs_dofs]
    np.testing.assert_allclose(meas.y_true, y_static, rtol=0, atol=1e-6 * np.max(np.abs(y_static)))
    e = y_static - m.target
    assert plant.true_rms() == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-5)


def test_paper_model_no_lasting_ringing_after_command_step(paper_model):
    """The sub-step sawtooth of the rotational velocities (second difference
    over Δt = 1 ms) that a 0 → 100 V step leaves falls by orders of magnitude
    within a few Ts in the default plant. A plant with ts = Δt, 1 sub-step is
    the same integration, seen at every sub-step."""
    m = paper_model
    u = np.full(m.n_inputs, 100.0)
    fine = Plant(m, ts=0.001, substeps=1, noise_sigma=0.0)
    v = np.array([fine.step(u).v for _ in range(200)])
    default = Plant(m, noise_sigma=0.0)
    np.testing.assert_allclose(default.step(u).x, _state_after(m, u, 20), rtol=1e-12, atol=1e-18)
    rot = v[:, m.dof_kinds != W]
    saw = np.abs(rot[2:] - 2 * rot[1:-1] + rot[:-2]).max(axis=1)  # index j: sub-step j + 1
    per_ts = np.array([saw[max(0, 20 * j - 1): 20 * j + 19].max() for j in range(10)])
    assert per_ts[0] > 0.1  # rad/s: the step excites the stiff rotational modes
    assert per_ts[2] < 2e-2 * per_ts[0]
    assert per_ts[9] < 3e-3 * per_ts[0]


def _state_after(model, u, substeps):
    """x after `substeps` single-sub-step plant steps (Δt = 1 ms) under u."""
    p = Plant(model, ts=0.001, substeps=1, noise_sigma=0.0)
    for _ in range(substeps):
        meas = p.step(u)
    return meas.x


def test_prepared_periods_equal_the_direct_integration():
    """Real time: the period integrated ahead with the held command plus the response to the
    change (superposition) equals stepping directly, for new, repeated, clipped and invalid
    commands, and a step without preparation falls back to the direct path."""
    from plant.model import build_model
    from plant.scenario import load_scenario

    model = build_model(load_scenario("paper"))
    direct, ahead = Plant(model, seed=5), Plant(model, seed=5)
    rng = np.random.default_rng(11)
    commands = [rng.uniform(-20, 170, model.n_inputs) for _ in range(12)]
    commands[3] = commands[2].copy()          # repeated: Δu = 0
    commands[6] = np.full(model.n_inputs, np.nan)  # invalid: the held command
    scale = 0.0
    for k, u in enumerate(commands):
        if k != 8:                            # step 8 unprepared: the direct path
            ahead.prepare_period()
        md, ma = direct.step(u), ahead.step(u)
        scale = max(scale, np.max(np.abs(md.x)))
        assert ma.k == md.k and np.array_equal(ma.u, md.u)
        np.testing.assert_allclose(ma.x, md.x, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(ma.v, md.v, rtol=0, atol=1e-10 * np.max(np.abs(md.v)))
        np.testing.assert_allclose(ma.y, md.y, rtol=0, atol=1e-12 * scale)   # same noise draws
    assert ahead.rejected_commands == direct.rejected_commands == 1


def test_both_plants_are_plant_models_and_the_node_uses_nothing_else(model):
    """The seam for a new plant model: `PlantModel` lists what `PlantNode` uses, and no more."""
    import ast
    import inspect

    import plant.node
    from plant.modal import ModalPlant
    from plant.simulator import PlantModel

    assert isinstance(Plant(model, noise_sigma=0.0), PlantModel)
    assert isinstance(ModalPlant(model, noise_sigma=0.0), PlantModel)
    used = {n.attr for n in ast.walk(ast.parse(inspect.getsource(plant.node)))
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Attribute)
            and n.value.attr == "plant" and isinstance(n.value.value, ast.Name)
            and n.value.value.id == "self"}
    declared = {name for name in dir(PlantModel) if not name.startswith("_")}
    declared |= set(PlantModel.__annotations__)
    assert used and used <= declared, f"PlantNode uses {sorted(used - declared)} outside PlantModel"
