"""The coarse correction of the cooperative iteration: Newton's method on the free moves
(docs/design.md section 6).

For the shared cost Φ(U) = ½ Uᵀ G U + fᵀ U + c over the moves U (N,) in the box
lo ≤ U ≤ hi, with g = ∇Φ(U) known, the free set F holds the movable moves strictly inside the
box. On it the exact minimiser of Φ with the other moves fixed is the Newton step

    s_F = −G_FF⁻¹ g_F,      Φ(U + α s) − Φ(U) = −(α − ½ α²) s_Fᵀ G_FF s_F   (α ∈ [0, 1])

so every α ∈ (0, 1] lowers Φ. The largest α that keeps U + α s in the box is taken (the ratio
test); a move that blocks at its bound leaves F, and the next round solves again on the smaller
set. This carries the long-range coupling of the plate, which the agents' block best responses
cannot: G_FF couples every free move of every agent. Pure numpy/scipy: imports nothing of ours.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg as sla

__all__ = ["COARSE_CORRECTIONS", "FreeSetStep", "free_set_newton"]

#: The subspace rule's coarse corrections (``--coarse``): Newton on the free moves with the
#: shared Hessian G (`free_set_newton`), or none.
COARSE_CORRECTIONS = ("free-set", "none")


#: A round that gains less than this fraction of the decrease so far ends the rounds.
_TAIL = 1e-3


class FreeSetStep(NamedTuple):
    """What `free_set_newton` did: the step s (N,), its exact decrease −(gᵀs + ½ sᵀGs) ≥ 0 in
    the cost's units, the Newton rounds taken and the moves free in the last one."""

    s: np.ndarray
    decrease: float
    rounds: int
    n_free: int


def free_set_newton(G: np.ndarray, g: np.ndarray, U: np.ndarray, lo: float, hi: float,
                    movable: np.ndarray, rounds: int = 30) -> FreeSetStep:
    """Newton steps on the free moves of U (module docstring), at most ``rounds`` of them (fewer
    once a round gains less than `_TAIL` of the decrease so far).

    G (N, N) SPD, g (N,) = ∇Φ(U), U (N,) inside [lo, hi], ``movable`` (N,) bool: the moves
    that may change (a dead or late agent's are fixed). A move within 1e-9 (hi − lo) of a bound
    counts as at it. U + s stays in the box and the decrease is never negative.

    One Cholesky factor of G_FF serves every round: with the blocked moves R held at zero, the
    Newton step on F without R is s = −G_FF⁻¹ (g_F + E_R λ), λ = −W_RR⁻¹ (G_FF⁻¹ g_F)_R with
    W = G_FF⁻¹ E_R (the bordered KKT system), so a round costs two triangular solves and one
    more column of W, O(|F|²), instead of a new factor, O(|F|³).
    """
    eps = 1e-9 * (hi - lo)
    F = np.flatnonzero(movable & (U > lo + eps) & (U < hi - eps))
    s = np.zeros(U.size)
    if F.size == 0:
        return FreeSetStep(s, 0.0, 0, 0)
    G_FF = G[np.ix_(F, F)]
    try:
        factor = sla.cho_factor(G_FF, check_finite=False)
    except (np.linalg.LinAlgError, ValueError):
        return FreeSetStep(s, 0.0, 0, F.size)
    u, grad = U[F].astype(float), g[F].astype(float)
    blocked = np.zeros(F.size, dtype=bool)
    W = np.zeros((F.size, 0))             # G_FF⁻¹ E_R, one column per blocked move
    R = np.zeros(0, dtype=int)
    decrease, taken = 0.0, 0
    for taken in range(1, rounds + 1):
        y = sla.cho_solve(factor, grad, check_finite=False)
        if R.size:
            y -= W @ np.linalg.solve(W[R], y[R])
        step = -y
        step[blocked] = 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            to_bound = np.where(step > 0, (hi - u) / step,
                                np.where(step < 0, (lo - u) / step, np.inf))
        j = int(np.argmin(to_bound))
        alpha = min(1.0, float(to_bound[j]))
        step *= alpha
        gain = -(float(grad @ step) + 0.5 * float(step @ (G_FF @ step)))
        if not gain > 0.0:
            break
        decrease += gain
        u = np.minimum(np.maximum(u + step, lo), hi)
        grad = grad + G_FF @ step
        if alpha >= 1.0 or blocked.all() or gain < _TAIL * decrease:
            break                         # (the last: what is left is a rounding's worth)
        blocked[j] = True                 # it blocks at its bound: held there from now on
        e = np.zeros(F.size)
        e[j] = 1.0
        W = np.column_stack([W, sla.cho_solve(factor, e, check_finite=False)])
        R = np.append(R, j)
    s[F] = u - U[F]
    return FreeSetStep(s, decrease, taken, int(F.size - blocked.sum()))
