"""The first-second floor: the least first-second mean RMS that ANY controller can
reach with the plant, its initial condition and the actuator box — the optimal open-loop input
sequence with perfect knowledge (docs/design.md sections 3 and 5; `first_second_mean` in
launcher/experiments/dynamics.py is the measure it bounds).

Timing of the plant (plant/simulator.py `Plant`, plant/node.py `PlantNode`): sample k is taken
at t_k = k·Ts; the command u_j (m,) sent for step j is clipped to [u_min, u_max] and held over
[t_j, t_{j+1}] (zero-order hold); the state starts at rest with u = 0. So the true residual of
sample k, e_k = y_true,k − target (r,), depends on u_0 … u_{k−1} only, and the plant is linear:

    e_k(u) = e_k^free + Σ_{j<k} H_{k−1−j} (u_j − b)                                        (F1)

with e^free the residual under the base command b held throughout (b = clip(0) = 0 V here) and
H_i (r, m) the Markov parameters: column l of H_i is the residual change at sample i + 1 per volt
of one period's pulse on input l (`plant_response` gets both by simulating the plant object
itself: one run for the free response, one per input). The run's figure of merit is
RMS_k = ‖e_k‖/√r (`Plant.true_rms`), so the floor over the samples t_k ≤ 1 s, k = 0..K, is

    F* = min_{u_min ≤ u_j ≤ u_max}  f(u),   f(u) = 1/(K+1) Σ_{k=0}^{K} ‖e_k(u)‖/√r          (F2)

a sum of Euclidean norms of affine maps: convex. Its gradient (the norms stay far from 0),

    ∂f/∂u_j = 1/((K+1)√r) Σ_{k>j} H_{k−1−j}ᵀ e_k/‖e_k‖,                                    (F3)

feeds L-BFGS-B with the box as bounds, from several starts. Convexity also certifies the result:
for every feasible u, f(u) ≥ f(û) + ∇f(û)ᵀ(u − û), so with the box minimum of that linear term
(the Frank–Wolfe gap g(û) = −min_{u in box} ∇f(û)ᵀ(u − û) ≥ 0)

    f(û) − g(û)  ≤  F*  ≤  f(û)                                                           (F4)

i.e. ``lower_bound`` is a rigorous lower bound on the first-second mean of every feasible input
sequence of this model, whatever the controller (feedback cannot beat the best open-loop sequence
of a deterministic plant; the DIC noise enters only the measurement, never the true state).
The squared objective's optimum (a bounded least squares: mean RMS_k² — the quadratic cost MPC
descends from) is reported beside it, with the first-second mean of its minimiser.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: the first-second window [s] (dynamics.first_second_mean counts t ≤ window + 1e-12)
WINDOW_S = 1.0


@dataclass(frozen=True)
class PlantResponse:
    """The affine map (F1) of one plant from its initial condition.

    ``t`` (K+1,) sample times [s]; ``e_free`` (K+1, r) residual y_true − target under the base
    command [m]; ``H`` (K, r, m) Markov parameters [m/V] (H[i][:, l]: residual change at sample
    i + 1 per volt of one period's pulse on input l); ``base`` (m,) the base command [V];
    ``u_min``, ``u_max`` (m,) the box [V]."""

    t: np.ndarray
    e_free: np.ndarray
    H: np.ndarray
    base: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray

    @property
    def n_periods(self) -> int:
        return int(self.H.shape[0])

    @property
    def shape(self) -> tuple:
        """(K, m): the shape of an input sequence u (u[j] the command of step j)."""
        return self.H.shape[0], self.H.shape[2]

    def toeplitz(self) -> np.ndarray:
        """G (K·r, K·m): the block-lower-triangular Toeplitz matrix of (F1), e_{1..K} =
        e_free[1:] + G (u − b), row block k − 1, column block j holding H_{k−1−j} (j < k)."""
        K, r, m = self.H.shape
        G = np.zeros((K * r, K * m))
        for k in range(1, K + 1):
            for j in range(k):
                G[(k - 1) * r:k * r, j * m:(j + 1) * m] = self.H[k - 1 - j]
        return G

    def residuals(self, u) -> np.ndarray:
        """e_k (K+1, r) of (F1) for the input sequence u (K, m) [V]."""
        du = np.asarray(u, dtype=float) - self.base
        e = self.e_free.copy()
        for k in range(1, self.n_periods + 1):
            e[k] += np.einsum("irm,im->r", self.H[k - 1::-1], du[:k])
        return e

    def rms(self, u) -> np.ndarray:
        """RMS_k = ‖e_k‖/√r (K+1,) [m] (`Plant.true_rms` of the same samples)."""
        e = self.residuals(u)
        return np.sqrt(np.mean(e * e, axis=1))


def plant_response(make_plant, target, window_s: float = WINDOW_S, u_min=0.0, u_max=150.0,
                   pulse=None) -> PlantResponse:
    """(F1) of the plants ``make_plant()`` returns (fresh, at their initial condition; a
    `plant.simulator.PlantModel`: ``step(u)`` returns a measurement with ``t`` and ``y_true``).

    The samples are k = 0..K with t_k ≤ ``window_s`` (+1e-12, as `first_second_mean`).
    ``target`` (r,) [m]; box ``u_min``/``u_max`` scalars or (m,) [V]. One run with the base
    command b = clip(0) held gives e^free; one run per input l with b + a·e_l over period 0 and b
    after gives H[:, :, l] = (y_true − y_true^free)/a, a = ``pulse`` (default: the box's width,
    the largest exactly representable pulse; the plant then never clips it)."""
    target = np.asarray(target, dtype=float)
    probe = make_plant()
    m = int(probe.n_inputs)
    lo = np.broadcast_to(np.asarray(u_min, dtype=float), (m,)).copy()
    hi = np.broadcast_to(np.asarray(u_max, dtype=float), (m,)).copy()
    base = np.clip(np.zeros(m), lo, hi)
    amp = (hi - base) if pulse is None else np.broadcast_to(np.asarray(pulse, float), (m,))
    if np.any(amp == 0) or np.any(base + amp > hi) or np.any(base + amp < lo):
        raise ValueError("the pulse must be nonzero and inside the box")

    def run(plant, first):
        meas = plant.measure()
        t, y = [meas.t], [np.array(meas.y_true, dtype=float)]
        while (t[-1] + plant.ts) <= window_s + 1e-12:
            meas = plant.step(first if len(t) == 1 else base)
            t.append(meas.t)
            y.append(np.array(meas.y_true, dtype=float))
        return np.array(t), np.array(y)

    t, y_free = run(probe, base)
    K = t.size - 1
    H = np.empty((K, target.size, m))
    for l in range(m):
        pulse_u = base.copy()
        pulse_u[l] += amp[l]
        _, y = run(make_plant(), pulse_u)
        H[:, :, l] = (y[1:] - y_free[1:]) / amp[l]
    return PlantResponse(t=t, e_free=y_free - target, H=H, base=base, u_min=lo, u_max=hi)


def simulate_rms(make_plant, u) -> tuple:
    """(t, RMS) (K+1,) of the plant driven by u (K, m) directly: the run's ``rms_m``
    (`PlantModel.true_rms` after every step), and the true residuals' y_true (K+1, r)."""
    plant = make_plant()
    t, rms, y = [plant.measure().t], [plant.true_rms()], [np.array(plant.measure().y_true)]
    for uk in np.asarray(u, dtype=float):
        meas = plant.step(uk)
        t.append(meas.t)
        rms.append(plant.true_rms())
        y.append(np.array(meas.y_true))
    return np.array(t), np.array(rms), np.array(y)


def superposition_error(resp: PlantResponse, make_plant, u, target) -> float:
    """max_k ‖e_k^direct − e_k^(F1)‖ / max_k ‖e_k^direct‖ for the input sequence u (K, m) inside
    the box, e^direct from a direct simulation of the plant: (F1) is exact when this is at
    rounding level (the reflector: ~1e-14)."""
    _, _, y = simulate_rms(make_plant, u)
    e_direct = y - np.asarray(target, dtype=float)
    diff = np.linalg.norm(e_direct - resp.residuals(u), axis=1)
    return float(diff.max() / np.linalg.norm(e_direct, axis=1).max())


@dataclass
class FloorResult:
    """The solution of (F2). ``value`` f(û) [m] (an achievable first-second mean: the model's
    numbers for the sequence û); ``lower_bound`` f(û) − g(û) of (F4) [m], a certified lower bound
    on every feasible sequence's first-second mean; ``gap`` g(û) [m]; ``pg_norm`` the
    projected-gradient (KKT) ∞-norm [m/V]; ``u`` (K, m) û [V]; ``rms`` (K+1,) RMS_k of û [m];
    ``starts`` {start name: f at L-BFGS-B's end [m]}; ``iterations`` {name: L-BFGS-B
    iterations}; ``squared``: the minimiser of mean RMS_k² (bounded least squares) as
    {"value": its first-second mean [m], "rms_sq_mean": mean RMS_k² [m²], "u", "rms"};
    ``saturated`` (K, m) bool: û at a bound (1e-6 V)."""

    value: float
    lower_bound: float
    gap: float
    pg_norm: float
    u: np.ndarray
    rms: np.ndarray
    starts: dict = field(default_factory=dict)
    iterations: dict = field(default_factory=dict)
    squared: dict = field(default_factory=dict)
    saturated: np.ndarray = None


class _Objective:
    """f of (F2) and its gradient (F3) on the scaled variables z = (u − lo)/(hi − lo) ∈ [0, 1],
    f divided by ``scale`` (the free RMS of sample 0) so that L-BFGS-B's tolerances are
    relative."""

    def __init__(self, resp: PlantResponse):
        K, r, m = resp.H.shape
        self.K, self.r, self.m = K, r, m
        self.resp = resp
        self.Hs = np.ascontiguousarray(resp.H.reshape(K * r, m))     # lag-major stack of H_i
        self.lo = np.tile(resp.u_min, K)
        self.width = np.tile(resp.u_max - resp.u_min, K)
        self.base = np.tile(resp.base, K)
        self.e0 = resp.e_free[1:].ravel()
        self.n0 = float(np.linalg.norm(resp.e_free[0]))
        self.c = 1.0 / ((K + 1) * np.sqrt(r))
        self.scale = max(self.c * (K + 1) * self.n0, np.finfo(float).tiny)

    def u_of(self, z):
        return self.lo + self.width * z

    def z_of(self, u):
        return np.clip((np.ravel(u) - self.lo) / self.width, 0.0, 1.0)

    def forward(self, du):
        """G du (K, r) for flat du (K·m,): one product of the stacked H with all inputs
        (H_i du_j for every lag i and step j) summed along the anti-diagonals i + j = k − 1
        (compute-bound, where a dense Toeplitz product is bound by its memory)."""
        K, r, m = self.K, self.r, self.m
        A = (self.Hs @ np.reshape(du, (K, m)).T).reshape(K, r, K)     # A[i, :, j] = H_i du_j
        out = np.zeros((K, r))
        for i in range(K):
            out[i:] += A[i, :, :K - i].T
        return out

    def adjoint(self, w):
        """Gᵀ w (K·m,) for w (K, r) (w[k − 1] at sample k): g_j = Σ_i H_iᵀ w[j + i]."""
        K, r = self.K, self.r
        Wsh = np.zeros((K, r, K))                                       # Wsh[i, :, j] = w[j + i]
        for i in range(K):
            Wsh[i, :, :K - i] = np.asarray(w)[i:].T
        return (self.Hs.T @ Wsh.reshape(K * r, K)).T.ravel()

    def gram(self):
        """P = GᵀG (K·m, K·m) from the blocks' Gram matrix H_aᵀ H_b: in reversed block indices
        J = K − 1 − j, P'_{JL} = Σ_{s=0}^{min(J, L)} (H_{J−s}ᵀ H_{L−s}) (the sum over the
        samples both inputs reach), K shifted additions instead of a (K·r)·(K·m)² product."""
        K, r, m = self.K, self.r, self.m
        Hm = self.resp.H.transpose(1, 0, 2).reshape(r, K * m)
        gram = (Hm.T @ Hm).reshape(K, m, K, m)
        P = np.zeros((K, m, K, m))
        for s in range(K):
            P[s:, :, s:, :] += gram[:K - s, :, :K - s, :]
        return P[::-1, :, ::-1, :].reshape(K * m, K * m).copy()

    def residuals(self, u):
        """e_1..e_K (K, r) of (F1) for flat u (K·m,)."""
        return self.e0.reshape(self.K, self.r) + self.forward(u - self.base)

    def value_grad_u(self, u):
        """f(u) [m] and ∂f/∂u [m/V] (flat u (K·m,)), (F2) and (F3)."""
        e = self.residuals(u)
        norms = np.linalg.norm(e, axis=1)
        f = self.c * (self.n0 + norms.sum())
        return f, self.c * self.adjoint(e / norms[:, None])

    def __call__(self, z):
        f, g = self.value_grad_u(self.u_of(z))
        return f / self.scale, g * self.width / self.scale

    def certificate(self, u):
        """(f, gap, projected-gradient ∞-norm) at u (F4)."""
        f, g = self.value_grad_u(u)
        hi = self.lo + self.width
        # min over the box of gᵀ(v − u): v = lo where g > 0, hi where g < 0
        lin = np.where(g > 0, g * (self.lo - u), g * (hi - u))
        at_lo, at_hi = u <= self.lo + 1e-9 * self.width, u >= hi - 1e-9 * self.width
        pg = np.where((at_lo & (g > 0)) | (at_hi & (g < 0)), 0.0, g)
        return f, float(-lin.sum()), float(np.abs(pg).max())


def _lbfgsb(fun, z0, maxiter: int):
    from scipy.optimize import minimize

    return minimize(fun, z0, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * z0.size,
                    options=dict(maxiter=maxiter, maxfun=2 * maxiter, maxcor=50, ftol=1e-15,
                                 gtol=1e-13))


def squared_floor(resp: PlantResponse, obj: "_Objective | None" = None,
                  maxiter: int = 20000) -> dict:
    """min mean_k RMS_k² over the box (a bounded least squares on (F1), the quadratic cost that
    MPC descends from), by L-BFGS-B on ½ uᵀ P u + cᵀ u with P = GᵀG: {"u" (K, m) [V], "rms"
    (K+1,) [m], "value": its first-second mean RMS [m], "rms_sq_mean": mean RMS_k² [m²]}.
    Its first-second mean is ≥ the floor of (F2) by definition."""
    obj = obj or _Objective(resp)
    K, m = resp.shape
    P = obj.gram()
    c0 = obj.adjoint(obj.residuals(np.zeros(K * m)))         # Gᵀ (e^free − G b)
    W = obj.width
    s = max(float(obj.e0 @ obj.e0), np.finfo(float).tiny)

    def fun(z):
        u = obj.u_of(z)
        g = P @ u + c0
        return float(0.5 * u @ (g + c0)) / s, g * W / s

    res = _lbfgsb(fun, np.full(K * m, 0.5), maxiter)
    u = obj.u_of(res.x).reshape(K, m)
    rms = resp.rms(u)
    return {"u": u, "rms": rms, "value": float(rms.mean()),
            "rms_sq_mean": float(np.mean(rms ** 2)), "iterations": int(res.nit)}


def first_second_floor(resp: PlantResponse, starts: dict | None = None, maxiter: int = 20000,
                       squared: bool = True, restarts: int = 5) -> FloorResult:
    """Solve (F2) with L-BFGS-B (bounds = the box, gradient (F3)) from every start in ``starts``
    ({name: (K, m) input sequence [V]}, clipped into the box), and from the squared objective's
    minimiser (`squared_floor`) if ``squared`` (else from the box's middle when ``starts`` is
    empty), each restarted from its end (at most ``restarts`` runs) while that still lowers f;
    return the best with its certificate (F4). The problem is convex and (F4) certifies the
    optimum whatever the start: more starts only cross-check the solver."""
    obj = _Objective(resp)
    K, m = resp.shape
    lo, hi = resp.u_min, resp.u_max
    cand, sq = {}, {}
    if squared:
        sq = squared_floor(resp, obj, maxiter)
        cand["squared"] = sq["u"]
    cand.update(starts or {})
    if not cand:
        cand["mid"] = np.tile(0.5 * (lo + hi), (K, 1))
    best, results, iters = None, {}, {}
    for name, u0 in cand.items():
        z = obj.z_of(u0)
        f, nit = obj(z)[0], 0
        for _ in range(restarts):       # L-BFGS-B may stop on a tiny decrease in a flat stretch
            res = _lbfgsb(obj, z, maxiter)
            nit += int(res.nit)
            if not res.fun < f - 1e-14 * abs(f):
                break
            z, f = res.x, res.fun
        u = obj.u_of(z)
        f = obj.value_grad_u(u)[0]
        results[name], iters[name] = f, nit
        if best is None or f < best[0]:
            best = (f, u)
    f, gap, pg = obj.certificate(best[1])
    u = best[1].reshape(K, m)
    tol = 1e-6 * (hi - lo)
    return FloorResult(value=f, lower_bound=f - gap, gap=gap, pg_norm=pg, u=u, rms=resp.rms(u),
                       starts=results, iterations=iters, squared=sq,
                       saturated=(u <= lo + tol) | (u >= hi - tol))


def run_floor(model, cfg, window_s: float = WINDOW_S, starts: dict | None = None) -> tuple:
    """(PlantResponse, FloorResult) of the plant the run ``cfg`` drives (`System.make_plant`
    of launcher/system.py: its class, Ts, sub-steps, integrator; the DIC noise never reaches
    the true state) on ``model``, over the samples t ≤ ``window_s``."""
    from launcher.system import build_system

    make_plant = build_system(cfg, model).make_plant
    resp = plant_response(make_plant, model.target, window_s, model.u_min, model.u_max)
    return resp, first_second_floor(resp, starts=starts)
