"""Tests of controllers.lcp.lemke: textbook LCPs with known solutions, degenerate
(cycling) problems, ray termination, the pivot limit, random P-matrix LCPs."""
import numpy as np
import pytest

from controllers.lcp import LCPInputError, LCPStatus, lemke

ATOL = 1e-10


def _assert_solves(M, q, res, atol=ATOL):
    assert res.status is LCPStatus.SOLVED
    assert res.z.min() >= 0.0 and res.w.min() >= 0.0
    np.testing.assert_allclose(res.w, M @ res.z + q, rtol=0, atol=atol)
    assert abs(res.z @ res.w) <= atol


def _naive_lemke(M, q, max_pivots):
    """Lemke with the lowest-index tie-break and no lexicographic rule (test-only)."""
    n = q.size
    T = np.hstack([np.eye(n), -M, -np.ones((n, 1)), q[:, None]]).astype(float)
    basis = list(range(n))

    def pivot(r, s):
        T[r] /= T[r, s]
        for i in range(n):
            if i != r:
                T[i] -= T[i, s] * T[r]
        leaving, basis[r] = basis[r], s
        return leaving

    leaving = pivot(int(np.argmin(T[:, -1])), 2 * n)
    for k in range(1, max_pivots):
        if leaving == 2 * n:
            return "solved", k
        s = leaving + n if leaving < n else leaving - n
        d = T[:, s]
        cand = np.flatnonzero(d > 1e-12)
        if cand.size == 0:
            return "ray", k
        ratios = T[cand, -1] / d[cand]
        leaving = pivot(int(cand[np.flatnonzero(ratios <= ratios.min() + 1e-12)[0]]), s)
    return "limit", max_pivots


def test_q_nonnegative_returns_zero_without_pivots():
    M = np.array([[2.0, 1.0], [1.0, 2.0]])
    q = np.array([1.0, 0.0])
    res = lemke(M, q)
    assert res.status is LCPStatus.SOLVED and res.pivots == 0
    np.testing.assert_array_equal(res.z, 0.0)
    np.testing.assert_array_equal(res.w, q)


def test_textbook_2x2():
    # M = [[2,1],[1,2]], q = (-5,-6): both z positive, z = M⁻¹(-q) = (4/3, 7/3), w = 0.
    M = np.array([[2.0, 1.0], [1.0, 2.0]])
    q = np.array([-5.0, -6.0])
    res = lemke(M, q)
    _assert_solves(M, q, res)
    np.testing.assert_allclose(res.z, [4 / 3, 7 / 3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.w, 0.0, atol=1e-12)


def test_textbook_3x3_partial_support():
    # M = I + 11ᵀ, q = (-3, 1, -1). Support {1}: z1 = 3/2, w = (0, 5/2, 1/2) >= 0
    # (support {1, 3} would need z3 = -1/3 < 0): the unique solution.
    M = np.eye(3) + np.ones((3, 3))
    q = np.array([-3.0, 1.0, -1.0])
    res = lemke(M, q)
    _assert_solves(M, q, res)
    np.testing.assert_allclose(res.z, [1.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(res.w, [0.0, 2.5, 0.5], atol=1e-12)


def test_kostreva_cycling_example_solved_by_lexicographic_rule():
    # Kostreva (1979): M = [[1,2,0],[0,1,2],[2,0,1]], q = -1 (fully degenerate).
    # Lemke with a plain lowest-index tie-break cycles; the lexicographic rule
    # reaches z = (1/3, 1/3, 1/3), w = 0.
    M = np.array([[1.0, 2.0, 0.0], [0.0, 1.0, 2.0], [2.0, 0.0, 1.0]])
    q = -np.ones(3)
    assert _naive_lemke(M, q, max_pivots=200)[0] == "limit"
    res = lemke(M, q)
    _assert_solves(M, q, res)
    np.testing.assert_allclose(res.z, 1 / 3, atol=1e-12)
    assert res.pivots <= 10


def test_degenerate_box_lcp_with_ties():
    # The box-QP LCP of eq. 47 (singular PSD M) with tied q entries: P⁻¹ =
    # [[1, .5], [.5, 1]], U_unc = (2, 2), box [0, 1]², q_lcp = (-1, -1, 2, 2).
    # By hand: U = (1, 1), gradient P(U - U_unc) = -(2/3, 2/3), so
    # z = (λ̄, λ̲) = (2/3, 2/3, 0, 0) and w = (hi - U, U - lo) = (0, 0, 1, 1).
    Pinv = np.array([[1.0, 0.5], [0.5, 1.0]])
    M = np.block([[Pinv, -Pinv], [-Pinv, Pinv]])
    q = np.array([-1.0, -1.0, 2.0, 2.0])
    res = lemke(M, q)
    _assert_solves(M, q, res)
    np.testing.assert_allclose(res.z, [2 / 3, 2 / 3, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(res.w, [0.0, 0.0, 1.0, 1.0], atol=1e-12)


def test_ray_termination_on_infeasible_lcp():
    # w = -z - 1 >= 0 has no solution with z >= 0: Lemke must report the ray.
    res = lemke(np.array([[-1.0]]), np.array([-1.0]))
    assert res.status is LCPStatus.RAY_TERMINATION
    # PSD M = [[1,-1],[-1,1]], q = (-1,-1): w1 + w2 = q1 + q2 = -2 < 0 is impossible.
    M = np.array([[1.0, -1.0], [-1.0, 1.0]])
    q = np.array([-1.0, -1.0])
    res = lemke(M, q)
    assert res.status is LCPStatus.RAY_TERMINATION
    np.testing.assert_allclose(res.w, M @ res.z + q, atol=1e-12)
    assert res.w.min() < 0.0            # the returned point is visibly not a solution


def test_pivot_limit_status():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((12, 12))
    M = A @ A.T + np.eye(12)
    q = -np.abs(rng.standard_normal(12)) - 1.0
    full = lemke(M, q)
    _assert_solves(M, q, full, atol=1e-9)
    assert full.pivots > 2
    res = lemke(M, q, max_pivots=2)
    assert res.status is LCPStatus.PIVOT_LIMIT and res.pivots == 2


@pytest.mark.parametrize("seed", range(5))
def test_random_positive_definite_and_p_matrix_lcps(seed):
    rng = np.random.default_rng(seed)
    for _ in range(40):
        n = int(rng.integers(1, 15))
        A = rng.standard_normal((n, n))
        S = rng.standard_normal((n, n))
        M = A @ A.T + 0.1 * np.eye(n) + (S - S.T)     # positive definite, non-symmetric
        q = rng.standard_normal(n) * 10.0
        res = lemke(M, q)
        _assert_solves(M, q, res, atol=1e-9 * max(1.0, np.abs(q).max()))
        # uniqueness for a P-matrix: the support system reproduces z
        sup = res.z > 1e-12
        if sup.any():
            z_sup = np.linalg.solve(M[np.ix_(sup, sup)], -q[sup])
            np.testing.assert_allclose(res.z[sup], z_sup, rtol=1e-8, atol=1e-10)


def test_input_validation():
    with pytest.raises(LCPInputError, match="shape"):
        lemke(np.eye(2), np.ones(3))
    with pytest.raises(LCPInputError, match="finite"):
        lemke(np.eye(2), np.array([np.nan, -1.0]))
    with pytest.raises(LCPInputError, match="1-D"):
        lemke(np.eye(2), np.ones((2, 1)))
