"""Small dense QPs whose Hessian changes at every call (docs/design.md sections 2 and 6).

The coordinator's subspace rule solves one of these per cooperative iteration, over the
coefficients x (n,) of n ≤ a few dozen directions, with H (n, n) PSD and b (n,) in the
cooperative cost's units:

- `box_qp`: min_x bᵀx + ½ xᵀHx subject to lo ≤ x ≤ hi (per-coordinate bounds);
- `coefficient_qp`: min_x bᵀx + ½ xᵀHx subject to lo ≤ U + Aᵀx ≤ hi (the box of U [V] along
  the directions A (n, N)), numba-compiled.

Both are primal active-set methods with no set-up: H is new at every call, unlike the agents'
`controllers.boxqp.BoxQP`, whose P is fixed offline and factorised once. Pure numpy/numba:
imports nothing of ours.
"""
from __future__ import annotations

import numba
import numpy as np

__all__ = ["box_qp", "coefficient_qp"]


def coefficient_qp(H: np.ndarray, b: np.ndarray, A: np.ndarray, U: np.ndarray, lo: float,
                   hi: float, x0: np.ndarray, max_iter: int = 60) -> np.ndarray:
    """min_x bᵀx + ½ xᵀHx subject to lo ≤ U + Aᵀx ≤ hi, from a feasible x0 (n small, A (n, N)).

    The primal active-set method on the coordinates of U that the directions move: solve the
    KKT system of the active constraints for the step and their multipliers, step to the first
    blocking constraint, drop the active constraint with the most negative multiplier. Each step
    keeps x feasible and does not raise the objective; ``max_iter`` bounds degenerate cycling
    (the last iterate is kept). Compiled by numba (`_coefficient_qp_kernel`): the coordinator
    runs it once per iteration on its critical path.
    """
    return _coefficient_qp_kernel(np.ascontiguousarray(H, dtype=float),
                                  np.ascontiguousarray(b, dtype=float),
                                  np.ascontiguousarray(A, dtype=float),
                                  np.ascontiguousarray(U, dtype=float), float(lo), float(hi),
                                  np.array(x0, dtype=float), int(max_iter))


@numba.njit(cache=True)
def _coefficient_qp_kernel(H, b, A, U_all, lo, hi, x, max_iter):
    """`coefficient_qp` on the coordinates of U that A moves, with H + 1e-12 (tr H / n) I."""
    n = b.size
    moved = np.zeros(U_all.size, dtype=np.bool_)
    for r in range(n):
        for c in range(U_all.size):
            if A[r, c] != 0.0:
                moved[c] = True
    cols = np.flatnonzero(moved)
    A_t = np.ascontiguousarray(A[:, cols].T)
    U = U_all[cols]
    H = H.copy()
    ridge = 1e-12 * max(np.trace(H) / n, 1e-300)
    for i in range(n):
        H[i, i] += ridge
    n, N = b.size, U.size
    work = np.empty(n + N, dtype=np.int64)       # active coordinates
    sign = np.empty(n + N)                       # +1 at the upper bound, −1 at the lower
    k = 0
    slack_tol = 1e-9 * max(hi - lo, 1.0)
    for _ in range(max_iter):
        grad = H @ x + b
        K = np.zeros((n + k, n + k))
        K[:n, :n] = H
        for r in range(k):
            for c in range(n):
                K[n + r, c] = sign[r] * A_t[work[r], c]
                K[c, n + r] = K[n + r, c]
        rhs = np.zeros(n + k)
        rhs[:n] = -grad
        sol = np.linalg.solve(K, rhs)   # nonsingular: H > 0, active rows independent
        p, lam = sol[:n], sol[n:]
        dv = A_t @ p
        if np.abs(dv).max() <= slack_tol:
            if k == 0:
                return x
            j = int(np.argmin(lam))              # λ_j < 0: leaving bound j lowers the objective
            if lam[j] >= -1e-12 * max(np.abs(grad).max(), 1e-300):
                return x
            for r in range(j, k - 1):
                work[r], sign[r] = work[r + 1], sign[r + 1]
            k -= 1
            continue
        v = U + A_t @ x
        t_min, j = np.inf, -1
        for c in range(N):
            if dv[c] > slack_tol:
                t = (hi - v[c]) / dv[c]
            elif dv[c] < -slack_tol:
                t = (lo - v[c]) / dv[c]
            else:
                continue
            active = False
            for r in range(k):
                if work[r] == c:
                    active = True
                    break
            if not active and t < t_min:
                t_min, j = t, c
        if t_min >= 1.0:
            x = x + p
            continue
        x = x + max(t_min, 0.0) * p
        work[k], sign[k] = j, (1.0 if dv[j] > 0 else -1.0)
        k += 1
    return x


def box_qp(H: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray,
           max_iter: int | None = None) -> np.ndarray:
    """min_x bᵀx + ½ xᵀHx, lo ≤ x ≤ hi, for a small PSD H (n ≤ a few dozen; lo ≤ 0 ≤ hi).

    The primal active-set method from x = 0 (feasible): solve on the free set with the others
    at their bounds, step to the first blocking bound, free the bound with the most wrong-signed
    multiplier; every step lowers the objective, so it ends at the exact solution in finitely
    many steps. A ridge of 1e-12·mean(diag H) keeps a semidefinite H (parallel directions)
    solvable.
    """
    n = b.size
    scale = max(float(np.trace(H)) / max(n, 1), 1e-300)
    H = H + 1e-12 * scale * np.eye(n)
    x = np.zeros(n)
    fixed = np.zeros(n, dtype=bool)
    tol = 1e-12 * max(np.abs(b).max(initial=0.0), scale)
    for _ in range(max_iter or 10 * n + 10):
        F = ~fixed
        target = x.copy()
        if F.any():
            rhs = -(b[F] + H[np.ix_(F, fixed)] @ x[fixed])
            target[F] = np.linalg.solve(H[np.ix_(F, F)], rhs)
        p = target - x
        with np.errstate(all="ignore"):
            t = np.where(p > 0, (hi - x) / p, np.where(p < 0, (lo - x) / p, np.inf))
        t_min = float(t.min(initial=np.inf))
        if t_min >= 1.0:
            x = target
            grad = H @ x + b
            wrong = np.where(fixed & (x <= lo), -grad, 0.0) + np.where(fixed & (x >= hi), grad, 0.0)
            j = int(np.argmax(wrong))
            if wrong[j] <= tol:
                return np.clip(x, lo, hi)
            fixed[j] = False
        else:
            x = np.clip(x + t_min * p, lo, hi)
            block = np.flatnonzero(t <= t_min * (1 + 1e-12))
            fixed[block] = True
            x[block] = np.where(p[block] > 0, hi[block], lo[block])
    return np.clip(x, lo, hi)
