"""Tests of controllers.boxqp.BoxQP (docs/design.md section 5, eqs. 42-50): Lemke and
the active-set method against an independent solver (scipy lsq_linear BVLS on
the Cholesky form ½‖Lᵀu + L⁻¹q‖²), KKT conditions, degenerate and
ill-conditioned cases, MPC-scale Hessians, warm starts, bounds always held.
Each test runs with the compiled kernel and with the numpy path (fixture
``active_set_path``); tests/test_boxqp_kernel.py compares the two directly."""
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import lsq_linear

import controllers.boxqp as boxqp
from controllers.boxqp import BoxQP, BoxQPInputError, NotPositiveDefiniteError, QPResult, QPStatus

U_MAX = 150.0
RTOL = 1e-6                      # relative to the box scale (|u| <= 150 V)
ATOL_U = RTOL * U_MAX
METHODS = ("lemke", "active-set")


@pytest.fixture(autouse=True, params=["kernel", "numpy"])
def active_set_path(request, monkeypatch):
    """Every test runs twice: with the compiled kernel (the default when numba
    imports) and with the numpy path (what runs when numba is missing)."""
    if request.param == "numpy":
        monkeypatch.setattr(boxqp, "HAVE_KERNEL", False)
    elif not boxqp.HAVE_KERNEL:
        pytest.skip("numba not importable")
    return request.param


def reference(P, q, lo, hi):
    """Independent solution: min ½uᵀPu + qᵀu = ½‖Lᵀu + L⁻¹q‖² + c by BVLS
    (inputs with lo == hi are substituted first: lsq_linear needs lo < hi)."""
    n = q.size
    lo = np.broadcast_to(np.asarray(lo, float), (n,))
    hi = np.broadcast_to(np.asarray(hi, float), (n,))
    fx = lo == hi
    u = lo.copy()
    fr = ~fx
    if fr.any():
        Pf = P[np.ix_(fr, fr)]
        qf = q[fr] + P[np.ix_(fr, fx)] @ u[fx]
        L = np.linalg.cholesky(Pf)
        b = -sla.solve_triangular(L, qf, lower=True)
        res = lsq_linear(L.T, b, bounds=(lo[fr], hi[fr]), method="bvls", tol=1e-15,
                         lsmr_tol=None)
        assert res.status > 0
        u[fr] = res.x
    return u


def kkt_violation(P, q, lo, hi, u):
    """Largest KKT violation of u, relative to the gradient scale |P|·150 + |q|."""
    lo = np.broadcast_to(lo, u.shape)
    hi = np.broadcast_to(hi, u.shape)
    g = P @ u + q
    scale = np.abs(P).max() * U_MAX + np.abs(q).max()
    btol = 1e-9 * U_MAX
    at_lo = u <= lo + btol
    at_hi = u >= hi - btol
    viol = np.where(at_lo & at_hi, 0.0,
                    np.where(at_lo, np.maximum(-g, 0.0),
                             np.where(at_hi, np.maximum(g, 0.0), np.abs(g))))
    return float(viol.max()) / scale


def mpc_like_P(n, rng, rows=200, duplicate=False):
    """P = WᵀQ̂W + R̂ at the real scale (docs/design.md section 5): W (rows, n) smooth
    influence functions of ~1e-6 m/V (displacements) and their rates, Q̂ =
    diag(9e13, 1e8), R̂ = 0.01 I. ``duplicate`` makes two actuators identical
    (exact null space of W: smallest eigenvalue of P is R)."""
    npt = max(rows, 2 * n) // 2
    x = np.linspace(0.0, 1.0, npt)
    c = np.linspace(0.05, 0.95, n)
    G = np.exp(-((x[:, None] - c[None, :]) / 0.25) ** 2) * 1e-6 * (1 + 0.1 * rng.standard_normal(n))
    W = np.vstack([G, 0.3 * G * rng.standard_normal(n)])
    if duplicate:
        W[:, -1] = W[:, -2]
    qd = np.r_[np.full(npt, 9e13), np.full(npt, 1e8)]
    return W.T @ (qd[:, None] * W) + 0.01 * np.eye(n)


def random_spd(n, rng, cond=1e3):
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = np.logspace(0, np.log10(cond), n)
    return (Q * ev) @ Q.T


def q_for_target(P, target):
    """q whose unconstrained minimizer is ``target``."""
    return -P @ target


def assert_in_box(u, lo, hi):
    assert np.all(u >= lo) and np.all(u <= hi)


def check_solution(P, q, lo, hi, res, u_ref=None):
    assert res.status is QPStatus.SOLVED, res
    assert_in_box(res.u, lo, hi)
    assert res.active.dtype == np.int8 and res.active.shape == q.shape
    assert kkt_violation(P, q, lo, hi, res.u) < 1e-8
    if u_ref is not None:
        np.testing.assert_allclose(res.u, u_ref, rtol=0, atol=ATOL_U)


# --------------------------------------------------------------- hand-checkable
@pytest.mark.parametrize("method", METHODS)
def test_diagonal_P_is_clipping(method):
    # P diagonal: the box QP decouples and U = clip(U_unc).
    d = np.array([1.0, 2.0, 4.0, 8.0])
    target = np.array([-10.0, 50.0, 200.0, 150.0])
    qp = BoxQP(np.diag(d), 0.0, U_MAX, method=method)
    res = qp.solve(q_for_target(np.diag(d), target))
    assert res.status is QPStatus.SOLVED
    np.testing.assert_allclose(res.u, [0.0, 50.0, 150.0, 150.0], rtol=0, atol=1e-12)
    assert list(res.active[:3]) == [-1, 0, 1]


@pytest.mark.parametrize("method", METHODS)
def test_two_by_two_by_hand(method):
    # P = [[2, 1], [1, 2]], q = (-10, 0), box [0, 1]: u1 = 1 (upper), then
    # u2 minimizes u2² + u2·1 -> u2 = max(0, -1/2) = 0 (lower): u = (1, 0),
    # gradient (2 - 10, 1) = (-8, 1): signs right for (upper, lower).
    P = np.array([[2.0, 1.0], [1.0, 2.0]])
    q = np.array([-10.0, 0.0])
    res = BoxQP(P, 0.0, 1.0, method=method).solve(q)
    np.testing.assert_allclose(res.u, [1.0, 0.0], atol=1e-13)
    assert list(res.active) == [1, -1]
    assert res.status is QPStatus.SOLVED


# ---------------------------------------------------- random box QPs vs reference
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("n", [1, 2, 5, 12, 30])
def test_random_box_qps_against_reference(method, n):
    rng = np.random.default_rng(100 + n)
    for trial in range(12):
        P = random_spd(n, rng, cond=10.0 ** rng.uniform(0, 6))
        lo = rng.uniform(-50.0, 0.0, n) if trial % 2 else 0.0
        hi = rng.uniform(10.0, U_MAX, n) if trial % 3 else U_MAX
        target = rng.uniform(-200.0, 350.0, n)     # many saturated inputs
        q = q_for_target(P, target) + rng.standard_normal(n)
        res = BoxQP(P, lo, hi, method=method).solve(q)
        check_solution(P, q, lo, hi, res, reference(P, q, lo, hi))


@pytest.mark.parametrize("method", METHODS)
def test_all_free_and_all_saturated(method):
    rng = np.random.default_rng(7)
    n = 8
    P = random_spd(n, rng, cond=1e4)
    qp = BoxQP(P, 0.0, U_MAX, method=method)
    inside = rng.uniform(20.0, 130.0, n)
    res = qp.solve(q_for_target(P, inside))
    np.testing.assert_allclose(res.u, inside, rtol=1e-10)
    assert np.all(res.active == 0)
    # gradient pushing every input up hard: all at the upper bound
    res = qp.solve(-1e6 * np.abs(P).sum(axis=1))
    np.testing.assert_array_equal(res.u, U_MAX)
    assert np.all(res.active == 1)
    res = qp.solve(1e6 * np.abs(P).sum(axis=1))
    np.testing.assert_array_equal(res.u, 0.0)
    assert np.all(res.active == -1)
    assert res.status is QPStatus.SOLVED


# ------------------------------------------------------------- degenerate cases
@pytest.mark.parametrize("method", METHODS)
def test_weakly_active_constraints(method):
    # Unconstrained minimizer exactly on several bounds: multipliers are zero there.
    rng = np.random.default_rng(11)
    n = 10
    P = random_spd(n, rng, cond=1e3)
    target = rng.uniform(10.0, 140.0, n)
    target[[0, 3, 7]] = U_MAX
    target[[2, 5]] = 0.0
    q = q_for_target(P, target)
    res = BoxQP(P, 0.0, U_MAX, method=method).solve(q)
    check_solution(P, q, 0.0, U_MAX, res)
    np.testing.assert_allclose(res.u, target, rtol=0, atol=1e-9 * U_MAX)
    # a mix of weakly active and strongly active bounds
    target2 = target.copy()
    target2[[1, 4]] = [-30.0, 400.0]
    q2 = q_for_target(P, target2)
    res2 = BoxQP(P, 0.0, U_MAX, method=method).solve(q2)
    check_solution(P, q2, 0.0, U_MAX, res2, reference(P, q2, 0.0, U_MAX))


@pytest.mark.parametrize("method", METHODS)
def test_fixed_inputs_lo_equals_hi(method):
    rng = np.random.default_rng(12)
    n = 7
    P = random_spd(n, rng, cond=1e2)
    lo = np.zeros(n)
    hi = np.full(n, U_MAX)
    lo[[1, 4]] = hi[[1, 4]] = [30.0, 150.0]
    lo[6] = hi[6] = 0.0
    for k in range(5):
        q = q_for_target(P, rng.uniform(-100.0, 250.0, n))
        res = BoxQP(P, lo, hi, method=method).solve(q)
        check_solution(P, q, lo, hi, res, reference(P, q, lo, hi))
        np.testing.assert_array_equal(res.u[[1, 4, 6]], [30.0, 150.0, 0.0])


@pytest.mark.parametrize("method", METHODS)
def test_duplicated_actuator_and_ill_conditioned_P(method):
    # Two identical actuators: P has an eigenvalue R = 0.01 next to ~1e4 (cond ~1e6).
    rng = np.random.default_rng(13)
    for n, dup in [(5, True), (6, True), (30, False)]:
        P = mpc_like_P(n, rng, duplicate=dup)
        assert np.linalg.cond(P) > 1e5
        qp = BoxQP(P, 0.0, U_MAX, method=method)
        for k in range(4):
            q = q_for_target(P, rng.uniform(-150.0, 300.0, n))
            res = qp.solve(q)
            check_solution(P, q, 0.0, U_MAX, res, reference(P, q, 0.0, U_MAX))


# ------------------------------------------------------- MPC-like at the real scale
def test_mpc_like_real_scale_both_methods_agree_with_reference():
    # Agent (n = 5) and centralized (n = 30) Hessians P = WᵀQ̂W + R̂ with W ~ 1e-6
    # m/V, Qu = 9e13: entries ~1e3-1e5, R = 0.01; q from a distorted surface.
    rng = np.random.default_rng(21)
    for n in (5, 30):
        P = mpc_like_P(n, rng)
        assert 1e2 < np.abs(P).max() < 1e6
        lem = BoxQP(P, 0.0, U_MAX, method="lemke")
        act = BoxQP(P, 0.0, U_MAX, method="active-set")
        for k in range(6):
            q = q_for_target(P, rng.uniform(-200.0, 350.0, n))
            ref = reference(P, q, 0.0, U_MAX)
            r1, r2 = lem.solve(q), act.solve(q)
            check_solution(P, q, 0.0, U_MAX, r1, ref)
            check_solution(P, q, 0.0, U_MAX, r2, ref)
            assert np.count_nonzero(r2.active) >= 1


# -------------------------------------------------------- active-set == Lemke, warm
def test_active_set_equals_lemke_on_thousands_of_problems():
    # 4 sizes x 50 Hessians x 10 q = 2000 problems; every other Hessian with all
    # active-set maps precomputed (the n <= 6 default), the others without.
    rng = np.random.default_rng(31)
    count = 0
    for n in (2, 3, 5, 8):
        for k in range(50):
            P = random_spd(n, rng, cond=10.0 ** rng.uniform(0, 4))
            lem = BoxQP(P, 0.0, U_MAX, method="lemke")
            act = BoxQP(P, 0.0, U_MAX, method="active-set", precompute=k % 2 == 0)
            for _ in range(10):
                q = q_for_target(P, rng.uniform(-150.0, 300.0, n))
                r1, r2 = lem.solve(q), act.solve(q)
                assert r1.status is QPStatus.SOLVED and r2.status is QPStatus.SOLVED
                assert_in_box(r2.u, 0.0, U_MAX)
                np.testing.assert_allclose(r2.u, r1.u, rtol=0, atol=1e-8 * U_MAX)
                count += 1
            assert act.n_fallbacks == 0
    assert count == 2000


def test_a_problem_built_again_reuses_its_precomputed_maps_and_solves_the_same(monkeypatch):
    """The n <= 6 maps depend only on (P, lo, hi): a second BoxQP of the same problem in the
    process builds none and gives the same answers bit for bit; another bound builds its own."""
    monkeypatch.setattr(boxqp, "_MAPS", {})          # (nothing kept from other tests)
    rng = np.random.default_rng(43)
    P = mpc_like_P(5, rng)
    first = BoxQP(P, 0.0, U_MAX)
    again = BoxQP(P.copy(), 0.0, U_MAX)
    other = BoxQP(P, 0.0, 100.0)
    assert first.n_cache_builds == other.n_cache_builds == 3 ** 5 and again.n_cache_builds == 0
    for _ in range(20):
        q = q_for_target(P, rng.uniform(-150.0, 300.0, 5))
        a, b, c = first.solve(q), again.solve(q), other.solve(q)
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.active, b.active)
        np.testing.assert_allclose(c.u, reference(P, q, 0.0, 100.0), rtol=0, atol=1e-8 * U_MAX)


def test_warm_start_gives_the_same_answer_and_uses_the_cache():
    rng = np.random.default_rng(41)
    n = 5
    P = mpc_like_P(n, rng)
    qp = BoxQP(P, 0.0, U_MAX)
    lem = BoxQP(P, 0.0, U_MAX, method="lemke")
    target = rng.uniform(-100.0, 250.0, n)
    prev = qp.solve(q_for_target(P, target))
    one_step = 0
    for k in range(200):
        target = target + rng.standard_normal(n) * 3.0       # a slowly moving MPC problem
        q = q_for_target(P, target)
        warm = qp.solve(q, warm_start=prev)
        cold = qp.solve(q)
        ref = lem.solve(q)
        assert warm.status is QPStatus.SOLVED
        np.testing.assert_allclose(warm.u, ref.u, rtol=0, atol=1e-8 * U_MAX)
        np.testing.assert_allclose(warm.u, cold.u, rtol=0, atol=1e-9 * U_MAX)
        one_step += warm.iterations == 1
        prev = warm
    assert one_step > 100                      # most warm solves: cached set still optimal
    assert qp.n_fallbacks == 0
    # the active array of a result works as a warm start too (what the agents pass)
    q = q_for_target(P, target)
    r1 = qp.solve(q, warm_start=prev)
    r2 = qp.solve(q, warm_start=r1.active)
    assert r2.iterations == 1
    np.testing.assert_array_equal(r2.u, r1.u)
    r3 = qp.solve(q, warm_start=r1.active.copy())      # a set is found by its value
    assert r3.iterations == 1
    np.testing.assert_array_equal(r3.u, r1.u)
    # warm start given as a plain int array, and a deliberately wrong warm start
    r_arr = qp.solve(q, warm_start=np.array(prev.active, dtype=int))
    r_bad = qp.solve(q, warm_start=-np.asarray(prev.active, dtype=int))
    np.testing.assert_allclose(r_arr.u, r_bad.u, rtol=0, atol=1e-9 * U_MAX)


def test_fallback_to_lemke_is_exact_and_counted():
    rng = np.random.default_rng(51)
    n = 12
    P = mpc_like_P(n, rng)
    q = q_for_target(P, rng.uniform(-200.0, 350.0, n))
    qp = BoxQP(P, 0.0, U_MAX, max_iter=1)
    res = qp.solve(q)
    assert res.method == "lemke-fallback" and qp.n_fallbacks == 1
    check_solution(P, q, 0.0, U_MAX, res, reference(P, q, 0.0, U_MAX))


def test_bounds_hold_even_when_not_solved():
    rng = np.random.default_rng(61)
    n = 10
    P = mpc_like_P(n, rng)
    q = q_for_target(P, rng.uniform(-300.0, 450.0, n))
    res = BoxQP(P, 0.0, U_MAX, method="lemke", max_pivots=2).solve(q)
    assert res.status is QPStatus.PIVOT_LIMIT
    assert_in_box(res.u, 0.0, U_MAX)
    res = BoxQP(P, 0.0, U_MAX, max_iter=1, max_pivots=2).solve(q)
    assert res.status is QPStatus.PIVOT_LIMIT and res.method == "lemke-fallback"
    assert_in_box(res.u, 0.0, U_MAX)
    res = BoxQP(P, 0.0, U_MAX, max_iter=2, fallback=False).solve(q)
    assert res.status is QPStatus.MAX_ITER
    assert_in_box(res.u, 0.0, U_MAX)


def test_result_is_frozen_and_active_read_only():
    P = np.diag([1.0, 2.0])
    qp = BoxQP(P, 0.0, 1.0)
    res = qp.solve(np.array([-5.0, 0.5]))
    assert isinstance(res, QPResult)
    with pytest.raises(AttributeError):
        res.u = np.zeros(2)
    with pytest.raises(ValueError):
        res.active[0] = 0


# ------------------------------------------------------------------- validation
def test_input_validation():
    P = np.diag([1.0, 2.0])
    with pytest.raises(NotPositiveDefiniteError):
        BoxQP(np.diag([1.0, -1.0]), 0.0, 1.0)
    with pytest.raises(NotPositiveDefiniteError, match="symmetric"):
        BoxQP(np.array([[1.0, 0.5], [0.0, 1.0]]), 0.0, 1.0)
    with pytest.raises(BoxQPInputError, match="lo must be <= hi"):
        BoxQP(P, [0.0, 2.0], [1.0, 1.0])
    with pytest.raises(BoxQPInputError, match="shape"):
        BoxQP(P, np.zeros(3), 1.0)
    with pytest.raises(BoxQPInputError, match="square"):
        BoxQP(np.ones((2, 3)), 0.0, 1.0)
    with pytest.raises(BoxQPInputError, match="method"):
        BoxQP(P, 0.0, 1.0, method="simplex")
    with pytest.raises(BoxQPInputError, match="finite"):
        BoxQP(P, 0.0, np.inf)
    qp = BoxQP(P, 0.0, 1.0)
    with pytest.raises(BoxQPInputError, match="shape"):
        qp.solve(np.zeros(3))
    with pytest.raises(BoxQPInputError, match="finite"):
        qp.solve(np.array([np.nan, 0.0]))
    fixed0 = BoxQP(P, [1.0, 0.0], [1.0, 1.0])           # a NaN behind a fixed input
    for _ in range(3):
        with pytest.raises(BoxQPInputError, match="finite"):
            fixed0.solve(np.array([0.0, np.nan]), warm_start=fixed0.solve(np.zeros(2)))
    with pytest.raises(BoxQPInputError, match="-1, 0 or"):
        qp.solve(np.zeros(2), warm_start=np.array([2, 0]))
    # the bytes of a valid set in another dtype or shape are not that set
    with pytest.raises(BoxQPInputError, match="-1, 0 or"):
        qp.solve(np.zeros(2), warm_start=np.array([255, 0], dtype=np.uint8))
    with pytest.raises(BoxQPInputError, match="shape"):
        qp.solve(np.zeros(2), warm_start=np.array([[-1], [0]], dtype=np.int8))
    with pytest.raises(BoxQPInputError, match="finite"):
        BoxQP(P, 0.0, 1.0, method="lemke").solve(np.array([np.inf, 0.0]))
    assert issubclass(BoxQPInputError, ValueError)


def test_warm_cached_maps_stay_exact_at_large_n():
    # n = 80, cond(P) ~1e7: the cached maps' U must be refined, or multiplier
    # round-off (P times ~1e-7 V) accepts wrong active sets (0.06 V off).
    rng = np.random.default_rng(80)
    n = 80
    P = mpc_like_P(n, rng)
    warm = BoxQP(P, 0.0, U_MAX)
    direct = BoxQP(P, 0.0, U_MAX, cache_size=0)
    for _ in range(1000):                 # (the state of benchmarks/bench_solver.py's case)
        rng.uniform(-150.0, 300.0, n)
    target = rng.uniform(-150.0, 300.0, n)
    prev = None
    hits = 0
    for _ in range(60):
        target = target + 2.0 * rng.standard_normal(n)
        q = q_for_target(P, target)
        prev = warm.solve(q, warm_start=prev)
        ref = direct.solve(q)
        assert prev.status is QPStatus.SOLVED
        np.testing.assert_allclose(prev.u, ref.u, rtol=0, atol=ATOL_U)
        hits += prev.iterations == 1
    assert hits > 20
