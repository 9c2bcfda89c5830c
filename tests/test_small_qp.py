"""The small dense QPs of numerics/small_qp.py: `box_qp` agrees with the agents' `BoxQP` (an
independent method on the same problems), `coefficient_qp` meets the optimality conditions."""
import numpy as np

from controllers.boxqp import BoxQP
from numerics.small_qp import box_qp, coefficient_qp

LO, HI = 0.0, 150.0


def test_box_qp_matches_the_reference_solver():
    rng = np.random.default_rng(6)
    for n in (1, 3, 6, 12):
        A = rng.normal(size=(n, n))
        H = A @ A.T + 0.1 * np.eye(n)
        b = rng.normal(size=n) * 10
        lo, hi = -rng.uniform(0, 2, n), rng.uniform(0.5, 3, n)
        x = box_qp(H, b, lo, hi)
        ref = BoxQP(H, lo, hi).solve(b).u
        np.testing.assert_allclose(x, ref, atol=1e-9)


def test_coefficient_qp_is_feasible_and_optimal():
    """Against a fine check of the KKT conditions: no feasible direction lowers the objective."""
    rng = np.random.default_rng(8)
    n, N = 4, 40
    A = rng.normal(size=(n, N))
    U = rng.uniform(10, 140, N)
    M = rng.normal(size=(n, n))
    H, b = M @ M.T + np.eye(n), rng.normal(size=n) * 50
    x = coefficient_qp(H, b, A, U, LO, HI, np.zeros(n))
    v = U + A.T @ x
    assert v.min() >= LO - 1e-9 and v.max() <= HI + 1e-9
    obj = lambda y: b @ y + 0.5 * y @ H @ y
    for _ in range(2000):                     # random feasible points are never better
        y = x + rng.normal(size=n) * rng.choice([1e-3, 1e-1, 1.0])
        w = U + A.T @ y
        if w.min() >= LO and w.max() <= HI:
            assert obj(y) >= obj(x) - 1e-9
