"""Compiled kernel of the box-QP active-set method (docs/design.md section 5, eqs. 42-50).

:func:`active_set_kernel` is the method of :meth:`controllers.boxqp.BoxQP._iterate`
(primal-dual active-set block steps, then the primal active-set method) on dense
arrays, compiled by numba (``@njit(cache=True)``: compiled once per machine, ~5 s,
and loaded from ``__pycache__`` by later processes, ~0.2 s, when a BoxQP is set
up). It makes the same decisions on the same tests (same iterations, same sets);
only the order of floating-point summation differs, so its U agrees with the
numpy path to round-off. The GIL is kept (the kernel runs for < 1 µs at the
paper size; releasing it would let other threads delay its return).

The equality-constrained minimizer of one active set (free inputs F, held inputs
A at their bounds b_A), U_F = −P_FF⁻¹ (q_F + P_FA b_A), U_A = b_A, is formed

- from the offline maps, U = G[c] @ [q; 1] with G (3^m, n, n+1) and c the base-3
  code of the set, when BoxQP precomputed them (m ≤ 6 free inputs: the paper's
  agents have 5), so that every step online costs O(n²) with vectors only;
- otherwise by a Cholesky factor of P_FF formed in the work rows of ``F``; the
  final U is then refined once with a double-double residual (exact to rounding,
  where a plain Cholesky solve is off by up to cond(P_FF)·ε·|U|). The factor stays
  in the work rows between calls, with its free set in I[6]: a set with the same
  free inputs as the last one factored (a warm start whose set did not change, the
  usual case from one step to the next) reuses it, O(n·m) instead of O(m³).

All data live in one int64 buffer ``B`` built by :func:`pack` and owned by a
BoxQP (three arguments per call keep numba's dispatch cheap; no allocation per
call). Header B[0:8] = [n, max_iter, pdas_backup, 3^m (number of maps, or 0),
offset of F, offset of I, offset of G, 0]; then the sections, viewed as

``F`` float64 (2n + 8, n):  rows 0..n−1 P (V⁻² cost units); n lo; n+1 hi [V];
    n+2 [dual tolerance (gradient units), ...]; n+3..2n+2 Cholesky work; 2n+3 U;
    2n+4 g = P U + q (held rows); 2n+5 x (phase-2 point); 2n+6 best U; 2n+7 step
    p / right-hand side.
``I`` int64 (7, n):  row 0 base-3 place value of each input (0 for fixed inputs,
    lo == hi, and without maps); 1 fixed flag; 2 the set (in: warm start when
    code = −1; out: the final set, −1 lower / 0 free / +1 upper); 3 best set;
    4 free list; 5 next set; 6 the free set of the factor in the work rows (1 free, 0
    held; a −1 anywhere, as in entry 0 while a factor is formed: none).
``G`` float64 (3^m, n, n + 1): the offline maps (no rows without maps).
"""
from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

__all__ = ["active_set_kernel", "pack", "set_codes", "COLD", "STATUS_SOLVED", "STATUS_MAX_ITER",
           "STATUS_NONFINITE", "STATUS_NOT_PD"]

COLD = -2               # code argument: start from the unconstrained minimizer
STATUS_SOLVED = 0       # the returned set's minimizer passed the KKT test
STATUS_MAX_ITER = 1     # max_iter steps: U is the projected phase-2 point
STATUS_NONFINITE = 2    # q has a NaN or an infinity (nothing computed)
STATUS_NOT_PD = 3       # a free block of P failed its Cholesky factorization

# rows of F and I (see the module docstring)
_R_LO, _R_HI, _R_TOL, _R_L = 0, 1, 2, 3          # offsets from n
_I_PW, _I_FIXED, _I_ACT, _I_BEST, _I_FREE, _I_NEW, _I_FACTOR = 0, 1, 2, 3, 4, 5, 6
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
    if nmaps:
        free_idx = np.flatnonzero(~fixed)
        I[_I_PW, free_idx] = 3 ** np.arange(free_idx.size, dtype=np.int64)
    I[_I_FIXED] = fixed
    I[_I_FACTOR] = -1
    if nmaps:
        G[:] = maps
    return B, F, I, G


def set_codes(active: np.ndarray, fixed: np.ndarray) -> np.ndarray:
    """Base-3 codes c = Σ_k (a_k + 1) 3^k over the free inputs k of sets
    active (..., n) of −1/0/+1 (fixed inputs ignored); int64 (...)."""
    free_idx = np.flatnonzero(~fixed)
    pw = 3 ** np.arange(free_idx.size, dtype=np.int64)
    return (np.asarray(active, dtype=np.int64)[..., free_idx] + 1) @ pw


@numba.njit(cache=True, inline="always")
def _cholesky_solve(F, rl, rr, m):
    """Solve L Lᵀ x = b in place: b in F[rr, :m], L (m, m) lower in F[rl:rl+m, :m]
    (forward, then back substitution)."""
    for ii in range(m):                          # L y = b
        s = F[rr, ii]
        for kk in range(ii):
            s -= F[rl + ii, kk] * F[rr, kk]
        F[rr, ii] = s / F[rl + ii, ii]
    for ii in range(m - 1, -1, -1):              # Lᵀ x = y
        s = F[rr, ii]
        for kk in range(ii + 1, m):
            s -= F[rl + kk, ii] * F[rr, kk]
        F[rr, ii] = s / F[rl + ii, ii]


@numba.njit(cache=True, inline="always")
def _minimizer(q, F, I, G, maps, code):
    """U and the held rows of g = P U + q for the set in I[2] (code: its base-3
    number when the maps G are used, else ignored). Writes F rows 2n+3, 2n+4.
    Returns False if the free block of P is not positive definite.
    (Rows are indexed in place, without views: each view costs reference counts.)"""
    n = q.size
    ru = 2 * n + 3
    rg = ru + 1
    rlo = n + _R_LO
    rhi = n + _R_HI
    if maps:
        for i in range(n):
            s = G[code, i, n]
            for j in range(n):
                s += G[code, i, j] * q[j]
            F[ru, i] = s
    else:
        m = 0
        factored = True                            # the factor in the work rows is P_FF's
        for i in range(n):
            a = I[_I_ACT, i]
            if a == 0:
                I[_I_FREE, m] = i
                m += 1
                if I[_I_FACTOR, i] != 1:
                    factored = False
            else:
                if I[_I_FACTOR, i] != 0:
                    factored = False
                F[ru, i] = F[rhi, i] if a > 0 else F[rlo, i]
        rl = n + _R_L                              # L (m, m) in rows rl.., lower
        rr = 2 * n + 7                             # rhs, then U_F
        # rhs = −(q_F + P_FA b_A); Cholesky P_FF = L Lᵀ in place
        for ii in range(m):
            i = I[_I_FREE, ii]
            s = -q[i]
            for j in range(n):
                if I[_I_ACT, j] != 0:
                    s -= F[i, j] * F[ru, j]
            F[rr, ii] = s
        if not factored:
            I[_I_FACTOR, 0] = -1                   # (no valid factor while it is formed)
            for jj in range(m):
                j = I[_I_FREE, jj]
                s = F[j, j]
                for kk in range(jj):
                    s -= F[rl + jj, kk] * F[rl + jj, kk]
                if not s > 0.0:
                    return False
                d = np.sqrt(s)
                F[rl + jj, jj] = d
                for ii in range(jj + 1, m):
                    t = F[I[_I_FREE, ii], j]
                    for kk in range(jj):
                        t -= F[rl + ii, kk] * F[rl + jj, kk]
                    F[rl + ii, jj] = t / d
            for i in range(n):
                I[_I_FACTOR, i] = 1 if I[_I_ACT, i] == 0 else 0
        _cholesky_solve(F, rl, rr, m)            # U_F = L⁻ᵀ L⁻¹ rhs, in row rr
        for ii in range(m):
            F[ru, I[_I_FREE, ii]] = F[rr, ii]
    for i in range(n):
        if I[_I_ACT, i] != 0:
            s = q[i]
            for j in range(n):
                s += F[i, j] * F[ru, j]
            F[rg, i] = s
    return True


@intrinsic
def _fma(typingctx, a, b, c):
    """a·b + c rounded once (LLVM's llvm.fma.f64: the FMA instruction, or libm)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)
    return sig, codegen


@numba.njit(cache=True, inline="always")
def _two_prod(a, b):
    """a·b = p + e exactly (e = fma(a, b, −p))."""
    p = a * b
    return p, _fma(a, b, -p)


@numba.njit(cache=True, inline="always")
def _refine(q, F, I):
    """One step of iterative refinement of the free inputs of the last Cholesky
    solve: r_F = −(q + P U)_F summed in double-double (TwoSum / FMA
    products), U_F += P_FF⁻¹ r_F with the factor still in the work rows, then
    clipped into the box. Leaves U within ~ε|U| of the exact minimizer of the
    set where the plain solve is off by up to cond(P_FF)·ε|U| (~1e-7 V at
    cond 1e7), so the kernel's U is the most accurate of all the paths."""
    n = q.size
    ru = 2 * n + 3
    rl = n + _R_L
    rr = 2 * n + 7
    m = 0
    for i in range(n):
        if I[_I_ACT, i] == 0:
            m += 1
    for ii in range(m):
        i = I[_I_FREE, ii]
        hi_ = -q[i]
        lo_ = 0.0
        for j in range(n):
            p, e = _two_prod(F[i, j], F[ru, j])
            p = -p
            s = hi_ + p                            # TwoSum(hi_, p)
            bb = s - hi_
            lo_ += (hi_ - (s - bb)) + (p - bb) - e
            hi_ = s
        F[rr, ii] = hi_ + lo_
    _cholesky_solve(F, rl, rr, m)                # d = L⁻ᵀ L⁻¹ r, in row rr
    for ii in range(m):
        i = I[_I_FREE, ii]
        F[ru, i] = min(max(F[ru, i] + F[rr, ii], F[n + _R_LO, i]), F[n + _R_HI, i])


@numba.njit(cache=True)
def active_set_kernel(q, B, code):
    """Active-set solve of min ½UᵀPU + qᵀU, lo <= U <= hi (docs/design.md section 5).

    q (n,) float64; B from :func:`pack` (its I[2] holds the warm-start set when
    code = −1); code: base-3 number of the warm-start set (with the maps), −1:
    read I[2], COLD (−2): start from all inputs free.
    Without maps each step is a Cholesky solve of the free block.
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
    rlo = n + _R_LO
    rhi = n + _R_HI
    tol = F[n + _R_TOL, 0]
    ru = 2 * n + 3                               # U
    rg = ru + 1                                  # g (held rows)
    rx = ru + 2                                  # x, the phase-2 point
    rb = ru + 3                                  # best U
    rp = ru + 4                                  # step p
    A, BEST, NEW, PW, FX = _I_ACT, _I_BEST, _I_NEW, _I_PW, _I_FIXED
    if maps and code >= nmaps:
        code = -1
    if code == COLD:                            # all free (fixed inputs held at lo)
        code = 0
        for i in range(n):
            I[A, i] = -1 if I[FX, i] else 0
            code += (I[A, i] + 1) * I[PW, i]
    elif code >= 0:                             # decode the set from its number
        c = code
        for i in range(n):
            if I[FX, i]:
                I[A, i] = -1
            else:
                I[A, i] = c % 3 - 1
                c //= 3
    else:                                       # sanitise a given set
        code = 0
        for i in range(n):
            a = I[A, i]
            a = -1 if (a < 0 or I[FX, i]) else (1 if a > 0 else 0)
            I[A, i] = a
            code += (a + 1) * I[PW, i]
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
            a = I[A, i]
            b = a
            if a == 0:
                ui = F[ru, i]
                if ui < F[rlo, i]:
                    b = -1
                    count += 1
                elif ui > F[rhi, i]:
                    b = 1
                    count += 1
            elif not I[FX, i]:
                gi = F[rg, i]
                if (a > 0 and gi > tol) or (a < 0 and gi < -tol):
                    b = 0
                    count += 1
            I[NEW, i] = b
        if count == 0:
            if maps:
                return STATUS_SOLVED, it, code
            _refine(q, F, I)
            return STATUS_SOLVED, it, -1
        if count < best:
            best = count
            backup = pdas_backup
            for i in range(n):
                F[rb, i] = F[ru, i]
                I[BEST, i] = I[A, i]
        else:
            backup -= 1
            if backup <= 0:
                break
        code = 0
        for i in range(n):
            b = I[NEW, i]
            I[A, i] = b
            code += (b + 1) * I[PW, i]
    # ---- phase 2: primal active-set method from the projected best point
    code = 0
    for i in range(n):
        xi = min(max(F[rb, i], F[rlo, i]), F[rhi, i])
        F[rx, i] = xi
        a = I[BEST, i]
        if a == 0:
            if xi <= F[rlo, i]:
                a = -1
            elif xi >= F[rhi, i]:
                a = 1
        I[A, i] = a
        code += (a + 1) * I[PW, i]
    while it < max_iter:
        it += 1
        if not _minimizer(q, F, I, G, maps, code):
            return STATUS_NOT_PD, it, -1
        outside = False
        for i in range(n):
            if I[A, i] == 0 and (F[ru, i] < F[rlo, i] or F[ru, i] > F[rhi, i]):
                outside = True
                break
        if not outside:
            # x = u, the minimizer on the working set: release the held input
            # with the most negative multiplier (largest g·side among the wrong)
            jbest = -1
            vbest = -np.inf
            for i in range(n):
                a = I[A, i]
                if a != 0 and not I[FX, i]:
                    gi = F[rg, i]
                    if (a > 0 and gi > tol) or (a < 0 and gi < -tol):
                        v = gi * a
                        if v > vbest:
                            vbest = v
                            jbest = i
            if jbest < 0:
                if maps:
                    return STATUS_SOLVED, it, code
                _refine(q, F, I)
                return STATUS_SOLVED, it, -1
            for i in range(n):
                F[rx, i] = F[ru, i]
            code -= I[A, jbest] * I[PW, jbest]
            I[A, jbest] = 0
        else:
            # step from x towards u until the first free input hits a bound
            s_hi = np.inf
            j_hi = 0
            s_lo = np.inf
            j_lo = 0
            for i in range(n):
                xi = F[rx, i]
                pi = F[ru, i] - xi
                F[rp, i] = pi
                if I[A, i] == 0:
                    if pi > 0.0:
                        s = (F[rhi, i] - xi) / pi
                        if s < s_hi:
                            s_hi = s
                            j_hi = i
                    elif pi < 0.0:
                        s = (F[rlo, i] - xi) / pi
                        if s < s_lo:
                            s_lo = s
                            j_lo = i
            if s_hi <= s_lo:
                alpha, j, side = s_hi, j_hi, 1
            else:
                alpha, j, side = s_lo, j_lo, -1
            alpha = min(max(alpha, 0.0), 1.0)
            for i in range(n):
                F[rx, i] = min(max(F[rx, i] + alpha * F[rp, i], F[rlo, i]), F[rhi, i])
            F[rx, j] = F[rhi, j] if side > 0 else F[rlo, j]
            code += (side - I[A, j]) * I[PW, j]
            I[A, j] = side                       # hold the blocking bound
    return STATUS_MAX_ITER, it, code if maps else -1
