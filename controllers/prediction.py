"""Explicit Newmark prediction of a reduced model (docs/design.md sections 3 and 5,
paper eqs. 27–32 and 41).

Model: M ẍ + C ẋ + K x = D u over n reduced DOFs (dense (n, n) matrices
[kg, N·s/m, N/m and their rotational equivalents], D (n, m) [N/V]); inputs
u (m,) [V]; state z = (x, ẋ) (2n,) [m, rad, m/s, rad/s]; outputs at prediction
point q: y_q = [x_obs; ẋ_obs] (2r,) [m; m/s], the displacements and velocities
of the r observed DOFs ``obs_local``.

This module holds

- `newmark_one_step_map`: the explicit Newmark step v_q = Φ v_{q−1} + Γ u_q,
  v = (x, ẋ, ẍ) (3n,) (eqs. 27–29);
- `initial_state_map`: v_0 = g1 z + g2 u_0 (eqs. 30–31);
- `consistent_step_map`: the same step written on z = (x, ẋ) alone,
  z_q = Ψ z_{q−1} + Θ0 u_{q−1} + Θ1 u_q, exact because every Newmark step ends
  in equilibrium (see its docstring); used for fast prediction matrices and by
  the estimator's sampling-period model;
- `input_schedule`: the 0/1 matrix E mapping decision moves to the input u_q at
  every prediction point (input blocks of whole sampling periods, or the
  paper's free moves);
- `prediction_matrices`: Y = H z + W U over q = 1..N (eq. 41), as a
  `Prediction`.
"""
from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from numerics.newmark import newmark_coefficients

MOVES = ("blocks", "free")

#: Relative tolerance for "T = N·η is a whole number of sampling periods" and for
#: placing a prediction step's midpoint on a block boundary.
_GRID_RTOL = 1e-9


class PredictionError(ValueError):
    """Invalid matrices, parameters or schedule for the Newmark prediction."""


# --------------------------------------------------------------------------- validation


def _dense(name: str, A) -> np.ndarray:
    if sp.issparse(A):
        A = A.toarray()
    A = np.asarray(A, dtype=float)
    if not np.all(np.isfinite(A)):
        raise PredictionError(f"{name} has non-finite entries")
    return A


def _check_model(M, C, K, D) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Dense float copies of M, C, K (n, n) and D (n, m), shapes checked."""
    M, C, K, D = (_dense(name, A) for name, A in (("M", M), ("C", C), ("K", K), ("D", D)))
    if M.ndim != 2 or M.shape[0] != M.shape[1] or M.shape[0] == 0:
        raise PredictionError(f"M must be a non-empty square (n, n) matrix, got shape {M.shape}")
    n = M.shape[0]
    for name, A in (("C", C), ("K", K)):
        if A.shape != (n, n):
            raise PredictionError(f"{name} must have the shape of M {(n, n)}, got {A.shape}")
    if D.ndim == 1:
        D = D.reshape(n, 1) if D.size == n else D
    if D.ndim != 2 or D.shape[0] != n or D.shape[1] == 0:
        raise PredictionError(f"D must be (n, m) = ({n}, m ≥ 1), got shape {D.shape}")
    return M, C, K, D


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise PredictionError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise PredictionError(f"{name} must be finite and > 0, got {value!r}")
    return value


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise PredictionError(f"{name} must be an integer, got {value!r}")
    if int(value) < minimum:
        raise PredictionError(f"{name} must be ≥ {minimum}, got {value!r}")
    return int(value)


def _check_newmark(alpha, delta) -> tuple[float, float]:
    alpha = _check_positive("Newmark alpha", alpha)
    if isinstance(delta, bool) or not isinstance(delta, numbers.Real) or not (
        math.isfinite(float(delta)) and float(delta) >= 0.5
    ):
        raise PredictionError(f"Newmark delta must be finite and ≥ 0.5, got {delta!r}")
    return alpha, float(delta)


def _check_obs(obs_local, n: int) -> np.ndarray:
    obs = np.asarray(obs_local)
    if obs.ndim != 1 or obs.size == 0:
        raise PredictionError(f"obs_local must be a non-empty 1-D index array, got shape {obs.shape}")
    if not np.issubdtype(obs.dtype, np.integer):
        if not (np.issubdtype(obs.dtype, np.floating) and np.all(obs == np.round(obs))):
            raise PredictionError(f"obs_local must hold integer indices, got dtype {obs.dtype}")
        obs = obs.astype(np.int64)
    if obs.min() < 0 or obs.max() >= n:
        raise PredictionError(f"obs_local indices must lie in [0, {n}), got [{obs.min()}, {obs.max()}]")
    if np.unique(obs).size != obs.size:
        raise PredictionError("obs_local has repeated indices")
    return obs.astype(np.int64)


def _solve(A: np.ndarray, B: np.ndarray, what: str) -> np.ndarray:
    """A⁻¹ B through one LU factorisation (A (n, n) dense, B (n, k))."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sla.LinAlgWarning)  # zero pivots are checked below
            lu = sla.lu_factor(A, check_finite=False)
        if np.any(np.diag(lu[0]) == 0.0):
            raise np.linalg.LinAlgError("exactly zero pivot")
        X = sla.lu_solve(lu, B, check_finite=False)
    except (np.linalg.LinAlgError, sla.LinAlgError, ValueError) as exc:
        raise PredictionError(f"{what} is singular: {exc}") from exc
    if not np.all(np.isfinite(X)):
        raise PredictionError(f"{what} is singular (non-finite solution)")
    return X


# --------------------------------------------------------------------------- maps


def newmark_one_step_map(M, C, K, D, dt, alpha=0.25, delta=0.5) -> tuple[np.ndarray, np.ndarray]:
    """Explicit Newmark step v_q = Φ v_{q−1} + Γ u_q (docs/design.md sections 3 and 5,
    paper eqs. 27–29), v = (x, ẋ, ẍ) (3n,).

    With K̄ = K + c0 M + c1 C and G = [c0 M + c1 C, c2 M + c4 C, c3 M + c5 C] (n, 3n):

        x_q = K̄⁻¹ (G v_{q−1} + D u_q)
        ẍ_q = c0 (x_q − x_{q−1}) − c2 ẋ_{q−1} − c3 ẍ_{q−1}
        ẋ_q = ẋ_{q−1} + c6 ẍ_{q−1} + c7 ẍ_q

    u_q (m,) [V] is the input over the step (the load D u_q acts at the step's
    end). M, C, K (n, n), D (n, m); dt [s]; alpha, delta the Newmark
    parameters (the paper's ¼, ½ by default). Returns Φ (3n, 3n), Γ (3n, m).
    """
    M, C, K, D = _check_model(M, C, K, D)
    dt = _check_positive("dt", dt)
    alpha, delta = _check_newmark(alpha, delta)
    n, m = D.shape
    c0, c1, c2, c3, c4, c5, c6, c7 = newmark_coefficients(dt, alpha, delta)
    kbar = K + c0 * M + c1 * C
    G = np.hstack([c0 * M + c1 * C, c2 * M + c4 * C, c3 * M + c5 * C])
    sol = _solve(kbar, np.hstack([G, D]), "effective stiffness K̄ = K + c0 M + c1 C")
    Ax, Bx = sol[:, : 3 * n], sol[:, 3 * n :]
    eye = np.eye(n)
    # ẍ row: c0 x_q − [c0 I, c2 I, c3 I] v_{q−1}
    Aa = c0 * Ax
    Aa[:, :n] -= c0 * eye
    Aa[:, n : 2 * n] -= c2 * eye
    Aa[:, 2 * n :] -= c3 * eye
    # ẋ row: [0, I, c6 I] v_{q−1} + c7 ẍ_q
    Av = c7 * Aa
    Av[:, n : 2 * n] += eye
    Av[:, 2 * n :] += c6 * eye
    Phi = np.vstack([Ax, Av, Aa])
    Gamma = np.vstack([Bx, c7 * c0 * Bx, c0 * Bx])
    return Phi, Gamma


def initial_state_map(M, C, K, D) -> tuple[np.ndarray, np.ndarray]:
    """Initial Newmark state v_0 = g1 z + g2 u_0 (docs/design.md section 5, paper eqs. 30–31).

    z = (x_0, ẋ_0) (2n,); the acceleration is the equilibrium one,
    ẍ_0 = M⁻¹ (D u_0 − C ẋ_0 − K x_0):

        g1 = [[I, 0], [0, I], [−M⁻¹K, −M⁻¹C]] (3n, 2n),   g2 = [0; 0; M⁻¹D] (3n, m).

    M, C, K (n, n) [kg, N·s/m, N/m], D (n, m) [N/V].
    """
    M, C, K, D = _check_model(M, C, K, D)
    n, m = D.shape
    sol = _solve(M, np.hstack([K, C, D]), "mass matrix M")
    g1 = np.zeros((3 * n, 2 * n))
    g1[: 2 * n, : 2 * n] = np.eye(2 * n)
    g1[2 * n :, :n] = -sol[:, :n]
    g1[2 * n :, n:] = -sol[:, n : 2 * n]
    g2 = np.zeros((3 * n, m))
    g2[2 * n :] = sol[:, 2 * n :]
    return g1, g2


def consistent_step_map(M, C, K, D, dt, alpha=0.25, delta=0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Newmark step on z = (x, ẋ) alone (docs/design.md sections 3 and 5):

        z_q = Ψ z_{q−1} + Θ0 u_{q−1} + Θ1 u_q,
        Ψ = P Φ g1 (2n, 2n),  Θ0 = P Φ g2 (2n, m),  Θ1 = P Γ (2n, m),

    P = [I_2n, 0] picks (x, ẋ) out of v. Exact for any (α, δ): eliminating
    ẍ_q and ẋ_q from the step's K̄-solve gives M ẍ_q + C ẋ_q + K x_q = D u_q,
    so every step ends in equilibrium with its own load and
    v_q = g1 z_q + g2 u_q for q ≥ 1; v_0 = g1 z_0 + g2 u_0 by eq. 30–31. The
    previous input u_{q−1} enters through ẍ_{q−1}. With α = ¼, δ = ½ (the
    trapezoidal rule) Θ0 = Θ1: the state depends only on u_{q−1} + u_q.

    Shapes and units as `newmark_one_step_map`. Returns (Ψ, Θ0, Θ1).
    """
    Phi, Gamma = newmark_one_step_map(M, C, K, D, dt, alpha, delta)
    g1, g2 = initial_state_map(M, C, K, D)
    n2 = g1.shape[1]
    # g1 = [I_2n; g1_a], g2 = [0; g2_a]: only the acceleration rows need products
    Psi = Phi[:n2, :n2] + Phi[:n2, n2:] @ g1[n2:]
    theta0 = Phi[:n2, n2:] @ g2[n2:]
    theta1 = Gamma[:n2].copy()
    return Psi, theta0, theta1


# --------------------------------------------------------------------------- input schedule


def input_schedule(n_points, eta, ts, n_blocks, moves="blocks", block_periods=None) -> np.ndarray:
    """0/1 matrix E ((N+1), n_moves): u_q = U E[q]ᵀ maps the decision moves
    U (m, n_moves) [V] to the input u_q at prediction points q = 0..N
    (docs/design.md section 5).

    ``moves="blocks"``: the horizon T = N·η [s] must be a whole number
    n_per = T/ts of sampling periods ts [s]; ``n_blocks`` blocks, block b
    held over periods [b·L, (b+1)·L) with L = ceil(n_per / n_blocks), the last
    block running to T (it must not be empty). The input of the initial
    state (eq. 31) is block 0: u_0 = block 0. Step q ≥ 1 covers the interval
    ((q−1)η, qη]; its input u_q is the block that contains the interval's
    midpoint (q − ½)η, blocks taken as half-open intervals (b·L·ts, (b+1)·L·ts]
    like the plant's zero-order hold (a midpoint on a block boundary goes to
    the earlier block). When η divides ts the rule is exact; when a step
    straddles a block boundary the block covering most of the step wins.
    Every block must drive at least one u_q, otherwise its value would not
    enter the prediction.

    ``block_periods`` (a sequence of n_blocks whole numbers of sampling periods summing to T/ts):
    uneven blocks, block b held over its own periods (short blocks first and long ones later
    put the decisions where the transient is); step q ≥ 1 takes the block of the period that
    contains its midpoint, by the same rule.

    ``moves="free"``: the paper's literal parametrisation, N + 1 free moves
    u_0..u_N, E = I (ts and n_blocks are not used).

    Raises PredictionError on invalid values.
    """
    n_points = _check_int("n_points", n_points, 1)
    eta = _check_positive("eta", eta)
    if moves not in MOVES:
        raise PredictionError(f"moves must be one of {MOVES}, got {moves!r}")
    if moves == "free":
        return np.eye(n_points + 1)
    ts = _check_positive("ts", ts)
    n_blocks = _check_int("n_blocks", n_blocks, 1)
    periods = n_points * eta / ts
    n_per = int(round(periods))
    if n_per < 1 or abs(periods - n_per) > _GRID_RTOL * max(1.0, periods):
        raise PredictionError(
            f"horizon T = N·η = {n_points}·{eta} = {n_points * eta:.6g} s is not a whole number "
            f"of sampling periods ts = {ts} s (T/ts = {periods:.9g})"
        )
    if n_blocks > n_per:
        raise PredictionError(
            f"n_blocks = {n_blocks} exceeds the {n_per} sampling periods of the horizon"
        )
    if block_periods is not None:
        return _uneven_schedule(n_points, eta, ts, n_per, n_blocks, block_periods)
    L = -(-n_per // n_blocks)
    if (n_blocks - 1) * L >= n_per:
        raise PredictionError(
            f"{n_blocks} blocks of L = ceil({n_per}/{n_blocks}) = {L} periods leave the last "
            f"block empty (horizon of {n_per} periods); use at most {-(-n_per // L)} blocks"
        )
    # midpoint of step q in block lengths; block b holds (b, b+1] there
    mid = (np.arange(1, n_points + 1) - 0.5) * eta / (ts * L)
    block = np.ceil(mid - _GRID_RTOL * np.maximum(1.0, mid)).astype(np.int64) - 1
    block = np.clip(block, 0, n_blocks - 1)
    E = np.zeros((n_points + 1, n_blocks))
    E[0, 0] = 1.0
    E[np.arange(1, n_points + 1), block] = 1.0
    unused = np.flatnonzero(E.sum(axis=0) == 0)
    if unused.size:
        raise PredictionError(
            f"blocks {unused.tolist()} drive no prediction point: with η = {eta} s and "
            f"blocks of {L}·ts = {L * ts:.6g} s their values would not enter the prediction; "
            "use fewer blocks or more prediction points"
        )
    return E


def _uneven_schedule(n_points, eta, ts, n_per, n_blocks, periods) -> np.ndarray:
    """`input_schedule` for blocks of ``periods`` sampling periods each."""
    periods = [int(p) for p in periods]
    if len(periods) != n_blocks or min(periods) < 1 or sum(periods) != n_per:
        raise PredictionError(
            f"block periods {periods} must be {n_blocks} whole numbers ≥ 1 summing to the "
            f"{n_per} sampling periods of the horizon")
    owner = np.repeat(np.arange(n_blocks), periods)            # period -> its block
    mid = (np.arange(1, n_points + 1) - 0.5) * eta / ts         # midpoints in periods
    period = np.ceil(mid - _GRID_RTOL * np.maximum(1.0, mid)).astype(np.int64) - 1
    E = np.zeros((n_points + 1, n_blocks))
    E[0, 0] = 1.0
    E[np.arange(1, n_points + 1), owner[np.clip(period, 0, n_per - 1)]] = 1.0
    unused = np.flatnonzero(E.sum(axis=0) == 0)
    if unused.size:
        raise PredictionError(
            f"blocks {unused.tolist()} drive no prediction point (η = {eta} s against their "
            f"{[periods[b] for b in unused]} periods of {ts} s); use more prediction points")
    return E


# --------------------------------------------------------------------------- prediction


@dataclass(frozen=True, eq=False)
class Prediction:
    """Stacked prediction Y = H z + W U (paper eq. 41, docs/design.md section 5).

    Y (N·2r,) stacks q = 1..N, each block [x_obs (r) [m]; ẋ_obs (r) [m/s]];
    z = (x, ẋ) (2n,); U (m·n_moves,) is an (m, n_moves) array of moves [V]
    flattened in C order (column index j·n_moves + b). H (N·2r, 2n),
    W (N·2r, m·n_moves). The columns of W belonging to input j are
    ``W[:, j*n_moves:(j+1)*n_moves]`` (this is how W_ii and W_ij of eq. 41 are
    cut out of one W over all predicted inputs).
    """

    H: np.ndarray
    W: np.ndarray
    n_points: int
    n_obs: int
    n_moves: int

    def offset(self, d: np.ndarray) -> np.ndarray:
        """Contribution (N·2r,) of a constant output disturbance d (r,) [m] (the estimator's
        offset-free state, docs/design.md section 7) to Y: d on every x_obs block, 0 on ẋ_obs.
        The offset-free prediction is Y = H z + W U + offset(d)."""
        d = np.asarray(d, dtype=float)
        if d.shape != (self.n_obs,):
            raise PredictionError(f"d must have shape ({self.n_obs},), got {d.shape}")
        return np.tile(np.concatenate([d, np.zeros(self.n_obs)]), self.n_points)

    def outputs(self, z: np.ndarray, U: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """Predicted outputs as an (N, 2, r) array: [q−1, 0] = x_obs, [q−1, 1] = ẋ_obs at
        point q, for z (2n,), U (m, n_moves) or (m·n_moves,) and an optional output
        disturbance d (r,)."""
        Y = self.H @ np.asarray(z, dtype=float) + self.W @ np.asarray(U, dtype=float).ravel()
        if d is not None:
            Y = Y + self.offset(d)
        return Y.reshape(self.n_points, 2, self.n_obs)


def prediction_matrices(M, C, K, D, obs_local, eta, n_points, E, alpha=0.25, delta=0.5) -> Prediction:
    """Prediction matrices H, W of Y = H z + W U (paper eqs. 29–32 and 41,
    docs/design.md section 5).

    The Newmark step of size η [s] (`newmark_one_step_map`) starts from
    v_0 = g1 z + g2 u_0 (`initial_state_map`) and is applied N times with
    inputs u_q = U E[q]ᵀ (`input_schedule`, E (N+1, n_moves)). Computed on
    z = (x, ẋ) through `consistent_step_map` (exact, see there):

        z_q = Ψ^q z_0 + Σ_{p<q} Ψ^{q−1−p} Θ0 u_p + Σ_{1≤p≤q} Ψ^{q−p} Θ1 u_p,

    propagating only the 2r observed rows S Ψ^j (S picks x_obs, ẋ_obs), so
    the cost is N products (2r, 2n)·(2n, 2n).

    M, C, K (n, n), D (n, m) the reduced model; obs_local (r,) indices of the
    observed DOFs; n_points N ≥ 1; alpha, delta the Newmark parameters.
    Returns a `Prediction` with H (N·2r, 2n), W (N·2r, m·n_moves).
    """
    M, C, K, D = _check_model(M, C, K, D)
    n, m = D.shape
    obs = _check_obs(obs_local, n)
    r = obs.size
    n_points = _check_int("n_points", n_points, 1)
    eta = _check_positive("eta", eta)
    E = _dense("E", E)
    if E.ndim != 2 or E.shape[0] != n_points + 1 or E.shape[1] == 0:
        raise PredictionError(f"E must be (N+1, n_moves) = ({n_points + 1}, ≥1), got shape {E.shape}")
    n_moves = E.shape[1]
    Psi, theta0, theta1 = consistent_step_map(M, C, K, D, eta, alpha, delta)
    rows = np.concatenate([obs, n + obs])
    N = n_points
    # R_j = S Ψ^j for j = 0..N; impulse responses R_j Θ0, R_j Θ1 for j = 0..N−1
    H = np.empty((N, 2 * r, 2 * n))
    G0 = np.empty((N, 2 * r, m))
    G1 = np.empty((N, 2 * r, m))
    step = np.hstack([Psi, theta0, theta1])  # one product per point: R_j [Ψ, Θ0, Θ1]
    n2 = 2 * n
    R = step[rows]  # [R_1, R_0 Θ0, R_0 Θ1]
    for j in range(N):
        H[j] = R[:, :n2]
        G0[j], G1[j] = R[:, n2 : n2 + m], R[:, n2 + m :]
        if j + 1 < N:
            R = R[:, :n2] @ step
    # Imp[q−1, p] (2r, m): response of y_q to u_p, p = 0..N
    Imp = np.zeros((N, N + 1, 2 * r, m))
    q_idx, p_idx = np.tril_indices(N, k=0)  # q−1 ≥ p, i.e. p ≤ q−1
    Imp[q_idx, p_idx] += G0[q_idx - p_idx]
    Imp[q_idx, p_idx + 1] += G1[q_idx - p_idx]  # p' = p + 1 ≤ q, lag q − p' = q_idx − p_idx
    W = np.einsum("qpij,pb->qijb", Imp, E, optimize=True).reshape(N * 2 * r, m * n_moves)
    return Prediction(H=H.reshape(N * 2 * r, 2 * n), W=W, n_points=N, n_obs=r, n_moves=n_moves)
