"""Exact solvers of the agents' box-constrained QP (docs/design.md section 5, eqs. 42-50).

Every MPC agent solves, at each cooperative iteration,

    min_U  ½ Uᵀ P U + qᵀ U    subject to  lo <= U <= hi,

with P (n, n) SPD fixed offline (V⁻² cost units) and q (n,) changing every solve;
U are the input-block voltages [V]. :class:`BoxQP` is built once (offline:
Cholesky of P, P⁻¹, the LCP matrix) and then solves for new q vectors with

- ``method="lemke"`` — the paper's method: the LCP of eqs. 42-50
  (ν = (λ̄, λ̲), U = U_unc − P⁻¹(λ̄ − λ̲), w = M ν + q_lcp) solved by
  :func:`controllers.lcp.lemke`;
- ``method="active-set"`` (default) — an exact active-set method on the same
  KKT system, warm-started from a previous active set: primal-dual active-set
  (block) steps, then, if they stall, the primal active-set method; each step
  solves the equality-constrained problem of one set by a Cholesky factor of
  the free block of P. For a set visited in two solves, the exact
  solution and the KKT test rows are cached as affine maps of q (`_SetMap`), so a
  warm solve whose active set did not change costs two small matrix-vector
  products. With at most 3^6 sets (n <= 6, the paper's agents) all maps are
  built offline. It falls back to Lemke after a bounded number of steps, so it is
  exact and finite. The method is written twice: the compiled kernel
  :mod:`controllers.boxqp_kernel` (numba; the default when numba imports and
  ``kernel=True``: the offline maps for n <= 6 free inputs, else a Cholesky factor
  of the free block per step) and its readable numpy reference,
  :meth:`BoxQP._iterate` (what runs without numba, and what the tests compare the
  kernel with: same steps, same sets, U equal to round-off).

``solve`` validates q (shape, finite) and the warm start once; the numerics
behind it trust them.

Both return a :class:`QPResult` whose ``u`` is always inside [lo, hi]; the status
says whether it is a verified solution.
"""
from __future__ import annotations

import enum
import hashlib
import itertools
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from controllers.lcp import LCPStatus, lemke
from numerics.free_set import free_set_newton

try:
    from controllers import boxqp_kernel as _bk
except ImportError:           # numba missing: the numpy path is used, silently
    _bk = None

#: True when the compiled kernel can be used (numba importable); tests may set it False.
HAVE_KERNEL = _bk is not None

__all__ = ["QPStatus", "QPResult", "BoxQP", "BoxQPInputError", "NotPositiveDefiniteError",
           "HAVE_KERNEL"]

# Backend tolerances (relative to the problem scales; see BoxQP.__init__).
_ROUNDOFF_RTOL = 1e-10   # recovered U may leave the box by this x scale of the terms (then clipped)
_DUAL_RTOL = 1e-12       # a wrong-sign multiplier smaller than this x |P| |U| scale is round-off
_KKT_RTOL = 1e-8         # final gradient check of the Lemke path
_SYM_RTOL = 1e-10        # P must be symmetric to this relative accuracy
_PRECOMPUTE_MAX_SETS = 729  # build all active-set maps offline up to 3^6 sets
_CRASH_MIN_N = 256          # warm solves of this many variables or more start by projected Newton
_MAPS_KEPT = 64              # problems whose precomputed maps a process keeps (0.32 MB each at
                             # 5 free inputs, the paper's agents; 1.4 MB at 6)

# (P, lo, hi) digest -> the maps of all its sets, most recently used last (`BoxQP._precompute`)
_MAPS: dict[bytes, dict[bytes, "_SetMap"]] = {}


class QPStatus(enum.Enum):
    """Outcome of :meth:`BoxQP.solve`.

    SOLVED: u satisfies the KKT conditions (checked). RAY_TERMINATION,
    PIVOT_LIMIT: Lemke stopped that way (cannot happen for SPD P and lo <= hi
    unless the data are numerically broken or max_pivots is small). MAX_ITER:
    the active-set method reached max_iter with its Lemke fallback disabled. INACCURATE: the recovered u failed the
    box/KKT check by more than round-off. For every status other than SOLVED,
    u is the projection onto the box of the best available point.
    """

    SOLVED = "solved"
    RAY_TERMINATION = "ray_termination"
    PIVOT_LIMIT = "pivot_limit"
    MAX_ITER = "max_iter"
    INACCURATE = "inaccurate"


_FROM_LCP = {
    LCPStatus.SOLVED: QPStatus.SOLVED,
    LCPStatus.RAY_TERMINATION: QPStatus.RAY_TERMINATION,
    LCPStatus.PIVOT_LIMIT: QPStatus.PIVOT_LIMIT,
    LCPStatus.INACCURATE: QPStatus.INACCURATE,
}


@dataclass(frozen=True, slots=True)
class QPResult:
    """Result of :meth:`BoxQP.solve`.

    u (n,) [V], always within [lo, hi]; status; iterations (Lemke pivots, or
    active-set iterations plus the pivots of a Lemke fallback); active (n,) int8
    (−1 at the lower bound, 0 free, +1 at the upper bound; read-only, may be
    shared between results; variables with lo == hi are −1); method: the
    algorithm that produced u ("active-set", "lemke", or "lemke-fallback").
    """

    u: np.ndarray
    status: QPStatus
    iterations: int
    active: np.ndarray
    method: str = "active-set"


_SOLVED = QPStatus.SOLVED
_F64 = np.dtype(np.float64)
_I8 = np.dtype(np.int8)
_NDARRAY = np.ndarray
_new_object = object.__new__
_set_u, _set_status, _set_iterations, _set_active, _set_method = (
    QPResult.__dict__[f].__set__ for f in ("u", "status", "iterations", "active", "method"))


@dataclass(frozen=True, slots=True)
class _SetMap:
    """The exact KKT solution of one active set as affine maps of q (see `BoxQP._build`).

    G (n, n+1): U = G @ [q; 1]; T (2n, 2n+1): the KKT test rows t = T @ [U; q; 1], all >= 0
    exactly when the set is optimal; active (n,) int8, read-only: the set (−1 lower, 0 free,
    +1 upper), shared by the results of that set; G_q = G[:, :n], contiguous (refinement).
    """

    G: np.ndarray
    T: np.ndarray
    active: np.ndarray
    G_q: np.ndarray


class BoxQPInputError(ValueError):
    """P, lo, hi, q or a warm start has the wrong shape, values or type."""


class NotPositiveDefiniteError(BoxQPInputError):
    """P is not symmetric positive definite (its Cholesky factorization failed)."""


def _spd_inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of an SPD matrix from its Cholesky factor (LAPACK potrf + potri).

    As accurate as a Cholesky solve in practice, and 100× more accurate than an
    LU inverse on the ill-conditioned MPC Hessians (cond ~1e7).
    """
    c, info = sla.lapack.dpotrf(A, lower=1)
    if info != 0:
        raise NotPositiveDefiniteError(f"matrix is not positive definite (potrf info {info})")
    X, info = sla.lapack.dpotri(c, lower=1)
    if info != 0:
        raise NotPositiveDefiniteError(f"matrix is singular (potri info {info})")
    X = np.tril(X)
    return X + np.tril(X, -1).T


def _as_bound(b, n: int, name: str) -> np.ndarray:
    b = np.asarray(b, dtype=float)
    if b.ndim == 0:
        b = np.full(n, float(b))
    if b.shape != (n,):
        raise BoxQPInputError(f"{name} must be a scalar or have shape ({n},), got {b.shape}")
    if not np.all(np.isfinite(b)):
        raise BoxQPInputError(f"{name} must be finite")
    return b


class BoxQP:
    """The box QP min ½UᵀPU + qᵀU, lo <= U <= hi, set up once (docs/design.md section 5).

    Parameters
    ----------
    P : (n, n) symmetric positive definite Hessian.
    lo, hi : scalars or (n,) bounds [V], finite, lo <= hi (lo == hi fixes an input).
    method : "active-set" (default, fast, exact) or "lemke" (the paper's LCP).
    max_iter : iteration bound of the active-set method before it falls back to
        Lemke (default 4n + 20).
    cache_size : number of active sets remembered (FIFO); a set's solution map
        is built when it is visited again in a later solve. 0 disables the cache.
    max_pivots : Lemke's pivot limit (default 50 · 2n).
    fallback : after max_iter active-set steps, solve by Lemke (default); if
        False, return the current feasible point with status MAX_ITER.
    precompute : build the maps of all 3^n active sets offline (default: when
        3^n <= 729, i.e. n <= 6 free inputs — the paper's agents have 5), so
        that every active-set step online is a map evaluation.
    kernel : run the active-set method in the compiled kernel
        (:mod:`controllers.boxqp_kernel`) when numba is importable (default);
        False forces the numpy path. ``uses_kernel`` says which one runs. The
        kernel and the numpy path take the same steps; their solutions agree to
        round-off. With the kernel the set cache holds only the offline maps
        (precompute); without precompute every step is a Cholesky solve.
    crash : start a warm solve by projected Newton (`numerics.free_set.free_set_newton`) from
        the warm set's minimiser projected on the box, and hand its active set to the
        active-set method (default: for n >= 256, the CMPC's QP at 12 and 24 agents, where
        a step changes hundreds of bounds). The solution is the active-set method's, verified
        as without it.

    Offline work: Cholesky factor L of P (P = L Lᵀ), P⁻¹ = L⁻ᵀ L⁻¹, the LCP
    matrix M = [[P⁻¹, −P⁻¹], [−P⁻¹, P⁻¹]] (2n, 2n) of eq. 47. ``solve`` forms
    vectors; the active-set method also factors principal blocks of P when the
    warm-start set is not optimal (or its map is not cached yet).

    Counters: n_solves, n_fallbacks (active-set → Lemke), n_cache_builds (maps built here;
    maps taken from an earlier build of the same problem count 0).
    ``solve`` works in buffers of the object: one BoxQP per thread.
    """

    METHODS = ("active-set", "lemke")

    def __init__(self, P, lo, hi, method: str = "active-set", *, max_iter: int | None = None,
                 cache_size: int = 1024, max_pivots: int | None = None,
                 precompute: bool | None = None, fallback: bool = True, kernel: bool = True,
                 crash: bool | None = None):
        P = np.asarray(P, dtype=float)
        if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] == 0:
            raise BoxQPInputError(f"P must be a non-empty square matrix, got shape {P.shape}")
        if not np.all(np.isfinite(P)):
            raise BoxQPInputError("P must be finite")
        n = P.shape[0]
        pscale = float(np.abs(P).max())
        if np.abs(P - P.T).max() > _SYM_RTOL * pscale:
            raise NotPositiveDefiniteError("P must be symmetric")
        P = 0.5 * (P + P.T)
        lo = _as_bound(lo, n, "lo")
        hi = _as_bound(hi, n, "hi")
        if np.any(lo > hi):
            i = int(np.flatnonzero(lo > hi)[0])
            raise BoxQPInputError(f"lo must be <= hi; input {i}: lo={lo[i]} > hi={hi[i]}")
        if method not in self.METHODS:
            raise BoxQPInputError(f"method must be one of {self.METHODS}, got {method!r}")
        try:
            L = np.linalg.cholesky(P)
        except np.linalg.LinAlgError as exc:
            raise NotPositiveDefiniteError("P is not positive definite (Cholesky failed)") from exc
        if np.any(np.diag(L) <= 0.0) or not np.all(np.isfinite(L)):
            raise NotPositiveDefiniteError("P is not positive definite (Cholesky failed)")

        self._B = None                      # the compiled kernel's buffer (_setup_kernel)
        self.n = n
        self.method = method
        self.P = P
        self.lo = lo
        self.hi = hi
        self.L = L
        self.Pinv = _spd_inverse(P)
        self.M_lcp = np.block([[self.Pinv, -self.Pinv], [-self.Pinv, self.Pinv]])
        self.max_iter = 4 * n + 20 if max_iter is None else max_iter
        self.max_pivots = max_pivots
        self.fallback = bool(fallback)
        self.cache_size = int(cache_size)

        self.fixed = lo == hi
        self._any_fixed = bool(self.fixed.any())
        self.uscale = max(1.0, float(np.abs(lo).max()), float(np.abs(hi).max()))
        self.gscale = pscale * self.uscale          # scale of P U, the gradient
        self._dual_tol = _DUAL_RTOL * self.gscale
        # Counters: a failed or inexact solve is counted, never hidden.
        self.n_solves = 0
        self.n_fallbacks = 0
        self.n_cache_builds = 0

        # active set (its int8 bytes) -> its _SetMap, or the number of the solve that first
        # visited it (no map yet; see _lookup); insertion order = FIFO eviction order
        self._cache: dict[bytes, _SetMap | int] = {}
        self._y = np.ones(2 * n + 1)       # [U; q; 1]: U = G @ y[n:], tests t = T @ y
        self._t = np.empty(2 * n)
        self._yu, self._yq, self._yqa = self._y[:n], self._y[n:2 * n], self._y[n:]
        self._shape = (n,)
        self._lemke = method == "lemke"
        self._refine = n > 16               # iterative refinement of the maps' U (see _apply)
        self._R = np.hstack([P, np.eye(n), np.zeros((n, 1))])   # g = P U + q = R @ [U; q; 1]
        self._g = np.empty(n)
        self.pdas_backup = 3                # PDAS steps allowed without fewer violations
        cold = np.where(self.fixed, -1, 0).astype(np.int8)
        cold.flags.writeable = False
        self._cold = cold
        n_sets = 3 ** int(np.count_nonzero(~self.fixed))
        if precompute is None:
            precompute = n_sets <= _PRECOMPUTE_MAX_SETS and method == "active-set"
        self._precomputed = bool(precompute and n_sets <= self.cache_size)
        if self._precomputed:
            self._precompute()
        self._crash = n >= _CRASH_MIN_N if crash is None else bool(crash)
        self._kernel = None
        self.uses_kernel = bool(kernel and HAVE_KERNEL and method == "active-set")
        if self.uses_kernel:
            self._setup_kernel()

    # ----------------------------------------------------------------- helpers
    def _precompute(self) -> None:
        """Offline: the maps of every active set (3^n of them, inputs with lo == hi held).
        They depend only on (P, lo, hi): a problem solved before in this process (the same
        agent's MPC built again, as the offline studies do) takes its maps from `_MAPS`."""
        key = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in
                                      (self.P, self.lo, self.hi, np.array(self._dual_tol))
                                      )).digest()
        maps = _MAPS.pop(key, None)
        if maps is None:
            maps = {}
            free_idx = np.flatnonzero(~self.fixed)
            for combo in itertools.product((-1, 0, 1), repeat=free_idx.size):
                active = self._cold.copy()
                active[free_idx] = combo
                maps[active.tobytes()] = self._build(active)
            self.n_cache_builds += 3 ** free_idx.size
        _MAPS[key] = maps                    # (most recent last)
        while len(_MAPS) > _MAPS_KEPT:
            del _MAPS[next(iter(_MAPS))]
        self._cache.update(maps)             # (its own dict: the maps are only read)

    def _setup_kernel(self) -> None:
        """Offline: the buffer of the compiled kernel with, when all maps are
        precomputed, their stack G (3^m, n, n+1) indexed by the sets' base-3
        codes (see :mod:`controllers.boxqp_kernel`)."""
        n = self.n
        self._code_of: dict[bytes, int] = {}    # active set (int8 bytes) of a map -> its code
        maps = None
        if self._precomputed:
            entries = list(self._cache.values())        # all maps (precompute)
            codes = _bk.set_codes(np.array([e.active for e in entries]), self.fixed)
            maps = np.empty((3 ** int(np.count_nonzero(~self.fixed)), n, n + 1))
            acts = [None] * maps.shape[0]
            for c, e in zip(codes.tolist(), entries):
                maps[c] = e.G
                acts[c] = e.active
                self._code_of[e.active.tobytes()] = c
            self._act_of = acts
        B, F, _, _ = _bk.pack(self.P, self.lo, self.hi, self.fixed, self._dual_tol,
                              self._max_iter, self._pdas_backup, maps)
        self._B = B
        self._ku = F[2 * n + 3]            # U of a solved set (a view: copied per result)
        self._kx = F[2 * n + 5]            # the projected point after max_iter
        self._kact = B[B[5] + 2 * n:B[5] + 3 * n]   # I[2], the set (in and out)
        self._cold_code = int(_bk.set_codes(self._cold, self.fixed)) if maps is not None else _bk.COLD
        self._kernel = _bk.active_set_kernel
        # numba compiles (first run on a machine, ~5 s) or loads from its disk
        # cache (~0.2 s) at the first call in a process: do it here, offline.
        self._kernel(np.zeros(n), B, _bk.COLD)

    @property
    def max_iter(self) -> int:
        """Iteration bound of the active-set method (>= 1) before the Lemke fallback."""
        return self._max_iter

    @max_iter.setter
    def max_iter(self, value: int) -> None:
        value = int(value)
        if value < 1:
            raise BoxQPInputError(f"max_iter must be >= 1, got {value}")
        self._max_iter = value
        if self._B is not None:
            self._B[1] = value

    @property
    def pdas_backup(self) -> int:
        """Primal-dual steps allowed without fewer KKT violations (phase 1 of _iterate)."""
        return self._pdas_backup

    @pdas_backup.setter
    def pdas_backup(self, value: int) -> None:
        self._pdas_backup = int(value)
        if self._B is not None:
            self._B[2] = int(value)

    def _warm_active(self, warm_start) -> np.ndarray:
        a = warm_start.active if isinstance(warm_start, QPResult) else warm_start
        a = np.asarray(a)
        if a.shape != (self.n,):
            raise BoxQPInputError(f"warm_start active set must have shape ({self.n},), got {a.shape}")
        if a.dtype != np.int8 or self._any_fixed:
            if not np.all((a == -1) | (a == 0) | (a == 1)):
                raise BoxQPInputError("warm_start active set entries must be -1, 0 or +1")
            a = np.where(self.fixed, -1, a).astype(np.int8)
        return a

    def _build(self, active: np.ndarray):
        """Exact KKT solution for one active set, as two affine maps (docs/design.md section 5).

        With F the free and A the held inputs at b_A (hi or lo):
        U_F = −P_FF⁻¹ (q_F + P_FA b_A), U_A = b_A (P_FF⁻¹ from its Cholesky
        factor), multipliers μ = −(P U + q). Maps:
        G (n, n+1) with U = G @ [q; 1]; T (2n, 2n+1) with t = T @ [U; q; 1] the
        KKT test rows, all >= 0 exactly when the set is optimal: for free i,
        t_i = U_i − lo_i and t_{n+i} = hi_i − U_i; for i held at hi (lo),
        t_i = μ_i (−μ_i) + tolerance and t_{n+i} = 1; for a fixed input
        (lo == hi) both are 1. μ is formed from U (not folded into one map) so
        that its round-off stays at ε·(|P||U| + |q|) on ill-conditioned P.
        active is returned as a read-only int8 copy; G_q = G[:, :n] (contiguous)
        serves the iterative refinement of :meth:`_apply`. Returned as a `_SetMap`.
        """
        n, P = self.n, self.P
        free = np.flatnonzero(active == 0)
        held = np.flatnonzero(active != 0)
        b_held = np.where(active[held] > 0, self.hi[held], self.lo[held])
        G = np.zeros((n, n + 1))
        G[held, n] = b_held
        if free.size:
            Xf = _spd_inverse(P[np.ix_(free, free)])  # P_FF⁻¹ via its Cholesky factor
            G[np.ix_(free, free)] = -Xf
            G[free, n] = -Xf @ (P[np.ix_(free, held)] @ b_held)
        T = np.zeros((2 * n, 2 * n + 1))
        c = 2 * n
        T[free, free] = 1.0
        T[free, c] = -self.lo[free]
        T[n + free, free] = -1.0
        T[n + free, c] = self.hi[free]
        up = np.flatnonzero((active > 0) & ~self.fixed)
        low = np.flatnonzero((active < 0) & ~self.fixed)
        T[up, :n] = -P[up]
        T[up, n + up] = -1.0
        T[low, :n] = P[low]
        T[low, n + low] = 1.0
        T[up, c] = self._dual_tol
        T[low, c] = self._dual_tol
        T[n + held, c] = 1.0
        fx = np.flatnonzero(self.fixed)
        T[fx, c] = 1.0
        act_ro = active.astype(np.int8, copy=True)
        G_q = np.ascontiguousarray(G[:, :n])
        for a in (act_ro, G, T, G_q):             # (shared by the BoxQPs of one problem: _MAPS)
            a.flags.writeable = False
        return _SetMap(G, T, act_ro, G_q)

    def _apply(self, entry: _SetMap) -> None:
        """Evaluate a set's maps: U into self._yu, the KKT test rows into self._t.

        For n > 16 one step of iterative refinement, U += G_q (P U + q), runs
        before the test: on ill-conditioned P (cond ~1e7, n ~100) the explicit
        P_FF⁻¹ leaves U errors of ~1e-7 V that P turns into multiplier errors
        larger than the dual tolerance (wrong active sets, 0.1 V off).
        """
        yu = self._yu
        np.dot(entry.G, self._yqa, out=yu)
        if self._refine:
            g = self._g
            np.dot(self._R, self._y, out=g)
            yu += np.dot(entry.G_q, g)
        np.dot(entry.T, self._y, out=self._t)

    def _lookup(self, key: bytes, active: np.ndarray) -> _SetMap | None:
        """Cache policy: a set's map is built when the set is visited again in a
        later solve (as an iterate or as the warm start), so the one-off sets
        of cold solves cost no O(n³) build. Returns the set's map, or None
        (direct solve this time)."""
        cache = self._cache
        entry = cache.get(key)
        if entry is None:
            if self.cache_size > 0:
                if len(cache) >= self.cache_size:
                    del cache[next(iter(cache))]
                cache[key] = self.n_solves          # the solve of the first visit
            return None
        if entry.__class__ is int:
            if entry == self.n_solves:
                return None
            self.n_cache_builds += 1
            entry = cache[key] = self._build(active)
        return entry

    # ------------------------------------------------------------------ solve
    def solve(self, q, warm_start=None) -> QPResult:
        """Solve min ½UᵀPU + qᵀU, lo <= U <= hi for q (n,) (docs/design.md section 5).

        warm_start: a previous :class:`QPResult` or an active-set array (n,) of
        −1/0/+1 (used by the active-set method; Lemke ignores it). None starts
        from the unconstrained minimizer.
        Returns a :class:`QPResult`; u is always within [lo, hi]. Raises
        BoxQPInputError for a q of the wrong shape or not finite, or a bad warm start.
        """
        if q.__class__ is not _NDARRAY or q.dtype is not _F64:
            q = np.asarray(q, dtype=float)
        if q.shape != self._shape:
            raise BoxQPInputError(f"q must have shape ({self.n},), got {q.shape}")
        self.n_solves += 1
        if self._crash and warm_start is not None and self.method == "active-set":
            warm_start = self._crashed(q, warm_start)
        kernel = self._kernel
        if kernel is not None:           # (the kernel checks that q is finite)
            if warm_start is None:
                code = self._cold_code
            else:
                a = warm_start.active if warm_start.__class__ is QPResult else warm_start
                code = -1                    # (int8 and 1-D: n bytes are a shape (n,) set)
                if a.__class__ is _NDARRAY and a.dtype is _I8 and a.ndim == 1:
                    code = self._code_of.get(a.tobytes(), -1)   # a set with an offline map
                if code < 0:
                    self._kact[:] = self._warm_active(warm_start)
            if not q.flags.c_contiguous:
                q = np.ascontiguousarray(q)
            status, it, code = kernel(q, self._B, code)
            if status == 0:
                # QPResult(...) through the slot descriptors: the frozen dataclass's
                # __init__ costs ~0.3 µs more per solve (hot path)
                r = _new_object(QPResult)
                _set_u(r, self._ku.copy())
                _set_status(r, _SOLVED)
                _set_iterations(r, it)
                _set_active(r, self._act_of[code] if code >= 0 else self._kernel_active())
                _set_method(r, "active-set")
                return r
            return self._kernel_failed(q, status, it, code)
        if not np.isfinite(q).all():
            raise BoxQPInputError("q must be finite")
        if self._lemke:
            return self._solve_lemke(q)
        active = self._cold if warm_start is None else self._warm_active(warm_start)
        return self._iterate(q, active)

    def _crashed(self, q: np.ndarray, warm_start) -> np.ndarray:
        """The active set of projected Newton (numerics/free_set.py) from the warm set's
        minimiser projected on the box: the active-set method then starts at (nearly) the
        solution's set and verifies it. Many bounds change between two solves of a large QP
        (the CMPC's: 100–235 of 960 at paper24), and the active-set method's primal phase
        changes one per step."""
        active = self._warm_active(warm_start)
        u0, _ = self._eqp(q, active)
        np.clip(u0, self.lo, self.hi, out=u0)
        g0 = self.P @ u0 + q
        step = free_set_newton(self.P, g0, u0, self.lo, self.hi, ~self.fixed)
        u, g = u0 + step.s, g0 + self.P @ step.s
        tol = 1e-9 * (self.hi - self.lo)
        crashed = np.where((u <= self.lo + tol) & (g >= 0.0), -1,
                           np.where((u >= self.hi - tol) & (g <= 0.0), 1, 0)).astype(np.int8)
        crashed[self.fixed] = -1
        return crashed

    def _kernel_active(self) -> np.ndarray:
        """The kernel's final set as a new read-only int8 array (n,)."""
        act = self._kact.astype(np.int8)
        act.flags.writeable = False
        return act

    def _kernel_failed(self, q: np.ndarray, status: int, it: int, code: int) -> QPResult:
        """A kernel solve that did not end SOLVED: raise on bad data, else the
        max_iter outcome of :meth:`_iterate` (Lemke fallback or MAX_ITER)."""
        if status == _bk.STATUS_NONFINITE:
            raise BoxQPInputError("q must be finite")
        if status == _bk.STATUS_NOT_PD:
            raise NotPositiveDefiniteError("free block of P not positive definite (Cholesky)")
        if not self.fallback:
            act = self._act_of[code] if code >= 0 else self._kernel_active()
            return QPResult(self._kx.copy(), QPStatus.MAX_ITER, it, act)
        self.n_fallbacks += 1
        res = self._solve_lemke(q)
        return QPResult(res.u, res.status, it + res.iterations, res.active, "lemke-fallback")

    def _eqp(self, q: np.ndarray, active: np.ndarray):
        """Equality-constrained minimizer for one set (docs/design.md section 5).

        U_A = b_A (the held bounds), U_F = −P_FF⁻¹(q_F + P_FA b_A) by a
        Cholesky solve of the free block; returns (U (n,), g = P U + q (n,)).
        """
        P = self.P
        u = np.where(active > 0, self.hi, self.lo)
        free = np.flatnonzero(active == 0)
        if free.size:
            held = np.flatnonzero(active != 0)
            rhs = -q[free]
            if held.size:
                rhs -= P[np.ix_(free, held)] @ u[held]
            c, info = sla.lapack.dpotrf(P[np.ix_(free, free)], lower=1)
            if info != 0:
                raise NotPositiveDefiniteError(f"free block of P not positive definite (info {info})")
            u[free], info = sla.lapack.dpotrs(c, rhs, lower=1)
        return u, P @ u + q

    def _violations(self, u: np.ndarray, g: np.ndarray, active: np.ndarray):
        """KKT violations of an equality-constrained minimizer (same test as the maps).

        Returns (below, above, wrong): free inputs below lo / above hi, and held
        (non-fixed) inputs whose multiplier μ = −g has the wrong sign beyond the
        round-off tolerance.
        """
        free = active == 0
        tol = self._dual_tol
        below = free & (u < self.lo)
        above = free & (u > self.hi)
        wrong = ~self.fixed & (((active > 0) & (g > tol)) | ((active < 0) & (g < -tol)))
        return below, above, wrong

    def _kkt(self, q: np.ndarray, active: np.ndarray):
        """Minimizer of one set and its KKT violations (docs/design.md section 5).

        Uses the cached map of the set when there is one, else a direct
        Cholesky solve (:meth:`_eqp`). Returns (u (n,), below, above, wrong,
        dual_viol, act_ro): free inputs below lo / above hi, held inputs with a
        wrong-sign multiplier, the size of that wrong sign (larger is worse) and
        a read-only copy of the set.
        """
        entry = self._lookup(active.tobytes(), active)
        if entry is not None:
            act_ro = entry.active
            n, y, t = self.n, self._y, self._t
            self._yq[:] = q
            self._apply(entry)
            viol_a = t[:n] < 0.0
            free = act_ro == 0
            return (y[:n].copy(), viol_a & free, t[n:] < 0.0, viol_a & ~free, -t[:n], act_ro)
        u, g = self._eqp(q, active)
        below, above, wrong = self._violations(u, g, active)
        act_ro = active.astype(np.int8, copy=True)
        act_ro.flags.writeable = False
        return u, below, above, wrong, g * active, act_ro

    def _iterate(self, q: np.ndarray, active: np.ndarray) -> QPResult:
        """Active-set iterations on the KKT system of the box QP (docs/design.md section 5).

        Phase 1, primal-dual active-set steps (block principal pivoting,
        Hintermüller, Ito & Kunisch 2003): from the equality-constrained
        minimizer of the current set, every free input that violates a bound
        moves to that bound and every held input whose multiplier has the wrong
        sign is freed. Kept while the number of violations falls (with 3 steps of grace, as in
        Portugal, Júdice & Vicente 1994).
        Phase 2, if that stalls: the primal active-set method (Nocedal & Wright,
        Algorithm 16.3) from the projection of the best phase-1 point; every
        non-degenerate step decreases the cost strictly, adding the first
        blocking bound or releasing the held input with the most negative
        multiplier, so it is finite. Both phases stop only when a set's exact
        minimizer passes the KKT test. After max_iter steps in all: Lemke.

        The readable reference of the method (used without numba): the compiled
        kernel (:func:`controllers.boxqp_kernel.active_set_kernel`) takes the
        same steps on the same tests. q is finite and ``active`` a valid set
        (``solve`` checked both).
        """
        lo, hi = self.lo, self.hi
        best = self.n + 1
        best_u, best_set, backup = None, active, self.pdas_backup
        it = 0
        # ---- phase 1: primal-dual active-set (block) steps
        while it < self.max_iter:
            it += 1
            u, below, above, wrong, _, act_ro = self._kkt(q, active)
            count = int(np.count_nonzero(below | above | wrong))
            if count == 0:
                return QPResult(u, QPStatus.SOLVED, it, act_ro)
            if count < best:
                best, best_u, best_set, backup = count, u, active, self.pdas_backup
            else:
                backup -= 1
                if backup <= 0:
                    break
            active = active.copy()
            active[below] = -1
            active[above] = 1
            active[wrong] = 0
        # ---- phase 2: primal active-set method from the projected best point
        x = np.clip(best_u, lo, hi)
        work = best_set.copy()
        free = work == 0
        work[free & (x <= lo)] = -1
        work[free & (x >= hi)] = 1
        while it < self.max_iter:
            it += 1
            u, below, above, wrong, dual_viol, act_ro = self._kkt(q, work)
            free = work == 0
            if not (below.any() or above.any()):
                if not wrong.any():
                    return QPResult(u, QPStatus.SOLVED, it, act_ro)
                # x = u is the minimizer on the working set: release the held
                # input with the most negative multiplier μ = −g·side.
                x = u
                viol = np.where(wrong, dual_viol, -np.inf)
                work = work.copy()
                work[int(np.argmax(viol))] = 0
            else:
                # step from x towards u until the first free input hits a bound
                p = u - x
                with np.errstate(divide="ignore", invalid="ignore"):
                    step_hi = np.where(free & (p > 0.0), (hi - x) / p, np.inf)
                    step_lo = np.where(free & (p < 0.0), (lo - x) / p, np.inf)
                j_hi = int(np.argmin(step_hi))
                j_lo = int(np.argmin(step_lo))
                if step_hi[j_hi] <= step_lo[j_lo]:
                    alpha, j, side = step_hi[j_hi], j_hi, 1
                else:
                    alpha, j, side = step_lo[j_lo], j_lo, -1
                alpha = min(max(float(alpha), 0.0), 1.0)
                x = np.clip(x + alpha * p, lo, hi)
                x[j] = hi[j] if side > 0 else lo[j]
                work = work.copy()
                work[j] = side                # hold the blocking bound
        if not self.fallback:
            act_ro = work.astype(np.int8, copy=True)
            act_ro.flags.writeable = False
            return QPResult(np.clip(x, lo, hi), QPStatus.MAX_ITER, it, act_ro)
        self.n_fallbacks += 1
        res = self._solve_lemke(q)
        return QPResult(res.u, res.status, it + res.iterations, res.active, "lemke-fallback")

    def _solve_lemke(self, q: np.ndarray) -> QPResult:
        """The paper's route (eqs. 42-50): LCP in ν = (λ̄, λ̲), recovery of U.

        U_unc = −P⁻¹q, q_lcp = [hi − U_unc; U_unc − lo], ν from Lemke,
        U = U_unc − P⁻¹(λ̄ − λ̲). Round-off outside the box (up to 1e-10 × the
        scale of the terms |U_unc|, |P⁻¹λ|, 150 V) is clipped; a larger excursion
        or a failed KKT gradient check makes the status INACCURATE. When solved,
        U is polished on the identified active set (see the code comment).
        """
        n = self.n
        u_unc = -sla.cho_solve((self.L, True), q)
        q_lcp = np.concatenate([self.hi - u_unc, u_unc - self.lo])
        res = lemke(self.M_lcp, q_lcp, self.max_pivots)
        lam = res.z[:n] - res.z[n:]
        corr = self.Pinv @ lam
        u = u_unc - corr
        status = _FROM_LCP[res.status]
        scale = max(self.uscale, float(np.abs(u_unc).max()), float(np.abs(corr).max()))
        tol_u = _ROUNDOFF_RTOL * scale
        excursion = max(float((u - self.hi).max()), float((self.lo - u).max()))
        np.clip(u, self.lo, self.hi, out=u)
        lam_tol = _DUAL_RTOL * max(self.gscale, float(np.abs(q).max()))
        active = np.zeros(n, dtype=np.int8)
        active[res.z[:n] > lam_tol] = 1
        active[res.z[n:] > lam_tol] = -1
        active[self.fixed] = -1
        active.flags.writeable = False
        if status is QPStatus.SOLVED:
            # Polish: re-solve the equality-constrained problem of the set Lemke
            # identified (complementarity: λ̄_i > 0 ⇒ U_i = hi_i, λ̲_i > 0 ⇒ U_i = lo_i)
            # with a Cholesky factor of P_FF; avoids the cancellation in
            # U_unc − P⁻¹λ when |U_unc| >> 150 V. Kept only if it passes the checks.
            u_pol, _ = self._eqp(q, active)
            free = active == 0
            if (np.all(u_pol[free] >= self.lo[free]) and np.all(u_pol[free] <= self.hi[free])
                    and self.kkt_ok(u_pol, q, active)):
                return QPResult(u_pol, status, res.pivots, active, "lemke")
            if excursion > tol_u or not self.kkt_ok(u, q, active):
                status = QPStatus.INACCURATE
        return QPResult(u, status, res.pivots, active, "lemke")

    def kkt_ok(self, u: np.ndarray, q: np.ndarray, active: np.ndarray | None = None) -> bool:
        """KKT test of a point u (n,) in the box for gradient g = P u + q.

        Free inputs need |g_i| small, inputs at hi need g_i <= tol, inputs at lo
        need g_i >= −tol, with tol = 1e-8 × (|P| |U| + |q|) scale. ``active``
        (from a result) decides which inputs are held; by default inputs within
        1e-9 × scale of a bound count as held.
        """
        g = self.P @ u + q
        tol = _KKT_RTOL * (self.gscale + float(np.abs(q).max()))
        if active is None:
            btol = 1e-9 * self.uscale
            at_hi = u >= self.hi - btol
            at_lo = u <= self.lo + btol
        else:
            at_hi = active > 0
            at_lo = active < 0
        fixed = self.fixed
        ok_free = np.abs(g[~(at_hi | at_lo)]) <= tol
        ok_hi = g[at_hi & ~fixed] <= tol
        ok_lo = g[at_lo & ~fixed] >= -tol
        return bool(ok_free.all() and ok_hi.all() and ok_lo.all())
