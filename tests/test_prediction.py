"""Tests of controllers/prediction.py: the explicit Newmark maps, the input
schedule and the prediction matrices (docs/design.md sections 3 and 5)."""
from __future__ import annotations

import numpy as np
import pytest

from controllers.prediction import (
    Prediction,
    PredictionError,
    consistent_step_map,
    initial_state_map,
    input_schedule,
    newmark_one_step_map,
    prediction_matrices,
)

PAPER = (0.25, 0.5)
DISSIPATIVE = ((0.6 + 0.5) ** 2 / 4.0, 0.6)


def random_mechanical(rng, n, m, damping=(0.5, 2e-4)):
    """SPD M, K with a spread of frequencies (≈ 5–60 Hz), Rayleigh C, random D."""
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    M = Q @ np.diag(rng.uniform(0.5, 2.0, n)) @ Q.T
    Qk, _ = np.linalg.qr(rng.standard_normal((n, n)))
    K = Qk @ np.diag(rng.uniform(1e3, 1e5, n)) @ Qk.T
    C = damping[0] * M + damping[1] * K
    D = rng.standard_normal((n, m)) * 1e-2
    return M, C, K, D


def newmark_acceleration_form(M, C, K, D, x, v, a, inputs, dt, alpha, delta):
    """Independent textbook Newmark loop (acceleration form, no Φ):
    (M + δΔt C + αΔt² K) ẍ⁺ = D u − C (ẋ + (1−δ)Δt ẍ) − K (x + Δt ẋ + (½−α)Δt² ẍ),
    x⁺ = x + Δt ẋ + Δt² ((½−α) ẍ + α ẍ⁺), ẋ⁺ = ẋ + Δt ((1−δ) ẍ + δ ẍ⁺).
    Returns the list of (x, ẋ) after each input of ``inputs``."""
    lhs = M + delta * dt * C + alpha * dt * dt * K
    out = []
    for u in inputs:
        x_pred = x + dt * v + (0.5 - alpha) * dt * dt * a
        v_pred = v + (1.0 - delta) * dt * a
        a_new = np.linalg.solve(lhs, D @ u - C @ v_pred - K @ x_pred)
        x = x_pred + alpha * dt * dt * a_new
        v = v_pred + delta * dt * a_new
        a = a_new
        out.append((x.copy(), v.copy()))
    return out


@pytest.fixture
def system():
    rng = np.random.default_rng(20240611)
    n, m = 8, 3
    M, C, K, D = random_mechanical(rng, n, m)
    obs = np.array([1, 4, 6, 7])
    return M, C, K, D, obs


# --------------------------------------------------------------------------- one-step maps


def test_single_dof_one_step_map_by_hand():
    # m ẍ + c ẋ + k x = d u; α = ¼, δ = ½, Δt = 0.1: K̄ = k + 400 m + 20 c
    m_, c_, k_, d_, dt = 2.0, 0.3, 50.0, 1.5, 0.1
    Phi, Gamma = newmark_one_step_map([[m_]], [[c_]], [[k_]], [[d_]], dt)
    c0, c1, c2, c3, c4, c5, c6, c7 = 400.0, 20.0, 40.0, 1.0, 1.0, 0.0, 0.05, 0.05
    kbar = k_ + c0 * m_ + c1 * c_
    row_x = np.array([c0 * m_ + c1 * c_, c2 * m_ + c4 * c_, c3 * m_ + c5 * c_]) / kbar
    row_a = c0 * row_x - np.array([c0, c2, c3])
    row_v = np.array([0.0, 1.0, c6]) + c7 * row_a
    np.testing.assert_allclose(Phi, np.vstack([row_x, row_v, row_a]), rtol=1e-14, atol=1e-14)
    gx = d_ / kbar
    np.testing.assert_allclose(Gamma.ravel(), [gx, c7 * c0 * gx, c0 * gx], rtol=1e-14)


def test_initial_state_map_is_equilibrium(system):
    M, C, K, D, _ = system
    rng = np.random.default_rng(1)
    n = M.shape[0]
    z, u0 = rng.standard_normal(2 * n), rng.standard_normal(D.shape[1])
    g1, g2 = initial_state_map(M, C, K, D)
    assert g1.shape == (3 * n, 2 * n) and g2.shape == (3 * n, D.shape[1])
    v0 = g1 @ z + g2 @ u0
    np.testing.assert_array_equal(v0[: 2 * n], z)
    resid = M @ v0[2 * n :] + C @ z[n:] + K @ z[:n] - D @ u0
    assert np.linalg.norm(resid) <= 1e-12 * np.linalg.norm(K @ z[:n])


@pytest.mark.parametrize("setting", [PAPER, DISSIPATIVE])
def test_one_step_map_equals_acceleration_form(system, setting):
    M, C, K, D, _ = system
    alpha, delta = setting
    rng = np.random.default_rng(2)
    n, m = D.shape
    dt = 3e-3
    Phi, Gamma = newmark_one_step_map(M, C, K, D, dt, alpha, delta)
    # an arbitrary (not equilibrium) start: Φ must handle any v
    x, v, a = (rng.standard_normal(n) for _ in range(3))
    u = rng.standard_normal(m)
    (x1, v1), = newmark_acceleration_form(M, C, K, D, x, v, a, [u], dt, alpha, delta)
    v_next = Phi @ np.concatenate([x, v, a]) + Gamma @ u
    np.testing.assert_allclose(v_next[:n], x1, rtol=1e-10, atol=1e-12 * np.abs(x1).max())
    np.testing.assert_allclose(v_next[n : 2 * n], v1, rtol=1e-10, atol=1e-12 * np.abs(v1).max())


@pytest.mark.parametrize("setting", [PAPER, DISSIPATIVE])
def test_every_step_ends_in_equilibrium(system, setting):
    """The fact behind consistent_step_map: M ẍ_q + C ẋ_q + K x_q = D u_q after any step."""
    M, C, K, D, _ = system
    rng = np.random.default_rng(3)
    n, m = D.shape
    Phi, Gamma = newmark_one_step_map(M, C, K, D, 5e-3, *setting)
    v = rng.standard_normal(3 * n)
    u = rng.standard_normal(m)
    v1 = Phi @ v + Gamma @ u
    resid = M @ v1[2 * n :] + C @ v1[n : 2 * n] + K @ v1[:n] - D @ u
    assert np.linalg.norm(resid) <= 1e-10 * np.linalg.norm(K @ v1[:n])


def test_trapezoidal_rule_input_maps_coincide(system):
    M, C, K, D, _ = system
    _, th0, th1 = consistent_step_map(M, C, K, D, 4e-3, *PAPER)
    np.testing.assert_allclose(th0, th1, rtol=1e-10, atol=1e-12 * np.abs(th1).max())
    _, th0d, th1d = consistent_step_map(M, C, K, D, 4e-3, *DISSIPATIVE)
    assert np.abs(th0d - th1d).max() > 1e-3 * np.abs(th1d).max()


# --------------------------------------------------------------------------- input schedule


def test_schedule_one_block_default():
    E = input_schedule(10, 0.016, 0.02, 1)
    np.testing.assert_array_equal(E, np.ones((11, 1)))


def test_schedule_blocks_midpoint_rule():
    # T = 0.16 s = 8 periods, 3 blocks → L = 3: periods [0,3) [3,6) [6,8)
    E = input_schedule(10, 0.016, 0.02, 3)
    # midpoints (q − ½)·16 ms = 8, 24, ..., 152 ms; block edges at 60 and 120 ms
    # (q = 8's midpoint 120 ms is on the edge: earlier block)
    expect = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    assert E.shape == (11, 3)
    np.testing.assert_array_equal(E.argmax(axis=1), expect)
    np.testing.assert_array_equal(E.sum(axis=1), np.ones(11))
    assert set(np.unique(E)) == {0.0, 1.0}


def test_schedule_fine_points_exact_within_periods():
    # η = 2 ms divides Ts: every step lies inside one period; 8 blocks of one period
    E = input_schedule(80, 0.002, 0.02, 8)
    expect = np.concatenate([[0], np.repeat(np.arange(8), 10)])
    np.testing.assert_array_equal(E.argmax(axis=1), expect)


def test_schedule_midpoint_on_block_edge_goes_to_earlier_block():
    # η = 2 Ts, blocks of L = 3 periods (T = 12 periods, 4 blocks): midpoints at 1, 3, 5, 7,
    # 9, 11 periods; 3 and 9 lie on block edges and go to the earlier block (ZOH (a, b])
    E = input_schedule(6, 0.04, 0.02, 4)
    np.testing.assert_array_equal(E.argmax(axis=1), [0, 0, 0, 1, 2, 2, 3])


def test_schedule_unused_block_is_an_error():
    # T = 0.06 s = 3 periods, 3 blocks of one period; midpoints 15 ms (block 0) and 45 ms
    # (block 2): block 1 would not enter the prediction
    with pytest.raises(PredictionError, match="drive no prediction point"):
        input_schedule(2, 0.03, 0.02, 3)
    # 2 blocks of 2 periods with η = 2 Ts: midpoints in block 0 and block 1
    np.testing.assert_array_equal(input_schedule(2, 0.04, 0.02, 2).argmax(axis=1), [0, 0, 1])


def test_schedule_free_moves_is_identity():
    np.testing.assert_array_equal(input_schedule(10, 0.002, 0.02, 1, moves="free"), np.eye(11))


@pytest.mark.parametrize(
    "args, kwargs, match",
    [
        ((10, 0.015, 0.02, 1), {}, "whole number"),
        ((10, 0.016, 0.02, 9), {}, "exceeds"),
        ((10, 0.016, 0.02, 5), {}, "last block empty"),
        ((0, 0.016, 0.02, 1), {}, "n_points"),
        ((10, -0.016, 0.02, 1), {}, "eta"),
        ((10, 0.016, 0.0, 1), {}, "ts"),
        ((10, 0.016, 0.02, 0), {}, "n_blocks"),
        ((10, 0.016, 0.02, 1.5), {}, "n_blocks"),
        ((10, 0.016, 0.02, 1), {"moves": "chunks"}, "moves"),
        ((10, float("nan"), 0.02, 1), {}, "eta"),
    ],
)
def test_schedule_rejects_bad_values(args, kwargs, match):
    with pytest.raises(PredictionError, match=match):
        input_schedule(*args, **kwargs)


def test_prediction_error_is_value_error():
    assert issubclass(PredictionError, ValueError)


# --------------------------------------------------------------------------- prediction matrices


def loop_with_phi(M, C, K, D, obs, eta, n_points, z, inputs, alpha, delta):
    """Y by stepping v_q = Φ v_{q−1} + Γ u_q from v_0 = g1 z + g2 u_0."""
    n = M.shape[0]
    Phi, Gamma = newmark_one_step_map(M, C, K, D, eta, alpha, delta)
    g1, g2 = initial_state_map(M, C, K, D)
    v = g1 @ z + g2 @ inputs[0]
    Y = []
    for q in range(1, n_points + 1):
        v = Phi @ v + Gamma @ inputs[q]
        Y.append(np.concatenate([v[obs], v[n + obs]]))
    return np.concatenate(Y)


def loop_independent(M, C, K, D, obs, eta, z, inputs, alpha, delta):
    """Y by the acceleration-form Newmark loop started in equilibrium with u_0."""
    n = M.shape[0]
    x, v = z[:n], z[n:]
    a = np.linalg.solve(M, D @ inputs[0] - C @ v - K @ x)
    steps = newmark_acceleration_form(M, C, K, D, x, v, a, inputs[1:], eta, alpha, delta)
    return np.concatenate([np.concatenate([xq[obs], vq[obs]]) for xq, vq in steps])


def assert_close(a, b, rtol=1e-10):
    """Entrywise rtol, with an absolute floor rtol·max|b| for entries near zero."""
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * np.abs(b).max())


@pytest.mark.parametrize("setting", [PAPER, DISSIPATIVE])
@pytest.mark.parametrize("points, eta, ts, blocks", [(10, 0.016, 0.02, 1), (10, 0.016, 0.02, 3),
                                                     (16, 0.005, 0.02, 4), (8, 0.02, 0.02, 8)])
def test_prediction_equals_newmark_stepping(system, setting, points, eta, ts, blocks):
    M, C, K, D, obs = system
    n, m = D.shape
    rng = np.random.default_rng(points * 100 + blocks)
    E = input_schedule(points, eta, ts, blocks)
    pred = prediction_matrices(M, C, K, D, obs, eta, points, E, *setting)
    assert isinstance(pred, Prediction)
    assert pred.H.shape == (points * 2 * obs.size, 2 * n)
    assert pred.W.shape == (points * 2 * obs.size, m * blocks)
    for _ in range(3):
        z = rng.standard_normal(2 * n) * 1e-4
        U = rng.uniform(0.0, 150.0, (m, blocks))
        inputs = (E @ U.T)  # (N+1, m): u_q
        Y = pred.H @ z + pred.W @ U.ravel()
        assert_close(Y, loop_with_phi(M, C, K, D, obs, eta, points, z, inputs, *setting))
        assert_close(Y, loop_independent(M, C, K, D, obs, eta, z, inputs, *setting))
        assert_close(pred.outputs(z, U).ravel(), Y, rtol=1e-14)


def test_prediction_column_order_is_c_order(system):
    """Column j·n_moves + b of W is input j, block b."""
    M, C, K, D, obs = system
    m, nb = D.shape[1], 3
    E = input_schedule(10, 0.016, 0.02, nb)
    pred = prediction_matrices(M, C, K, D, obs, 0.016, 10, E)
    z = np.zeros(2 * M.shape[0])
    for j in range(m):
        for b in range(nb):
            U = np.zeros((m, nb))
            U[j, b] = 1.0
            inputs = E @ U.T
            assert_close(pred.W[:, j * nb + b], loop_independent(M, C, K, D, obs, 0.016, z, inputs, *PAPER))


def test_prediction_state_only_and_zero_input(system):
    """H alone is the free response; W alone the forced response from rest."""
    M, C, K, D, obs = system
    n, m = D.shape
    rng = np.random.default_rng(9)
    E = input_schedule(6, 0.02, 0.02, 2)
    pred = prediction_matrices(M, C, K, D, obs, 0.02, 6, E, *DISSIPATIVE)
    z = rng.standard_normal(2 * n)
    assert_close(pred.H @ z, loop_independent(M, C, K, D, obs, 0.02, z, np.zeros((7, m)), *DISSIPATIVE))


def test_prediction_offset_adds_disturbance_to_displacements(system):
    M, C, K, D, obs = system
    rng = np.random.default_rng(10)
    n, m = D.shape
    pred = prediction_matrices(M, C, K, D, obs, 0.016, 10, input_schedule(10, 0.016, 0.02, 2))
    z, U, d = rng.standard_normal(2 * n), rng.standard_normal((m, 2)), rng.standard_normal(obs.size)
    diff = pred.outputs(z, U, d) - pred.outputs(z, U)
    np.testing.assert_allclose(diff[:, 0, :], np.tile(d, (10, 1)), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(diff[:, 1, :], 0.0)
    with pytest.raises(PredictionError, match="d must have shape"):
        pred.offset(np.zeros(obs.size + 1))


def test_free_moves_null_space_is_alternating_inputs(system):
    """docs/design.md section 5: with α = ¼, δ = ½ the outputs depend only on u_{q−1} + u_q,
    so W (moves="free") has exactly the m-dimensional null space of alternating moves."""
    M, C, K, D, obs = system
    n, m = D.shape
    N = 10
    E = input_schedule(N, 0.002, 0.02, 1, moves="free")
    pred = prediction_matrices(M, C, K, D, obs, 0.002, N, E, *PAPER)
    assert pred.W.shape == (N * 2 * obs.size, m * (N + 1))
    alt = (-1.0) ** np.arange(N + 1)
    null = np.zeros((m * (N + 1), m))
    for j in range(m):
        null[j * (N + 1) : (j + 1) * (N + 1), j] = alt  # input j alternates, C order
    scale = np.linalg.norm(pred.W, 2)
    assert np.linalg.norm(pred.W @ null, 2) <= 1e-10 * scale
    # exactly that null space: rank m·N, and the next singular value is far from zero
    sv = np.linalg.svd(pred.W, compute_uv=False)
    assert sv.size == m * (N + 1)
    assert sv[m * N - 1] > 1e-6 * sv[0]
    np.testing.assert_array_less(sv[m * N :], 1e-10 * sv[0])
    # alternating 0/150 V looks like a constant 75 V to the prediction
    U_alt = np.tile(np.where(np.arange(N + 1) % 2 == 0, 0.0, 150.0), (m, 1))
    U_const = np.full((m, N + 1), 75.0)
    assert_close(pred.W @ U_alt.ravel(), pred.W @ U_const.ravel())
    # the dissipative rule has no such null space
    pred_d = prediction_matrices(M, C, K, D, obs, 0.002, N, E, *DISSIPATIVE)
    assert np.linalg.norm(pred_d.W @ null, 2) > 1e-4 * np.linalg.norm(pred_d.W, 2)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a: {**a, "C": a["C"][:-1]}, "C must have the shape"),
        (lambda a: {**a, "D": a["D"][:-1]}, "D must be"),
        (lambda a: {**a, "obs_local": np.array([0, 99])}, "obs_local indices"),
        (lambda a: {**a, "obs_local": np.array([1, 1])}, "repeated"),
        (lambda a: {**a, "obs_local": np.array([0.5])}, "integer"),
        (lambda a: {**a, "E": np.ones((5, 1))}, "E must be"),
        (lambda a: {**a, "eta": 0.0}, "eta"),
        (lambda a: {**a, "n_points": 0}, "n_points"),
        (lambda a: {**a, "alpha": -1.0}, "alpha"),
        (lambda a: {**a, "delta": 0.4}, "delta"),
        (lambda a: {**a, "K": np.full_like(a["K"], np.nan)}, "non-finite"),
        (lambda a: {**a, "M": np.zeros_like(a["M"]), "K": np.zeros_like(a["K"]),
                    "C": np.zeros_like(a["C"])}, "singular"),
    ],
)
def test_prediction_rejects_bad_input(system, change, match):
    M, C, K, D, obs = system
    args = dict(M=M, C=C, K=K, D=D, obs_local=obs, eta=0.016, n_points=10,
                E=input_schedule(10, 0.016, 0.02, 1))
    with pytest.raises(PredictionError, match=match):
        prediction_matrices(**change(args))
