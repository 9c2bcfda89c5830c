"""Tests of controllers/estimator.py: the sampling-period model, the offset-free
steady-state Kalman filter and the truth estimator (docs/design.md section 7)."""
from __future__ import annotations

import numpy as np
import pytest

from controllers.estimator import (
    DetectabilityError,
    EstimatorError,
    OffsetFreeKalman,
    PeriodModel,
    StateEstimate,
    RiccatiError,
    TruthEstimator,
    dare_by_doubling,
    default_kalman,
    discrete_period_model,
)

PAPER = (0.25, 0.5)
DISSIPATIVE = ((0.6 + 0.5) ** 2 / 4.0, 0.6)
TS = 0.02


def mechanical(rng, n, m, k_range=(1e3, 1e7), gamma=0.5, beta=1e-4):
    """Random SPD M, K (ω from ≈ 30 to ≈ 3 000 rad/s), Rayleigh C = γM + βK, D (n, m):
    the stiff modes are heavily damped (fast), the first ones lightly (slow)."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    M = Q @ np.diag(rng.uniform(0.5, 2.0, n)) @ Q.T
    Qk, _ = np.linalg.qr(rng.standard_normal((n, n)))
    K = Qk @ np.diag(np.geomspace(*k_range, n)) @ Qk.T
    return M, gamma * M + beta * K, K, rng.standard_normal((n, m)) * 1e-2


class NewmarkPlant:
    """Independent plant: acceleration-form Newmark, `substeps` per period, input
    held over each period (load at every sub-step's end), state (x, ẋ, ẍ)."""

    def __init__(self, M, C, K, D, substeps, alpha, delta, x0, v0, u_prev):
        self.M, self.C, self.K, self.D = M, C, K, D
        self.dt = TS / substeps
        self.s, self.alpha, self.delta = substeps, alpha, delta
        self.lhs = M + delta * self.dt * C + alpha * self.dt**2 * K
        self.x, self.v = x0.copy(), v0.copy()
        self.a = np.linalg.solve(M, D @ u_prev - C @ v0 - K @ x0)

    def step(self, u):
        dt, al, de = self.dt, self.alpha, self.delta
        for _ in range(self.s):
            xp = self.x + dt * self.v + (0.5 - al) * dt * dt * self.a
            vp = self.v + (1.0 - de) * dt * self.a
            a = np.linalg.solve(self.lhs, self.D @ u - self.C @ vp - self.K @ xp)
            self.x, self.v, self.a = xp + al * dt * dt * a, vp + de * dt * a, a

    @property
    def z(self):
        return np.concatenate([self.x, self.v])


@pytest.fixture
def small():
    rng = np.random.default_rng(7)
    n, m = 6, 2
    M, C, K, D = mechanical(rng, n, m)
    obs = np.array([0, 2, 5])
    return M, C, K, D, obs


def selection(obs, n):
    Cy = np.zeros((obs.size, 2 * n))
    Cy[np.arange(obs.size), obs] = 1.0
    return Cy


# --------------------------------------------------------------------------- period model


@pytest.mark.parametrize("setting", [PAPER, DISSIPATIVE])
@pytest.mark.parametrize("substeps", [1, 7])
def test_period_model_equals_plant_integrator(small, setting, substeps):
    M, C, K, D, _ = small
    rng = np.random.default_rng(substeps)
    n, m = D.shape
    pm = discrete_period_model(M, C, K, D, TS, substeps, *setting)
    assert isinstance(pm, PeriodModel)
    assert pm.A.shape == (2 * n, 2 * n) and pm.B.shape == (n * 2, m) and pm.B_prev.shape == (2 * n, m)
    x0, v0, u_prev = rng.standard_normal(n) * 1e-4, rng.standard_normal(n) * 1e-3, rng.uniform(0, 150, m)
    plant = NewmarkPlant(M, C, K, D, substeps, *setting, x0, v0, u_prev)
    z = plant.z
    for _ in range(6):
        u = rng.uniform(0.0, 150.0, m)
        plant.step(u)
        z = pm.A @ z + pm.B @ u + pm.B_prev @ u_prev
        u_prev = u
        np.testing.assert_allclose(z, plant.z, rtol=1e-10, atol=1e-10 * np.abs(plant.z).max())


def test_period_model_static_gain(small):
    """Held input forever: z → (K⁻¹ D u, 0), i.e. (I − A)⁻¹ (B + B_prev) u."""
    M, C, K, D, _ = small
    n = M.shape[0]
    pm = discrete_period_model(M, C, K, D, TS, 4, *DISSIPATIVE)
    u = np.array([30.0, 70.0])
    z_inf = np.linalg.solve(np.eye(2 * n) - pm.A, (pm.B + pm.B_prev) @ u)
    np.testing.assert_allclose(z_inf[:n], np.linalg.solve(K, D @ u), rtol=1e-9)
    np.testing.assert_allclose(z_inf[n:], 0.0, atol=1e-9 * np.abs(z_inf[:n]).max())


@pytest.mark.parametrize("kw, match", [({"substeps": 0}, "substeps"), ({"substeps": 2.5}, "substeps"),
                                       ({"ts": -1.0}, "ts"), ({"delta": 0.3}, "delta")])
def test_period_model_rejects_bad_values(small, kw, match):
    M, C, K, D, _ = small
    args = dict(ts=TS, substeps=4, alpha=0.25, delta=0.5) | kw
    with pytest.raises(EstimatorError, match=match):
        discrete_period_model(M, C, K, D, **args)


# --------------------------------------------------------------------------- Kalman


def run_filter(kf, plant, rng, steps, offset=None, noise=0.0, noise_rng=None):
    """Closed estimation run: the agent's order per step k ≥ 1 is predict(u_{k−1}), update(y_k)."""
    obs_y = lambda: kf.Cy @ plant.z  # noqa: E731  (true outputs)
    y = obs_y() + (0.0 if offset is None else offset)
    est = kf.update(y)
    history = [(est, plant.z)]
    for _ in range(steps):
        u = rng.uniform(0.0, 150.0, kf.n_inputs)
        plant.step(u)
        kf.predict(u)
        y = obs_y() + (0.0 if offset is None else offset)
        if noise:
            y = y + noise * noise_rng.standard_normal(y.size)
        est = kf.update(y)
        history.append((est, plant.z))
    return history


def make_filter(M, C, K, D, obs, setting, substeps, threshold, q_scale=1e-6, r_scale=1e-8):
    n = M.shape[0]
    pm = discrete_period_model(M, C, K, D, TS, substeps, *setting)
    r = obs.size
    Q = np.eye(2 * n + r) * q_scale
    return OffsetFreeKalman(pm.A, pm.B, selection(obs, n), Q, np.eye(r) * r_scale,
                            B_prev=pm.B_prev, modal_threshold=threshold)


@pytest.mark.parametrize("threshold", [0.0, 0.85])
@pytest.mark.parametrize("setting", [PAPER, DISSIPATIVE])
def test_kalman_converges_to_truth_without_noise(small, setting, threshold):
    M, C, K, D, obs = small
    n, m = D.shape
    rng = np.random.default_rng(11)
    kf = make_filter(M, C, K, D, obs, setting, 5, threshold)
    if threshold:
        assert kf.n_retained < 2 * n  # the stiff, damped modes run open loop
    assert 0.0 < kf.spectral_radius < 1.0
    plant = NewmarkPlant(M, C, K, D, 5, *setting, rng.standard_normal(n) * 1e-4,
                         rng.standard_normal(n) * 1e-3, np.zeros(m))
    history = run_filter(kf, plant, rng, 300)
    est0, z0 = history[0]
    assert np.linalg.norm(est0.z - z0) > 1e-2 * np.linalg.norm(z0)  # it did start wrong
    est, z = history[-1]
    np.testing.assert_allclose(est.z, z, rtol=1e-6, atol=1e-6 * np.abs(z).max())
    np.testing.assert_allclose(est.d, 0.0, atol=1e-6 * np.abs(kf.Cy @ z).max())
    np.testing.assert_array_equal(kf.state, est.z)
    np.testing.assert_array_equal(kf.disturbance, est.d)


def test_prepared_time_update_is_the_same_update(small):
    """An agent prepares A z + B_prev u_prev between steps (controllers/node.py); the estimate
    must be bit for bit the one of an unprepared filter, and an update in between must not
    leave a stale prepared part behind."""
    M, C, K, D, obs = small
    n, m = D.shape
    rng = np.random.default_rng(5)
    plain, prepared = (make_filter(M, C, K, D, obs, PAPER, 5, 0.0) for _ in range(2))
    for k in range(30):
        y = rng.standard_normal(obs.size) * 1e-4
        u = rng.uniform(0.0, 150.0, m)
        for kf in (plain, prepared):
            kf.update(y)
        if k % 3:
            prepared.prepare()
        if k % 5 == 0:                   # prepared, then a new measurement: recomputed
            prepared.update(y)
            plain.update(y)
        for kf in (plain, prepared):
            kf.predict(u)
        np.testing.assert_array_equal(prepared.state, plain.state)
        np.testing.assert_array_equal(prepared.disturbance, plain.disturbance)


def test_prior_then_commit_is_the_predict_update_filter(small):
    """The agent's innovation form (controllers/node.py): the prior for an input, computed
    before the measurement, then `commit` with ν = y − ŷ⁻, is the filter of `predict` then
    `update` (to rounding: the sums run in another order); a prior alone changes nothing."""
    M, C, K, D, obs = small
    n, m = D.shape
    rng = np.random.default_rng(11)
    classic, split = (make_filter(M, C, K, D, obs, PAPER, 5, 0.0) for _ in range(2))
    for k in range(40):
        y = rng.standard_normal(obs.size) * 1e-4
        u = rng.uniform(0.0, 150.0, m) if k else None
        if u is not None:
            classic.predict(u)
            split.prior(rng.uniform(0.0, 150.0, m))      # anticipated another input: unused
        classic.update(y)
        prior = split.prior(u)
        nu = split.innovation(prior, y)
        np.testing.assert_allclose(nu, y - split.Cy @ prior.z - prior.d, rtol=0, atol=1e-18)
        split.commit(prior, nu)
        scale = np.abs(classic.state).max()
        np.testing.assert_allclose(split.state, classic.state, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(split.disturbance, classic.disturbance, rtol=0,
                                   atol=1e-12 * np.abs(classic.disturbance).max())
    with pytest.raises(EstimatorError, match="y"):
        split.innovation(split.prior(None), np.full(obs.size, np.nan))


def test_kalman_offset_free_with_constant_output_offset(small):
    M, C, K, D, obs = small
    n, m = D.shape
    rng = np.random.default_rng(12)
    kf = make_filter(M, C, K, D, obs, DISSIPATIVE, 5, 0.0)
    plant = NewmarkPlant(M, C, K, D, 5, *DISSIPATIVE, np.zeros(n), np.zeros(n), np.zeros(m))
    offset = np.array([3e-5, -2e-5, 5e-5])
    history = run_filter(kf, plant, rng, 300, offset=offset)
    est, z = history[-1]
    np.testing.assert_allclose(est.d, offset, rtol=1e-6)
    np.testing.assert_allclose(est.z, z, rtol=1e-6, atol=1e-6 * np.abs(z).max())
    # the offset went into d, not into the output estimate of the plant
    np.testing.assert_allclose(kf.Cy @ est.z, kf.Cy @ z, rtol=1e-6, atol=1e-6 * np.abs(offset).max())


def test_kalman_gains_and_riccati(small):
    M, C, K, D, obs = small
    kf = make_filter(M, C, K, D, obs, PAPER, 3, 0.0)
    n = M.shape[0]
    assert kf.gain.shape == (2 * n + obs.size, obs.size)
    assert np.all(np.isfinite(kf.gain)) and np.all(np.isfinite(kf.prior_cov))
    assert kf.dare_residual < 1e-8
    np.testing.assert_allclose(kf.prior_cov, kf.prior_cov.T, rtol=1e-10, atol=1e-14)
    assert np.linalg.eigvalsh(kf.prior_cov)[0] > -1e-12 * np.abs(kf.prior_cov).max()


def test_dare_by_doubling_equals_the_schur_solution():
    """Doubling and scipy's Schur method solve the same DARE on a random stabilisable problem
    with an integrator (eigenvalue 1, as the disturbance states are), and its residual is 0."""
    import scipy.linalg as sla

    rng = np.random.default_rng(7)
    n, m = 12, 4
    a = rng.standard_normal((n, n))
    a = 0.9 * a / np.abs(np.linalg.eigvals(a)).max()
    a[0, :], a[:, 0], a[0, 0] = 0.0, 0.0, 1.0                  # an integrator
    b = rng.standard_normal((n, m))
    q = rng.standard_normal((n, n)) * 1e-3
    q = q @ q.T
    r = np.diag(rng.uniform(0.5, 2.0, m)) * 1e-4
    x = dare_by_doubling(a, b, q, r)
    ref = sla.solve_discrete_are(a, b, q, r)
    np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    res = a.T @ x @ a - a.T @ x @ b @ np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a) + q - x
    assert np.linalg.norm(res) <= 1e-11 * np.linalg.norm(x)
    with pytest.raises(RiccatiError, match="did not converge in 1 doublings"):
        dare_by_doubling(a, b, q, r, max_iter=1)


def test_kalman_solves_by_doubling_and_falls_back_to_scipy(small, monkeypatch):
    """The DARE is solved by doubling (to ~1e-14, where scipy's QZ method leaves 1e-6 to 1e-8
    on the paper's filters); where doubling fails the filter takes scipy's solution: the
    same gain, and it says so in ``dare_note``."""
    import controllers.estimator as est

    M, C, K, D, obs = small
    ref = make_filter(M, C, K, D, obs, PAPER, 3, 0.0)
    assert ref.dare_note == "" and ref.dare_residual < 1e-12

    def failing(*args, **kw):
        raise est.RiccatiError("doubling for the DARE did not converge in 100 doublings")

    monkeypatch.setattr(est, "dare_by_doubling", failing)
    kf = make_filter(M, C, K, D, obs, PAPER, 3, 0.0)
    assert kf.dare_note.startswith("solved by scipy's QZ method (doubling: doubling for")
    np.testing.assert_allclose(kf.gain, ref.gain, rtol=1e-6, atol=1e-9 * np.abs(ref.gain).max())
    assert kf.dare_residual < 1e-6 and kf.spectral_radius < 1.0


def test_kalman_scalar_random_walk_by_hand():
    """A = [[0]] state (no memory), one output: the disturbance is a random walk seen in
    white noise; the steady-state gain is the scalar DARE's: P² − qP − qr = 0, L = P/(P + r)."""
    q, r = 0.3, 2.0
    kf = OffsetFreeKalman([[0.0]], [[1.0]], [[1.0]], np.diag([1.0, q]), [[r]])
    # augmented: z has no memory and variance 1 each step, d is the random walk
    # P = diag(1, p) with p = ((q + sqrt(q² + 4 q (1 + r)) / 2) the DARE of y = z + d
    p = 0.5 * (q + np.sqrt(q * q + 4.0 * q * (1.0 + r)))
    np.testing.assert_allclose(kf.prior_cov, np.diag([1.0, p]), rtol=1e-10, atol=1e-12)
    s = 1.0 + p + r
    np.testing.assert_allclose(kf.gain.ravel(), [1.0 / s, p / s], rtol=1e-10)


def test_all_modes_truncated_leaves_the_disturbance_filter():
    """modal_threshold above every |λ|: z runs open loop and only d is filtered; the
    d-only DARE p² = q (p + r) with q = r = 1 gives p = golden ratio, gain p / (p + 1)."""
    kf = OffsetFreeKalman(np.diag([0.5, 0.3]), np.ones((2, 1)), [[1.0, 0.0]], np.eye(3), [[1.0]],
                          modal_threshold=0.9)
    assert kf.n_retained == 0
    phi = 0.5 * (1.0 + np.sqrt(5.0))
    np.testing.assert_allclose(kf.gain.ravel(), [0.0, 0.0, phi / (phi + 1.0)], rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(kf.spectral_radius, 0.5, rtol=1e-12)


def test_undetectable_rigid_body_mode_is_an_error():
    """A free-free (unsupported) structure: the rigid-body mode is at λ = 1, which an
    output disturbance cannot be told apart from."""
    rng = np.random.default_rng(5)
    n = 4
    M = np.eye(n)
    L = np.diag(np.full(n, 2.0)) - np.diag(np.ones(n - 1), 1) - np.diag(np.ones(n - 1), -1)
    L[0, 0] = L[-1, -1] = 1.0  # spring chain, free at both ends: K 1 = 0
    K = 1e3 * L
    C = 1e-3 * K
    D = rng.standard_normal((n, 1))
    obs = np.array([0, 3])
    pm = discrete_period_model(M, C, K, D, TS, 2, *DISSIPATIVE)
    with pytest.raises(DetectabilityError, match="eigenvalue at 1"):
        OffsetFreeKalman(pm.A, pm.B, selection(obs, n), np.eye(2 * n + 2) * 1e-6, np.eye(2) * 1e-8,
                         B_prev=pm.B_prev)


def test_unobserved_unstable_mode_is_an_error():
    A = np.diag([1.2, 0.5])
    with pytest.raises(DetectabilityError, match="do not see"):
        OffsetFreeKalman(A, np.ones((2, 1)), [[0.0, 1.0]], np.eye(3), [[1.0]])
    # observed, it is fine
    kf = OffsetFreeKalman(A, np.ones((2, 1)), [[1.0, 1.0]], np.eye(3), [[1.0]])
    assert kf.spectral_radius < 1.0


def test_detectability_error_is_value_error():
    assert issubclass(DetectabilityError, ValueError)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"A": np.ones((3, 2))}, "A must be"),
        ({"B": np.ones((3, 1))}, "B must have"),
        ({"Cy": np.ones((1, 3))}, "Cy must be"),
        ({"process_cov": np.eye(2)}, "process_cov must have shape"),
        ({"process_cov": np.diag([1.0, -1.0, 1.0])}, "semidefinite"),
        ({"process_cov": np.triu(np.ones((3, 3)))}, "symmetric"),
        ({"meas_cov": [[0.0]]}, "positive definite"),
        ({"meas_cov": [[np.nan]]}, "non-finite"),
        ({"B_prev": np.ones((2, 2))}, "B_prev must have shape"),
        ({"modal_threshold": 1.0}, "modal_threshold"),
    ],
)
def test_kalman_rejects_bad_shapes(kw, match):
    args = dict(A=np.diag([0.9, 0.5]), B=np.ones((2, 1)), Cy=[[1.0, 1.0]], process_cov=np.eye(3),
                meas_cov=[[1.0]]) | kw
    with pytest.raises(EstimatorError, match=match):
        OffsetFreeKalman(**args)


def test_kalman_rejects_bad_measurement_and_input(small):
    M, C, K, D, obs = small
    kf = make_filter(M, C, K, D, obs, PAPER, 2, 0.0)
    with pytest.raises(EstimatorError, match="y must have shape"):
        kf.update(np.zeros(obs.size + 1))
    with pytest.raises(EstimatorError, match="non-finite"):
        kf.update(np.full(obs.size, np.nan))
    with pytest.raises(EstimatorError, match="u must have shape"):
        kf.predict(np.zeros(5))


# --------------------------------------------------------------------------- defaults


def test_default_kalman_filters_dic_noise(small):
    """σ = 1e-5 m noise, exact model: the output estimate is much better than one
    measurement, and the state estimate is close to the truth."""
    M, C, K, D, obs = small
    n, m = D.shape
    sigma = 1e-5
    kf = default_kalman(M, C, K, D, obs, TS, 5, sigma, *DISSIPATIVE)
    assert isinstance(kf, OffsetFreeKalman)
    np.testing.assert_allclose(kf.gain.shape, (2 * n + obs.size, obs.size))
    assert kf.spectral_radius < 1.0
    rng, noise_rng = np.random.default_rng(21), np.random.default_rng(22)
    plant = NewmarkPlant(M, C, K, D, 5, *DISSIPATIVE, np.zeros(n), np.zeros(n), np.zeros(m))
    history = run_filter(kf, plant, rng, 400, noise=sigma, noise_rng=noise_rng)
    err = np.array([kf.Cy @ z - (kf.Cy @ est.z + est.d) for est, z in history[100:]])
    rms_err = float(np.sqrt(np.mean(err**2)))
    assert rms_err < 0.5 * sigma


def test_default_kalman_is_the_two_gain_filter(small):
    """`default_kalman`'s defaults: the slow gain of state share 0.01 and the fast one of 0.3,
    switched at 2.5 σ² for 5 steps (the run's defaults, launcher/config.py)."""
    M, C, K, D, obs = small
    kw = (M, C, K, D, obs, TS, 5, 1e-5, *DISSIPATIVE)
    kf = default_kalman(*kw)
    for ratio, gain in ((0.01, kf.gain), (0.3, kf.fast_gain)):
        np.testing.assert_array_equal(
            gain, default_kalman(*kw, state_noise_ratio=ratio, fast_state_noise_ratio=None).gain)
    assert (kf.switch_nis, kf.switch_hold) == (2.5, 5)


def test_default_kalman_validates(small):
    M, C, K, D, obs = small
    with pytest.raises(EstimatorError, match="sigma"):
        default_kalman(M, C, K, D, obs, TS, 5, 0.0, *PAPER)
    with pytest.raises(EstimatorError, match="obs_local"):
        default_kalman(M, C, K, D, np.array([0, 17]), TS, 5, 1e-5, *PAPER)


# --------------------------------------------------------------------------- truth


def test_truth_estimator_restricts_to_retained():
    rng = np.random.default_rng(4)
    n_full = 10
    retained = np.array([7, 1, 4])
    x, v, a = (rng.standard_normal(n_full) for _ in range(3))
    est = TruthEstimator(retained, n_full, n_obs=2)
    for state in (np.concatenate([x, v]), np.concatenate([x, v, a])):
        out = est.update(np.zeros(2), true_state=state)
        assert isinstance(out, StateEstimate)
        np.testing.assert_array_equal(out.z, np.concatenate([x[retained], v[retained]]))
        np.testing.assert_array_equal(out.d, np.zeros(2))
    est.predict(np.zeros(3))
    np.testing.assert_array_equal(est.state, np.concatenate([x[retained], v[retained]]))
    with pytest.raises(EstimatorError, match="true state"):
        est.update(np.zeros(2))
    with pytest.raises(EstimatorError, match="true_state"):
        est.update(np.zeros(2), true_state=np.zeros(5))
    with pytest.raises(EstimatorError, match="retained"):
        TruthEstimator(np.array([0, 10]), n_full, 2)


def test_two_gains_switch_on_an_innovation_outside_the_noise_and_back(small):
    """`with_fast_gain`: an innovation inside the noise band is the one-gain filter's update;
    one with ‖ν‖²/tr(R) above the threshold uses L_f for it and the hold − 1 steps after, then
    L again; commit and update choose alike."""
    M, C, K, D, obs = small
    sigma = 1e-5
    slow = default_kalman(M, C, K, D, obs, TS, 5, sigma, *DISSIPATIVE, state_noise_ratio=0.01,
                          fast_state_noise_ratio=None)
    two = default_kalman(M, C, K, D, obs, TS, 5, sigma, *DISSIPATIVE, state_noise_ratio=0.01,
                         fast_state_noise_ratio=0.3, switch_nis=2.5, switch_hold=3)
    fast = default_kalman(M, C, K, D, obs, TS, 5, sigma, *DISSIPATIVE, state_noise_ratio=0.3,
                          fast_state_noise_ratio=None)
    assert slow.fast_gain is None and fast.fast_gain is None
    np.testing.assert_array_equal(two.gain, slow.gain)
    np.testing.assert_array_equal(two.fast_gain, fast.gain)
    assert not np.allclose(two.fast_gain, two.gain)
    r = obs.size
    quiet = np.full(r, sigma)                          # ‖ν‖²/tr(R) = 1
    shock = np.full(r, 3.0 * sigma)                    # = 9 > 2.5
    assert not two.uses_fast_gain(quiet) and two.uses_fast_gain(shock)
    used = []
    for nu in (quiet, shock, quiet, quiet, quiet, quiet):
        used.append(two.uses_fast_gain(nu))
        before = two.snapshot()
        prior = two.prior(None)
        two.commit(prior, nu)
        L = two.fast_gain if used[-1] else two.gain
        np.testing.assert_allclose(two.snapshot()[:L.shape[0]] - before[:L.shape[0]], L @ nu,
                                   rtol=1e-12, atol=1e-30)
    assert used == [False, True, True, True, False, False]        # hold 3: this step and 2
    # update() (the predict/update path) switches the same way
    one = two.fresh()
    assert not one.uses_fast_gain(quiet)
    one.update(one.Cy @ one.state + one.disturbance + shock)
    assert one.uses_fast_gain(quiet)
    # the steps of L_f left travel with the state: a filter that loads the snapshot taken in a
    # hold switches as the one it came from (a rejoining agent's cost stays the others')
    src = two.fresh()
    src.commit(src.prior(None), shock)
    snap = src.snapshot()
    assert snap.shape == (src.n_state + r + src.n_inputs + 1,) and snap[-1] == 2
    dst = two.fresh()
    assert not dst.uses_fast_gain(quiet)
    dst.load(snap)
    assert dst.uses_fast_gain(quiet) and np.array_equal(dst.snapshot(), snap)
    for bad in (0.5, 3.0, -1.0):                       # hold 3: 0, 1 or 2 steps left
        with pytest.raises(EstimatorError, match="fast-gain steps"):
            two.fresh().load(np.r_[snap[:-1], bad])
    with pytest.raises(EstimatorError, match="fast-gain steps"):
        slow.fresh().load(np.r_[slow.snapshot()[:-1], 1.0])   # one gain: h = 0 only
    with pytest.raises(EstimatorError, match="switch_hold"):
        slow.fresh().with_fast_gain(fast.gain, 2.5, 0)
    with pytest.raises(EstimatorError, match="fast_gain"):
        slow.fresh().with_fast_gain(fast.gain[:, :-1], 2.5, 3)
