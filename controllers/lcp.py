"""The linear complementarity problem and Lemke's algorithm (docs/design.md section 5,
paper eqs. 42-50).

Holds :func:`lemke`, a dense implementation of Lemke's complementary pivoting
method with covering vector e = (1, ..., 1) and the lexicographic minimum-ratio
test (degeneracy-safe: it cannot cycle), and its result type.

The LCP(M, q): find z, w in R^N with

    w = M z + q,   w >= 0,   z >= 0,   wᵀ z = 0.

The local MPC problem of every agent is a box QP that the paper writes as such an
LCP (eq. 42-50; :mod:`controllers.boxqp` forms it). Units are those of the caller
(for the MPC: z = multipliers of the voltage bounds, w = slacks in V).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

__all__ = ["LCPStatus", "LCPResult", "LCPInputError", "lemke"]

# Relative tolerances of the pivoting (not user settings: the backend owns them).
_PIVOT_RTOL = 1e-12     # an entry of the entering column counts as > 0 above this x max|column|
_PIVOT_ATOL = 1e-14     # ... and above this x max|M| (a numerically zero column is no pivot)
_TIE_RTOL = 1e-12       # two ratios tie when they differ by less than this x scale
_CHECK_RTOL = 1e-9      # final check of w = M z + q, z >= 0, w >= 0 (relative to the data scale)


class LCPStatus(enum.Enum):
    """Outcome of :func:`lemke`.

    SOLVED: z, w solve the LCP (checked). RAY_TERMINATION: the entering column
    has no positive entry (secondary ray): for a copositive-plus M this proves
    the LCP has no solution. PIVOT_LIMIT: max_pivots reached. INACCURATE: the
    pivoting ended but the recomputed solution fails the final check by more
    than round-off (ill-conditioned data); z, w are the best available point.
    """

    SOLVED = "solved"
    RAY_TERMINATION = "ray_termination"
    PIVOT_LIMIT = "pivot_limit"
    INACCURATE = "inaccurate"


@dataclass(frozen=True)
class LCPResult:
    """Result of :func:`lemke`: z (N,), w (N,) (w = M z + q), status, number of pivots."""

    z: np.ndarray
    w: np.ndarray
    status: LCPStatus
    pivots: int


class LCPInputError(ValueError):
    """M or q of an LCP has the wrong shape or non-finite entries."""


def _validate(M, q) -> tuple[np.ndarray, np.ndarray]:
    M = np.asarray(M, dtype=float)
    q = np.asarray(q, dtype=float)
    if q.ndim != 1 or q.size == 0:
        raise LCPInputError(f"q must be a non-empty 1-D array, got shape {q.shape}")
    if M.shape != (q.size, q.size):
        raise LCPInputError(f"M must have shape ({q.size}, {q.size}) to match q, got {M.shape}")
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(q))):
        raise LCPInputError("M and q must be finite")
    return M, q


def _lexico_min_row(T: np.ndarray, rows: np.ndarray, d: np.ndarray, n: int) -> int:
    """Lexicographic tie-break of the minimum-ratio test.

    Among the tied ``rows`` (all of the same minimum ratio x_i / d_i), return the
    one whose row of B⁻¹ divided by d_i (B⁻¹ = T[:, :n], the columns of the w
    variables) is lexicographically smallest. Since B⁻¹ is non-singular the rows
    are distinct, so the choice is unique: this is the perturbation
    q + (ε, ε², ..., εⁿ) of the classic anti-cycling argument.
    """
    for j in range(n):
        if rows.size == 1:
            break
        vals = T[rows, j] / d[rows]
        vmin = vals.min()
        tol = _TIE_RTOL * max(1.0, float(np.abs(vals).max()))
        rows = rows[vals <= vmin + tol]
    return int(rows[0])


def lemke(M, q, max_pivots: int | None = None) -> LCPResult:
    """Solve LCP(M, q) by Lemke's algorithm (docs/design.md section 5, paper eqs. 42-50).

    Complementary pivoting on the tableau ``w - M z - e z0 = q`` with covering
    vector e = 1 and the lexicographic minimum-ratio test, so degenerate problems
    do not cycle. The final basis is re-solved from the original data for
    accuracy and the result is checked (z >= 0, w >= 0, w = M z + q, zᵀw = 0).

    Parameters: M (N, N), q (N,); max_pivots defaults to 50·N.
    Returns an :class:`LCPResult` with z, w (N,) and the status: SOLVED (checked),
    RAY_TERMINATION (no solution for copositive-plus M; for a general M Lemke
    may fail although a solution exists), PIVOT_LIMIT, or INACCURATE (then z is
    the last iterate and w = M z + q shows its violation). When q >= 0,
    z = 0 is returned at once with 0 pivots. z and w are never silently wrong:
    any status other than SOLVED says the point is not a verified solution.
    """
    M, q = _validate(M, q)
    n = q.size
    if max_pivots is None:
        max_pivots = 50 * n
    if q.min() >= 0.0:
        return LCPResult(np.zeros(n), q.copy(), LCPStatus.SOLVED, 0)

    # Columns: 0..n-1 w, n..2n-1 z, 2n z0, 2n+1 right-hand side.
    ncol = 2 * n + 2
    A0 = np.empty((n, 2 * n + 1))
    A0[:, :n] = np.eye(n)
    A0[:, n:2 * n] = -M
    A0[:, 2 * n] = -1.0
    T = np.empty((n, ncol))
    T[:, :2 * n + 1] = A0
    T[:, -1] = q
    basis = np.arange(n)
    z0 = 2 * n
    mscale = max(1.0, float(np.abs(M).max()))
    xscale = max(1.0, float(np.abs(q).max()))

    def pivot(r: int, s: int) -> int:
        T[r] /= T[r, s]
        col = T[:, s].copy()
        col[r] = 0.0
        T[:] -= np.outer(col, T[r])
        T[:, s] = 0.0
        T[r, s] = 1.0
        leaving = int(basis[r])
        basis[r] = s
        return leaving

    # Initial pivot: z0 enters at the level that makes all w >= 0; the leaving row
    # is the most negative q_i (ties broken lexicographically).
    qmin = q.min()
    rows = np.flatnonzero(q <= qmin + _TIE_RTOL * xscale)
    r = _lexico_min_row(T, rows, np.ones(n), n)
    leaving = pivot(r, z0)
    pivots = 1
    status = None
    while True:
        if leaving == z0:
            status = LCPStatus.SOLVED
            break
        if pivots >= max_pivots:
            status = LCPStatus.PIVOT_LIMIT
            break
        s = leaving + n if leaving < n else leaving - n   # complement of the leaving variable
        d = T[:, s]
        tol = max(_PIVOT_RTOL * float(np.abs(d).max()), _PIVOT_ATOL * mscale)
        cand = np.flatnonzero(d > tol)
        if cand.size == 0:
            status = LCPStatus.RAY_TERMINATION
            break
        x = T[cand, -1]
        ratios = x / d[cand]
        theta = ratios.min()
        ties = cand[x - theta * d[cand] <= _TIE_RTOL * xscale]
        z0_rows = ties[basis[ties] == z0]
        if z0_rows.size:
            r = int(z0_rows[0])        # z0 can leave: a solution is reached now
        else:
            r = _lexico_min_row(T, ties, d, n)
        leaving = pivot(r, s)
        pivots += 1

    x_basic = T[:, -1].copy()
    if status is LCPStatus.SOLVED:
        # Re-solve the final basis from the original data (removes the round-off
        # accumulated by the pivots), keep it if it is at least as good.
        try:
            refined = np.linalg.solve(A0[:, basis], q)
            if np.all(np.isfinite(refined)) and refined.min() >= min(0.0, x_basic.min()):
                x_basic = refined
        except np.linalg.LinAlgError:
            pass
    full = np.zeros(2 * n + 1)
    full[basis] = x_basic
    w = full[:n].copy()
    z = full[n:2 * n].copy()
    if status is LCPStatus.SOLVED:
        neg_tol = _CHECK_RTOL * xscale
        if min(z.min(), w.min()) < -neg_tol:
            status = LCPStatus.INACCURATE
        np.maximum(z, 0.0, out=z)
        np.maximum(w, 0.0, out=w)
        resid = np.abs(w - M @ z - q).max()
        if resid > _CHECK_RTOL * (xscale + mscale * max(1.0, float(z.max()))):
            status = LCPStatus.INACCURATE
    else:
        w = M @ z + q      # the current iterate is not a solution: w shows by how much
    return LCPResult(z, w, status, pivots)
