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


class FreeSetStep(NamedTuple):
    """What `free_set_newton` did: the step s (N,), its exact decrease −(gᵀs + ½ sᵀGs) ≥ 0 in
    the cost's units, the Newton rounds taken and the moves free in the last one."""

    s: np.ndarray
    decrease: float
    rounds: int
    n_free: int


def free_set_newton(G: np.ndarray, g: np.ndarray, U: np.ndarray, lo: float, hi: float,
                    movable: np.ndarray, rounds: int = 8) -> FreeSetStep:
    """Newton steps on the free moves of U (module docstring), at most ``rounds`` of them.

    G (N, N) SPD, g (N,) = ∇Φ(U), U (N,) inside [lo, hi], ``movable`` (N,) bool: the moves
    that may change (a dead or late agent's are fixed). A move within 1e-9 (hi − lo) of a bound
    counts as at it. U + s stays in the box and the decrease is never negative.
    """
    N = U.size
    eps = 1e-9 * (hi - lo)
    free = movable & (U > lo + eps) & (U < hi - eps)
    u, grad = U.astype(float).copy(), g.astype(float).copy()
    decrease, n_free, taken = 0.0, int(free.sum()), 0
    for taken in range(1, rounds + 1):
        F = np.flatnonzero(free)
        n_free = F.size
        if F.size == 0:
            taken -= 1
            break
        G_FF = G[np.ix_(F, F)]
        try:
            s_F = -sla.cho_solve(sla.cho_factor(G_FF, check_finite=False), grad[F],
                                 check_finite=False)
        except (np.linalg.LinAlgError, ValueError):
            taken -= 1
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            to_bound = np.where(s_F > 0, (hi - u[F]) / s_F,
                                np.where(s_F < 0, (lo - u[F]) / s_F, np.inf))
        j = int(np.argmin(to_bound))
        alpha = min(1.0, float(to_bound[j]))
        step = alpha * s_F
        gain = -(float(grad[F] @ step) + 0.5 * float(step @ (G_FF @ step)))
        if not gain > 0.0:
            break
        decrease += gain
        u[F] = np.minimum(np.maximum(u[F] + step, lo), hi)
        grad += G[:, F] @ step
        if alpha >= 1.0:
            break
        free[F[j]] = False                # it blocks at its bound: fixed there from now on
    s = u - U
    s[~movable] = 0.0
    return FreeSetStep(s, decrease, taken, n_free)
