"""The coarse correction of the cooperative iteration: projected Newton on the free moves
(Bertsekas 1982; docs/design.md section 6).

For the shared cost Φ(U) = ½ Uᵀ G U + fᵀ U + c over the moves U (N,) in the box
lo ≤ U ≤ hi, with g = ∇Φ(U) known, a round of the method

1. frees the movable moves that are not at a bound with the gradient pushing them out of the
   box: F = {j movable: lo < U_j < hi, or U_j = lo and g_j < 0, or U_j = hi and g_j > 0};
2. takes the Newton direction on F, d_F = −G_FF⁻¹ g_F, and holds at its bound every move of F
   at a bound whose d points out of the box (the bordered system below), until none does;
3. goes to the first minimiser of Φ along the projected path U(α) = P(U + α d), α ≥ 0
   (P the projection on the box, `path_minimum`: exact, a quadratic between breakpoints).

Φ falls in every round that moves (the path starts downhill: g_Fᵀ d_F < 0, and the path's
first segment is d on the moves that can move) and U stays in the box. Moves that enter or
leave the bounds change F at once, many per round: the active set is found in a handful of
rounds where a ratio test, one bound a round, needs hundreds. Pure numpy/scipy: imports nothing
of ours.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg as sla

__all__ = ["COARSE_CORRECTIONS", "FreeSetStep", "box_gap", "free_set_newton", "path_minimum"]

#: The subspace rule's coarse corrections (``--coarse``): projected Newton on the free moves
#: with the shared Hessian G (`free_set_newton`), or none.
COARSE_CORRECTIONS = ("free-set", "none")

#: A round that gains less than this fraction of the decrease so far ends the rounds.
_TAIL = 1e-6

#: Times a round holds the moves whose Newton direction leaves the box before its path search.
_HOLDS = 5


class FreeSetStep(NamedTuple):
    """What `free_set_newton` did: the step s (N,), its exact decrease −(gᵀs + ½ sᵀGs) ≥ 0 in
    the cost's units, the rounds taken, the moves free in the last one and the gradient
    g + G s (N,) at U + s."""

    s: np.ndarray
    decrease: float
    rounds: int
    n_free: int
    gradient: np.ndarray


def box_gap(g: np.ndarray, U: np.ndarray, lo, hi, movable: np.ndarray) -> float:
    """A certified bound on Φ(U) − Φ* for a convex Φ with gradient g (N,) at U, Φ* its minimum
    over the box lo ≤ V ≤ hi with the moves not ``movable`` held at U (the Frank–Wolfe gap):

        Φ(U) − Φ* ≤ max_V gᵀ(U − V) = Σ_j∈movable [g_j > 0] g_j (U_j − lo) + [g_j < 0] |g_j| (hi − U_j)

    (convexity: Φ(V) ≥ Φ(U) + gᵀ(V − U)). It is 0 exactly at a KKT point.
    """
    over = np.where(g > 0, g * (U - lo), -g * (hi - U))
    return float(np.sum(over[movable], initial=0.0))


def path_minimum(G: np.ndarray, g: np.ndarray, u: np.ndarray, d: np.ndarray,
                 lo, hi) -> np.ndarray:
    """The first minimiser of q(x) = gᵀ(x − u) + ½ (x − u)ᵀ G (x − u) along the projected path
    x(α) = P(u + α d), α ≥ 0, with u inside [lo, hi] (numbers, or arrays like u): the
    Cauchy-point search of Moré and Toraldo 1989, on a Newton direction.

    Between two breakpoints (where a coordinate reaches its bound and stops) the path is a
    line with direction p (d without the stopped coordinates) and q a parabola in α: slope
    q′ = ∇q(x)ᵀp, curvature pᵀGp. The search stops at the first α where the slope turns
    non-negative. Each breakpoint costs O(n) (G p and ∇q updated by one column).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (hi - u) / d, np.where(d < 0, (lo - u) / d, np.inf))
    t = np.maximum(t, 0.0)
    p = d.astype(float).copy()
    Gp = G @ p
    grad = g.astype(float).copy()               # ∇q at x(α)
    slope, curv = float(grad @ p), float(p @ Gp)
    alpha = 0.0
    for k in np.argsort(t, kind="stable"):
        if slope >= 0.0:
            break
        if curv > 0.0 and alpha - slope / curv <= t[k]:
            alpha -= slope / curv                # the minimum inside this segment
            break
        if not np.isfinite(t[k]):
            break                                # (G SPD: not reached with p ≠ 0)
        grad += (t[k] - alpha) * Gp
        alpha = float(t[k])
        Gp -= G[:, k] * p[k]                     # coordinate k stops at its bound
        p[k] = 0.0
        slope, curv = float(grad @ p), float(p @ Gp)
    return np.minimum(np.maximum(u + alpha * d, lo), hi)


def _held_direction(factor, grad: np.ndarray, at_bound: np.ndarray, at_lo: np.ndarray,
                    n_holds: int) -> np.ndarray:
    """The Newton direction on F with the moves of F at a bound whose direction leaves the box
    held there (step 2 of the module docstring), from one Cholesky factor of G_FF.

    With the held moves R at zero, d = −G_FF⁻¹ (g + E_R λ), λ = −W_RR⁻¹ (G_FF⁻¹ g)_R with
    W = G_FF⁻¹ E_R (the bordered KKT system): two triangular solves and the new columns of W
    per hold, instead of a new factor.
    """
    y0 = sla.cho_solve(factor, grad, check_finite=False)
    d = -y0
    held = np.zeros(grad.size, dtype=bool)
    W = np.zeros((grad.size, 0))
    R = np.zeros(0, dtype=int)
    for _ in range(n_holds):
        out = np.flatnonzero(~held & at_bound & ((d < 0) == at_lo) & (d != 0))
        if not out.size:
            break
        E = np.zeros((grad.size, out.size))
        E[out, np.arange(out.size)] = 1.0
        W = np.column_stack([W, sla.cho_solve(factor, E, check_finite=False)])
        R = np.append(R, out)
        held[out] = True
        d = -(y0 - W @ np.linalg.solve(W[R], y0[R]))
        d[held] = 0.0
    return d


def free_set_newton(G: np.ndarray, g: np.ndarray, U: np.ndarray, lo: float, hi: float,
                    movable: np.ndarray, rounds: int = 100) -> FreeSetStep:
    """Projected Newton rounds on the free moves of U (module docstring), at most ``rounds`` of
    them (fewer once a round gains less than `_TAIL` of the decrease so far, or nothing moves).

    G (N, N) SPD, g (N,) = ∇Φ(U), U (N,) inside [lo, hi] (numbers or (N,) arrays),
    ``movable`` (N,) bool: the moves that may change (a dead or late agent's, or one with
    lo = hi, are fixed). A move within 1e-9 (hi − lo) of a bound
    counts as at it. U + s stays in the box and the decrease is never negative; a round whose
    G_FF is not numerically positive definite ends the rounds.
    """
    lo, hi = np.broadcast_to(lo, U.shape), np.broadcast_to(hi, U.shape)
    eps = 1e-9 * (hi - lo)
    u, grad = U.astype(float).copy(), g.astype(float).copy()
    decrease, taken, n_free = 0.0, 0, 0
    for taken in range(1, rounds + 1):
        at_lo, at_hi = u <= lo + eps, u >= hi - eps
        F = np.flatnonzero(movable & ~(at_lo & (grad > 0)) & ~(at_hi & (grad < 0)))
        n_free = int(F.size)
        if not F.size:
            break
        G_F = G[F]                        # rows F (G is symmetric: also its columns F)
        G_FF = G_F[:, F]
        try:
            factor = sla.cho_factor(G_FF, check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            break
        d = _held_direction(factor, grad[F], at_lo[F] | at_hi[F], at_lo[F], _HOLDS)
        step = path_minimum(G_FF, grad[F], u[F], d, lo[F], hi[F]) - u[F]
        G_step = step @ G_F
        gain = -(float(grad[F] @ step) + 0.5 * float(step @ G_step[F]))
        if not gain > 0.0:
            break
        u[F] += step
        np.clip(u, lo, hi, out=u)
        grad += G_step
        decrease += gain
        if gain < _TAIL * decrease:
            break                         # what is left is a rounding's worth
    return FreeSetStep(u - U, decrease, taken, n_free, grad)
