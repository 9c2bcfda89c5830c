"""The dynamics study's measures (launcher/experiments/dynamics.py)."""
import numpy as np
import pytest

from launcher.experiments.dynamics import first_second_mean, largest_step_v, settling_step


def test_settling_step_is_the_first_step_that_stays_in_the_band():
    rms = np.r_[150.0, 100.0, 40.0, 29.5, 27.0, 28.8, 27.5, np.full(30, 27.6)]
    # final 27.6, band ±1.38: 29.5 (step 3) is outside, 28.8 (step 5) is inside
    assert settling_step(rms) == 4
    # ±0.276: the 5-sample median is 28.8 at step 4, 27.6 from step 5 (27.0 and 28.8 are
    # each outvoted by their neighbours)
    assert settling_step(rms, band=0.01) == 5
    assert settling_step(rms, band=0.01, window=1) == 6   # the raw RMS: 28.8 at step 5 leaves
    assert settling_step(np.full(10, 5.0)) == 0


def test_settling_step_sees_late_ringing_and_rejects_empty():
    rms = np.r_[np.full(50, 27.6), 35.0, 36.0, 34.0, np.full(30, 27.6)]
    assert settling_step(rms) == 53                       # three samples out: ringing
    with pytest.raises(ValueError):
        settling_step([])


def test_settling_step_ignores_noise_excursions_the_raw_band_does_not():
    """A transient that settles at step 5, then noise: an excursion of one or two samples
    beyond the 5 % band (below or above the final value) leaves the median in the band."""
    rng = np.random.default_rng(0)
    rms = np.r_[150.0, 90.0, 50.0, 35.0, 30.0, 28.5, 27.8 + 0.3 * rng.standard_normal(180)]
    rms[[60, 61, 120, 169]] = [26.0, 25.9, 29.6, 25.8]    # each ~6 % off the final 27.8
    assert settling_step(rms, window=1) == 170            # the raw band: broken by noise
    assert settling_step(rms) == 5                        # the median: the transient's end


def test_first_second_mean_and_largest_step():
    t = np.arange(0, 2.0001, 0.02)
    rms = np.where(t <= 1.0, 2.0, 10.0)
    assert first_second_mean(t, rms) == pytest.approx(2.0)
    assert t[t <= 1.0 + 1e-12].size == 51                # t = 1.00 s counts
    u = np.array([[0.0, 0.0], [150.0, 20.0], [140.0, 25.0]])
    assert largest_step_v(u) == 150.0


# ------------------------------------------------------------------ the first-second floor
# launcher/experiments/floor.py: the optimal open-loop inputs of a linear plant in a box.
import scipy.sparse as sp  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from launcher.experiments.floor import (PlantResponse, _Objective, first_second_floor,  # noqa: E402
                                        plant_response, simulate_rms, superposition_error)
from plant.model import W, ReflectorModel  # noqa: E402
from plant.simulator import Plant  # noqa: E402


def oscillator(u_max=10.0):
    """A 2-state stand-in for the reflector: one 2 Hz mass–spring DOF (1 kg, ζ ≈ 2 %), one
    input (1 N/V, box 0..u_max V), observed twice with targets 3 and 5 cm, so every residual
    norm stays ≥ 1 cm / √2 (the objective is smooth) and reaching the targets fast needs the
    box's edge (saturation) and braking."""
    M, K = sp.csr_matrix([[1.0]]), sp.csr_matrix([[(2 * np.pi * 2.0) ** 2]])
    return ReflectorModel(
        name="oscillator", nodes=np.array([[0.0, 0.0]]), triangles=np.zeros((0, 3), dtype=int),
        element_subsystem=np.zeros(0, dtype=int), dof_nodes=np.array([0]),
        dof_kinds=np.array([W]), M=M, K=K, K_sub=(K,), M_sub=(M,), rayleigh_gamma=0.5,
        rayleigh_beta=0.0, D=np.array([[1.0]]), actuator_nodes=np.array([[0, 0]]),
        actuator_subsystem=np.array([1]), obs_nodes=np.array([0, 0]), obs_dofs=np.array([0, 0]),
        obs_subsystem=np.array([1, 1]), target=np.array([0.03, 0.05]), u_min=0.0, u_max=u_max)


@pytest.fixture(scope="module")
def osc():
    model = oscillator()

    def make_plant():
        return Plant(model, ts=0.05, noise_sigma=1e-3, seed=7)
    resp = plant_response(make_plant, model.target, 0.5, model.u_min, model.u_max)
    return model, make_plant, resp


def test_plant_response_superposes_to_the_direct_simulation(osc):
    model, make_plant, resp = osc
    assert resp.shape == (10, 1) and resp.t.size == 11 and resp.t[-1] == pytest.approx(0.5)
    rng = np.random.default_rng(0)
    for _ in range(3):
        u = rng.uniform(0.0, 10.0, resp.shape)
        assert superposition_error(resp, make_plant, u, model.target) < 1e-9
        t, rms, _ = simulate_rms(make_plant, u)                # Plant.true_rms, step by step
        np.testing.assert_allclose(resp.rms(u), rms, rtol=1e-9, atol=0)
        np.testing.assert_array_equal(t, resp.t)
    # the DIC noise is in the measurement only: the true RMS does not see it
    quiet = lambda: Plant(model, ts=0.05, noise_sigma=0.0)     # noqa: E731
    np.testing.assert_array_equal(simulate_rms(quiet, u)[1], rms)


def test_structured_products_equal_the_dense_toeplitz():
    rng = np.random.default_rng(1)
    K, r, m = 4, 3, 2
    resp = PlantResponse(t=np.arange(K + 1) * 0.1, e_free=rng.normal(size=(K + 1, r)),
                         H=rng.normal(size=(K, r, m)), base=np.zeros(m), u_min=np.zeros(m),
                         u_max=np.full(m, 2.0))
    obj, G = _Objective(resp), resp.toeplitz()
    du, w = rng.normal(size=K * m), rng.normal(size=(K, r))
    np.testing.assert_allclose(obj.forward(du).ravel(), G @ du, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(obj.adjoint(w), G.T @ w.ravel(), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(obj.gram(), G.T @ G, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(resp.residuals(du.reshape(K, m))[1:].ravel(),
                               resp.e_free[1:].ravel() + G @ du, rtol=1e-13, atol=1e-13)
    u = rng.uniform(0.0, 2.0, K * m)
    f, g = obj.value_grad_u(u)
    h = 1e-6
    fd = [(obj.value_grad_u(u + h * e)[0] - obj.value_grad_u(u - h * e)[0]) / (2 * h)
          for e in np.eye(K * m)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)
    assert f == pytest.approx(resp.rms(u.reshape(K, m)).mean(), rel=1e-13)


def test_floor_equals_an_independent_optimum_and_bounds_every_sequence(osc):
    model, make_plant, resp = osc
    fl = first_second_floor(resp, starts={"lo": np.zeros(resp.shape),
                                          "hi": np.full(resp.shape, 10.0)})
    # every start reaches the same optimum; the certificate (F4) brackets it tightly
    assert max(fl.starts.values()) - min(fl.starts.values()) < 1e-9 * fl.value
    assert fl.lower_bound <= fl.value and fl.gap < 1e-6 * fl.value
    assert fl.saturated.any() and not fl.saturated.all()       # the box binds, not everywhere
    # another method: SLSQP with finite differences from three starts
    f = lambda u: resp.rms(u.reshape(resp.shape)).mean()       # noqa: E731
    other = min(minimize(f, x0, method="SLSQP", bounds=[(0.0, 10.0)] * resp.H.shape[0],
                         options=dict(ftol=1e-15, maxiter=1000)).fun
                for x0 in (np.zeros(10), np.full(10, 5.0), np.full(10, 10.0)))
    assert fl.value == pytest.approx(other, rel=1e-6)
    assert fl.lower_bound <= other + 1e-15
    # the optimum's inputs driven through the plant itself give the same first-second mean
    t, rms, _ = simulate_rms(make_plant, fl.u)
    assert first_second_mean(t, rms) == pytest.approx(fl.value, rel=1e-9)
    # no feasible sequence does better: random, bang-bang and the squared-cost minimiser
    rng = np.random.default_rng(2)
    tried = [rng.uniform(0.0, 10.0, resp.shape) for _ in range(10)]
    tried += [10.0 * rng.integers(0, 2, resp.shape) for _ in range(10)]
    tried += [fl.squared["u"], np.clip(fl.u + rng.normal(0.0, 0.05, resp.shape), 0.0, 10.0)]
    for u in tried:
        t, rms, _ = simulate_rms(make_plant, u)
        assert first_second_mean(t, rms) >= fl.lower_bound - 1e-15
    # the squared objective: its own minimiser is best for mean RMS², worse for mean RMS
    assert fl.squared["value"] >= fl.value - 1e-15
    assert fl.squared["rms_sq_mean"] <= np.mean(fl.rms ** 2) * (1 + 1e-9)
