"""Compiled kernel of the box-QP active-set method (DESIGN.md section 5, eqs. 42-50).

:func:`active_set_kernel` is the method of :meth:`controllers.boxqp.BoxQP._iterate`
(primal-dual active-set block steps, then the primal active-set method) on dense
arrays, compiled by numba (``@njit(cache=True)``: compiled once per machine and
loaded from ``__pycache__`` by later processes). It makes the same decisions on
the same tests; only the order of floating-point summation differs, so its
solutions agree with the numpy path to round-off.

The equality-constrained minimizer of one active set (free inputs F, held inputs
A at their bounds b_A), U_F = −P_FF⁻¹ (q_F + P_FA b_A), U_A = b_A, is formed

- from the offline maps, U = G[c] @ [q; 1] with G (3^m, n, n+1) and c the base-3
  code of the set (m ≤ 6 free inputs: the paper's agents), when ``G`` has more
  than one map, so that every step online costs O(n²) with vectors only;
- otherwise by a Cholesky factor of P_FF, formed in the work rows of ``F``.

All data live in one int64 buffer ``B`` built by :func:`pack` and owned by a
BoxQP (three arguments per call keep numba's dispatch cheap; no allocation per
call). Header B[0:8] = [n, max_iter, pdas_backup, 3^m (number of maps, or 0),
offset of F, offset of I, offset of G, 0]; then the sections, viewed as

``F`` float64 (2n + 8, n):  rows 0..n−1 P (V⁻² cost units); n lo; n+1 hi [V];
    n+2 [dual tolerance, ...]; n+3..2n+2 Cholesky work; 2n+3 U; 2n+4 g = P U + q
    (held rows); 2n+5 x (phase-2 point); 2n+6 best U; 2n+7 step p.
``I`` int64 (7, n):  row 0 base-3 place value of each input (0 for fixed inputs,
    lo == hi); 1 fixed flag; 2 the set (in: warm start when code < 0; out: the
    final set, −1 lower / 0 free / +1 upper); 3 best set; 4 free list; 5 next set.
``G`` float64 (3^m, n, n + 1): the offline maps U = G[c] @ [q; 1] (absent when
    3^m = 0).
"""
from __future__ import annotations

import numpy as np
import numba

__all__ = ["active_set_kernel", "pack", "set_codes", "STATUS_SOLVED", "STATUS_MAX_ITER",
           "STATUS_NONFINITE", "STATUS_NOT_PD"]

STATUS_SOLVED = 0       # the returned set's minimizer passed the KKT test
STATUS_MAX_ITER = 1     # max_iter steps: U is the projected phase-2 point
STATUS_NONFINITE = 2    # q has a NaN or an infinity (nothing computed)
STATUS_NOT_PD = 3       # a free block of P failed its Cholesky factorization

# rows of F and I (see the module docstring)
_R_LO, _R_HI, _R_TOL, _R_L = 0, 1, 2, 3          # offsets from n
_I_PW, _I_FIXED, _I_ACT, _I_BEST, _I_FREE, _I_NEW = 0, 1, 2, 3, 4, 5
_HEADER = 8


def pack(P: np.ndarray, lo: np.ndarray, hi: np.ndarray, fixed: np.ndarray,
         dual_tol: float, max_iter: int, pdas_backup: int,
         maps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The buffer B of :func:`active_set_kernel` and its views (F, I, G).

    P (n, n), bounds lo, hi (n,) [V], fixed (n,) bool (lo == hi), the multiplier
    round-off tolerance (gradient units), the iteration limits, and optionally
    the maps (3^m, n, n+1) indexed by the sets' codes (see :func:`set_codes`).
    Place values 3^k number the free inputs k = 0, 1, ... in order."""
    n = P.shape[0]
    nmaps = 0 if maps is None else maps.shape[0]
    off_f = _HEADER
    off_i = off_f + (2 * n + 8) * n
    off_g = off_i + 7 * n
    B = np.zeros(off_g + nmaps * n * (n + 1), dtype=np.int64)
    B[:7] = (n, max_iter, pdas_backup, nmaps, off_f, off_i, off_g)
    F = B[off_f:off_i].view(np.float64).reshape(2 * n + 8, n)
    I = B[off_i:off_g].reshape(7, n)
    G = B[off_g:].view(np.float64).reshape(nmaps, n, n + 1)
    F[:n] = P
    F[n + _R_LO] = lo
    F[n + _R_HI] = hi
    F[n + _R_TOL, 0] = dual_tol
    free_idx = np.flatnonzero(~fixed)
    I[_I_PW, free_idx] = 3 ** np.arange(free_idx.size, dtype=np.int64)
    I[_I_FIXED] = fixed
    if nmaps:
        G[:] = maps
    return B, F, I, G


def set_codes(active: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Base-3 codes c = Σ_k (a_k + 1) 3^k over the free inputs k of sets
    active (..., n) of −1/0/+1 (fixed inputs ignored); int64 (...)."""
    free_idx = np.flatnonzero(~fixed)
    pw = 3 ** np.arange(free_idx.size, dtype=np.int64)
    return (np.asarray(active, dtype=np.int64)[..., free_idx] + 1) @ pw


@numba.njit(cache=True, nogil=True)
def _minimizer(q, F, I, G, maps, code):
    """U and the held rows of g = P U + q for the set in I[2] (code: its base-3
    number when the maps G are used, else ignored). Writes F rows 2n+3, 2n+4.
    Returns False if the free block of P is not positive definite."""
    n = q.size
    u = F[2 * n + 3]
    g = F[2 * n + 4]
    act = I[_I_ACT]
    lo = F[n + _R_LO]
    hi = F[n + _R_HI]
    if maps:
        Gc = G[code]
        for i in range(n):
            s = Gc[i, n]
            for j in range(n):
                s += Gc[i, j] * q[j]
            u[i] = s
    else:
        fr = I[_I_FREE]
        m = 0
        for i in range(n):
            if act[i] == 0:
                fr[m] = i
                m += 1
            elif act[i] > 0:
                u[i] = hi[i]
            else:
                u[i] = lo[i]
        L = F[n + _R_L:2 * n + _R_L]
        rhs = F[2 * n + 7]
        # rhs = −(q_F + P_FA b_A); Cholesky P_FF = L Lᵀ (lower, in place)
        for ii in range(m):
            i = fr[ii]
            s = -q[i]
            for j in range(n):
                if act[j] != 0:
                    s -= F[i, j] * u[j]
            rhs[ii] = s
        for jj in range(m):
            j = fr[jj]
            s = F[j, j]
            for kk in range(jj):
                s -= L[jj, kk] * L[jj, kk]
            if not s > 0.0:
                return False
            d = np.sqrt(s)
            L[jj, jj] = d
            for ii in range(jj + 1, m):
                t = F[fr[ii], j]
                for kk in range(jj):
                    t -= L[ii, kk] * L[jj, kk]
                L[ii, jj] = t / d
        for ii in range(m):                      # L y = rhs
            s = rhs[ii]
            for kk in range(ii):
                s -= L[ii, kk] * rhs[kk]
            rhs[ii] = s / L[ii, ii]
        for ii in range(m - 1, -1, -1):          # Lᵀ U_F = y
            s = rhs[ii]
            for kk in range(ii + 1, m):
                s -= L[kk, ii] * rhs[kk]
            rhs[ii] = s / L[ii, ii]
        for ii in range(m):
            u[fr[ii]] = rhs[ii]
    for i in range(n):
        if act[i] != 0:
            s = q[i]
            for j in range(n):
                s += F[i, j] * u[j]
            g[i] = s
    return True


@numba.njit(cache=True, nogil=True)
def active_set_kernel(q, B, code):
    """Active-set solve of min ½UᵀPU + qᵀU, lo <= U <= hi (DESIGN.md section 5).

    q (n,) float64; B from :func:`pack` (its I[2] holds the warm-start set when
    code < 0); code: base-3 number of the warm-start set (with the maps; < 0:
    read I[2]). Without maps each step is a Cholesky solve of the free block.
    Phase 1: primal-dual active-set steps while the number of KKT violations
    falls (pdas_backup steps of grace); phase 2: the primal active-set method
    from the projection of the best phase-1 point (see
    :meth:`controllers.boxqp.BoxQP._iterate`); at most max_iter steps in all.

    Returns (status, iterations, code of the final set or −1 without maps). U [V]
    is in F row 2n+3 (solved) or 2n+5 (max_iter, projected into the box); the
    set in I[2].
    """
    n = q.size
    if B[0] != n:
        return STATUS_NONFINITE, 0, -1           # (the caller checks shapes)
    for i in range(n):
        if not np.isfinite(q[i]):
            return STATUS_NONFINITE, 0, -1
    max_iter = B[1]
    pdas_backup = B[2]
    nmaps = B[3]
    maps = nmaps > 0
    F = B[B[4]:B[5]].view(np.float64).reshape((2 * n + 8, n))
    I = B[B[5]:B[6]].reshape((7, n))
    G = B[B[6]:].view(np.float64).reshape((nmaps, n, n + 1))
    lo = F[n + _R_LO]
    hi = F[n + _R_HI]
    tol = F[n + _R_TOL, 0]
    u = F[2 * n + 3]
    g = F[2 * n + 4]
    x = F[2 * n + 5]
    best_u = F[2 * n + 6]
    p = F[2 * n + 7]
    pw = I[_I_PW]
    fixed = I[_I_FIXED]
    act = I[_I_ACT]
    best_set = I[_I_BEST]
    new = I[_I_NEW]
    if maps and code >= nmaps:
        code = -1
    if code >= 0:                               # decode the set from its number
        c = code
        for i in range(n):
            if fixed[i]:
                act[i] = -1
        for i in range(n):
            if not fixed[i]:
                act[i] = c % 3 - 1
                c //= 3
    else:                                       # sanitise a given set
        code = 0
        for i in range(n):
            a = act[i]
            a = -1 if (a < 0 or fixed[i]) else (1 if a > 0 else 0)
            act[i] = a
            code += (a + 1) * pw[i]
    best = n + 1
    backup = pdas_backup
    it = 0
    # ---- phase 1: primal-dual active-set (block) steps
    while it < max_iter:
        it += 1
        if not _minimizer(q, F, I, G, maps, code):
            return STATUS_NOT_PD, it, -1
        count = 0
        for i in range(n):
            a = act[i]
            new[i] = a
            if a == 0:
                if u[i] < lo[i]:
                    new[i] = -1
                    count += 1
                elif u[i] > hi[i]:
                    new[i] = 1
                    count += 1
            elif not fixed[i]:
                if (a > 0 and g[i] > tol) or (a < 0 and g[i] < -tol):
                    new[i] = 0
                    count += 1
        if count == 0:
            return STATUS_SOLVED, it, code if maps else -1
        if count < best:
            best = count
            backup = pdas_backup
            for i in range(n):
                best_u[i] = u[i]
                best_set[i] = act[i]
        else:
            backup -= 1
            if backup <= 0:
                break
        code = 0
        for i in range(n):
            act[i] = new[i]
            code += (new[i] + 1) * pw[i]
    # ---- phase 2: primal active-set method from the projected best point
    code = 0
    for i in range(n):
        xi = min(max(best_u[i], lo[i]), hi[i])
        x[i] = xi
        a = best_set[i]
        if a == 0:
            if xi <= lo[i]:
                a = -1
            elif xi >= hi[i]:
                a = 1
        act[i] = a
        code += (a + 1) * pw[i]
    while it < max_iter:
        it += 1
        if not _minimizer(q, F, I, G, maps, code):
            return STATUS_NOT_PD, it, -1
        outside = False
        for i in range(n):
            if act[i] == 0 and (u[i] < lo[i] or u[i] > hi[i]):
                outside = True
                break
        if not outside:
            # x = u, the minimizer on the working set: release the held input
            # with the most negative multiplier (largest g·side among the wrong)
            jbest = -1
            vbest = -np.inf
            for i in range(n):
                a = act[i]
                if a != 0 and not fixed[i]:
                    if (a > 0 and g[i] > tol) or (a < 0 and g[i] < -tol):
                        v = g[i] * a
                        if v > vbest:
                            vbest = v
                            jbest = i
            if jbest < 0:
                return STATUS_SOLVED, it, code if maps else -1
            for i in range(n):
                x[i] = u[i]
            code -= (act[jbest] + 1) * pw[jbest] - pw[jbest]
            act[jbest] = 0
        else:
            # step from x towards u until the first free input hits a bound
            s_hi = np.inf
            j_hi = 0
            s_lo = np.inf
            j_lo = 0
            for i in range(n):
                pi = u[i] - x[i]
                p[i] = pi
                if act[i] == 0:
                    if pi > 0.0:
                        s = (hi[i] - x[i]) / pi
                        if s < s_hi:
                            s_hi = s
                            j_hi = i
                    elif pi < 0.0:
                        s = (lo[i] - x[i]) / pi
                        if s < s_lo:
                            s_lo = s
                            j_lo = i
            if s_hi <= s_lo:
                alpha, j, side = s_hi, j_hi, 1
            else:
                alpha, j, side = s_lo, j_lo, -1
            alpha = min(max(alpha, 0.0), 1.0)
            for i in range(n):
                x[i] = min(max(x[i] + alpha * p[i], lo[i]), hi[i])
            x[j] = hi[j] if side > 0 else lo[j]
            code += (side - act[j]) * pw[j]
            act[j] = side                       # hold the blocking bound
    return STATUS_MAX_ITER, it, code if maps else -1
