"""Newmark-β time integration of M ẍ + C ẋ + K x = f (docs/design.md section 3,
paper eqs. (13)–(18)).

Holds the integration constants c0..c7 (`NewmarkConstants`), the two
settings the project uses (`PAPER`: average acceleration α = ¼, δ = ½, the
controllers' prediction; `DISSIPATIVE`: δ = 0.6, α = (δ + ½)²/4 = 0.3025, the
plant's default, which damps the stiffest modes), the equivalent static
stiffness K̄ = K + c0 M + c1 C, and `NewmarkIntegrator`, which factorises K̄
once and advances the state (x, ẋ, ẍ) one step at a time.

States: x (n,) [m, rad], ẋ (n,) [m/s, rad/s], ẍ (n,) [m/s², rad/s²]; load
f (n,) [N, N·m] at the end of the step; step Δt [s].
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from numerics.newmark import COEFFICIENTS, newmark_coefficients


class NewmarkError(ValueError):
    """Invalid Newmark parameters, matrices or state vectors."""


class NewmarkSetting(NamedTuple):
    """A member (α, δ) of the Newmark family (the paper's notation); unpacks as
    ``alpha, delta = PAPER``."""

    alpha: float
    delta: float


#: The paper's average-acceleration rule: second order, no numerical damping.
PAPER = NewmarkSetting(alpha=0.25, delta=0.5)
#: Slightly dissipative member: δ = 0.6, α = (δ + ½)²/4 = 0.3025 (docs/design.md section 3).
DISSIPATIVE = NewmarkSetting(alpha=(0.6 + 0.5) ** 2 / 4.0, delta=0.6)

SETTINGS = {"paper": PAPER, "dissipative": DISSIPATIVE}

#: SuperLU options for the symmetric positive definite K̄ (see NewmarkIntegrator).
SUPERLU_OPTIONS = {"SymmetricMode": True, "DiagPivotThresh": 0.0}


def setting_by_name(name: str) -> NewmarkSetting:
    """The named Newmark setting: ``"paper"`` (`PAPER`) or ``"dissipative"`` (`DISSIPATIVE`)."""
    try:
        return SETTINGS[name]
    except KeyError:
        raise NewmarkError(
            f"unknown Newmark setting {name!r}; expected one of {sorted(SETTINGS)}"
        ) from None


@dataclass(frozen=True)
class NewmarkConstants:
    """Integration constants c0..c7 of docs/design.md section 3 (paper eqs. 13–18)
    for parameters α, δ and step Δt [s], as `numerics.newmark.newmark_coefficients` defines
    them.

    Requires Δt > 0, α > 0 and δ ≥ ½; unconditional stability further needs
    2α ≥ δ (both project settings satisfy it).
    """

    alpha: float
    delta: float
    dt: float
    c0: float = field(init=False)
    c1: float = field(init=False)
    c2: float = field(init=False)
    c3: float = field(init=False)
    c4: float = field(init=False)
    c5: float = field(init=False)
    c6: float = field(init=False)
    c7: float = field(init=False)

    def __post_init__(self):
        alpha, delta, dt = float(self.alpha), float(self.delta), float(self.dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise NewmarkError(f"time step must be finite and > 0, got dt={self.dt!r}")
        if not (math.isfinite(alpha) and alpha > 0.0):
            raise NewmarkError(f"Newmark alpha must be finite and > 0, got {self.alpha!r}")
        if not (math.isfinite(delta) and delta >= 0.5):
            raise NewmarkError(f"Newmark delta must be finite and >= 0.5, got {self.delta!r}")
        values = {"alpha": alpha, "delta": delta, "dt": dt,
                  **dict(zip(COEFFICIENTS, newmark_coefficients(dt, alpha, delta)))}
        for key, value in values.items():
            object.__setattr__(self, key, value)

    @classmethod
    def from_setting(cls, setting: NewmarkSetting, dt: float) -> "NewmarkConstants":
        """Constants for a setting (`PAPER`, `DISSIPATIVE`) and step Δt [s]."""
        return cls(setting.alpha, setting.delta, dt)


def effective_stiffness(M, C, K, consts: NewmarkConstants) -> sp.csc_matrix:
    """Equivalent static stiffness K̄ = K + c0 M + c1 C (docs/design.md section 3).

    M, C, K: (n, n) sparse or dense [kg, N·s/m, N/m]. Returns (n, n) CSC.
    """
    M, C, K = _as_square_sparse(M, C, K)
    return (K + consts.c0 * M + consts.c1 * C).tocsc()


def consistent_acceleration(M, C, K, f, x, v) -> np.ndarray:
    """Acceleration that satisfies the equation of motion: ẍ = M⁻¹ (f − C ẋ − K x)
    (docs/design.md section 5, eq. 31's ẍ_0).

    M, C, K: (n, n); f (n,) [N]; x (n,) [m]; v (n,) [m/s]. Returns ẍ (n,) [m/s²].
    """
    M, C, K = _as_square_sparse(M, C, K)
    n = M.shape[0]
    f, x, v = (_as_vector(name, arr, n) for name, arr in (("f", f), ("x", x), ("v", v)))
    rhs = f - C @ v - K @ x
    return np.asarray(spla.spsolve(M.tocsc(), rhs), dtype=float).reshape(n)


def factorize_effective_stiffness(kbar, rtol: float = 1e-8):
    """Sparse LU of K̄ (n, n) for repeated solves (docs/design.md section 3).

    First SuperLU with the minimum-degree ordering on Kᵀ + K, symmetric mode
    and diagonal pivots (`SUPERLU_OPTIONS`, DiagPivotThresh = 0: any nonzero
    diagonal entry is taken; the fast choice for a symmetric positive
    definite K̄); it is accepted if a solve with a seeded random
    right-hand side leaves a relative residual below ``rtol``. Otherwise (an
    indefinite or badly scaled user model) it falls back to scipy's default
    COLAMD ordering with partial pivoting. Returns (SuperLU object, name of
    the method used: ``"mmd-diagonal"`` or ``"colamd-pivot"``); raises
    NewmarkError if K̄ is singular.
    """
    kbar = sp.csc_matrix(kbar)
    b = np.random.default_rng(0).standard_normal(kbar.shape[0])
    try:
        lu = spla.splu(kbar, permc_spec="MMD_AT_PLUS_A", options=SUPERLU_OPTIONS)
        x = lu.solve(b)
        if np.all(np.isfinite(x)) and np.linalg.norm(kbar @ x - b) <= rtol * np.linalg.norm(b):
            return lu, "mmd-diagonal"
    except RuntimeError:  # singular on this path: let partial pivoting decide
        pass
    try:
        return spla.splu(kbar), "colamd-pivot"
    except RuntimeError as exc:  # SuperLU reports a singular K̄ this way
        raise NewmarkError(f"effective stiffness K̄ is singular: {exc}") from exc


class NewmarkIntegrator:
    """One-step Newmark map for M ẍ + C ẋ + K x = f (docs/design.md section 3).

    The constructor forms K̄ = K + c0 M + c1 C and factorises it once
    (`factorize_effective_stiffness`; ``factorization`` names the method
    used) with SuperLU: minimum-degree ordering on Kᵀ + K, symmetric mode and no
    threshold pivoting (DiagPivotThresh = 0, safe for the symmetric positive
    definite K̄; with pivoting allowed SuperLU picks off-diagonal pivots on
    the plate's mixed w/θ scaling and the fill explodes). Measured on the
    paper model's K̄ (benchmarks/bench_plant.py; ranges: idle vs loaded
    machine): 2 430 DOFs: LU fill 0.24 M, factorisation 16–24 ms, solve
    0.2 ms; 10 620 DOFs: fill 1.6 M, 55–180 ms, solve 1.4–2.6 ms. scipy's
    default (COLAMD, partial pivoting): 0.38 M / 18–50 ms / 0.31 ms and
    2.9 M / 140–340 ms / 4.8–13 ms; the same MMD ordering with pivoting: 3.3 M
    fill / 3.3 ms per solve and 65 M fill / 0.2–0.3 s per solve. The right-hand
    side's M and C products are precombined into one sparse matrix
    B = [c0 M + c1 C, c2 M + c4 C, c3 M + c5 C] (n, 3n), so a step costs
    one sparse product, one pair of triangular solves and a few vector
    updates.

    Parameters: M, C, K (n, n) sparse or dense [kg, N·s/m, N/m]; dt [s];
    alpha, delta the Newmark parameters (default: the paper's ¼, ½).
    """

    def __init__(self, M, C, K, dt: float, alpha: float = PAPER.alpha, delta: float = PAPER.delta):
        M, C, K = _as_square_sparse(M, C, K)
        self.consts = NewmarkConstants(alpha, delta, dt)
        self.n = int(M.shape[0])
        c = self.consts
        self.M, self.C, self.K = M, C, K
        kbar = effective_stiffness(M, C, K, c)
        self._lu, self.factorization = factorize_effective_stiffness(kbar)
        self._rhs = sp.hstack(
            [c.c0 * M + c.c1 * C, c.c2 * M + c.c4 * C, c.c3 * M + c.c5 * C], format="csr"
        )
        self._xva = np.empty(3 * self.n)

    @property
    def dt(self) -> float:
        """Step Δt [s]."""
        return self.consts.dt

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x = K̄⁻¹ rhs with the stored factorisation; rhs (n,) [N]."""
        return self._lu.solve(rhs)

    def step(self, x: np.ndarray, v: np.ndarray, a: np.ndarray, f: np.ndarray):
        """Advance one step with load f (n,) [N] at the step's end (docs/design.md
        section 3):

            F̄ = f + M (c0 x + c2 ẋ + c3 ẍ) + C (c1 x + c4 ẋ + c5 ẍ)
            x⁺ = K̄⁻¹ F̄
            ẍ⁺ = c0 (x⁺ − x) − c2 ẋ − c3 ẍ
            ẋ⁺ = ẋ + c6 ẍ + c7 ẍ⁺

        x, v, a: (n,) state at the step's start. Returns new arrays (x⁺, ẋ⁺, ẍ⁺);
        the inputs are not modified. Shapes are trusted (inner loop); use
        `check_state` at a boundary.
        """
        c = self.consts
        n = self.n
        xva = self._xva
        xva[:n] = x
        xva[n : 2 * n] = v
        xva[2 * n :] = a
        fbar = self._rhs @ xva
        fbar += f
        x_new = self._lu.solve(fbar)
        a_new = c.c0 * (x_new - x) - c.c2 * v - c.c3 * a
        v_new = v + c.c6 * a + c.c7 * a_new
        return x_new, v_new, a_new

    def step_block(self, X: np.ndarray, V: np.ndarray, A: np.ndarray, F: np.ndarray):
        """`step` for m states at once: X, V, A, F (n, m), column j one state and its load
        (the responses to unit inputs, plant/simulator.py). Returns new (n, m) arrays."""
        c = self.consts
        fbar = self._rhs @ np.vstack([X, V, A])
        fbar += F
        X_new = self._lu.solve(fbar)
        A_new = c.c0 * (X_new - X) - c.c2 * V - c.c3 * A
        V_new = V + c.c6 * A + c.c7 * A_new
        return X_new, V_new, A_new

    def run(self, x, v, a, f, steps: int):
        """`steps` steps with the same load f (n,) held (zero-order hold).
        Returns the final (x, ẋ, ẍ)."""
        for _ in range(int(steps)):
            x, v, a = self.step(x, v, a, f)
        return x, v, a

    def check_state(self, x, v, a, f=None):
        """Validate state vectors (and optionally a load) as finite (n,) float arrays."""
        out = [_as_vector(name, arr, self.n) for name, arr in (("x", x), ("v", v), ("a", a))]
        if f is not None:
            out.append(_as_vector("f", f, self.n))
        return tuple(out)


def _as_square_sparse(M, C, K):
    """M, C, K as CSR matrices of one common square shape; named errors otherwise."""
    mats = []
    for name, A in (("M", M), ("C", C), ("K", K)):
        A = sp.csr_matrix(A, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise NewmarkError(f"{name} must be square, got shape {A.shape}")
        if not np.all(np.isfinite(A.data)):
            raise NewmarkError(f"{name} has non-finite entries")
        mats.append(A)
    shapes = {A.shape for A in mats}
    if len(shapes) != 1:
        raise NewmarkError(f"M, C, K shapes differ: {[A.shape for A in mats]}")
    return tuple(mats)


def _as_vector(name: str, arr, n: int) -> np.ndarray:
    """arr as a finite float (n,) array; NewmarkError naming it otherwise."""
    out = np.asarray(arr, dtype=float).reshape(-1) if np.ndim(arr) <= 1 else None
    if out is None or out.shape != (n,):
        raise NewmarkError(f"{name} must have shape ({n},), got {np.shape(arr)}")
    if not np.all(np.isfinite(out)):
        raise NewmarkError(f"{name} has non-finite entries")
    return out
