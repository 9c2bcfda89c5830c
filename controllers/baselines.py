"""Static baselines of the paper's Table IV (docs/design.md section 8).

Both act on the static influence matrix G (r, m) [m/V] (y = G u at equilibrium) and the target
z_d (r,) [m], within the amplifier box [u_min, u_max] V, and are applied as a step command:

- LS: bounded-variable least squares, min ‖G u − z_d‖ (also the physical limit of the residual);
- PSO: a seeded, bounded particle swarm on the same objective (Kennedy & Eberhart, with the
  constriction coefficients of Clerc: inertia 0.7298, c1 = c2 = 1.49618).

The centralized MPC (CMPC) baseline is the DMPC machinery with S = 1 (coordinator/).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear


@dataclass(frozen=True)
class StaticResult:
    """A static command and its residual at the observation points."""

    u: np.ndarray          # (m,) V
    residual_rms_m: float
    iterations: int


def residual_rms(G: np.ndarray, target: np.ndarray, u: np.ndarray) -> float:
    """RMS of G u − z_d over the observation points [m]."""
    return float(np.sqrt(np.mean((G @ u - target) ** 2)))


def least_squares_command(G: np.ndarray, target: np.ndarray, u_min: float = 0.0,
                          u_max: float = 150.0) -> StaticResult:
    """LS baseline: argmin ‖G u − z_d‖₂ over u_min ≤ u ≤ u_max (bounded-variable LS)."""
    res = lsq_linear(G, target, bounds=(u_min, u_max), method="bvls", tol=1e-12)
    u = np.clip(res.x, u_min, u_max)
    return StaticResult(u=u, residual_rms_m=residual_rms(G, target, u), iterations=int(res.nit))


def pso_command(G: np.ndarray, target: np.ndarray, u_min: float = 0.0, u_max: float = 150.0,
                *, seed: int = 0, particles: int = 40, iterations: int = 200,
                inertia: float = 0.7298, c1: float = 1.49618, c2: float = 1.49618) -> StaticResult:
    """PSO baseline on ‖G u − z_d‖² within the box; positions are clipped to the box."""
    if particles < 2 or iterations < 1:
        raise ValueError("PSO needs at least 2 particles and 1 iteration")
    rng = np.random.default_rng(seed)
    m = G.shape[1]
    span = u_max - u_min
    x = u_min + span * rng.random((particles, m))
    v = 0.1 * span * (rng.random((particles, m)) - 0.5)

    def f(X):
        return np.sum((X @ G.T - target) ** 2, axis=1)

    fx = f(x)
    best_x, best_f = x.copy(), fx.copy()
    g = int(np.argmin(best_f))
    for _ in range(iterations):
        r1, r2 = rng.random((2, particles, m))
        v = inertia * v + c1 * r1 * (best_x - x) + c2 * r2 * (best_x[g] - x)
        v = np.clip(v, -span, span)
        x = np.clip(x + v, u_min, u_max)
        fx = f(x)
        better = fx < best_f
        best_x[better], best_f[better] = x[better], fx[better]
        g = int(np.argmin(best_f))
    u = best_x[g].copy()
    return StaticResult(u=u, residual_rms_m=residual_rms(G, target, u), iterations=iterations)
