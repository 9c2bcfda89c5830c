"""Solver benchmark: the agents' box QP at the paper size and larger.

For n = 5 (paper agent), 20 (4×), 30 (centralized controller), 80 (16× agent) and
120 (4× CMPC) inputs, on random MPC-like Hessians P = WᵀQ̂W + R̂ at the real
scale (docs/design.md section 5; W smooth influence functions ~1e-6 m/V, Qu = 9e13,
Qv = 1e8, R = 0.01, cond(P) ~1e6) and q giving many saturated inputs, it times
per solve (median and p99):

- ``lemke``            — controllers.boxqp, method="lemke" (the paper's LCP),
- ``active-set cold``  — method="active-set" (the default: the compiled kernel of
  controllers/boxqp_kernel.py when numba imports), no warm start, set cache on,
- ``active-set nocache`` — the same with cache_size=0 (no offline maps: every
  step a Cholesky solve),
- ``active-set warm``  — warm-started from the previous result on a slowly moving
  problem sequence (the MPC situation),
- ``active-set numpy cold`` / ``active-set numpy warm`` — the same with
  kernel=False (the numpy path, what runs without numba),
- ``daqp``, ``osqp``   — the libraries (daqp.Model / osqp.OSQP set up once, only q
  updated; OSQP at eps_abs = eps_rel = 1e-9 with polishing), on the same problems,

with the largest |u − u_ref| over all solves, u_ref from scipy's BVLS
(lsq_linear on the Cholesky form). Each method gets 1000 solves (200 quick) or
as many as fit in 30 s (at least 20): only OSQP at n >= 80 hits that budget;
``solves`` in each row says how many were timed. "random" problems are independent draws of
q; "sequence" problems are a random walk of the target (for the warm runs).

Fairness: every method is timed the same way, a Python call from q to the
solution vector, wrapper included — ``BoxQP.solve(q)`` (input checks, kernel
call, QPResult) plus the status check, against ``model.update(f=q);
model.solve()`` (DAQP's Python interface, its exit flag checked) and
``update(q=q); solve()`` for OSQP; one perf_counter_ns pair per solve, the same
q vectors in the same order, 3 untimed warm-up solves each (first-call costs:
numba's compile or cache load happens there). The methods are interleaved in
blocks of 50 solves, so that load from other processes on the machine falls on
all of them alike. DAQP warm-starts itself from its previous working set; the
"active-set warm" row passes the previous QPResult.

The summary gives library time / default time per size (DAQP "random" vs
"active-set cold", DAQP "sequence" vs "active-set warm"; >= 1: ours is faster),
and the kernel's first-call cost in fresh processes: compile with an empty numba
cache, then load from that cache (:func:`compile_times`).

Run:  python benchmarks/bench_solver.py [--quick]
API:  run(quick: bool) -> list[dict] with keys method, inputs, problems,
      time_us_median, time_us_p99, max_abs_diff, solves;
      ratios(rows) -> list[dict]; compile_times() -> dict.
"""
from __future__ import annotations

import os

# Small dense problems: BLAS threads only add contention (must precede numpy's import).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import contextlib
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg as sla
from scipy.optimize import lsq_linear

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers.boxqp import BoxQP, QPStatus  # noqa: E402
from launcher.summary import distribution  # noqa: E402

U_MAX = 150.0
SIZES = (5, 20, 30, 80, 120)
BUDGET_S = 30.0      # per method and size: OSQP at 1e-9 takes ~2 s per solve at n = 120
MIN_SOLVES = 20


def mpc_like_problem(n: int, rng: np.random.Generator, rows: int = 200) -> np.ndarray:
    """P = WᵀQ̂W + R̂ (n, n) with W (max(rows, 2n), n): Gaussian influence bumps of
    ~1e-6 m/V over a line of observation points plus their rates (docs/design.md
    section 5 weights Qu = 9e13, Qv = 1e8, R = 0.01)."""
    npt = max(rows, 2 * n) // 2
    x = np.linspace(0.0, 1.0, npt)
    c = np.linspace(0.05, 0.95, n)
    G = np.exp(-((x[:, None] - c[None, :]) / 0.25) ** 2) * 1e-6 * (1 + 0.1 * rng.standard_normal(n))
    W = np.vstack([G, 0.3 * G * rng.standard_normal(n)])
    qd = np.r_[np.full(npt, 9e13), np.full(npt, 1e8)]
    return W.T @ (qd[:, None] * W) + 0.01 * np.eye(n)


def random_qs(P: np.ndarray, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Independent q = −P·target, target ~ U(−150, 300) V: about half saturate."""
    n = P.shape[0]
    return [-P @ rng.uniform(-150.0, 300.0, n) for _ in range(count)]


def sequence_qs(P: np.ndarray, count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """q along a random walk of the target (steps of 2 V rms): consecutive MPC solves."""
    n = P.shape[0]
    target = rng.uniform(-150.0, 300.0, n)
    out = []
    for _ in range(count):
        target = target + 2.0 * rng.standard_normal(n)
        out.append(-P @ target)
    return out


def reference(P: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Independent box-QP solution: BVLS on ½‖Lᵀu + L⁻¹q‖², 0 <= u <= 150.

    On these ill-conditioned P (smallest eigenvalue R = 0.01 next to ~1e4) BVLS
    sometimes stops up to ~2 V away along the weak direction (cost higher by
    ~0.01 out of ~1e9); the solution with the lower cost of BVLS and Lemke (the
    KKT-checked LCP route) is the reference.
    """
    L = np.linalg.cholesky(P)
    b = -sla.solve_triangular(L, q, lower=True)
    u = lsq_linear(L.T, b, bounds=(0.0, U_MAX), method="bvls", tol=1e-15, lsmr_tol=None).x
    res = BoxQP(P, 0.0, U_MAX, method="lemke").solve(q)
    if res.status is QPStatus.SOLVED and _cost(P, q, res.u) < _cost(P, q, u):
        return res.u
    return u


def _cost(P, q, u):
    return 0.5 * float(u @ P @ u) + float(q @ u)


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level prints (OSQP's polish messages) during a timing loop."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(devnull)
        os.close(saved)


def _time_interleaved(cases, qs: dict, budget_s: float = BUDGET_S, block: int = 50):
    """Per-solve wall times [µs] and solutions of each case's ``solve(q)`` over
    its problem list, the cases taking turns in blocks of ``block`` solves; a
    case stops once it has spent ``budget_s`` (after at least MIN_SOLVES)."""
    clock = time.perf_counter_ns
    times = [[] for _ in cases]
    sols = [[] for _ in cases]
    spent = [0] * len(cases)
    active = list(range(len(cases)))
    count = max(len(qs[c[1]]) for c in cases)
    for start in range(0, count, block):
        for k in list(active):
            solve, tk, sk = cases[k][2], times[k], sols[k]
            for q in qs[cases[k][1]][start:start + block]:
                t0 = clock()
                u = solve(q)
                t1 = clock()
                tk.append((t1 - t0) * 1e-3)
                sk.append(u)
                spent[k] += t1 - t0
                if len(tk) >= MIN_SOLVES and spent[k] * 1e-9 > budget_s:
                    active.remove(k)
                    break
    return [np.array(t) for t in times], sols


def _boxqp_solver(P, **kw):
    qp = BoxQP(P, 0.0, U_MAX, **kw)

    def solve(q):
        res = qp.solve(q)
        if res.status is not QPStatus.SOLVED:
            raise RuntimeError(f"BoxQP {kw}: {res.status}")
        return res.u
    return solve, qp


def _boxqp_warm(P, **kw):
    qp = BoxQP(P, 0.0, U_MAX, **kw)
    state = {"prev": None}

    def solve(q):
        res = qp.solve(q, warm_start=state["prev"])
        if res.status is not QPStatus.SOLVED:
            raise RuntimeError(f"BoxQP warm: {res.status}")
        state["prev"] = res
        return res.u
    return solve, qp


def library_available(name: str) -> bool:
    """Whether the optional reference solver ``name`` ("daqp", "osqp") imports."""
    import importlib.util
    return importlib.util.find_spec(name) is not None


def _daqp_solver(P, q0):
    import daqp
    n = P.shape[0]
    model = daqp.Model()
    model.setup(P, q0, np.zeros((0, n)), np.full(n, U_MAX), np.zeros(n), np.zeros(n, dtype=np.int32))

    def solve(q):
        model.update(f=q)
        x, _, flag, _ = model.solve()
        if flag != 1:
            raise RuntimeError(f"DAQP exit flag {flag}")
        return x
    return solve


def _osqp_solver(P, q0):
    import osqp
    import scipy.sparse as sp
    n = P.shape[0]
    s = osqp.OSQP()
    s.setup(sp.csc_matrix(np.triu(P)), q0, sp.identity(n, format="csc"), np.zeros(n),
            np.full(n, U_MAX), eps_abs=1e-9, eps_rel=1e-9, polish=True, verbose=False,
            max_iter=100000)

    def solve(q):
        s.update(q=q)
        r = s.solve()
        return np.asarray(r.x)
    return solve


def bench_size(n: int, count: int, seed: int = 0) -> list[dict]:
    """All methods on one size; returns the rows (see module docstring)."""
    rng = np.random.default_rng(seed + n)
    P = mpc_like_problem(n, rng)
    qs_rand = random_qs(P, count, rng)
    qs_seq = sequence_qs(P, count, rng)
    refs = {"random": [reference(P, q) for q in qs_rand],
            "sequence": [reference(P, q) for q in qs_seq]}
    qs = {"random": qs_rand, "sequence": qs_seq}
    cases = [
        ("lemke", "random", _boxqp_solver(P, method="lemke")[0]),
        ("active-set cold", "random", _boxqp_solver(P)[0]),
        ("active-set nocache", "random", _boxqp_solver(P, cache_size=0)[0]),
        ("active-set warm", "sequence", _boxqp_warm(P)[0]),
        ("active-set numpy cold", "random", _boxqp_solver(P, kernel=False)[0]),
        ("active-set numpy warm", "sequence", _boxqp_warm(P, kernel=False)[0]),
    ]
    for lib, make in (("daqp", _daqp_solver), ("osqp", _osqp_solver)):
        if library_available(lib):      # optional (extra "bench"): rows left out when missing
            cases += [(lib, "random", make(P, qs_rand[0])), (lib, "sequence", make(P, qs_seq[0]))]
    with _quiet_stdout():
        for method, problems, solve in cases:
            for q in qs[problems][:3]:                  # warm-up (first-call overheads)
                solve(q)
        all_times, all_sols = _time_interleaved(cases, qs)
    rows = []
    for (method, problems, _), times, sols in zip(cases, all_times, all_sols):
        diff = max(float(np.abs(u - r).max()) for u, r in zip(sols, refs[problems]))
        rows.append({
            "method": method, "inputs": n, "problems": problems, "solves": int(times.size),
            **{f"time_us_{k}": v for k, v in distribution(times, ("median", "p99")).items()},
            "max_abs_diff": diff,
        })
    return rows


def ratios(rows: list[dict]) -> list[dict]:
    """Per size: DAQP median / default median, cold ("random": active-set cold) and
    warm ("sequence": active-set warm); >= 1 means the default is faster."""
    out = []
    for n in sorted({r["inputs"] for r in rows}):
        at = {(r["method"], r["problems"]): r["time_us_median"] for r in rows if r["inputs"] == n}
        row = {"inputs": n}
        for key, ours, problems in (("cold", "active-set cold", "random"),
                                    ("warm", "active-set warm", "sequence")):
            if (ours, problems) in at and ("daqp", problems) in at:
                row[f"{key}_us"] = at[(ours, problems)]
                row[f"daqp_{key}_us"] = at[("daqp", problems)]
                row[f"ratio_{key}"] = at[("daqp", problems)] / at[(ours, problems)]
        out.append(row)
    return out


_FIRST_CALL = """
import time
t0 = time.perf_counter()
import numpy as np
from controllers.boxqp import BoxQP
P = np.array([[2.0, 0.5], [0.5, 1.0]])
q = np.array([-1.0, 0.3])
t1 = time.perf_counter()
qp = BoxQP(P, 0.0, 1.0)
t2 = time.perf_counter()
qp.solve(q)
t3 = time.perf_counter()
BoxQP(P, 0.0, 1.0)
t4 = time.perf_counter()
print(qp.uses_kernel, t1 - t0, t2 - t1, t3 - t2, t4 - t3)
"""


def compile_times() -> dict:
    """First-call cost of the compiled kernel in fresh processes [s]: with an empty
    numba cache (compiled, then written to the cache) and again with that cache
    (loaded). Each: import of controllers.boxqp (numba included), the first
    BoxQP set-up (which runs the kernel once: compile or cache load happen there),
    the first solve, a second set-up."""
    import subprocess
    import tempfile
    root = str(Path(__file__).resolve().parents[1])
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=root)
        for label in ("compile", "cached"):
            res = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, cwd=root,
                                 capture_output=True, text=True, check=True)
            kern, imp, setup, first, setup2 = res.stdout.split()
            out[label] = {"uses_kernel": kern == "True", "import_s": float(imp),
                          "first_setup_s": float(setup), "first_solve_s": float(first),
                          "second_setup_s": float(setup2)}
    return out


def plan(quick: bool) -> tuple[tuple[int, ...], int]:
    """(sizes, solves per method): quick = sizes 5 and 30 with 200 solves."""
    return ((5, 30), 200) if quick else (SIZES, 1000)


def run(quick: bool = False) -> list[dict]:
    """Benchmark every method at every size (see :func:`plan`); returns the rows."""
    sizes, count = plan(quick)
    rows = []
    for n in sizes:
        rows.extend(bench_size(n, count))
    return rows


def format_table(rows: list[dict]) -> str:
    head = (f"{'inputs':>6} {'method':<22} {'problems':<9} {'solves':>6} {'median µs':>10} "
            f"{'p99 µs':>10} {'max |u-u_ref| V':>16}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['inputs']:>6} {r['method']:<22} {r['problems']:<9} {r['solves']:>6} "
                     f"{r['time_us_median']:>10.1f} {r['time_us_p99']:>10.1f} {r['max_abs_diff']:>16.2e}")
    return "\n".join(lines)


def format_ratios(rat: list[dict]) -> str:
    head = (f"{'inputs':>6} {'cold µs':>9} {'daqp µs':>9} {'ratio':>6}   "
            f"{'warm µs':>9} {'daqp µs':>9} {'ratio':>6}")
    lines = ["DAQP time / default time (>= 1: default faster)", head, "-" * len(head)]
    if not library_available("daqp"):
        lines.append("(daqp is not installed: pip install daqp, or the extra [bench])")
    for r in rat:
        if "ratio_cold" in r and "ratio_warm" in r:
            lines.append(f"{r['inputs']:>6} {r['cold_us']:>9.1f} {r['daqp_cold_us']:>9.1f} "
                         f"{r['ratio_cold']:>6.2f}   {r['warm_us']:>9.1f} {r['daqp_warm_us']:>9.1f} "
                         f"{r['ratio_warm']:>6.2f}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sizes 5 and 30, 200 solves")
    args = ap.parse_args(argv)
    print(f"cores: {os.cpu_count()}  OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    ct = compile_times()
    for label, c in ct.items():
        print(f"kernel first call, numba cache {label:7s}: import {c['import_s']:.2f} s, "
              f"first BoxQP set-up {c['first_setup_s']:.2f} s, first solve "
              f"{1e6 * c['first_solve_s']:.0f} µs, second set-up {1e3 * c['second_setup_s']:.1f} ms"
              f" (kernel used: {c['uses_kernel']})")
    print(flush=True)
    sizes, count = plan(args.quick)
    rows = []
    for n in sizes:                              # the same as run(), printed as it goes
        rows.extend(bench_size(n, count))
        print(format_table([r for r in rows if r["inputs"] == n]), "\n", flush=True)
    print(format_table(rows))
    print()
    print(format_ratios(ratios(rows)))


if __name__ == "__main__":
    main()
