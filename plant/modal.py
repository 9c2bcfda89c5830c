"""The plant's sampling period in modal coordinates, for real time (docs/design.md section 3).

With Rayleigh damping, C = γM + βK, the mass-normalised modes Φ (Φᵀ M Φ = I, Φᵀ K Φ = Ω²)
diagonalise M, C and K at once, and the Newmark recurrence — linear in (x, ẋ, ẍ) and in the
load — splits into one scalar recurrence per mode with the same constants c0..c7. Over one
sampling period with the command held (ZOH: the load D u is constant over the sub-steps) the
`substeps` sub-steps of mode i compose into one map

    s_i(k+1) = T_i s_i(k) + g_i f_i,   s_i = (q_i, q̇_i, q̈_i),   f = Φᵀ D u,

T_i = P_i^S, g_i = Σ_{j<S} P_i^j p_i, with P_i, p_i one sub-step of mode i (`newmark_period_maps`).
A period then costs O(n) plus the observation product Φ_obs q (r × n), instead of `substeps`
sparse solves, for the price of a dense eigenbasis (n × n: 47 MB at 2 430 DOFs, computed once
when the plant starts). Its numbers equal the direct integration's to ~5e-8 of the peak, not to
rounding: the dense eigenbasis is accurate relative to the stiffest mode (tested to 1e-6).

`ModalPlant` is the plant with its state kept in modal coordinates; the real-time plant role
uses it (plant/node.py: the period's command must cost nothing when it arrives, and the plant's
CPU is the largest share of a real-time run). The sim clock keeps `Plant`'s direct path.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from plant.newmark import NewmarkConstants
from plant.simulator import DEFAULT_SUBSTEPS, Plant, PlantError, PlantMeasurement

#: Largest model for the dense modal basis (n² doubles: 128 MB and ~10 s of eigh at 4 000).
MODAL_MAX_DOFS = 4000


def modal_basis(M, K) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues ω² (n,) ascending and mass-normalised modes Φ (n, n) of K φ = ω² M φ.

    M (n, n) symmetric positive definite (a diagonal, lumped M takes the standard symmetric
    problem of M^-½ K M^-½), K (n, n) symmetric; sparse or dense."""
    Md = M.toarray() if sp.issparse(M) else np.asarray(M, dtype=float)
    Kd = K.toarray() if sp.issparse(K) else np.asarray(K, dtype=float)
    d = np.diag(Md)
    if np.count_nonzero(Md - np.diag(d)) == 0 and np.all(d > 0):
        s = 1.0 / np.sqrt(d)
        w2, V = np.linalg.eigh(s[:, None] * Kd * s[None, :])
        return w2, s[:, None] * V
    w2, Phi = sla.eigh(Kd, Md)
    return w2, Phi


def newmark_period_maps(w2, damping, consts: NewmarkConstants,
                        substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-mode period maps (T (n, 3, 3), g (n, 3)) of ``substeps`` Newmark sub-steps of
    q̈ + c q̇ + ω² q = f with f held (plant/newmark.py's step, unit modal mass):

        q⁺ = (f + (c0 + c c1) q + (c2 + c c4) q̇ + (c3 + c c5) q̈) / k̄,   k̄ = ω² + c0 + c c1
        q̈⁺ = c0 (q⁺ − q) − c2 q̇ − c3 q̈,   q̇⁺ = q̇ + c6 q̈ + c7 q̈⁺

    w2 (n,) ω² [1/s²]; damping (n,) c = γ + β ω² [1/s]."""
    w2 = np.asarray(w2, dtype=float)
    c = np.asarray(damping, dtype=float)
    k = consts
    kbar = w2 + k.c0 + c * k.c1
    row_q = np.stack([(k.c0 + c * k.c1), (k.c2 + c * k.c4), (k.c3 + c * k.c5)], axis=1) / kbar[:, None]
    row_a = k.c0 * row_q - np.array([k.c0, k.c2, k.c3])[None, :]
    row_v = np.array([0.0, 1.0, k.c6])[None, :] + k.c7 * row_a
    P = np.stack([row_q, row_v, row_a], axis=1)                    # (n, 3, 3), s = (q, q̇, q̈)
    p = np.stack([1.0 / kbar, k.c7 * k.c0 / kbar, k.c0 / kbar], axis=1)  # (n, 3)
    T = np.broadcast_to(np.eye(3), P.shape).copy()
    g = np.zeros_like(p)
    for _ in range(int(substeps)):
        T = np.einsum("nij,njk->nik", P, T)
        g = np.einsum("nij,nj->ni", P, g) + p
    return T, g


class ModalPlant(Plant):
    """`Plant` integrated period by period in modal coordinates (module docstring).

    Same parameters, commands, saturation, noise and measurements as `Plant` (equal to its
    direct integration to rounding). ``full_state``: keep the physical state x, ẋ, ẍ (n,) up to
    date each period (three dense n × n products; the truth estimator needs it); otherwise
    ``x``, ``v``, ``a`` and the measurement's x, v, a are None and only the observation points
    are formed. Raises PlantError above `MODAL_MAX_DOFS` DOFs (use `Plant`).
    """

    def __init__(self, model, ts: float = 0.02, substeps: int = DEFAULT_SUBSTEPS,
                 integrator: str = "dissipative", noise_sigma: float = 1e-5, seed: int = 0,
                 *, full_state: bool = False):
        if model.n_dof > MODAL_MAX_DOFS:
            raise PlantError(f"the modal plant needs a dense eigenbasis; {model.n_dof} DOFs is "
                             f"above its limit of {MODAL_MAX_DOFS} (use Plant)")
        self.full_state = bool(full_state)
        self._modes = None
        super().__init__(model, ts, substeps, integrator, noise_sigma, seed)
        if not self.full_state:
            self.x = self.v = self.a = None

    def _setup_modes(self) -> None:
        w2, Phi = modal_basis(self.model.M, self.model.K)
        damping = self.model.rayleigh_gamma + self.model.rayleigh_beta * w2
        consts = NewmarkConstants.from_setting(self.setting, self.dt)
        self._T, self._g = newmark_period_maps(w2, damping, consts, self.substeps)
        self._Phi = Phi if self.full_state else None   # the full basis only for x, ẋ, ẍ
        self._Phi_obs = np.ascontiguousarray(Phi[self._obs])
        self._Dm = Phi.T @ self._D                   # modal load per volt (n, m)
        self._s = np.zeros((self.model.n_dof, 3))    # (q, q̇, q̈) per mode
        self._obs_x = np.zeros(self._obs.size)       # x at the observation points
        self._modes = w2

    def step(self, command) -> PlantMeasurement:
        """One period with ``command`` (validated and clipped like `Plant.step`)."""
        u = self._accept(command)
        f = self._Dm @ u
        self._s = np.einsum("nij,nj->ni", self._T, self._s) + self._g * f[:, None]
        self.u = u
        self.k += 1
        self._obs_x = self._Phi_obs @ self._s[:, 0]
        if self.full_state:
            xva = self._Phi @ self._s
            self.x, self.v, self.a = (np.ascontiguousarray(xva[:, j]) for j in range(3))
        self._measurement = self._make_measurement()
        return self._measurement

    def prepare_period(self) -> None:
        """Nothing to prepare: a modal period already costs O(n)."""

    def unit_response(self):
        """Not needed by the modal plant (its command costs O(n) anyway); returns None."""
        return None

    def _y_true(self) -> np.ndarray:
        if self._modes is None:               # first called from Plant.__init__
            self._setup_modes()
        return self._obs_x

    def _full_state(self) -> tuple:
        return (self.x, self.v, self.a) if self.full_state else (None, None, None)
