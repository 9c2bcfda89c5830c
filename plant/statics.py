"""Static and modal analysis of the reflector model (docs/design.md sections 3 and 8).

Holds the static influence matrix G = Cobs K⁻¹ D (r × m, metres per volt at
the observation points), the bounded least-squares optimum of the static
shape problem min ‖G u − z_d‖ over u_min ≤ u ≤ u_max (the physical limit of
the achievable residual with these actuators), the response to a uniform
voltage on all actuators (the paper's Table III check), and the lowest
natural frequencies (generalised eigenproblem K φ = ω² M φ, shift-invert).

Units: displacements m, voltages V, frequencies Hz.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import lsq_linear

if TYPE_CHECKING:  # pragma: no cover
    from plant.model import ReflectorModel


class StaticsError(ValueError):
    """Invalid request to a static or modal analysis."""


def spd_factor(A) -> spla.SuperLU:
    """Sparse LU of a symmetric positive definite A (n, n) without pivoting, on a
    symmetric minimum-degree ordering (SuperLU's SymmetricMode): in effect
    LDLᵀ; less fill and faster than the default COLAMD with partial pivoting
    for the FE stiffness matrix, whose w and θ DOFs are scaled very differently."""
    return spla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


def static_influence_matrix(model: "ReflectorModel") -> np.ndarray:
    """G = Cobs K⁻¹ D (docs/design.md section 8, influence coefficients): (r, m) m/V.

    Column j is the static z-displacement at the r observation points for 1 V
    on actuator j. One sparse LU of K (n, n), m solves.
    """
    X = spd_factor(model.K).solve(np.asarray(model.D, dtype=float))  # (n, m)
    return np.asarray(X[model.obs_dofs, :])


def static_displacement(model: "ReflectorModel", u: np.ndarray) -> np.ndarray:
    """Static solution x = K⁻¹ D u over the free DOFs, u (m,) V → x (n,) [m, rad]
    (docs/design.md section 3 with ẍ = ẋ = 0)."""
    u = np.asarray(u, dtype=float)
    if u.shape != (model.n_inputs,):
        raise StaticsError(f"u must have shape ({model.n_inputs},), got {u.shape}")
    return spd_factor(model.K).solve(np.asarray(model.D @ u, dtype=float))


def rms(v: np.ndarray) -> float:
    """Root mean square of a vector, √(mean v²)."""
    v = np.asarray(v, dtype=float)
    return float(np.sqrt(np.mean(v * v)))


@dataclass(frozen=True)
class BoundedLSResult:
    """Bounded least-squares shape optimum (docs/design.md section 8).

    ``u`` (m,) V; ``residual`` (r,) G u − z_d [m]; ``residual_rms_m``,
    ``max_abs_m`` of the residual; ``uncontrolled_rms_m`` = RMS of z_d;
    ``n_saturated`` inputs at a bound (within 1e-6 of the range);
    ``status`` / ``message`` from scipy's lsq_linear (status > 0 = converged).
    """

    u: np.ndarray
    residual: np.ndarray
    residual_rms_m: float
    max_abs_m: float
    uncontrolled_rms_m: float
    n_saturated: int
    status: int
    message: str

    @property
    def success(self) -> bool:
        return self.status > 0

    @property
    def reduction(self) -> float:
        """1 − residual RMS / uncontrolled RMS."""
        return 1.0 - self.residual_rms_m / self.uncontrolled_rms_m


def bounded_least_squares(model: "ReflectorModel", G: np.ndarray | None = None) -> BoundedLSResult:
    """min ‖G u − z_d‖₂ subject to u_min ≤ u ≤ u_max (docs/design.md section 8, the
    LS baseline and static limit), by scipy.optimize.lsq_linear (BVLS).

    ``G`` (r, m) m/V, computed by `static_influence_matrix` if not given.
    """
    if G is None:
        G = static_influence_matrix(model)
    G = np.asarray(G, dtype=float)
    if G.shape != (model.n_obs, model.n_inputs):
        raise StaticsError(f"G must have shape ({model.n_obs}, {model.n_inputs}), got {G.shape}")
    # scale to micrometres-ish O(1) values: the solution u is unchanged
    s = 1.0 / max(float(np.max(np.abs(model.target))), 1e-300)
    sol = lsq_linear(G * s, model.target * s, bounds=(model.u_min, model.u_max), method="bvls", tol=1e-12, max_iter=10_000)
    u = np.clip(sol.x, model.u_min, model.u_max)
    res = G @ u - model.target
    tol = 1e-6 * (model.u_max - model.u_min)
    n_sat = int(np.sum((u <= model.u_min + tol) | (u >= model.u_max - tol)))
    return BoundedLSResult(
        u=u, residual=res, residual_rms_m=rms(res), max_abs_m=float(np.max(np.abs(res))),
        uncontrolled_rms_m=rms(model.target), n_saturated=n_sat, status=int(sol.status), message=str(sol.message),
    )


def uniform_voltage_response(model: "ReflectorModel", volts: float, G: np.ndarray | None = None) -> tuple[float, float]:
    """Static z-displacement at the observation points with ``volts`` [V] on
    every actuator (the paper's Table III check): (RMS [m], max |w| [m])."""
    if G is None:
        G = static_influence_matrix(model)
    y = np.asarray(G) @ np.full(model.n_inputs, float(volts))
    return rms(y), float(np.max(np.abs(y)))


def lowest_eigenpairs(K: sp.spmatrix, M: sp.spmatrix, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k smallest eigenpairs of K φ = ω² M φ (K, M (n, n) SPD), by ARPACK
    shift-invert about 0: (ω² (k,) rad²/s², Φ (n, k) M-normalised), ascending.
    The starting vector is fixed (seeded), so repeated builds agree bitwise."""
    n = K.shape[0]
    if not 1 <= k < n - 1:
        raise StaticsError(f"number of modes k must lie in 1..{n - 2}, got {k}")
    v0 = np.random.default_rng(12345).uniform(0.5, 1.5, n)
    lu = spd_factor(K)
    opinv = spla.LinearOperator((n, n), matvec=lu.solve, dtype=float)
    vals, vecs = spla.eigsh(sp.csc_matrix(K), k=k, M=sp.csc_matrix(M), sigma=0.0, which="LM", v0=v0, OPinv=opinv)
    order = np.argsort(vals)
    return vals[order], vecs[:, order]


def natural_frequencies(model: "ReflectorModel", k: int = 10) -> np.ndarray:
    """First k natural frequencies f = ω/2π [Hz] of the undamped model (k,)."""
    w2, _ = lowest_eigenpairs(model.K, model.M, k)
    return np.sqrt(np.maximum(w2, 0.0)) / (2 * np.pi)


def modal_damping_ratios(model: "ReflectorModel", k: int = 10) -> np.ndarray:
    """Damping ratios of the first k modes under Rayleigh damping,
    ζ = γ/(2ω) + βω/2 (docs/design.md section 3), (k,)."""
    w = 2 * np.pi * natural_frequencies(model, k)
    return model.rayleigh_gamma / (2 * w) + model.rayleigh_beta * w / 2
