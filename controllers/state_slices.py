"""The agents' shared prior in row slices (docs/design.md section 7, "One filter, S slices").

With interaction ``all`` and the cooperative cost every agent runs the same steady-state filter
(the same A, B, B_prev, Cy, L) on the same data (measurement, command) and the same MPC cost
matrices (F, F_d, c, HᵀQ̂H, ...). What an agent computes when a step ends, the prior for the
expected command and its MPC's linear term and constant there (`OffsetFreeKalman.prior`,
`LocalMPC.anticipate`), is then one vector that is linear in the agent's state:

    t = (z⁻, y⁻, f⁻, h⁻, g⁻) = Lf (A z + B_prev u_prev + B u) + Df d_c + c0        (n_t,)

    part  rows   Lf       Df         c0      what it is
    z     nz     I        0          0       z⁻ = A z + B_prev u_prev + B u
    y     r      Cy       0          0       ŷ⁻ − d = Cy z⁻
    f     mu     F        F_d        −c      f(ξ⁻) of eq. 43
    h     nz     HᵀQ̂H    2 HᵀQ̂S    0       so that c(ξ⁻) = ½ z⁻ᵀh − HᵀQ̂Y_dᵀz⁻ + ½ d_cᵀSᵀQ̂S d_c − SᵀQ̂Y_dᵀd_c + ½ Y_dᵀQ̂Y_d
    g     r      (PL)ᵀ_z  (PL)ᵀ_d    −Lᵀq    Lᵀ(P ξ⁻ − q) of `LocalMPC.use_innovation_form`

with z, u_prev the filter's state, u the expected command and d_c the output disturbance as the
MPC takes it (`Observer.cost_disturbance`). Agent a of S computes only its rows of t
(`SliceLayout`, contiguous, n_t/S each), as T_a x with T_a = [Lf_a A, Df_a, Lf_a B_prev, Lf_a B]
formed once at start-up (`StateSlices`), x = (z, d_c, u_prev, u); the agents exchange their
slices once per step (`bus_schemas.messages.Slice`) and each assembles t. An agent's work per
step is then n_t/S rows instead of the (2 nz + mu) · nz of the whole prior.

A received slice is used only if it is T_j x for the receiver's own x: a Freivalds check with a
secret random probe v drawn at start-up (vⱼᵀ t_j = (T_jᵀ v_j)ᵀ x + vⱼᵀ c0_j to rounding, one
inner product per slice). A slice that is missing, late, malformed or fails the check is
computed by the receiver from the shared matrices (`PriorRows.direct`): a dead, hung or lying
agent costs the others its share of the work, never a wrong estimate.

Shapes: nz = 2 nr states, r observation points, mu = m·Nu moves, m inputs.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

#: A received slice's allowed mismatch in the probe check, relative to the rounding bound
#: |v|ᵀ|T||x| + |v|ᵀ|t|: an honest agent's is ≤ 2e-17 of it (measured, 6 and 24 agents); the
#: bound is 15–1000 times |vᵀt|, so a slice off by more than ~1e-9 of its size is refused.
SLICE_RTOL = 1e-12

PARTS = ("z", "y", "f", "h", "g")


class SliceError(ValueError):
    """A filter and a cost whose shapes do not fit together."""


@dataclass(frozen=True)
class SliceLayout:
    """Contiguous rows [lo, hi) of t for each agent, in agent order: ``bounds`` {id: (lo, hi)}
    over ``n_rows`` rows, sizes differing by at most one."""

    n_rows: int
    bounds: dict

    @classmethod
    def even(cls, n_rows: int, agent_ids) -> "SliceLayout":
        ids = sorted(int(i) for i in agent_ids)
        S = len(ids)
        edges = [(a * n_rows) // S for a in range(S + 1)]
        return cls(int(n_rows), {i: (edges[a], edges[a + 1]) for a, i in enumerate(ids)})

    def size(self, agent_id: int) -> int:
        lo, hi = self.bounds[agent_id]
        return hi - lo


class PriorRows:
    """The shared matrices of t (module docstring), read by rows: the filter's A, B, B_prev,
    Cy (an `OffsetFreeKalman`) and an MPC's cost terms and innovation terms (a `LocalMPC` in
    innovation form). Holds references only (the matrices may be mapped from the offline
    cache); `left` and `direct` touch the rows they are asked for."""

    def __init__(self, kalman, mpc):
        cm, it = mpc.cost_terms, mpc._innovation
        if it is None:
            raise SliceError("the MPC is not in innovation form (use_innovation_form first)")
        self.A, self.B, self.B_prev, self.Cy = kalman.A, kalman.B, kalman.B_prev, kalman.Cy
        self.nz, self.m, self.r = kalman.n_state, kalman.n_inputs, kalman.n_obs
        self.cm, self.PLt, self.Lq = cm, it.PLt, it.Lq
        self.mu = cm.F.shape[0]
        if cm.F.shape[1] != self.nz or cm.Fd.shape[1] != self.r or it.PLt.shape[0] != self.r:
            raise SliceError(f"the cost's F {cm.F.shape}, F_d {cm.Fd.shape} do not fit a "
                             f"filter of {self.nz} states and {self.r} observations")
        sizes = (self.nz, self.r, self.mu, self.nz, self.r)
        self.offsets = dict(zip(PARTS, np.cumsum((0,) + sizes)[:-1].tolist()))
        self.sizes = dict(zip(PARTS, sizes))
        self.n_rows = int(sum(sizes))
        self.n_cols = self.nz + self.r + 2 * self.m     # x = (z, d_c, u_prev, u)

    def pieces(self, lo: int, hi: int):
        """The parts' row ranges inside [lo, hi) of t: (part, first, last) in part rows."""
        for p in PARTS:
            a, n = self.offsets[p], self.sizes[p]
            s, e = max(lo, a), min(hi, a + n)
            if s < e:
                yield p, s - a, e - a

    def _part_left(self, p: str, s: int, e: int):
        """(Lf, Df, c0) rows s:e of part p: (e−s, nz), (e−s, r), (e−s,)."""
        cm, nz, r = self.cm, self.nz, self.r
        if p == "z":
            Lf = np.zeros((e - s, nz))
            Lf[np.arange(e - s), np.arange(s, e)] = 1.0
            return Lf, np.zeros((e - s, r)), np.zeros(e - s)
        if p == "y":
            return np.asarray(self.Cy[s:e]), np.zeros((e - s, r)), np.zeros(e - s)
        if p == "f":
            return np.asarray(cm.F[s:e]), np.asarray(cm.Fd[s:e]), -np.asarray(cm.c[s:e])
        if p == "h":
            return np.asarray(cm.HQH[s:e]), 2.0 * np.asarray(cm.HQS[s:e]), np.zeros(e - s)
        return (np.asarray(self.PLt[s:e, :nz]), np.asarray(self.PLt[s:e, nz:]),
                -np.asarray(self.Lq[s:e]))

    def left(self, lo: int, hi: int):
        """(Lf, Df, c0) of rows [lo, hi) of t."""
        parts = [self._part_left(p, s, e) for p, s, e in self.pieces(lo, hi)]
        return tuple(np.vstack(x) if x[0].ndim == 2 else np.concatenate(x)
                     for x in zip(*parts))

    def product_rows(self, lo: int, hi: int):
        """(T, c0) of rows [lo, hi): T = [Lf A, Df, Lf B_prev, Lf B] (hi−lo, n_cols); the z
        part's rows of Lf A are A's own rows (no product with the identity)."""
        blocks, consts = [], []
        for p, s, e in self.pieces(lo, hi):
            Lf, Df, c0 = self._part_left(p, s, e)
            if p == "z":
                LA, LBp, LB = self.A[s:e], self.B_prev[s:e], self.B[s:e]
            else:
                LA, LBp, LB = Lf @ self.A, Lf @ self.B_prev, Lf @ self.B
            blocks.append(np.hstack([LA, Df, LBp, LB]))
            consts.append(c0)
        return np.ascontiguousarray(np.vstack(blocks)), np.concatenate(consts)

    def x(self, z, d_c, u_prev, u) -> np.ndarray:
        """The input of t: (z, d_c, u_prev, u) (n_cols,)."""
        return np.concatenate([z, d_c, u_prev, u])

    def direct(self, lo: int, hi: int, x: np.ndarray, z_prior: np.ndarray) -> np.ndarray:
        """Rows [lo, hi) of t computed from the shared matrices without T: the z part as
        A z + B_prev u_prev + B u, the others as Lf z⁻ + Df d_c + c0 from ``z_prior`` (the
        whole z⁻, which the z part's rows must be complete in)."""
        nz, r, m = self.nz, self.r, self.m
        z, d_c, u_prev, u = x[:nz], x[nz:nz + r], x[nz + r:nz + r + m], x[nz + r + m:]
        out = []
        for p, s, e in self.pieces(lo, hi):
            if p == "z":
                out.append(self.A[s:e] @ z + self.B_prev[s:e] @ u_prev + self.B[s:e] @ u)
            else:
                Lf, Df, c0 = self._part_left(p, s, e)
                out.append(Lf @ z_prior + Df @ d_c + c0)
        return np.concatenate(out)

    def split(self, t: np.ndarray, d_c: np.ndarray) -> dict:
        """The parts of t, and c(ξ⁻) (eq. 43's constant at the prior) from h."""
        parts = {p: t[self.offsets[p]:self.offsets[p] + self.sizes[p]] for p in PARTS}
        cm, z = self.cm, parts["z"]
        parts["c"] = (0.5 * float(z @ parts["h"]) - float(cm.HQy @ z) + 0.5 * cm.yQy
                      + 0.5 * float(d_c @ (cm.SQS * d_c)) - float(cm.SQy @ d_c))
        return parts


class StateSlices:
    """Agent ``agent_id``'s share of t: its rows' T (formed here, once), its slice per step
    (`own`), the check of the others' (`accepts`) with a probe drawn from the operating
    system's entropy (or ``seed``), and t assembled from them (`gather`).

    Holds T_own (its rows, n_cols), and per agent j of the layout the probe's w_j = T_jᵀ v_j
    and bound a_j ≥ |T_j|ᵀ |v_j| (n_cols,) each: O(n_t/S + S) · n_cols numbers."""

    def __init__(self, rows: PriorRows, layout: SliceLayout, agent_id: int,
                 seed: int | None = None):
        if layout.n_rows != rows.n_rows:
            raise SliceError(f"layout of {layout.n_rows} rows, t has {rows.n_rows}")
        self.rows, self.layout, self.id = rows, layout, int(agent_id)
        lo, hi = layout.bounds[self.id]
        self.T, self.c0 = rows.product_rows(lo, hi)
        rng = np.random.default_rng(
            seed if seed is not None else int.from_bytes(os.urandom(16), "little"))
        self.v = rng.standard_normal(rows.n_rows)
        self._probes = self._probe_terms()

    def _probe_terms(self) -> dict:
        """{j: (v_j, w_j, a_j, v_jᵀc0_j, |v_j|ᵀ|c0_j|)} for every agent j of the layout:
        w_j = [Aᵀy, Df_jᵀv_j, B_prevᵀy, Bᵀy] with y = Lf_jᵀ v_j, a_j the same with |·|."""
        R = self.rows
        ids = sorted(self.layout.bounds)
        Y, Ya = np.zeros((R.nz, len(ids))), np.zeros((R.nz, len(ids)))
        wd, wda, e, ea = {}, {}, {}, {}
        for a, j in enumerate(ids):
            lo, hi = self.layout.bounds[j]
            vj = self.v[lo:hi]
            Lf, Df, c0 = R.left(lo, hi)
            Y[:, a], Ya[:, a] = Lf.T @ vj, np.abs(Lf).T @ np.abs(vj)
            wd[j], wda[j] = Df.T @ vj, np.abs(Df).T @ np.abs(vj)
            e[j], ea[j] = float(vj @ c0), float(np.abs(vj) @ np.abs(c0))
        mats = (R.A, R.B_prev, R.B)
        W = [M.T @ Y for M in mats]
        Wa = [np.abs(M).T @ Ya for M in mats]
        out = {}
        for a, j in enumerate(ids):
            lo, hi = self.layout.bounds[j]
            w = np.concatenate([W[0][:, a], wd[j], W[1][:, a], W[2][:, a]])
            wa = np.concatenate([Wa[0][:, a], wda[j], Wa[1][:, a], Wa[2][:, a]])
            out[j] = (self.v[lo:hi], w, wa, e[j], ea[j])
        return out

    def own(self, x: np.ndarray) -> np.ndarray:
        """Its slice of t at the input x = (z, d_c, u_prev, u) (`PriorRows.x`)."""
        return self.T @ x + self.c0

    def accepts(self, j: int, t_j: np.ndarray, x: np.ndarray) -> bool:
        """Whether agent j's slice ``t_j`` is T_j x to rounding (the probe check), finite and
        of its length."""
        if j not in self._probes or t_j.shape != (self.layout.size(j),):
            return False
        v, w, wa, e, ea = self._probes[j]
        lhs, rhs = float(v @ t_j), float(w @ x) + e
        scale = float(wa @ np.abs(x)) + ea + float(np.abs(v) @ np.abs(t_j))
        return bool(np.isfinite(lhs) and abs(lhs - rhs) <= SLICE_RTOL * scale)

    def gather(self, x: np.ndarray, own: np.ndarray, received: dict) -> tuple:
        """(t, refused, computed): t (n_t,) from its own slice, the received ones {j: t_j}
        that pass `accepts`, and the rest computed from the shared matrices
        (`PriorRows.direct`: the z part first, it is the others' input); ``refused`` the ids
        whose slice failed the check, ``computed`` those computed here (missing or refused)."""
        t = np.empty(self.layout.n_rows)
        lo, hi = self.layout.bounds[self.id]
        t[lo:hi] = own
        refused, todo = [], []
        for j, (a, b) in self.layout.bounds.items():
            if j == self.id:
                continue
            t_j = received.get(j)
            if t_j is not None and self.accepts(j, t_j, x):
                t[a:b] = t_j
                continue
            if t_j is not None:
                refused.append(j)
            todo.append((a, b))
        R = self.rows
        z_end = R.offsets["z"] + R.sizes["z"]
        first = [(a, min(b, z_end)) for a, b in todo if a < z_end]
        for a, b in first:                     # z⁻ complete before the rows that use it
            t[a:b] = R.direct(a, b, x, None)
        z_prior = t[:z_end]
        for a, b in todo:
            s = max(a, z_end)
            if s < b:
                t[s:b] = R.direct(s, b, x, z_prior)
        return t, refused, sorted(j for j in self.layout.bounds
                                  if j != self.id and (received.get(j) is None or j in refused))
