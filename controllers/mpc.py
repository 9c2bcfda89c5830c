"""Local MPC of one agent: offline set-up and the online solve (docs/design.md section 5).

Agent i predicts the observation outputs Y (N·2r,) of its reduced model from its state
z = (x, ẋ) (2 nr,) and the input trajectories of the agents it predicts with (eq. 41):

    Y = H z + W U,   U = stacked (m_pred, Nu) block values [V], C order

and minimises over its own block values U_i (eqs. 33, 38, 43)

    Φ_i = ½ ‖Y − Y_d‖²_Q̂ + ½ ‖U‖²_R̂ = ½ Uᵀ G U + fᵀ U + c(z)
    G = Wᵀ Q̂ W + R̂,   f = Wᵀ Q̂ (H z − Y_d)

subject to u_min ≤ U_i ≤ u_max, with the others' U_j fixed at their accepted values.
Offline: G, Wᵀ Q̂ H, Wᵀ Q̂ Y_d, the box QP of P_i = G_ii (Cholesky, LCP matrix).
Online: per step f = F z + F_d d (mu × 2nr); per iteration one product with G (mu × mu) and one
with its own column block G_{:,i} (mu × m_i Nu), mu = m_pred·Nu.

Cost ``cooperative`` (the paper's Section IV.B, eq. 33): Φ_i sums w_j φ_j, w_j = 1/S, over every
subsystem whose observation points the model holds; ``local`` (eq. 38): only agent i's own.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from controllers.prediction import MOVES, input_schedule, prediction_matrices
from controllers.qp import QP_SOLVERS, make_qp_solver
from controllers.reduced_model import ReducedModel

COST_MODES = ("cooperative", "local")
#: A received G U's allowed mismatch in the probe check, relative to its rounding bound.
PRODUCT_RTOL = 1e-12
MOVE_MODES = MOVES


class SettingsError(ValueError):
    """An MPC setting is out of range or inconsistent."""


def default_block_periods(n_periods: int) -> tuple:
    """The default uneven input blocks over a horizon of ``n_periods`` sampling periods: four of
    one period, then pairs of doubling length (2, 2, 4, 4, 8, 8, …), the last cut to fit —
    1,1,1,1,2,2,4,4 over the default 16 (docs/design.md section 5)."""
    out, length, left = [], 1, int(n_periods)
    while left > 0:
        for _ in range(4 if length == 1 else 2):
            if left > 0:
                out.append(min(length, left))
                left -= out[-1]
        length *= 2
    return tuple(out)


#: Prediction points N with the paper's free moves (``moves="free"``, horizon T = ts).
FREE_MOVES_POINTS = 10
_TS, _HORIZON = 0.02, 0.32


@dataclass(frozen=True)
class MPCSettings:
    """Horizon, weights and bounds of every local MPC; the defaults are the run's
    (docs/design.md section 5; `launcher.config.RunConfig` reads them from here).

    ``horizon`` T [s] with ``points`` N prediction points at η = T/N; ``blocks`` Nu input
    blocks of whole sampling periods ``ts`` [s], of equal length or, ``block_periods`` (Nu
    whole numbers summing to T/ts), of those lengths (``moves="free"``: the paper's N + 1 free
    moves at η, horizon T = ts); weights Qu [1/m²], Qv [s²/m²], R [1/V²]; bounds [V];
    ``overlap`` K: the actuators of other agents, most coupled to its own, in each agent's
    extended block (`LocalMPC.solve`; 0: none); ``products``: each proposal carries the
    G-products of its directions (False, the run's default with the coarse level: the
    coordinator holds the shared G and forms them). A horizon other than the default takes
    ``block_periods`` too (``()`` for even blocks). Defaults: T = 0.32 s (above one period of the
    first mode) over N = 32 points (η = 10 ms), Nu = 8 blocks of 1,1,1,1,2,2,4,4 periods of
    Ts = 20 ms.
    """

    ts: float = _TS
    horizon: float = _HORIZON
    points: int = 32
    blocks: int = len(default_block_periods(round(_HORIZON / _TS)))
    block_periods: tuple = default_block_periods(round(_HORIZON / _TS))
    moves: str = "blocks"
    qu: float = 9e13
    qv: float = 1e8
    r: float = 0.01
    cost: str = "cooperative"
    u_min: float = 0.0
    u_max: float = 150.0
    solver: str = next(iter(QP_SOLVERS))
    overlap: int = 0
    products: bool = False
    alpha: float = 0.25
    delta: float = 0.5

    def __post_init__(self):
        if self.cost not in COST_MODES:
            raise SettingsError(f"cost must be one of {COST_MODES}, not {self.cost!r}")
        if self.moves not in MOVE_MODES:
            raise SettingsError(f"moves must be one of {MOVE_MODES}, not {self.moves!r}")
        for name in ("ts", "horizon", "qu", "r"):
            if not (getattr(self, name) > 0 and np.isfinite(getattr(self, name))):
                raise SettingsError(f"{name} must be a positive finite number, not {getattr(self, name)!r}")
        if not (self.qv >= 0 and np.isfinite(self.qv)):
            raise SettingsError(f"qv must be a finite number ≥ 0, not {self.qv!r}")
        if int(self.points) != self.points or self.points < 1:
            raise SettingsError(f"points must be an integer ≥ 1, not {self.points!r}")
        if int(self.overlap) != self.overlap or self.overlap < 0:
            raise SettingsError(f"overlap must be an integer ≥ 0, not {self.overlap!r}")
        if int(self.blocks) != self.blocks or self.blocks < 1:
            raise SettingsError(f"blocks must be an integer ≥ 1, not {self.blocks!r}")
        if self.block_periods and (len(self.block_periods) != self.blocks
                                   or any(int(p) != p or p < 1 for p in self.block_periods)):
            raise SettingsError(f"block_periods must be {self.blocks} whole numbers ≥ 1, "
                                f"not {self.block_periods!r}")
        if not self.u_min < self.u_max:
            raise SettingsError(f"u_min {self.u_min} must be below u_max {self.u_max}")

    @property
    def eta(self) -> float:
        """Prediction step η = T/N [s]."""
        return self.horizon / self.points

    @property
    def n_moves(self) -> int:
        """Decision moves per input: Nu blocks, or N + 1 free moves."""
        return self.points + 1 if self.moves == "free" else self.blocks

    def schedule(self) -> np.ndarray:
        """(N+1, n_moves) 0/1 map from moves to the input at each prediction point."""
        return input_schedule(self.points, self.eta, self.ts, self.blocks, self.moves,
                              self.block_periods or None)


class InnovationTerms(NamedTuple):
    """`LocalMPC.use_innovation_form`'s products: K = [F F_d] L (mu, r_i), PLt = (P L)ᵀ
    (r_i, 2nr + r_i), M = LᵀPL (r_i, r_i), Lq = Lᵀq (r_i,)."""

    K: np.ndarray
    PLt: np.ndarray
    M: np.ndarray
    Lq: np.ndarray


@dataclass(frozen=True)
class LocalProposal:
    """One agent's answer to an iteration: its own block values and how they were found
    (the agent node sends it as the bus message ``bus_schemas.messages.Proposal``)."""

    U: np.ndarray          # (m_i, n_moves) V
    cost: float            # Φ_i at (U_i*, U_others), up to nothing: includes c(z)
    status: str            # the QP status name
    iterations: int        # the QP solver's: active-set steps or Lemke pivots
    solve_time_s: float
    grad: np.ndarray       # (m_i, n_moves) ∇_i Φ_i at the accepted U (before the solve)
    gd: np.ndarray         # (m_i, m, n_moves) G_{:,j} d_j per own actuator j, d = U_i* − U_i
    cost_accepted: float   # Φ_i at the accepted U
    gshift: np.ndarray | None = None   # (m, n_moves) G_{:,i} (U_i^alt − U_i), or None
    ext: np.ndarray | None = None      # (m, n_moves) the extended block's best response − U
    gext: np.ndarray | None = None     # (m, n_moves) G ext (both None: no extended block)


def output_weights(rm: ReducedModel, settings: MPCSettings, n_agents: int) -> np.ndarray:
    """Diagonal of Q̂ (N·2r,): Qu, Qv per held observation point, weighted w_j (eqs. 33, 38)."""
    if settings.cost == "cooperative":
        w_point = np.full(rm.obs_rows.size, 1.0 / n_agents)
    else:  # local: own observation points only, weight 1
        w_point = (rm.obs_subsystem == rm.agent_id).astype(float)
    per_q = np.concatenate([settings.qu * w_point, settings.qv * w_point])  # [x_obs; ẋ_obs]
    return np.tile(per_q, settings.points)


def input_weights(rm: ReducedModel, settings: MPCSettings, n_agents: int,
                  input_subsystem: np.ndarray) -> np.ndarray:
    """Diagonal of R̂ (m_pred·n_moves,): R w_j for the inputs of subsystem j (eqs. 33, 38)."""
    own = input_subsystem[rm.input_ids] == rm.agent_id
    if settings.cost == "cooperative":
        w = np.full(rm.input_ids.size, 1.0 / n_agents)
    else:
        w = own.astype(float)
    # R on the inputs outside the cost is only a constant for agent i; keep G SPD on own inputs.
    return np.repeat(settings.r * w, settings.n_moves)


@dataclass(frozen=True, eq=False)
class CostMatrices:
    """Offline terms of Φ_i(U) = ½ Uᵀ G U + fᵀ U + c(z), f = F z − c (eq. 43).

    G (mu, mu), F (mu, 2nr), c (mu,) with mu = m_pred·Nu; c(z) = ½ zᵀ HQH z − HQyᵀ z + ½ yQy.
    """

    G: np.ndarray
    F: np.ndarray
    c: np.ndarray
    HQH: np.ndarray
    HQy: np.ndarray
    yQy: float
    Fd: np.ndarray      # (mu, r)   Wᵀ Q̂ S: f gains Fd d for an output disturbance d
    HQS: np.ndarray     # (2nr, r)  Hᵀ Q̂ S
    SQS: np.ndarray     # (r,)      diag Sᵀ Q̂ S
    SQy: np.ndarray     # (r,)      Sᵀ Q̂ Y_d


def cost_weights(rm: ReducedModel, settings: MPCSettings, n_agents: int,
                 input_subsystem: np.ndarray) -> tuple:
    """(diag Q̂ (N·2r,), diag R̂ (mu,), Y_d (N·2r,)) of agent ``rm.agent_id`` (eqs. 33, 38, 43)."""
    y_d = np.tile(np.concatenate([rm.target, np.zeros_like(rm.target)]), settings.points)
    return (output_weights(rm, settings, n_agents),
            input_weights(rm, settings, n_agents, np.asarray(input_subsystem)), y_d)


def extended_block(G: np.ndarray, own_cols: np.ndarray, input_ids: np.ndarray, n_moves: int,
                   overlap: int) -> np.ndarray:
    """Agent i's extended block: its own actuators and the ``overlap`` predicted actuators of
    other agents most coupled to them, by ‖G_{own,j}‖ (Frobenius over the moves), sorted global
    ids (docs/design.md section 6). G (mu, mu) over the predicted inputs ``input_ids``
    (n_moves columns each), ``own_cols`` its own moves."""
    own = np.zeros(input_ids.size, dtype=bool)
    own[np.unique(own_cols // n_moves)] = True
    coupling = np.sqrt((G[own_cols].reshape(own_cols.size, input_ids.size, n_moves) ** 2)
                       .sum(axis=(0, 2)))
    coupling[own] = -np.inf
    k = min(int(overlap), int((~own).sum()))
    foreign = np.argsort(-coupling, kind="stable")[:k]
    return np.sort(input_ids[np.concatenate([np.flatnonzero(own), foreign])])


def cost_matrices(pred, q_diag: np.ndarray, r_diag: np.ndarray, y_d: np.ndarray) -> CostMatrices:
    """Quadratic form of the MPC cost in the moves U from Y = H z + W U + S d (eqs. 41, 43).

    ``q_diag`` (N·2r,) the diagonal of Q̂, ``r_diag`` (mu,) that of R̂, ``y_d`` (N·2r,) Y_d.
    S (N·2r, r) adds the estimator's output disturbance d to every x_obs block (section 7).
    """
    N, r = pred.n_points, pred.n_obs

    def S_t(X):                      # Sᵀ X for X with N·2r rows
        return X.reshape(N, 2, r, -1)[:, 0].sum(axis=0)

    QW = q_diag[:, None] * pred.W
    QH = q_diag[:, None] * pred.H
    return CostMatrices(G=pred.W.T @ QW + np.diag(r_diag), F=QW.T @ pred.H, c=QW.T @ y_d,
                        HQH=pred.H.T @ QH, HQy=QH.T @ y_d, yQy=float(y_d @ (q_diag * y_d)),
                        Fd=S_t(QW).T, HQS=S_t(QH).T, SQS=S_t(q_diag[:, None])[:, 0],
                        SQy=S_t((q_diag * y_d)[:, None])[:, 0])


@runtime_checkable
class LocalController(Protocol):
    """What the agent role (controllers/node.py `AgentNode`) uses of its local controller, and
    all it uses: the seam a new local controller implements (here: `LocalMPC`).

    ``settings`` its `MPCSettings` (the box [u_min, u_max] [V]); ``n_inputs`` m, the actuators
    of the whole structure; ``own_ids`` (m_i,) the global ids of its agent's own actuators; ``set_state(z, d)`` once per step from the estimate, or, in
    innovation form (`use_innovation_form(L)` once), ``anticipate(z⁻, d⁻)`` at the prior and
    ``set_innovation(anticipated, ν)`` after the measurement; ``solve(U, U_alt, GU)`` the proposal
    for the accepted trajectories U (m, n_moves) [V] (``GU``: the coordinator's G U, used if it
    passes the controller's check); ``warm_up()`` a throwaway solve."""

    settings: MPCSettings
    n_inputs: int
    own_ids: np.ndarray

    def set_state(self, z: np.ndarray, d: np.ndarray | None = None) -> None: ...

    def use_innovation_form(self, gain: np.ndarray) -> None: ...

    def anticipate(self, z: np.ndarray, d: np.ndarray) -> tuple: ...

    def set_innovation(self, anticipated: tuple, nu: np.ndarray) -> None: ...

    def warm_up(self) -> None: ...

    def solve(self, U_global: np.ndarray, U_alt: np.ndarray | None = None,
              GU: np.ndarray | None = None) -> "LocalProposal": ...


class LocalMPC:
    """Agent i's MPC: offline matrices at construction, ``solve`` online (docs/design.md section 5).

    ``input_subsystem`` (m,) is the subsystem id of every actuator of the whole reflector.
    """

    def __init__(self, rm: ReducedModel, settings: MPCSettings, n_agents: int,
                 input_subsystem: np.ndarray, prediction=None, cost=None):
        self.model = rm
        self.settings = settings
        nm = settings.n_moves
        cm = cost
        if cm is None:                       # the prediction matrices are needed only here
            pred = prediction if prediction is not None else prediction_matrices(
                rm.M, rm.C, rm.K, rm.D, rm.obs_local, settings.eta, settings.points,
                settings.schedule(), settings.alpha, settings.delta)
            cm = cost_matrices(pred, *cost_weights(rm, settings, n_agents, input_subsystem))
        self.cost_terms = cm
        self.G, self.F, self.c = cm.G, cm.F, cm.c
        own_pos = np.asarray(np.arange(rm.input_ids.size)[rm.own_inputs])
        self.own_cols = (own_pos[:, None] * nm + np.arange(nm)).ravel()
        self.own_ids = rm.input_ids[own_pos]                       # global actuator ids
        self.G_own = np.ascontiguousarray(self.G[np.ix_(self.own_cols, self.own_cols)])
        self.G_cols_own = np.ascontiguousarray(self.G[:, self.own_cols])
        # the same columns by own actuator j (m_i, mu, nm): G_{:,j} d_j in one batched product
        self._G_by_own = np.ascontiguousarray(
            self.G_cols_own.reshape(self.G.shape[0], -1, nm).transpose(1, 0, 2))
        self.n_inputs = int(np.asarray(input_subsystem).size)
        self._predicts_all = np.array_equal(rm.input_ids, np.arange(self.n_inputs))
        self.qp = make_qp_solver(settings.solver, self.G_own, settings.u_min, settings.u_max)
        self.ext_ids = extended_block(self.G, self.own_cols, rm.input_ids, nm, settings.overlap)
        self._ext = None     # (its moves in U_pred, and in the global moves, G_ext, G_{:,ext}, QP)
        if self.ext_ids.size > self.own_ids.size:
            pos = np.searchsorted(rm.input_ids, self.ext_ids)
            cols = (pos[:, None] * nm + np.arange(nm)).ravel()
            G_ext = np.ascontiguousarray(self.G[np.ix_(cols, cols)])
            flat = (rm.input_ids[:, None] * nm + np.arange(nm)).ravel()[cols]   # in (m·nm,)
            self._ext = (cols, flat, G_ext, np.ascontiguousarray(self.G[:, cols]),
                         make_qp_solver(settings.solver, G_ext, settings.u_min, settings.u_max))
        self._ext_warm = None
        self._f = np.zeros(self.G.shape[0])
        self._f_own = self._f[self.own_cols]
        self._cz = 0.0
        self._warm = None
        self._innovation = None       # `use_innovation_form`
        # a secret probe of G (G symmetric: vᵀ(G U) = (G v)ᵀU) to check a G U it is sent
        v = np.random.default_rng(int.from_bytes(os.urandom(16), "little")).standard_normal(
            self.G.shape[0])
        self._probe = (v, self.G @ v, np.abs(self.G) @ np.abs(v))
        self.products_used = 0        # G U products sent to it that it used
        self.products_refused = 0     # and that failed the check

    def set_state(self, z: np.ndarray, d: np.ndarray | None = None) -> None:
        """Once per step: f = Wᵀ Q̂ (H z + S d − Y_d) and the constant c(z, d) (eq. 43).

        z (2nr,) the state estimate; d (r_i,) the output-disturbance estimate [m] (offset-free
        prediction, docs/design.md section 7), None for none.
        """
        self._set_linear(*self.linear_term(z, d))

    def linear_term(self, z: np.ndarray, d: np.ndarray | None = None) -> tuple:
        """(f, c(z, d)) of eq. 43 at the estimate (z, d), without setting them."""
        cm = self.cost_terms
        f = self.F @ z - self.c
        cz = 0.5 * float(z @ (cm.HQH @ z)) - float(cm.HQy @ z) + 0.5 * cm.yQy
        if d is not None:
            f += cm.Fd @ d
            cz += float(z @ (cm.HQS @ d)) + 0.5 * float(d @ (cm.SQS * d)) - float(cm.SQy @ d)
        return f, cz

    def _set_linear(self, f: np.ndarray, cz: float) -> None:
        self._f, self._cz = f, cz
        self._f_own = self._f[self.own_cols]      # the own rows of f: once per step, not per solve

    def use_innovation_form(self, gain: np.ndarray) -> None:
        """Precompute what gives f and c(z, d) after a Kalman measurement update ξ = ξ⁻ + L ν
        (ξ = (z, d), L = ``gain`` (2nr + r_i, r_i), docs/design.md section 7) from their values
        at the prior ξ⁻, which is known before the measurement: f and c(ξ) = ½ ξᵀPξ − qᵀξ + ½ Y_dᵀQ̂Y_d
        are linear and quadratic in ξ, so

            f(ξ⁻ + Lν) = f(ξ⁻) + [F Fd] L ν,
            c(ξ⁻ + Lν) = c(ξ⁻) + (Pξ⁻ − q)ᵀ L ν + ½ νᵀ (LᵀPL) ν,

        P = [[HᵀQ̂H, HᵀQ̂S], [SᵀQ̂H, SᵀQ̂S]], q = (HᵀQ̂Y_d, SᵀQ̂Y_d): after the measurement only
        products with the r_i-vector ν remain (`anticipate`, `set_innovation`)."""
        cm, n = self.cost_terms, self.F.shape[1]
        Lz, Ld = gain[:n], gain[n:]
        PL = np.vstack([cm.HQH @ Lz + cm.HQS @ Ld, cm.HQS.T @ Lz + cm.SQS[:, None] * Ld])
        M = gain.T @ PL
        self._innovation = InnovationTerms(K=self.F @ Lz + cm.Fd @ Ld,
                                           PLt=np.ascontiguousarray(PL.T), M=0.5 * (M + M.T),
                                           Lq=Lz.T @ cm.HQy + Ld.T @ cm.SQy)

    def anticipate(self, z: np.ndarray, d: np.ndarray) -> tuple:
        """(f, c, Lᵀ(Pξ − q)) at the prior ξ⁻ = (z, d): the part of `set_innovation` that does
        not need the measurement (`use_innovation_form` first)."""
        f, cz = self.linear_term(z, d)
        t = self._innovation
        return f, cz, t.PLt[:, :z.size] @ z + t.PLt[:, z.size:] @ d - t.Lq

    def set_innovation(self, anticipated: tuple, nu: np.ndarray) -> None:
        """Set f and c(z, d) at ξ⁻ + L ν from ``anticipated`` (`anticipate` at ξ⁻) and the
        innovation ν (r_i,) [m]: the same numbers as `set_state` at the updated estimate, to
        rounding, in O(r_i (mu + r_i)) instead of O(2nr (mu + 2nr))."""
        t = self._innovation
        f, cz, g = anticipated
        self._set_linear(f + t.K @ nu, cz + float(g @ nu) + 0.5 * float(nu @ (t.M @ nu)))

    def warm_up(self) -> None:
        """A throwaway proposal at U = u_min that leaves the MPC as it was: a role's first step
        then finds its matrices in memory (the offline cache maps them on first touch) and
        every code path run once (docs/design.md section 9, readiness)."""
        saved = self._f, self._f_own, self._cz, self._warm
        z, d = np.zeros(self.F.shape[1]), np.zeros(self.cost_terms.Fd.shape[1])
        if self._innovation is not None:
            self.set_innovation(self.anticipate(z, d), np.zeros(self._innovation.M.shape[0]))
        else:
            self.set_state(z, d)
        U = np.full((self.n_inputs, self.settings.n_moves), self.settings.u_min)
        self.solve(U, U)
        self._f, self._f_own, self._cz, self._warm = saved

    def predicted_vector(self, U_global: np.ndarray) -> np.ndarray:
        """The predicted inputs' moves (m_pred·nm,) taken from a global (m, nm) trajectory."""
        return U_global[self.model.input_ids].ravel()

    def cost(self, U_pred: np.ndarray) -> float:
        """Φ_i = ½ Uᵀ G U + fᵀ U + c(z) for the predicted moves (m_pred·nm,) (eq. 43)."""
        return 0.5 * float(U_pred @ (self.G @ U_pred)) + float(self._f @ U_pred) + self._cz

    def product(self, U_pred: np.ndarray, GU: np.ndarray | None = None) -> np.ndarray:
        """G U_pred (mu,): ``GU`` (m, nm), the coordinator's product over the global moves,
        if the model predicts every input and GU passes the probe check (vᵀ(GU) = (Gv)ᵀU to
        1e-12 of the rounding bound |v|ᵀ|G||U| + |v|ᵀ|GU|; counted in ``products_used``,
        the others in ``products_refused``), else computed here (mu² multiplications)."""
        if GU is not None and self._predicts_all:
            w = np.asarray(GU, dtype=float).ravel()
            v, Gv, Gv_abs = self._probe
            if w.shape == U_pred.shape:
                lhs, rhs = float(v @ w), float(Gv @ U_pred)
                scale = float(Gv_abs @ np.abs(U_pred)) + float(np.abs(v) @ np.abs(w))
                if np.isfinite(lhs) and abs(lhs - rhs) <= PRODUCT_RTOL * scale:
                    self.products_used += 1
                    return w
            self.products_refused += 1
        return self.G @ U_pred

    def solve(self, U_global: np.ndarray, U_alt: np.ndarray | None = None,
              GU: np.ndarray | None = None) -> LocalProposal:
        """Best own moves with the others fixed at ``U_global`` (m, nm): the LCP of eqs. 42–50.

        Also the data of the coordinator's subspace combination (docs/design.md section 6): the
        own-block gradient g_i = G_ii U_i + q at the accepted moves, for d_i = U_i* − U_i the
        products G_{:,j} d_j of its part on each own actuator j (m_i, m, nm; global rows), and
        Φ_i at the accepted moves; with
        ``U_alt`` (m, nm) (the previous step's unshifted trajectory) also G_{:,i} (U_i^alt − U_i).
        ``GU`` (m, nm): the coordinator's G U (`product`).
        """
        t0 = time.perf_counter()
        U_pred = self.predicted_vector(U_global)
        own = U_pred[self.own_cols]
        GU = self.product(U_pred, GU)          # the one product with the whole G per proposal
        grad = GU[self.own_cols] + self._f_own     # g_i = ∇_i Φ_i at the accepted moves
        q = grad - self.G_own @ own                # = f_i + G_{i,others} U_others
        res = self.qp.solve(q, warm_start=self._warm)
        self._warm = res.active
        elapsed = time.perf_counter() - t0
        nm = self.settings.n_moves
        cost_accepted = 0.5 * float(U_pred @ GU) + float(self._f @ U_pred) + self._cz
        d = res.u - own
        # Φ_i(U_i*, U_others) = Φ_i(U) + g_iᵀd + ½ dᵀ G_ii d: exact for the quadratic (eq. 43)
        cost = cost_accepted + float(grad @ d) + 0.5 * float(d @ (self.G_own @ d))
        d = d.reshape(-1, nm)
        m_own = d.shape[0]
        if not self.settings.products:            # the coordinator forms G d, G δ, G ext
            ext = self._extended(GU, U_pred)[0] if self._ext is not None else None
            return LocalProposal(U=res.u.reshape(-1, nm), cost=cost,
                                 status=res.status.name, iterations=int(res.iterations),
                                 solve_time_s=elapsed, grad=grad.reshape(-1, nm), gd=None,
                                 cost_accepted=cost_accepted, ext=ext)
        Gd = np.matmul(self._G_by_own, d[:, :, None])[:, :, 0]   # row j: G_{:,j} d_j (mu,)
        if self._predicts_all:                    # the top level: the rows are the inputs
            gd = Gd.reshape(m_own, self.n_inputs, nm)
        else:
            gd = np.zeros((m_own, self.n_inputs, nm))
            gd[:, self.model.input_ids] = Gd.reshape(m_own, -1, nm)
        gshift = None
        if U_alt is not None:
            gshift = np.zeros((self.n_inputs, nm))
            alt = self.predicted_vector(U_alt)[self.own_cols]
            gshift[self.model.input_ids] = (self.G_cols_own @ (alt - own)).reshape(-1, nm)
        ext = gext = None
        if self._ext is not None:
            ext, gext = self._extended(GU, U_pred)
        return LocalProposal(U=res.u.reshape(-1, nm), cost=cost,
                             status=res.status.name, iterations=int(res.iterations),
                             solve_time_s=elapsed, grad=grad.reshape(-1, nm), gd=gd,
                             cost_accepted=cost_accepted, gshift=gshift, ext=ext, gext=gext)

    def _extended(self, GU: np.ndarray, U_pred: np.ndarray) -> tuple:
        """The extended block's best response (its moves free, the others fixed at the accepted
        ones): (ext, G ext), both (m, nm) on the global rows, ext = its moves − the accepted
        (zero outside the block); (None, None) if its QP did not solve."""
        cols, flat, G_ext, G_cols, qp = self._ext
        x = U_pred[cols]
        res = qp.solve(GU[cols] + self._f[cols] - G_ext @ x, warm_start=self._ext_warm)
        if res.status.name != "SOLVED":
            return None, None
        self._ext_warm = res.active
        d = res.u - x
        nm = self.settings.n_moves
        ext = np.zeros((self.n_inputs, nm))
        ext.reshape(-1)[flat] = d
        if not self.settings.products:
            return ext, None
        gext = np.zeros((self.n_inputs, nm))
        gext[self.model.input_ids] = (G_cols @ d).reshape(-1, nm)
        return ext, gext
