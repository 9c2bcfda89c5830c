"""Newmark-β integration (plant/newmark.py, docs/design.md section 3, eqs. 13–18):
constants, single-DOF oscillator against the exact solution and its
convergence order, energy conservation of the paper's rule, unconditional
stability, and the dissipative rule's damping of stiff modes."""
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from plant.newmark import (
    DISSIPATIVE,
    PAPER,
    NewmarkConstants,
    NewmarkError,
    NewmarkIntegrator,
    consistent_acceleration,
    effective_stiffness,
    factorize_effective_stiffness,
    setting_by_name,
)


# ---------------------------------------------------------------- helpers
def sdof_step_exact(m, c, k, F, t):
    """Exact response of m ẍ + c ẋ + k x = F (step at t = 0, from rest), ζ < 1."""
    wn = np.sqrt(k / m)
    zeta = c / (2.0 * np.sqrt(k * m))
    wd = wn * np.sqrt(1.0 - zeta**2)
    e = np.exp(-zeta * wn * t)
    x = F / k * (1.0 - e * (np.cos(wd * t) + zeta / np.sqrt(1.0 - zeta**2) * np.sin(wd * t)))
    v = F / k * e * (wn**2 / wd) * np.sin(wd * t)
    return x, v


def sdof_step_error(setting, dt, t_end=4.0, m=2.0, c=0.4, k=50.0, F=3.0):
    """Max |x_newmark − x_exact| over [0, t_end] for the step response."""
    one = lambda val: sp.csr_matrix([[val]])
    integ = NewmarkIntegrator(one(m), one(c), one(k), dt, *setting)
    f = np.array([F])
    x, v = np.zeros(1), np.zeros(1)
    a = consistent_acceleration(one(m), one(c), one(k), f, x, v)
    steps = int(round(t_end / dt))
    xs = np.empty(steps)
    for i in range(steps):
        x, v, a = integ.step(x, v, a, f)
        xs[i] = x[0]
    t = dt * np.arange(1, steps + 1)
    x_exact, _ = sdof_step_exact(m, c, k, F, t)
    return np.max(np.abs(xs - x_exact)), F / k


def random_spd(n, rng, scale):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T + n * np.eye(n))


def stiff_chain():
    """Two-DOF system: a 1 kg mass on a 1 kN/m spring, carrying a 1e-6 kg·m²-like
    light DOF on another 1 kN/m spring. Modes ≈ 31.6 rad/s and ≈ 3.2e4 rad/s
    (period ≈ 0.2 ms: a 'rotational' mode far above any control bandwidth)."""
    M = sp.diags([1.0, 1e-6]).tocsr()
    K = sp.csr_matrix(np.array([[2e3, -1e3], [-1e3, 1e3]]))
    C = (0.5 * M + 1e-6 * K).tocsr()
    return M, C, K


def amplification_matrix(setting, omega_dt, zeta=0.0):
    """3×3 one-step map (x, ẋ, ẍ) → (x⁺, ẋ⁺, ẍ⁺) of a free SDOF with ω = 1 rad/s."""
    dt = omega_dt
    integ = NewmarkIntegrator(np.eye(1), 2 * zeta * np.eye(1), np.eye(1), dt, *setting)
    A = np.zeros((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1.0
        A[:, j] = np.concatenate(integ.step(e[:1], e[1:2], e[2:], np.zeros(1)))
    return A


# --------------------------------------------------------------- constants
def test_constants_hand_values_paper():
    c = NewmarkConstants(0.25, 0.5, 0.1)
    got = [c.c0, c.c1, c.c2, c.c3, c.c4, c.c5, c.c6, c.c7]
    np.testing.assert_allclose(got, [400.0, 20.0, 40.0, 1.0, 1.0, 0.0, 0.05, 0.05], rtol=1e-14, atol=1e-15)


def test_constants_hand_values_dissipative():
    assert DISSIPATIVE.delta == 0.6
    assert DISSIPATIVE.alpha == pytest.approx(0.3025, rel=1e-14)
    c = NewmarkConstants.from_setting(DISSIPATIVE, 0.002)
    a, d, dt = 0.3025, 0.6, 0.002
    want = [1 / (a * dt**2), d / (a * dt), 1 / (a * dt), 1 / (2 * a) - 1, d / a - 1,
            dt / 2 * (d / a - 2), dt * (1 - d), d * dt]
    got = [c.c0, c.c1, c.c2, c.c3, c.c4, c.c5, c.c6, c.c7]
    np.testing.assert_allclose(got, want, rtol=1e-12)  # c5 has a cancellation
    assert setting_by_name("paper") == PAPER
    assert setting_by_name("dissipative") == DISSIPATIVE


@pytest.mark.parametrize("kwargs", [
    dict(alpha=0.25, delta=0.5, dt=0.0),
    dict(alpha=0.25, delta=0.5, dt=-1e-3),
    dict(alpha=0.25, delta=0.5, dt=float("nan")),
    dict(alpha=0.0, delta=0.5, dt=1e-3),
    dict(alpha=0.25, delta=0.4, dt=1e-3),
])
def test_constants_reject_bad_parameters(kwargs):
    with pytest.raises(NewmarkError):
        NewmarkConstants(**kwargs)


def test_unknown_setting_name():
    with pytest.raises(NewmarkError, match="unknown Newmark setting"):
        setting_by_name("hht")


def test_effective_stiffness_and_consistent_acceleration():
    rng = np.random.default_rng(1)
    n = 6
    M, K = random_spd(n, rng, 1.0), random_spd(n, rng, 100.0)
    C = 0.1 * M + 1e-3 * K
    c = NewmarkConstants(*PAPER, 0.01)
    kbar = effective_stiffness(sp.csr_matrix(M), sp.csr_matrix(C), sp.csr_matrix(K), c)
    assert sp.issparse(kbar)
    np.testing.assert_allclose(kbar.toarray(), K + c.c0 * M + c.c1 * C, rtol=1e-14)
    f, x, v = rng.standard_normal((3, n))
    a = consistent_acceleration(M, C, K, f, x, v)
    np.testing.assert_allclose(M @ a + C @ v + K @ x, f, rtol=1e-11, atol=1e-11)


def test_integrator_rejects_inconsistent_matrices():
    with pytest.raises(NewmarkError, match="shapes differ"):
        NewmarkIntegrator(np.eye(2), np.eye(2), np.eye(3), 0.01)
    with pytest.raises(NewmarkError, match="square"):
        NewmarkIntegrator(np.ones((2, 3)), np.ones((2, 3)), np.ones((2, 3)), 0.01)
    integ = NewmarkIntegrator(np.eye(2), np.zeros((2, 2)), np.eye(2), 0.01)
    with pytest.raises(NewmarkError, match="x must have shape"):
        integ.check_state(np.zeros(3), np.zeros(2), np.zeros(2))
    with pytest.raises(NewmarkError, match="non-finite"):
        integ.check_state(np.zeros(2), np.array([0.0, np.nan]), np.zeros(2))


def test_step_is_the_design_recurrence_and_leaves_inputs_untouched():
    rng = np.random.default_rng(2)
    n = 5
    M, K = random_spd(n, rng, 1.0), random_spd(n, rng, 50.0)
    C = 0.2 * M + 1e-3 * K
    dt = 0.003
    integ = NewmarkIntegrator(M, C, K, dt, *DISSIPATIVE)
    c = integ.consts
    x, v, a, f = rng.standard_normal((4, n))
    copies = [arr.copy() for arr in (x, v, a, f)]
    x1, v1, a1 = integ.step(x, v, a, f)
    for arr, cp in zip((x, v, a, f), copies):
        np.testing.assert_array_equal(arr, cp)
    kbar = K + c.c0 * M + c.c1 * C
    fbar = f + M @ (c.c0 * x + c.c2 * v + c.c3 * a) + C @ (c.c1 * x + c.c4 * v + c.c5 * a)
    xr = np.linalg.solve(kbar, fbar)
    ar = c.c0 * (xr - x) - c.c2 * v - c.c3 * a
    vr = v + c.c6 * a + c.c7 * ar
    np.testing.assert_allclose(x1, xr, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(a1, ar, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(v1, vr, rtol=1e-10, atol=1e-12)
    # the step satisfies the equation of motion at its end
    np.testing.assert_allclose(M @ a1 + C @ v1 + K @ x1, f, rtol=1e-8, atol=1e-8)


# ------------------------------------------------------- accuracy and order
def test_sdof_step_response_matches_exact_solution_second_order():
    err1, xstatic = sdof_step_error(PAPER, 2e-3)
    err2, _ = sdof_step_error(PAPER, 1e-3)
    # period error of the average-acceleration rule ≈ (ω Δt)²/12 per radian:
    # over 20 rad at ω Δt = 0.01 that is ≈ 2e-4 rad of phase → ≈ 2e-4 of x_static
    assert err1 < 4e-4 * xstatic
    assert err2 < 1e-4 * xstatic
    assert err1 / err2 == pytest.approx(4.0, rel=0.05)


def test_dissipative_rule_is_first_order():
    # δ ≠ ½ makes the rule first order: the error halves with Δt
    err1, xstatic = sdof_step_error(DISSIPATIVE, 2e-3)
    err2, _ = sdof_step_error(DISSIPATIVE, 1e-3)
    assert err2 < 5e-3 * xstatic
    assert err1 / err2 == pytest.approx(2.0, rel=0.05)


# ------------------------------------------------- energy and stability
def test_paper_rule_conserves_energy_without_damping():
    rng = np.random.default_rng(3)
    n = 6
    M, K = random_spd(n, rng, 1.0), random_spd(n, rng, 100.0)
    C = np.zeros((n, n))
    integ = NewmarkIntegrator(M, C, K, 0.01, *PAPER)
    x, v = rng.standard_normal((2, n))
    f = np.zeros(n)
    a = consistent_acceleration(M, C, K, f, x, v)
    energy = lambda x, v: 0.5 * v @ M @ v + 0.5 * x @ K @ x
    e0 = energy(x, v)
    drift = 0.0
    for _ in range(5000):
        x, v, a = integ.step(x, v, a, f)
        drift = max(drift, abs(energy(x, v) - e0))
    assert drift < 1e-11 * e0


def test_dissipative_rule_loses_energy_without_damping():
    rng = np.random.default_rng(3)
    n = 6
    M, K = random_spd(n, rng, 1.0), random_spd(n, rng, 100.0)
    C = np.zeros((n, n))
    integ = NewmarkIntegrator(M, C, K, 0.01, *DISSIPATIVE)
    x, v = rng.standard_normal((2, n))
    f = np.zeros(n)
    a = consistent_acceleration(M, C, K, f, x, v)
    energy = lambda x, v: 0.5 * v @ M @ v + 0.5 * x @ K @ x
    e0 = energy(x, v)
    for _ in range(2000):
        x, v, a = integ.step(x, v, a, f)
    assert energy(x, v) < 0.5 * e0


@pytest.mark.parametrize("setting", [PAPER, DISSIPATIVE], ids=["paper", "dissipative"])
def test_unconditionally_stable_with_huge_step(setting):
    # ω = 2π·100 rad/s (period 10 ms), Δt = 10 s: a thousand periods per step
    m, k = 1.0, (2 * np.pi * 100.0) ** 2
    M, C, K = np.array([[m]]), np.array([[0.0]]), np.array([[k]])
    integ = NewmarkIntegrator(M, C, K, 10.0, *setting)
    x, v, a = np.array([1e-3]), np.array([0.5]), np.array([-k * 1e-3])
    e0 = 0.5 * m * v[0] ** 2 + 0.5 * k * x[0] ** 2
    energies = []
    for _ in range(300):
        x, v, a = integ.step(x, v, a, np.zeros(1))
        energies.append(0.5 * m * v[0] ** 2 + 0.5 * k * x[0] ** 2)
    energies = np.array(energies) / e0
    assert np.all(np.isfinite(energies))
    if setting == PAPER:
        np.testing.assert_allclose(energies, 1.0, rtol=1e-9)
    else:
        # bounded: a transient (the c6·ẍ term at Δt ≫ period, ≈ 8e3·e0 here),
        # then decay with ρ∞ = 0.818 per step
        assert energies.max() < 1e5
        assert energies[-1] < 1e-40


@pytest.mark.parametrize("setting", [PAPER, DISSIPATIVE], ids=["paper", "dissipative"])
@pytest.mark.parametrize("zeta", [0.0, 0.02])
def test_spectral_radius_at_most_one_for_every_step(setting, zeta):
    for omega_dt in np.logspace(-2, 5, 29):
        rho = max(abs(np.linalg.eigvals(amplification_matrix(setting, omega_dt, zeta))))
        assert rho <= 1.0 + 1e-12, (omega_dt, rho)


def test_high_frequency_spectral_radius():
    # paper: no dissipation at ω Δt → ∞; δ = 0.6, α = (δ+½)²/4: ρ∞ = (1.5 − δ)/(δ + ½) = 0.9/1.1
    rho_paper = max(abs(np.linalg.eigvals(amplification_matrix(PAPER, 1e5))))
    rho_diss = max(abs(np.linalg.eigvals(amplification_matrix(DISSIPATIVE, 1e5))))
    assert rho_paper == pytest.approx(1.0, abs=1e-9)
    assert rho_diss == pytest.approx(0.9 / 1.1, rel=1e-4)
    # and the low modes are barely touched at ω Δt = 0.1
    rho_low = max(abs(np.linalg.eigvals(amplification_matrix(DISSIPATIVE, 0.1))))
    assert 0.99 < rho_low < 1.0


def test_stiff_mode_ringing_decays_only_with_dissipative_rule():
    """After a load step, the stiff mode's velocity rings for ever with the
    paper's rule but falls by orders of magnitude in 30 steps with δ = 0.6."""
    M, C, K = stiff_chain()
    w2, phi = scipy.linalg.eigh(K.toarray(), M.toarray())  # mass-normalised modes
    phi_h = phi[:, -1]  # the stiff mode
    assert np.sqrt(w2[-1]) * 2e-3 > 50  # Δt = 2 ms is far beyond the stiff period
    f = np.array([1.0, 1e-3])  # a force on the mass and a "moment" on the light DOF
    velocities = {}
    for name, setting in (("paper", PAPER), ("dissipative", DISSIPATIVE)):
        integ = NewmarkIntegrator(M, C, K, 2e-3, *setting)
        x, v, a = np.zeros(2), np.zeros(2), np.zeros(2)  # at rest, load steps at t = 0
        history = []
        for _ in range(40):
            x, v, a = integ.step(x, v, a, f)
            history.append(abs(phi_h @ (M @ v)))
        velocities[name] = np.array(history)
    early_p, early_d = velocities["paper"][:10].max(), velocities["dissipative"][:10].max()
    assert early_p > 1e-7 and early_d > 1e-7  # the step does excite the stiff mode
    assert velocities["paper"][30:].max() > 0.5 * early_p
    assert velocities["dissipative"][30:].max() < 1e-2 * early_d


def test_factorization_uses_fast_path_for_spd_and_falls_back_otherwise():
    rng = np.random.default_rng(5)
    n = 8
    M, K = random_spd(n, rng, 1.0), random_spd(n, rng, 10.0)
    integ = NewmarkIntegrator(M, 0.01 * M, K, 0.01)
    assert integ.factorization == "mmd-diagonal"
    # symmetric, well conditioned, tiny diagonal: diagonal pivots (1e-14) blow
    # the factors up, the residual check catches it and partial pivoting solves it
    A = np.array([[1e-14, 1.0, 0.0], [1.0, 1e-14, 0.0], [0.0, 0.0, 2.0]])
    lu, method = factorize_effective_stiffness(sp.csc_matrix(A))
    assert method == "colamd-pivot"
    b = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(A @ lu.solve(b), b, rtol=1e-12, atol=1e-12)
    # SuperLU still leaves an exactly zero diagonal pivot, so a zero diagonal is no trouble
    A0 = np.array([[0.0, 1.0], [1.0, 0.0]])
    lu, _ = factorize_effective_stiffness(sp.csc_matrix(A0))
    np.testing.assert_allclose(A0 @ lu.solve(b[:2]), b[:2], rtol=1e-12, atol=1e-12)
    with pytest.raises(NewmarkError, match="singular"):
        factorize_effective_stiffness(sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 1.0]])))
