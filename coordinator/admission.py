"""What an authenticated agent's proposal may hold: its numbers against bounds derived offline
from the agents' shared model and the box, its claims cross-checked (docs/design.md section 6,
docs/runtime.md threat model). Pure functions of arrays; the coordinator node calls `Admission`
before a proposal reaches the combiner and fails an agent whose proposal it refuses.

With the shared cost of the subspace rule, Φ(U) = ½ Uᵀ G U + fᵀ U + c ≥ 0 over the flattened
moves U (N = m·Nu) with one Hessian G (N, N) that is known offline; per proposal of agent i
(own moves c_i, own actuators j, U^{p−1} the accepted iterate):

    U_i*                 inside the box [u_min, u_max] (to rounding)
    cost_accepted Φ     ≥ 0, and cost ≤ Φ (its best response does not raise its cost)
    cost − Φ           = g_iᵀ d_i + ½ d_iᵀ G_ii d_i, d_i = U_i* − U_i^{p−1} (exact for the quadratic)
    ‖g_i‖²             ≤ 2 λ_max(G) Φ  (Φ ≥ 0 convex: ∇Φᵀ G⁻¹ ∇Φ ≤ 2 Φ; a Φ that differs from
                         the others' makes the iteration a Jacobi step, which uses no gradient)
    gd_j = G_{:,j} d_j   checked against a secret random probe v of the step (Freivalds):
                         vᵀ gd_j = (G v)_jᵀ d_j; also gext = G ext, gshift = G_{:,i} δ_i
    ext                  only on agent i's extended block, U^{p−1} + ext inside the box
    g_i^p − g_i^{p−1}   = (G (U^{p−1} − U^{p−2}))_i within a step (f is the step's): the probe
                         again, vᵢᵀ Δg = (G vᵢ)ᵀ ΔU

The probe is drawn per step from the operating system's entropy and never sent, so a sender
cannot fit its products to it: a wrong product passes with probability ~0 (each check is one
inner product per row, O(N) per direction; one product G v per step). What remains for an
agent's key is in docs/runtime.md's threat model. Without a shared cost (the Jacobi rule:
levels 1–2, local cost) the combination uses U_i* alone, and only its box is checked.
"""
from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

#: Rounding allowances: a claim's relative error an honest float64 agent stays far below
#: (its sums carry ~1e-13), and the box's.
CLAIM_RTOL = 1e-8
BOX_RTOL = 1e-6


class Refusal(NamedTuple):
    """Why a proposal was refused: ``check`` the claim that failed, ``detail`` its numbers."""

    check: str
    detail: str

    def __str__(self) -> str:
        return f"{self.check}: {self.detail}"


class ModelBounds(NamedTuple):
    """The offline facts of the shared cost (`model_bounds`)."""

    G: np.ndarray              # (N, N) the Hessian of Φ over the flattened moves
    lam_max: float             # its largest eigenvalue
    col_abs: np.ndarray        # (N,) Σ_r |G_rc|: the rounding scale of a product G d
    ext_rows: dict             # {agent id: (m,) bool, the actuators of its extended block}


def model_bounds(G: np.ndarray, ext_blocks: dict, n_inputs: int) -> ModelBounds:
    """`ModelBounds` of the shared Hessian G (N, N) and each agent's extended block
    ``ext_blocks`` {id: global actuator ids}."""
    G = np.ascontiguousarray(G, dtype=float)
    rows = {}
    for i, ids in ext_blocks.items():
        mask = np.zeros(n_inputs, dtype=bool)
        mask[np.asarray(ids, dtype=int)] = True
        rows[int(i)] = mask
    return ModelBounds(G, float(np.linalg.eigvalsh(G)[-1]), np.abs(G).sum(axis=0), rows)


class Probe(NamedTuple):
    """A step's secret probe: v (N,) and s = G v, and per agent t_i = G ṽ_i (ṽ_i: v on agent
    i's moves, 0 elsewhere)."""

    v: np.ndarray
    s: np.ndarray
    t: dict


def draw_probe(bounds: ModelBounds, cols: dict, rng: np.random.Generator) -> Probe:
    """A fresh probe for ``bounds.G`` and the agents' flattened moves ``cols`` {id: (m_i Nu,)}."""
    v = rng.standard_normal(bounds.G.shape[0])
    t = {i: bounds.G[:, c] @ v[c] for i, c in cols.items()}
    return Probe(v, bounds.G @ v, t)


def box_refusal(U: np.ndarray, lo: float, hi: float) -> Refusal | None:
    """U_i* must be inside the box (the agents' QP solution is, to rounding)."""
    slack = BOX_RTOL * (hi - lo)
    if not np.isfinite(U).all():
        return Refusal("box", "non-finite moves")
    over = max(float(U.max(initial=lo)) - hi, lo - float(U.min(initial=hi)))
    if over > slack:
        return Refusal("box", f"moves {over:.3g} V outside [{lo:g}, {hi:g}] V")
    return None


def _mismatch(lhs: float, rhs: float, scale: float) -> bool:
    return not abs(lhs - rhs) <= CLAIM_RTOL * scale + 1e-300


def product_refusal(name: str, w: np.ndarray, d: np.ndarray, probe: Probe,
                    col_abs: np.ndarray, cols=None) -> Refusal | None:
    """A reported product w = G_{:,cols} d (N,) (``cols`` None: all of G) against the probe:
    vᵀ w = (G v)[cols]ᵀ d to rounding."""
    s = probe.s if cols is None else probe.s[cols]
    ca = col_abs if cols is None else col_abs[cols]
    lhs, rhs = float(probe.v @ w), float(s @ d)
    scale = float(np.abs(probe.v).max()) * float(ca @ np.abs(d)) + float(np.abs(s) @ np.abs(d))
    if not np.isfinite(lhs) or _mismatch(lhs, rhs, scale):
        return Refusal(name, f"vᵀ(G d) = {lhs:.6g} but (G v)ᵀd = {rhs:.6g}")
    return None


def gradient_refusal(grad: np.ndarray, phi: float, lam_max: float) -> Refusal | None:
    """‖g_i‖² ≤ 2 λ_max(G) Φ: a convex Φ ≥ 0 has no steeper gradient."""
    g2 = float(grad.ravel() @ grad.ravel())
    limit = 2.0 * lam_max * max(phi, 0.0)
    if not (np.isfinite(g2) and g2 <= limit * (1.0 + CLAIM_RTOL) + 1e-300):
        return Refusal("gradient", f"‖g‖² = {g2:.3g} > 2 λ_max Φ = {limit:.3g}")
    return None


def cost_refusal(prop, d: np.ndarray, own_cols: np.ndarray,
                 G: np.ndarray | None = None) -> Refusal | None:
    """Φ ≥ 0, and cost = Φ + gᵀd + ½ dᵀ G_ii d with G_ii d from the reported products (or
    from the shared G when the proposal carries none)."""
    phi, cost = float(prop.cost_accepted), float(prop.cost)
    g = prop.grad.ravel()
    if prop.gd is not None:
        Gd_own = prop.gd.reshape(prop.gd.shape[0], -1).sum(axis=0)[own_cols]
    else:
        Gd_own = G[np.ix_(own_cols, own_cols)] @ d
    change = float(g @ d) + 0.5 * float(d @ Gd_own)
    scale = abs(phi) + float(np.abs(g) @ np.abs(d)) + float(np.abs(d) @ np.abs(Gd_own))
    if phi < -CLAIM_RTOL * scale:
        return Refusal("cost", f"Φ = {phi:.6g} < 0")
    if not np.isfinite(change) or _mismatch(cost - phi, change, scale):
        return Refusal("cost", f"cost − Φ = {cost - phi:.6g} but gᵀd + ½ dᵀGd = {change:.6g}")
    return None


def extended_refusal(ext: np.ndarray, U: np.ndarray, rows: np.ndarray, lo: float,
                     hi: float) -> Refusal | None:
    """ext moves only the agent's extended block and stays inside the box from U^{p−1}."""
    outside = int((ext[~rows] != 0).any(axis=1).sum())
    if outside:
        return Refusal("extended", f"moves {outside} actuators outside its block")
    if box_refusal(U + ext, lo, hi) is not None:
        return Refusal("extended", "leaves the box")
    return None


class Admission:
    """The coordinator's admission of proposals: `refusal` per proposal, with the step's probe
    (`new_step`) and each agent's last gradient of the step (the consistency of g within it).

    ``bounds`` None (no shared cost): only U_i*'s box is checked."""

    def __init__(self, agent_inputs: dict, n_moves: int, u_min: float, u_max: float,
                 bounds: ModelBounds | None = None, seed: int | None = None):
        self.agent_inputs = {int(i): np.asarray(r, dtype=int) for i, r in agent_inputs.items()}
        self.nm = int(n_moves)
        self.lo, self.hi = float(u_min), float(u_max)
        self.bounds = bounds
        self.cols = {i: (r[:, None] * self.nm + np.arange(self.nm)).ravel()
                     for i, r in self.agent_inputs.items()}
        self._rng = np.random.default_rng(
            seed if seed is not None else int.from_bytes(os.urandom(16), "little"))
        self.probe: Probe | None = None
        self._last: dict = {}              # {id: (p, grad, U^{p−1} flat)} of this step

    def new_step(self) -> None:
        """A new step: a new secret probe; the last gradients belong to the last step."""
        self._last = {}
        if self.bounds is not None:
            self.probe = draw_probe(self.bounds, self.cols, self._rng)

    def refusal(self, i: int, prop, U_prev: np.ndarray,
                previous: np.ndarray | None = None) -> Refusal | None:
        """Why agent i's proposal ``prop`` (for iteration p from U^{p−1} = ``U_prev`` (m, Nu);
        ``previous`` U(t_{k−1}) for gshift at p = 1) is refused, or None. The gradient's bound
        takes the agent's own Φ: a Φ that differs from the others' makes the iteration a Jacobi
        step, which uses no gradient."""
        U_i = np.asarray(prop.U, dtype=float)
        bad = box_refusal(U_i, self.lo, self.hi)
        if bad is not None or self.bounds is None or prop.grad is None:
            return bad
        b, probe, cols = self.bounds, self.probe, self.cols[i]
        if probe is None:
            self.new_step()
            probe = self.probe
        U = U_prev.ravel()
        d = np.clip(U_i.ravel(), self.lo, self.hi) - U[cols]
        bad = (gradient_refusal(prop.grad, float(prop.cost_accepted), b.lam_max)
               or cost_refusal(prop, d, cols, b.G))
        if bad is not None:
            return bad
        dj = d.reshape(-1, self.nm)
        for j in range(dj.shape[0] if prop.gd is not None else 0):
            c = cols[j * self.nm:(j + 1) * self.nm]
            bad = product_refusal("gd", prop.gd[j].ravel(), dj[j], probe, b.col_abs, c)
            if bad is not None:
                return bad
        if prop.ext is not None:
            bad = extended_refusal(prop.ext, U_prev, b.ext_rows[i], self.lo, self.hi)
            if bad is None and prop.gext is not None:
                bad = product_refusal("gext", prop.gext.ravel(), prop.ext.ravel(), probe,
                                      b.col_abs)
            if bad is not None:
                return bad
        if prop.gshift is not None and previous is not None and prop.p == 1:
            delta = (previous.ravel() - U)[cols]
            bad = product_refusal("gshift", prop.gshift.ravel(), delta, probe, b.col_abs, cols)
            if bad is not None:
                return bad
        return self._gradient_moved(i, prop, U, probe)

    def _gradient_moved(self, i: int, prop, U: np.ndarray, probe: Probe) -> Refusal | None:
        """g_i^p − g_i^{p'} = (G (U^{p−1} − U^{p'−1}))_i for an earlier iteration p' of the step."""
        g = prop.grad.ravel()
        last, self._last[i] = self._last.get(i), (prop.p, g.copy(), U.copy())
        if last is None or last[0] >= prop.p:
            return None
        dg, dU = g - last[1], U - last[2]
        cols = self.cols[i]
        v_i, t_i = probe.v[cols], probe.t[i]
        lhs, rhs = float(v_i @ dg), float(t_i @ dU)
        # g = G U + f carries the rounding of G U (≤ Σ|G| max|U| a row) and of f (≤ that + |g|)
        u_abs = max(abs(self.lo), abs(self.hi))
        scale = (float(np.abs(v_i) @ (4.0 * u_abs * self.bounds.col_abs[cols] + np.abs(g)
                                      + np.abs(last[1])))
                 + float(np.abs(t_i) @ (np.abs(U) + np.abs(last[2]))))
        if _mismatch(lhs, rhs, scale):
            return Refusal("gradient", f"moved by vᵀΔg = {lhs:.6g} but (G v)ᵀΔU = {rhs:.6g}")
        return None

