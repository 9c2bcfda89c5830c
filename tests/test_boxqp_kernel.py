"""Tests of the compiled active-set kernel (controllers/boxqp_kernel.py) behind
BoxQP(method="active-set") (docs/design.md section 5): it takes the same steps as the
numpy path (same iterations, same active sets) and returns the same U (to
1e-12 V on the paper-size MPC QP, 1e-12 × 150 V on random QPs of cond 1e3; on
ill-conditioned MPC Hessians to the numpy path's own round-off, cond(P)·ε·150 V,
the kernel being exact to rounding there), agrees with
Lemke, DAQP and scipy's BVLS, on random SPD box QPs (n = 1..80, many saturated),
degenerate cases, the paper-size MPC QP of benchmarks/bench_solver.py, warm
starts right and wrong, max_iter / fallback; and BoxQP falls back to the numpy
path when the kernel is disabled or numba is missing."""
from fractions import Fraction

import numpy as np
import pytest

import controllers.boxqp as boxqp
from benchmarks.bench_solver import mpc_like_problem, random_qs, sequence_qs
from controllers.boxqp import BoxQP, BoxQPInputError, QPResult, QPStatus
from test_boxqp import kkt_violation, mpc_like_P, random_spd, reference

pytestmark = pytest.mark.skipif(not boxqp.HAVE_KERNEL, reason="numba not importable")

U_MAX = 150.0
EPS = np.finfo(float).eps
ATOL_PAPER = 1e-12               # V: kernel vs numpy path / Lemke, paper-size MPC QP (cond 76)
ATOL_WELL = 1e-12 * U_MAX        # V: the same on random QPs of cond(P) = 1e3


def pair(P, lo=0.0, hi=U_MAX, **kw):
    """(kernel, numpy path, Lemke) solvers of one problem; the numpy path
    without a set cache: every step a direct Cholesky solve (its maps for n <= 6
    are built offline either way)."""
    k = BoxQP(P, lo, hi, **kw)
    assert k.uses_kernel
    npy = BoxQP(P, lo, hi, kernel=False, cache_size=0 if P.shape[0] > 6 else 1024, **kw)
    assert not npy.uses_kernel
    return k, npy, BoxQP(P, lo, hi, method="lemke")


def same_steps(a, b):
    assert a.status is b.status is QPStatus.SOLVED
    assert a.iterations == b.iterations
    np.testing.assert_array_equal(a.active, b.active)
    assert a.active.dtype == np.int8 and not a.active.flags.writeable
    assert a.method == b.method == "active-set"


def in_box(u, lo, hi):
    assert np.all(u >= lo) and np.all(u <= hi)


def exact_minimizer(P, q, active, lo, hi):
    """The equality-constrained minimizer of one set in rational arithmetic
    (Gauss-Jordan on Fractions of the doubles), rounded once to double."""
    n = q.size
    u = [Fraction(float(hi[i] if a > 0 else lo[i])) for i, a in enumerate(active)]
    fr = [i for i in range(n) if active[i] == 0]
    if not fr:
        return np.array([float(v) for v in u])
    A = [[Fraction(float(P[i, j])) for j in fr]
         + [-Fraction(float(q[i])) - sum(Fraction(float(P[i, j])) * u[j] for j in range(n)
                                          if active[j] != 0)] for i in fr]
    m = len(fr)
    for c in range(m):
        for r in range(m):
            if r != c and A[r][c] != 0:
                f = A[r][c] / A[c][c]
                A[r] = [x - f * y for x, y in zip(A[r], A[c])]
    for k, i in enumerate(fr):
        u[i] = A[k][m] / A[k][k]
    return np.array([float(v) for v in u])


# ------------------------------------------------------------ selection / fallback
def test_kernel_is_the_default_and_can_be_switched_off(monkeypatch):
    P = np.diag([1.0, 2.0, 3.0])
    assert BoxQP(P, 0.0, 1.0).uses_kernel
    assert not BoxQP(P, 0.0, 1.0, kernel=False).uses_kernel
    assert not BoxQP(P, 0.0, 1.0, method="lemke").uses_kernel
    monkeypatch.setattr(boxqp, "HAVE_KERNEL", False)      # as when numba is missing
    qp = BoxQP(P, 0.0, 1.0)
    assert not qp.uses_kernel
    res = qp.solve(np.array([-5.0, 0.5, -1.5]))
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.5], rtol=0, atol=1e-15)
    assert res.status is QPStatus.SOLVED


def test_the_kernel_is_compiled_with_a_disk_cache():
    from controllers import boxqp_kernel
    assert type(boxqp_kernel.active_set_kernel._cache).__name__ != "NullCache"


def test_results_are_frozen_dataclasses():
    qp = BoxQP(np.diag([1.0, 2.0]), 0.0, 1.0)
    for res in (qp.solve(np.array([-5.0, 0.5])), BoxQP(np.eye(8), 0.0, 1.0).solve(-np.ones(8))):
        assert isinstance(res, QPResult) and res.method == "active-set"
        with pytest.raises(AttributeError):
            res.u = None
        with pytest.raises(ValueError):
            res.active[0] = 0
        assert repr(res).startswith("QPResult(u=array(")


# -------------------------------------------------------- agreement on random QPs
@pytest.mark.parametrize("n", [1, 2, 3, 5, 6, 7, 12, 20, 40, 80])
def test_kernel_equals_numpy_path_lemke_and_bvls_on_random_spd(n):
    rng = np.random.default_rng(100 + n)
    P = random_spd(n, rng, cond=1e3)
    k, npy, lem = pair(P)
    atol = ATOL_WELL
    count = 30 if n <= 20 else 8
    saturated = 0
    for _ in range(count):
        q = -P @ rng.uniform(-150.0, 300.0, n)             # about half saturate
        a, b, c = k.solve(q), npy.solve(q), lem.solve(q)
        same_steps(a, b)
        in_box(a.u, 0.0, U_MAX)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=atol)
        np.testing.assert_allclose(a.u, c.u, rtol=0, atol=atol)
        assert kkt_violation(k.P, q, 0.0, U_MAX, a.u) < 1e-12
        saturated += int(np.count_nonzero(a.active))
    np.testing.assert_allclose(a.u, reference(P, q, 0.0, U_MAX), rtol=0, atol=1e-6 * U_MAX)
    assert saturated > 0.3 * n * count


def test_kernel_agrees_with_daqp():
    daqp = pytest.importorskip("daqp")
    for n in (5, 30):
        rng = np.random.default_rng(7 + n)
        P = random_spd(n, rng, cond=1e3)
        qp = BoxQP(P, 0.0, U_MAX)
        model = daqp.Model()
        model.setup(P, np.zeros(n), np.zeros((0, n)), np.full(n, U_MAX), np.zeros(n),
                    np.zeros(n, dtype=np.int32))
        for _ in range(20):
            q = -P @ rng.uniform(-150.0, 300.0, n)
            model.update(f=q)
            x, _, flag, _ = model.solve()
            assert flag == 1
            np.testing.assert_allclose(qp.solve(q).u, x, rtol=0, atol=1e-8 * U_MAX)


@pytest.mark.parametrize("n", [10, 20, 40])
def test_kernel_exact_to_rounding_on_ill_conditioned_mpc_hessians(n):
    # cond(P) ~1e6: the numpy path / Lemke (LAPACK Cholesky) are off by up to
    # cond·ε·150 V; the kernel refines its final U with a double-double residual.
    rng = np.random.default_rng(200 + n)
    P = mpc_like_P(n, rng)
    k, npy, lem = pair(P)
    lo, hi = np.zeros(n), np.full(n, U_MAX)
    cond = np.linalg.cond(P)
    assert cond > 1e5
    for i in range(12):
        q = -P @ rng.uniform(-150.0, 300.0, n)
        a, b, c = k.solve(q), npy.solve(q), lem.solve(q)
        same_steps(a, b)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=cond * EPS * U_MAX)
        np.testing.assert_allclose(a.u, c.u, rtol=0, atol=cond * EPS * U_MAX)
        if i < 3:
            ex = exact_minimizer(k.P, q, a.active, lo, hi)
            np.testing.assert_allclose(a.u, ex, rtol=0, atol=4 * EPS * U_MAX)


# ------------------------------------------------------- the paper-size MPC QP
def test_paper_size_mpc_qp_as_benchmarked():
    # benchmarks/bench_solver.py, 5 inputs: the same P and problem streams
    rng = np.random.default_rng(0 + 5)
    P = mpc_like_problem(5, rng)
    qs_rand, qs_seq = random_qs(P, 300, rng), sequence_qs(P, 300, rng)
    k, npy, lem = pair(P)
    for q in qs_rand:
        a, b, c = k.solve(q), npy.solve(q), lem.solve(q)
        same_steps(a, b)
        in_box(a.u, 0.0, U_MAX)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=ATOL_PAPER)
        np.testing.assert_allclose(a.u, c.u, rtol=0, atol=ATOL_PAPER)
    pa = pb = None
    one_step = 0
    for q in qs_seq:                                  # warm-started, as the agents run it
        pa, pb = k.solve(q, warm_start=pa), npy.solve(q, warm_start=pb)
        same_steps(pa, pb)
        np.testing.assert_allclose(pa.u, pb.u, rtol=0, atol=ATOL_PAPER)
        np.testing.assert_allclose(pa.u, lem.solve(q).u, rtol=0, atol=ATOL_PAPER)
        one_step += pa.iterations == 1
    assert one_step > 200
    assert k.n_fallbacks == npy.n_fallbacks == 0
    np.testing.assert_allclose(pa.u, reference(P, q, 0.0, U_MAX), rtol=0, atol=1e-6)


# ------------------------------------------------------------------ warm starts
@pytest.mark.parametrize("n", [5, 20])
def test_warm_starts_right_and_wrong_give_the_same_solution(n):
    rng = np.random.default_rng(300 + n)
    P = random_spd(n, rng, cond=1e2)
    k, npy, _ = pair(P)
    q = -P @ rng.uniform(-150.0, 300.0, n)
    cold = k.solve(q)
    starts = [cold, cold.active, np.array(cold.active, dtype=int), list(cold.active),
              -np.asarray(cold.active, dtype=int), np.ones(n, int), -np.ones(n, int),
              np.zeros(n, np.int8)] + [rng.integers(-1, 2, n) for _ in range(10)]
    for w in starts:
        a, b = k.solve(q, warm_start=w), npy.solve(q, warm_start=w)
        same_steps(a, b)
        np.testing.assert_allclose(a.u, cold.u, rtol=0, atol=ATOL_WELL)
        np.testing.assert_array_equal(a.active, cold.active)
    assert k.solve(q, warm_start=cold).iterations == 1
    with pytest.raises(BoxQPInputError, match="-1, 0 or"):
        k.solve(q, warm_start=np.full(n, 2))
    with pytest.raises(BoxQPInputError, match="shape"):
        k.solve(q, warm_start=np.zeros(n + 1, np.int8))
    # a result of another solver (its active array is not one of ours) works too
    other = BoxQP(P, 0.0, U_MAX).solve(q)
    same_steps(k.solve(q, warm_start=other), npy.solve(q, warm_start=other))


def test_a_kept_factor_gives_the_numbers_of_a_fresh_one_along_a_sequence():
    """Without maps the kernel keeps the last Cholesky factor with its free set and reuses it
    when the next set has the same free inputs (an MPC's warm start from one step to the next,
    docs/design.md section 5): along a sequence of q whose sets change and return, every warm
    solve gives bit for bit what a solver with no kept factor gives, and the numpy path's steps;
    cold and foreign warm starts in between too."""
    rng = np.random.default_rng(7)
    n = 40
    P = random_spd(n, rng, cond=1e3)
    k, npy, _ = pair(P)
    warm = None
    qs = sequence_qs(P, 60, rng)
    qs = qs[:30] + qs[29::-1]                      # out and back: sets repeat, not in a row
    factor_set = k._B[k._B[5] + 6 * n:k._B[5] + 7 * n]       # I[6] (module docstring)
    kept = 0
    for j, q in enumerate(qs):
        start = None if j in (0, 31) else (rng.integers(-1, 2, n) if j == 45 else warm)
        a = k.solve(q, warm_start=start)
        fresh = BoxQP(P, 0.0, U_MAX).solve(q, warm_start=start)
        same_steps(a, npy.solve(q, warm_start=start))
        np.testing.assert_array_equal(a.u, fresh.u)
        np.testing.assert_array_equal(a.active, fresh.active)
        # the factor kept is the final set's, the one the next warm start begins with
        np.testing.assert_array_equal(factor_set, (a.active == 0).astype(np.int64))
        kept += warm is not None and np.array_equal(warm.active == 0, a.active == 0)
        warm = a
    assert kept >= 10        # warm solves that began on the kept factor and ended on its set


# ------------------------------------------------------------------- degenerate
def test_degenerate_problems():
    rng = np.random.default_rng(400)
    cases = []
    # weakly active: targets exactly at the bounds (zero multipliers)
    P = random_spd(6, rng, cond=10.0)
    cases.append((P, 0.0, U_MAX, -P @ np.array([0.0, 150.0, 0.0, 150.0, 20.0, 80.0])))
    # duplicated actuator: P = R on the null space of W
    P = mpc_like_P(8, rng, duplicate=True)
    cases.append((P, 0.0, U_MAX, -P @ rng.uniform(-150.0, 300.0, 8)))
    # fixed inputs (lo == hi), some and all
    P = random_spd(7, rng, cond=1e2)
    lo = np.array([0.0, 10.0, 0.0, 30.0, 0.0, 0.0, 5.0])
    hi = np.array([150.0, 10.0, 150.0, 30.0, 150.0, 150.0, 5.0])
    cases.append((P, lo, hi, -P @ rng.uniform(-150.0, 300.0, 7)))
    cases.append((P, np.full(7, 3.0), np.full(7, 3.0), rng.standard_normal(7)))
    # one input; diagonal P (clipping)
    cases.append((np.array([[2.0]]), -1.0, 1.0, np.array([5.0])))
    cases.append((np.diag(np.arange(1.0, 11.0)), 0.0, 1.0, rng.uniform(-20.0, 5.0, 10)))
    for P, lo, hi, q in cases:
        k, npy, lem = pair(P, lo, hi)
        a, b, c = k.solve(q), npy.solve(q), lem.solve(q)
        assert a.status is b.status is QPStatus.SOLVED
        assert a.iterations == b.iterations
        in_box(a.u, lo, hi)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.u, c.u, rtol=0, atol=1e-9)
        assert kkt_violation(k.P, q, lo, hi, a.u) < 1e-10
        fixed = np.broadcast_to(lo, q.shape) == np.broadcast_to(hi, q.shape)
        assert np.all(a.active[fixed] == -1)


# --------------------------------------------------- phase 2, max_iter, fallback
@pytest.mark.parametrize("n", [6, 20, 40])
def test_primal_phase_and_iteration_limits_match_the_numpy_path(n):
    rng = np.random.default_rng(500 + n)
    P = mpc_like_P(n, rng)
    k, npy, _ = pair(P)
    k.pdas_backup = npy.pdas_backup = 0       # phase 2 after the first step without progress
    changed = 0
    qs = [-P @ rng.uniform(-200.0, 350.0, n) for _ in range(15)]
    for q in qs:
        a, b = k.solve(q), npy.solve(q)
        same_steps(a, b)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=np.linalg.cond(P) * EPS * U_MAX)
        changed += a.iterations != BoxQP(P, 0.0, U_MAX).solve(q).iterations
    assert changed > 0                           # the primal phase was taken
    for m in (1, 2, 3, 5):                       # the MAX_ITER point and set are the numpy path's
        k2 = BoxQP(P, 0.0, U_MAX, max_iter=m, fallback=False)
        n2 = BoxQP(P, 0.0, U_MAX, max_iter=m, fallback=False, kernel=False, cache_size=0)
        for q in qs[:5]:
            a, b = k2.solve(q), n2.solve(q)
            assert a.status is b.status and a.iterations == b.iterations
            np.testing.assert_array_equal(a.active, b.active)
            # (the interpolated point of unrefined solves: twice their round-off, and more)
            np.testing.assert_allclose(a.u, b.u, rtol=0, atol=4 * np.linalg.cond(P) * EPS * U_MAX)
            in_box(a.u, 0.0, U_MAX)
    k.max_iter = 1                               # the attribute reaches the kernel
    res = k.solve(qs[0])
    assert res.method == "lemke-fallback" and k.n_fallbacks == 1
    np.testing.assert_allclose(res.u, npy.solve(qs[0]).u, rtol=0, atol=1e-8 * U_MAX)
    with pytest.raises(BoxQPInputError, match="max_iter"):
        k.max_iter = 0


# ------------------------------------------------------------------ input checks
def test_inputs_nonfinite_strided_and_converted():
    rng = np.random.default_rng(600)
    for n in (5, 12):
        P = random_spd(n, rng, cond=10.0)
        qp = BoxQP(P, 0.0, U_MAX)
        q = -P @ rng.uniform(-150.0, 300.0, n)
        ref = qp.solve(q)
        strided = np.repeat(q, 2)[::2]
        assert not strided.flags.c_contiguous
        np.testing.assert_array_equal(qp.solve(strided).u, ref.u)
        np.testing.assert_array_equal(qp.solve(list(q)).u, ref.u)
        np.testing.assert_array_equal(qp.solve(q.astype(np.float32)).u,
                                      qp.solve(q.astype(np.float32).astype(float)).u)
        for bad in (np.nan, np.inf):
            q2 = q.copy()
            q2[n - 1] = bad
            with pytest.raises(BoxQPInputError, match="finite"):
                qp.solve(q2, warm_start=ref)
        with pytest.raises(BoxQPInputError, match="shape"):
            qp.solve(np.zeros(n + 1))
        np.testing.assert_array_equal(qp.solve(q, warm_start=ref).u, ref.u)   # state intact
