"""State estimation for the local MPC (docs/design.md section 7).

Holds

- `discrete_period_model`: the reduced model M ẍ + C ẋ + K x = D u over one
  sampling period Ts with the input held (zero-order hold), integrated like
  the plant by `substeps` Newmark sub-steps (a `PeriodModel`);
- `OffsetFreeKalman`: a steady-state Kalman filter on that model, augmented
  with an output disturbance d (y = Cy z + d, d⁺ = d) so that model mismatch
  leaves no offset; gain from the structured doubling algorithm (`dare_by_doubling`;
  scipy.linalg.solve_discrete_are where doubling fails), optionally on
  the slow modes only (see the class);
- `default_kalman`: the filter with this project's default covariances and its two gains;
- `TruthEstimator`: the exact plant state restricted to the retained DOFs
  (``--estimator truth``, for verification);
- `Estimator` / `InnovationEstimator`: what the agent (controllers/node.py `Observer`) uses of
  an estimator, and all it uses: the seam a new estimator implements (one module; the run
  builds it in `launcher.system.System.make_observer`).

States: z = (x, ẋ) (2n,) over the n reduced DOFs [m, rad, m/s, rad/s];
d (r,) output disturbance [m]; inputs u (m,) [V]; measurements y (r,) [m]
(DIC displacements of the observed DOFs).

Use at sampling step k (measurement k carries y_k and the input applied over
the period that ended at t_k): ``predict(u_applied)`` for k ≥ 1, then
``update(y_k)``, which returns the estimate the controller uses at step k.
"""
from __future__ import annotations

import copy
import math
import numbers
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.linalg as sla

from controllers.prediction import PredictionError, _check_model, _check_obs, consistent_step_map


class EstimatorError(ValueError):
    """Invalid estimator matrices, covariances, measurements or inputs."""


class DetectabilityError(EstimatorError):
    """The disturbance-augmented system is not detectable, so no stabilising
    (offset-free) Kalman gain exists."""


class RiccatiError(EstimatorError):
    """The discrete algebraic Riccati equation gave no usable stabilising solution."""


# --------------------------------------------------------------------------- period model


@dataclass(frozen=True, eq=False)
class PeriodModel:
    """Reduced model over one sampling period (docs/design.md sections 3 and 7):

        z_{k+1} = A z_k + B u_k + B_prev u_{k−1}

    z_k = (x, ẋ) (2n,) at t_k = k·Ts; u_k (m,) [V] held over (t_k, t_{k+1}];
    u_{k−1} the input of the period before, which enters through the
    acceleration at t_k (the plant's Newmark state ends every step in
    equilibrium with its load, so ẍ_k = M⁻¹(D u_{k−1} − C ẋ_k − K x_k)).
    A (2n, 2n), B (2n, m), B_prev (2n, m); ts [s], substeps, alpha, delta as
    given to `discrete_period_model`.
    """

    A: np.ndarray
    B: np.ndarray
    B_prev: np.ndarray
    ts: float
    substeps: int
    alpha: float
    delta: float


def _matrix_power(A: np.ndarray, k: int) -> np.ndarray:
    """A^k by binary powering, k ≥ 1."""
    result = None
    base = A
    while True:
        if k & 1:
            result = base if result is None else result @ base
        k >>= 1
        if not k:
            return result
        base = base @ base


def discrete_period_model(M, C, K, D, ts, substeps, alpha, delta) -> PeriodModel:
    """The reduced model over one sampling period with the input held (zero-order
    hold), as `substeps` Newmark sub-steps of Δt = ts/substeps (docs/design.md
    sections 3 and 7).

    State choice: z = (x, ẋ) (2n,); ẍ is not a state because every Newmark
    step ends in equilibrium with its own load (see
    `controllers.prediction.consistent_step_map`). With the sub-step map
    z_j = Ψ z_{j−1} + Θ0 u_{j−1} + Θ1 u_j and s = substeps:

        A = Ψ^s,   B_prev = Ψ^{s−1} Θ0,
        B = Ψ^{s−1} Θ1 + Σ_{j=0}^{s−2} Ψ^j (Θ0 + Θ1).

    This equals a Newmark integrator of M, C, K with the same α, δ and Δt,
    started at z_k with ẍ_k in equilibrium with u_{k−1} and loaded with D u_k
    at every sub-step (the plant, docs/design.md section 3), to round-off.

    M, C, K (n, n) [kg, N·s/m, N/m], D (n, m) [N/V]; ts [s] > 0; substeps ≥ 1;
    alpha, delta the Newmark parameters of the plant's integrator. Returns a
    `PeriodModel`.
    """
    if isinstance(substeps, bool) or not isinstance(substeps, numbers.Integral) or substeps < 1:
        raise EstimatorError(f"substeps must be an integer ≥ 1, got {substeps!r}")
    if isinstance(ts, bool) or not isinstance(ts, numbers.Real) or not (math.isfinite(ts) and ts > 0):
        raise EstimatorError(f"ts must be finite and > 0, got {ts!r}")
    s = int(substeps)
    try:
        Psi, theta0, theta1 = consistent_step_map(M, C, K, D, float(ts) / s, alpha, delta)
    except PredictionError as exc:
        raise EstimatorError(str(exc)) from exc
    A = _matrix_power(Psi, s)
    both = theta0 + theta1
    held = np.zeros_like(theta0)  # Σ_{j=0}^{s−2} Ψ^j (Θ0 + Θ1), Horner
    first = np.hstack([theta0, theta1])  # Ψ^{s−1} [Θ0, Θ1]
    for _ in range(s - 1):
        held = Psi @ held + both
        first = Psi @ first
    m = theta0.shape[1]
    return PeriodModel(
        A=A,
        B=first[:, m:] + held,
        B_prev=first[:, :m],
        ts=float(ts),
        substeps=s,
        alpha=float(alpha),
        delta=float(delta),
    )


# --------------------------------------------------------------------------- Kalman


@dataclass(frozen=True, eq=False)
class StateEstimate:
    """What an estimator gives the controller at step k: z (2n,) = (x, ẋ)
    [m, rad, m/s, rad/s] and the output disturbance d (r,) [m]."""

    z: np.ndarray
    d: np.ndarray


@dataclass(frozen=True)
class Prior:
    """`OffsetFreeKalman.prior`: the filter's prediction of step k before measurement k,
    ξ⁻ = (z⁻, d⁻), for the input ``u`` (m,) [V] applied over the period (None: no time update,
    step 0), and its predicted measurement ŷ⁻ = Cy z⁻ + d⁻ (r,) [m]."""

    u: np.ndarray | None
    z: np.ndarray
    d: np.ndarray
    y: np.ndarray


def _as_matrix(name: str, A, shape: tuple | None = None) -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.ndim != 2:
        raise EstimatorError(f"{name} must be a 2-D matrix, got shape {A.shape}")
    if shape is not None and A.shape != shape:
        raise EstimatorError(f"{name} must have shape {shape}, got {A.shape}")
    if not np.all(np.isfinite(A)):
        raise EstimatorError(f"{name} has non-finite entries")
    return A


def _check_covariance(name: str, S: np.ndarray, definite: bool) -> np.ndarray:
    scale = max(float(np.max(np.abs(S))), np.finfo(float).tiny)
    if np.max(np.abs(S - S.T)) > 1e-10 * scale:
        raise EstimatorError(f"{name} must be symmetric")
    S = 0.5 * (S + S.T)
    lam_min = float(np.linalg.eigvalsh(S)[0])
    if definite and lam_min <= 0.0:
        raise EstimatorError(f"{name} must be positive definite (smallest eigenvalue {lam_min:.3g})")
    if not definite and lam_min < -1e-10 * scale:
        raise EstimatorError(f"{name} must be positive semidefinite (smallest eigenvalue {lam_min:.3g})")
    return S


def _check_detectable(T: np.ndarray, Q1: np.ndarray, Cy: np.ndarray,
                      at_one_tol: float = 1e-6, marginal_tol: float = 1e-9,
                      rank_tol: float = 1e-8) -> None:
    """PBH test of the disturbance-augmented pair ([[A, 0], [0, I]], [Cy, I]).

    A acts on the retained subspace: A Q1 = Q1 T (Q1 (nz, k) orthonormal,
    T (k, k)); every eigenvalue of A outside that subspace has |λ| below the
    truncation threshold < 1 and needs no test. For λ = 1 the augmented pair
    is undetectable iff A itself has an eigenvalue at 1 (then d = −Cy v hides
    the mode v); for any other |λ| ≥ 1 iff Cy sees no vector of A's
    eigenspace. Raises DetectabilityError naming the failing mode.
    """
    lam, V = np.linalg.eig(T)
    near_one = np.abs(lam - 1.0) <= at_one_tol
    if np.any(near_one):
        j = int(np.argmin(np.abs(lam - 1.0)))
        raise DetectabilityError(
            f"the period model A has an eigenvalue at 1 (λ = {lam[j]:.9g}; e.g. a rigid-body or "
            "undamped static mode of an unsupported structure): an output disturbance cannot be "
            "told apart from it, so the offset-free (disturbance-augmented) system is not detectable"
        )
    if Cy.shape[0] == 0:
        return
    cy_norm = max(float(np.linalg.norm(Cy, 2)), np.finfo(float).tiny)
    marginal = np.flatnonzero(np.abs(lam) >= 1.0 - marginal_tol)
    done = np.zeros(lam.size, dtype=bool)
    for i in marginal:
        if done[i]:
            continue
        cluster = marginal[np.abs(lam[marginal] - lam[i]) <= at_one_tol * max(1.0, abs(lam[i]))]
        done[cluster] = True
        basis, sv, _ = np.linalg.svd(Q1 @ V[:, cluster], full_matrices=False)
        basis = basis[:, sv > rank_tol * sv[0]]
        seen = np.linalg.svd(Cy @ basis, compute_uv=False)
        if seen.size < basis.shape[1] or seen[-1] <= rank_tol * cy_norm:
            raise DetectabilityError(
                f"the period model A has a mode with |λ| = {abs(lam[i]):.9g} ≥ 1 (λ = {lam[i]:.6g}) "
                "that the measurements do not see (Cy v = 0): the system is not detectable"
            )


@runtime_checkable
class Estimator(Protocol):
    """A state estimator as the agent uses it: ``predict(u)`` the time update with the voltages
    u (m_pred,) [V] applied over the last period, ``update(y, true_state)`` the measurement
    update with the DIC values y (n_obs,) [m] (the plant's state only for a truth estimator),
    ``prepare()`` the input-free part of the next time update, between steps.
    ``innovation_form``: the estimator is also an `InnovationEstimator`."""

    n_obs: int
    innovation_form: bool

    def predict(self, u) -> None: ...

    def update(self, y, true_state=None) -> "StateEstimate": ...

    def prepare(self) -> None: ...


@runtime_checkable
class InnovationEstimator(Estimator, Protocol):
    """An estimator that gives its prior before the measurement (docs/design.md section 7):
    ``prior(u)`` ξ⁻ for the voltages u the plant will apply, ``innovation(prior, y)`` ν =
    y − ŷ⁻, ``commit(prior, ν)`` ξ = ξ⁻ + L ν, with the gain L (n_state + n_obs, n_obs);
    ``snapshot()`` what it carries between steps and ``load(state)`` continuing from another's
    (a rejoining agent's hand-over), ``estimate`` the current one."""

    gain: np.ndarray

    @property
    def estimate(self) -> "StateEstimate": ...

    def prior(self, u=None) -> "Prior": ...

    def innovation(self, prior: "Prior", y) -> np.ndarray: ...

    def commit(self, prior: "Prior", nu: np.ndarray) -> None: ...

    def snapshot(self) -> np.ndarray: ...

    def load(self, state: np.ndarray) -> None: ...


class OffsetFreeKalman:
    """Steady-state Kalman filter with an output disturbance (docs/design.md section 7).

    Model, augmented state ξ = (z, d) (nz + r,):

        z_{k+1} = A z_k + B u_k + B_prev u_{k−1} + w_z,    d_{k+1} = d_k + w_d
        y_k     = Cy z_k + d_k + e_k

    cov(w_z, w_d) = ``process_cov`` ((nz + r), (nz + r)), PSD; cov(e) =
    ``meas_cov`` (r, r), PD. A (nz, nz), B (nz, m), Cy (r, nz), optional
    B_prev (nz, m) (zero when not given; a `PeriodModel` provides it).

    Gain: the prior covariance P solves the filter DARE
    P = Ā P Āᵀ − Ā P C̄ᵀ (C̄ P C̄ᵀ + R)⁻¹ C̄ P Āᵀ + Q (scipy.linalg.solve_discrete_are
    on (Āᵀ, C̄ᵀ)), L = P C̄ᵀ (C̄ P C̄ᵀ + R)⁻¹ ((nz + r), r); the measurement
    update is ξ ← ξ + L (y − Cy z − d), the prediction z ← A z + B u +
    B_prev u_prev.

    ``modal_threshold`` ρ_t ∈ [0, 1): when > 0, the DARE is solved only on the
    slow modes. An ordered real Schur form A = [Q1 Q2] [[T11, T12], [0, T22]]
    [Q1 Q2]ᵀ puts the eigenvalues with |λ| ≥ ρ_t in T11 (k of them); the gain
    acts on span(Q1) and d only (the DARE of size k + r with A_r = blkdiag(T11, I),
    C_r = [Cy Q1, I] and the process covariance projected), and the fast modes
    run open loop. The estimation error then obeys a block-triangular map whose
    spectrum is that of the retained filter together with eig(T22), all
    |λ| < ρ_t: the estimate still converges to the truth exactly (no noise,
    matching model), the fast modes' error decaying at least like ρ_t^k. The
    filter is then suboptimal (it ignores the fast modes' noise), not biased.
    ρ_t = 0 solves the full DARE.

    Two gains (`with_fast_gain`): a second gain L_f (the same shapes) is used at every step
    whose innovation is far outside the filter's noise, ‖ν‖²/tr(R) > ``switch_nis`` (the mean
    square per point in units of the measurement variance: ≈ 1 for white DIC noise), and for
    the ``switch_hold`` − 1 steps after the last such one; L otherwise. With a slow L (little
    DIC noise passed on) and a fast L_f (an unmodelled impulse taken up in a few steps) the
    filter does both. The choice is a function of ν and the steps since the last switch only,
    so filters with the same matrices and measurements switch alike.

    Raises DetectabilityError when the augmented pair is not detectable (e.g.
    A has an eigenvalue at 1, or an unobserved mode with |λ| ≥ 1),
    RiccatiError when the DARE fails or its gain does not stabilise the error.

    Attributes after construction: ``gain`` L, ``prior_cov`` P on the retained
    basis ((k + r), (k + r)), ``n_retained`` k, ``spectral_radius`` of the
    error map (I − L C̄) Ā (< 1), ``dare_residual`` (relative Frobenius),
    ``dare_note`` (non-empty when `dare_by_doubling` failed and scipy's QZ method solved
    the DARE), ``truncation_note`` (non-empty when the Schur reordering failed and the
    full DARE was solved instead).
    """

    innovation_form = True      # an `InnovationEstimator`

    def __init__(self, A, B, Cy, process_cov, meas_cov, *, B_prev=None,
                 modal_threshold: float = 0.0, z0=None, d0=None):
        A = _as_matrix("A", A)
        nz = A.shape[0]
        if A.shape != (nz, nz) or nz == 0:
            raise EstimatorError(f"A must be a non-empty square matrix, got shape {A.shape}")
        B = _as_matrix("B", B)
        if B.shape[0] != nz:
            raise EstimatorError(f"B must have {nz} rows like A, got shape {B.shape}")
        m = B.shape[1]
        B_prev = np.zeros((nz, m)) if B_prev is None else _as_matrix("B_prev", B_prev, (nz, m))
        Cy = _as_matrix("Cy", Cy)
        if Cy.shape[1] != nz or Cy.shape[0] == 0:
            raise EstimatorError(f"Cy must be (r ≥ 1, {nz}), got shape {Cy.shape}")
        r = Cy.shape[0]
        Qp = _check_covariance("process_cov", _as_matrix("process_cov", process_cov, (nz + r, nz + r)),
                               definite=False)
        Rm = _check_covariance("meas_cov", _as_matrix("meas_cov", meas_cov, (r, r)), definite=True)
        if isinstance(modal_threshold, bool) or not isinstance(modal_threshold, numbers.Real) or not (
            0.0 <= modal_threshold < 1.0
        ):
            raise EstimatorError(f"modal_threshold must lie in [0, 1), got {modal_threshold!r}")
        self.A, self.B, self.B_prev, self.Cy = A, B, B_prev, Cy
        self.n_state, self.n_inputs, self.n_obs = nz, m, r
        self.modal_threshold = float(modal_threshold)

        # retained (slow) basis Q1 with A Q1 = Q1 T11, and the fast block's radius
        self.truncation_note = ""
        k, Q1, T11, fast = nz, np.eye(nz), A, np.zeros(0)
        if self.modal_threshold > 0.0:
            thr = self.modal_threshold
            try:
                T, Z, k = sla.schur(A, output="real", sort=lambda re, im: math.hypot(re, im) >= thr)
                Q1, T11 = Z[:, :k], T[:k, :k]
                fast = np.abs(np.linalg.eigvals(T[k:, k:])) if k < nz else np.zeros(0)
            except (np.linalg.LinAlgError, sla.LinAlgError) as exc:
                # reordering failed (ill-conditioned eigenvalue clusters): solve the full DARE
                k, Q1, T11, fast = nz, np.eye(nz), A, np.zeros(0)
                self.truncation_note = f"modal truncation skipped, full DARE solved: {exc}"
        self.n_retained = int(k)
        _check_detectable(T11, Q1, Cy)

        # DARE on the retained modes and the disturbance
        Pi = np.zeros((nz + r, k + r))
        Pi[:nz, :k] = Q1
        Pi[nz:, k:] = np.eye(r)
        A_r = np.zeros((k + r, k + r))
        A_r[:k, :k] = T11
        A_r[k:, k:] = np.eye(r)
        C_r = np.hstack([Cy @ Q1, np.eye(r)])
        Q_r = Pi.T @ Qp @ Pi
        Q_r = 0.5 * (Q_r + Q_r.T)
        self.dare_note = ""
        try:
            # doubling: residual ~1e-14 in 0.1 s on the paper's filters (n = 266), where
            # scipy's QZ method leaves 1e-6 to 1e-8 in 1.1 s and its reordering can fail
            # (paper12: 108 slow modes beside 168 disturbance states on the unit circle)
            P = dare_by_doubling(A_r.T, C_r.T, Q_r, Rm)
        except RiccatiError as exc:
            P = sla.solve_discrete_are(A_r.T, C_r.T, Q_r, Rm)
            self.dare_note = f"solved by scipy's QZ method (doubling: {exc})"
        if not np.all(np.isfinite(P)):
            raise RiccatiError("the Kalman DARE returned non-finite values")
        S = C_r @ P @ C_r.T + Rm
        L_r = sla.solve(S, C_r @ P, assume_a="pos").T  # P C̄ᵀ S⁻¹, S symmetric
        resid = (A_r @ P @ A_r.T - A_r @ P @ C_r.T @ L_r.T @ A_r.T + Q_r) - P
        self.dare_residual = float(np.linalg.norm(resid) / max(np.linalg.norm(P), np.finfo(float).tiny))
        err_map = (np.eye(k + r) - L_r @ C_r) @ A_r
        rho_r = float(np.max(np.abs(np.linalg.eigvals(err_map))))
        self.spectral_radius = max(rho_r, float(fast.max()) if fast.size else 0.0)
        if not (np.all(np.isfinite(L_r)) and self.spectral_radius < 1.0):
            raise RiccatiError(
                f"the Kalman gain does not stabilise the estimation error "
                f"(spectral radius {self.spectral_radius:.9g})"
            )
        self.prior_cov = P
        self.gain = Pi @ L_r  # ((nz + r), r)

        self._z = np.zeros(nz) if z0 is None else self._vector("z0", z0, nz)
        self._d = np.zeros(r) if d0 is None else self._vector("d0", d0, r)
        self._u_prev = np.zeros(m)
        self._free = None            # A z + B_prev u_prev, once `prepare` computed it
        self.noise_trace = float(np.trace(Rm))   # tr(R) [m²]: the innovation's scale
        self.fast_gain = None        # `with_fast_gain`: L_f, and when it is used
        self.switch_nis = 0.0
        self.switch_hold = 0
        self._hold = 0               # steps of L_f left after the last switch

    def with_fast_gain(self, fast_gain, switch_nis: float, switch_hold: int) -> "OffsetFreeKalman":
        """This filter with the second gain L_f = ``fast_gain`` ((nz + r), r) used while the
        innovation is far outside the noise (the class docstring): ‖ν‖²/tr(R) > ``switch_nis``
        (> 0) and ``switch_hold`` (≥ 1) steps from the last such one. Returns self."""
        L = _as_matrix("fast_gain", fast_gain, self.gain.shape)
        if not (isinstance(switch_nis, numbers.Real) and switch_nis > 0):
            raise EstimatorError(f"switch_nis must be > 0, got {switch_nis!r}")
        if isinstance(switch_hold, bool) or not isinstance(switch_hold, numbers.Integral) \
                or switch_hold < 1:
            raise EstimatorError(f"switch_hold must be an integer >= 1, got {switch_hold!r}")
        self.fast_gain, self.switch_nis, self.switch_hold = L, float(switch_nis), int(switch_hold)
        return self

    def _hold_at(self, nu: np.ndarray) -> int:
        """The steps of L_f from this one on, after an innovation ν (0: L this step)."""
        if self.fast_gain is None:
            return 0
        return self.switch_hold if float(nu @ nu) > self.switch_nis * self.noise_trace \
            else self._hold

    def uses_fast_gain(self, nu: np.ndarray) -> bool:
        """Whether the update with the innovation ν (r,) [m] uses L_f (the state unchanged)."""
        return self._hold_at(np.asarray(nu, dtype=float)) > 0

    def _gain_for(self, nu: np.ndarray) -> np.ndarray:
        """The gain of the update with ν, and the steps of L_f left after it."""
        h = self._hold_at(nu)
        self._hold = max(h - 1, 0)
        return self.fast_gain if h > 0 else self.gain

    def fresh(self) -> "OffsetFreeKalman":
        """A filter with these (shared, read-only) matrices and a state of its own: every agent
        of a run starts from the one computed filter (launcher/system.py) without copying its
        matrices (they may be mapped read-only from the offline cache)."""
        new = copy.copy(self)
        new._z, new._d, new._u_prev = self._z.copy(), self._d.copy(), self._u_prev.copy()
        new._free = None
        new._hold = 0
        return new

    @staticmethod
    def _vector(name: str, v, n: int) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        if v.shape != (n,):
            raise EstimatorError(f"{name} must have shape ({n},), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise EstimatorError(f"{name} has non-finite entries")
        return v.copy()

    def update(self, y, true_state=None) -> StateEstimate:
        """Measurement update with y_k (r,) [m]: ξ ← ξ + L (y − Cy z − d).
        ``true_state`` is ignored (it is there so that `TruthEstimator` and this
        class are called alike). Returns the filtered estimate at step k."""
        y = self._vector("y", y, self.n_obs)
        innovation = y - self.Cy @ self._z - self._d
        corr = self._gain_for(innovation) @ innovation
        self._z += corr[: self.n_state]
        self._d += corr[self.n_state :]
        self._free = None
        return self.estimate

    def prior(self, u=None) -> Prior:
        """The prediction ξ⁻ for the input u (m,) [V] over the next period (None: none, the
        state as it is) and ŷ⁻, without changing the filter: ξ⁻ depends on the input only, so an
        agent computes it when its step ends for the command it expects (docs/design.md
        section 7); `commit` then applies it with the measurement's innovation."""
        if u is None:
            z = self._z.copy()
        else:
            u = self._vector("u", u, self.n_inputs)
            free = self._free if self._free is not None else self.A @ self._z + self.B_prev @ self._u_prev
            z = free + self.B @ u
        return Prior(u=u, z=z, d=self._d.copy(), y=self.Cy @ z + self._d)

    def innovation(self, prior: Prior, y) -> np.ndarray:
        """ν = y − ŷ⁻ (r,) [m] of measurement y (r,) against ``prior``."""
        return self._vector("y", y, self.n_obs) - prior.y

    def commit(self, prior: Prior, nu: np.ndarray) -> None:
        """ξ ← ξ⁻ + L ν: ``prior``'s time update and the measurement update with innovation ν
        (the same filter as `predict` then `update`, its sums in another order)."""
        corr = self._gain_for(nu) @ nu
        self._z = prior.z + corr[: self.n_state]
        self._d = prior.d + corr[self.n_state :]
        if prior.u is not None:
            self._u_prev = prior.u
        self._free = None

    def prepare(self) -> None:
        """The part of the next time update that does not depend on the next input,
        A z + B_prev u_prev, computed now for `predict` (off the measurement's critical path
        when called while the plant runs; an agent's innovation form computes the whole prior
        then instead, `prior`)."""
        self._free = self.A @ self._z + self.B_prev @ self._u_prev

    def predict(self, u) -> None:
        """Time update with the input u (m,) [V] applied over the next period:
        z ← (A z + B_prev u_prev) + B u, d unchanged; u becomes u_prev. The bracket is the one
        `prepare` computed, if it was called since the last update (the same numbers)."""
        u = self._vector("u", u, self.n_inputs)
        if self._free is None:
            self.prepare()
        self._z = self._free + self.B @ u
        self._free = None
        self._u_prev = u

    @property
    def estimate(self) -> StateEstimate:
        """The current estimate (copies)."""
        return StateEstimate(z=self._z.copy(), d=self._d.copy())

    def snapshot(self) -> np.ndarray:
        """Everything the filter carries between steps, (z, d, u_prev, h) (nz + r + m + 1,),
        h the steps of the fast gain left (0 with one gain): what an agent hands to one that
        (re)joined (`load`)."""
        return np.concatenate([self._z, self._d, self._u_prev, [float(self._hold)]])

    def load(self, state: np.ndarray) -> None:
        """Continue from another filter's `snapshot` (of these very matrices): the same numbers
        and the same gains from then on. EstimatorError if h is not a whole number of steps
        below ``switch_hold`` (0 with one gain)."""
        nz, r, m = self._z.size, self._d.size, self._u_prev.size
        state = self._vector("state", state, nz + r + m + 1)
        hold = state[-1]
        if not (hold == int(hold) and 0 <= hold < max(self.switch_hold, 1)):
            raise EstimatorError(f"state's fast-gain steps must be a whole number in "
                                 f"[0, {max(self.switch_hold - 1, 0)}], got {hold!r}")
        self._z, self._d = state[:nz].copy(), state[nz:nz + r].copy()
        self._u_prev, self._hold = state[nz + r:nz + r + m].copy(), int(hold)
        self._free = None

    @property
    def state(self) -> np.ndarray:
        """Plant-state estimate z = (x, ẋ) (2n,) (a copy)."""
        return self._z.copy()

    @property
    def disturbance(self) -> np.ndarray:
        """Output-disturbance estimate d (r,) [m] (a copy)."""
        return self._d.copy()


def dare_by_doubling(a, b, q, r, tol: float = 1e-13, max_iter: int = 100) -> np.ndarray:
    """The stabilising solution X (n, n) of the DARE X = aᵀ X a − aᵀ X b (r + bᵀ X b)⁻¹ bᵀ X a + q
    (scipy.linalg.solve_discrete_are's convention: a (n, n), b (n, m), q (n, n) PSD, r (m, m)
    PD) by the structured doubling algorithm (Chu, Fan, Lin, Wang 2004, Linear Algebra Appl.
    379): A₀ = a, G₀ = b r⁻¹ bᵀ, H₀ = q; with W = I + G H,
    A⁺ = A W⁻¹ A, G⁺ = G + A W⁻¹ G Aᵀ, H⁺ = H + Aᵀ H W⁻¹ A; H → X quadratically when (a, b)
    is stabilisable and (q, a) detectable (eigenvalues of a on the unit circle included, where
    the QZ reordering of the Schur method can fail). Stops when ‖H⁺ − H‖_F ≤ tol ‖H⁺‖_F;
    RiccatiError if that takes more than ``max_iter`` doublings or a W is singular."""
    n = a.shape[0]
    A, H = np.array(a, dtype=float), 0.5 * (q + q.T)
    G = b @ sla.solve(r, b.T, assume_a="pos")
    G = 0.5 * (G + G.T)
    eye = np.eye(n)
    for _ in range(max_iter):
        W = eye + G @ H
        try:
            WA = np.linalg.solve(W, A)                          # W⁻¹ A
            WG = np.linalg.solve(W, G)                          # W⁻¹ G
        except np.linalg.LinAlgError as exc:
            raise RiccatiError(f"doubling for the DARE: I + G H is singular ({exc})") from exc
        H_new = H + A.T @ H @ WA          # Aᵀ H W⁻¹ A (H W⁻¹ = W⁻ᵀ H for symmetric G, H)
        H_new = 0.5 * (H_new + H_new.T)
        G_new = G + A @ WG @ A.T
        A = A @ WA
        G = 0.5 * (G_new + G_new.T)
        if not np.all(np.isfinite(H_new)):
            raise RiccatiError("doubling for the DARE diverged (non-finite iterate)")
        done = np.linalg.norm(H_new - H) <= tol * np.linalg.norm(H_new)
        H = H_new
        if done:
            return H
    raise RiccatiError(f"doubling for the DARE did not converge in {max_iter} doublings")


#: The default filter's two gains (docs/design.md section 7; the run options --kalman-state,
#: --kalman-fast, --kalman-switch take their defaults from here): a slow gain of state share
#: 0.01 (little DIC noise passed into the commands) and a fast one of 0.3 (an impulse taken up
#: in a few steps), the fast one used from an innovation whose mean square per point exceeds
#: 2.5 σ² and for the 4 steps after. One gain cannot meet the impulse and the drift goals.
STATE_NOISE_RATIO = 0.01
FAST_STATE_NOISE_RATIO = 0.3
SWITCH_NIS = 2.5
SWITCH_HOLD = 5


def default_kalman(M, C, K, D, obs_local, ts, substeps, sigma, alpha, delta, *,
                   state_noise_ratio: float = STATE_NOISE_RATIO,
                   disturbance_noise_ratio: float = 0.1, modal_threshold: float = 0.05,
                   fast_state_noise_ratio: float | None = FAST_STATE_NOISE_RATIO,
                   switch_nis: float = SWITCH_NIS, switch_hold: int = SWITCH_HOLD
                   ) -> OffsetFreeKalman:
    """`OffsetFreeKalman` on the reduced model's `discrete_period_model` with this
    project's default covariances (docs/design.md section 7):

    - measurement noise: R = σ² I_r, σ [m] the DIC noise (1e-5 m by default
      elsewhere); σ must be > 0;
    - state: a white random load f_k held over each period with covariance
      s² M. In M-orthonormal modes this is the same white forcing on every
      mode, so no weighting between metres and radians has to be chosen; its
      effect on z is w_z = B_f f_k (B_f the period model's input map for a
      unit load on every DOF). s is set so that the resulting one-period
      displacement at the observed DOFs has RMS state_noise_ratio·σ;
    - disturbance: a random walk on every observed point, std
      disturbance_noise_ratio·σ per period;
    - gain on the modes with |λ| ≥ modal_threshold (see `OffsetFreeKalman`);
    - ``fast_state_noise_ratio`` (None: one gain): a second gain from the same model with that
      state_noise_ratio, used while ‖ν‖²/tr(R) > ``switch_nis`` and ``switch_hold`` steps
      after (`OffsetFreeKalman.with_fast_gain`); by default the two gains above
      (`STATE_NOISE_RATIO`, `FAST_STATE_NOISE_RATIO`).

    M, C, K (n, n), D (n, m) the reduced model; obs_local (r,) observed DOFs;
    ts [s]; substeps, alpha, delta: the plant's integrator.
    """
    M, C, K, D = _check_model(M, C, K, D)
    n = M.shape[0]
    try:
        obs = _check_obs(obs_local, n)
    except PredictionError as exc:
        raise EstimatorError(str(exc)) from exc
    for name, val in (("sigma", sigma), ("state_noise_ratio", state_noise_ratio),
                      ("disturbance_noise_ratio", disturbance_noise_ratio),
                      *((("fast_state_noise_ratio", fast_state_noise_ratio),)
                        if fast_state_noise_ratio is not None else ())):
        if isinstance(val, bool) or not isinstance(val, numbers.Real) or not (math.isfinite(val) and val > 0):
            raise EstimatorError(f"{name} must be finite and > 0, got {val!r}")
    r, m = obs.size, D.shape[1]
    try:
        Lm = np.linalg.cholesky(0.5 * (M + M.T))
    except np.linalg.LinAlgError as exc:
        raise EstimatorError("M must be symmetric positive definite for the default covariances") from exc
    # one period model for the inputs D and the load f = Lm ε (cov M): B_f Lm = G (2n, n)
    ext = discrete_period_model(M, C, K, np.hstack([D, Lm]), ts, substeps, alpha, delta)
    pm = PeriodModel(A=ext.A, B=ext.B[:, :m], B_prev=ext.B_prev[:, :m], ts=ext.ts,
                     substeps=ext.substeps, alpha=ext.alpha, delta=ext.delta)
    G = ext.B[:, m:]
    Cy = np.zeros((r, 2 * n))
    Cy[np.arange(r), obs] = 1.0
    out_var = float(np.mean(np.sum((Cy @ G) ** 2, axis=1)))  # mean_i (Cy G Gᵀ Cyᵀ)_ii
    if not out_var > 0.0:
        raise EstimatorError("a random load does not move the observed DOFs (check obs_local and M, K)")
    def kalman(ratio):
        Q = np.zeros((2 * n + r, 2 * n + r))
        Q[: 2 * n, : 2 * n] = (ratio * sigma) ** 2 / out_var * (G @ G.T)
        Q[2 * n :, 2 * n :] = (disturbance_noise_ratio * sigma) ** 2 * np.eye(r)
        return OffsetFreeKalman(pm.A, pm.B, Cy, Q, sigma**2 * np.eye(r), B_prev=pm.B_prev,
                                modal_threshold=modal_threshold)

    kf = kalman(state_noise_ratio)
    if fast_state_noise_ratio is None:
        return kf
    return kf.with_fast_gain(kalman(fast_state_noise_ratio).gain, switch_nis, switch_hold)


# --------------------------------------------------------------------------- truth


class TruthEstimator:
    """``--estimator truth``: the exact plant state restricted to the retained
    DOFs (docs/design.md section 7), for verification.

    ``retained`` (nr,) indices of the reduced model's DOFs among the plant's
    n_full free DOFs (a Guyan reduction keeps those DOFs as they are);
    ``n_obs`` r, the length of the (zero) disturbance. ``update(y, true_state)``
    takes the plant's state as (x, ẋ) (2·n_full,) or (x, ẋ, ẍ) (3·n_full,) and
    returns z = (x[retained], ẋ[retained]), d = 0; y is checked for shape
    only. ``predict(u)`` does nothing.
    """

    innovation_form = False

    def __init__(self, retained, n_full: int, n_obs: int):
        if isinstance(n_full, bool) or not isinstance(n_full, numbers.Integral) or n_full < 1:
            raise EstimatorError(f"n_full must be an integer ≥ 1, got {n_full!r}")
        if isinstance(n_obs, bool) or not isinstance(n_obs, numbers.Integral) or n_obs < 0:
            raise EstimatorError(f"n_obs must be an integer ≥ 0, got {n_obs!r}")
        try:
            self.retained = _check_obs(retained, int(n_full))
        except PredictionError as exc:
            raise EstimatorError(str(exc).replace("obs_local", "retained")) from exc
        self.n_full, self.n_obs = int(n_full), int(n_obs)
        nr = self.retained.size
        self._z = np.zeros(2 * nr)
        self._d = np.zeros(self.n_obs)

    def update(self, y, true_state=None) -> StateEstimate:
        """z = (x, ẋ) of the retained DOFs from ``true_state`` ((2 or 3)·n_full,)."""
        y = np.asarray(y, dtype=float)
        if y.shape != (self.n_obs,):
            raise EstimatorError(f"y must have shape ({self.n_obs},), got {y.shape}")
        if true_state is None:
            raise EstimatorError("the truth estimator needs the plant's true state")
        s = np.asarray(true_state, dtype=float).ravel()
        if s.size not in (2 * self.n_full, 3 * self.n_full):
            raise EstimatorError(
                f"true_state must hold (x, ẋ) or (x, ẋ, ẍ) of {self.n_full} DOFs, got {s.size} values"
            )
        if not np.all(np.isfinite(s[: 2 * self.n_full])):
            raise EstimatorError("true_state has non-finite entries")
        self._z = np.concatenate([s[self.retained], s[self.n_full + self.retained]])
        return self.estimate

    def predict(self, u) -> None:
        """Nothing to do: the next update brings the exact state."""

    def prepare(self) -> None:
        """Nothing to prepare."""

    @property
    def estimate(self) -> StateEstimate:
        return StateEstimate(z=self._z.copy(), d=self._d.copy())

    @property
    def state(self) -> np.ndarray:
        return self._z.copy()

    @property
    def disturbance(self) -> np.ndarray:
        return self._d.copy()
