"""The cooperative iteration, Algorithm 1 of the paper (docs/design.md section 6).

State: the accepted trajectories U^p (m, Nu) [V] of all m actuators, where agent i owns the rows
``agent_inputs[i]``. One sampling step:

    U^0   = shift(U(t_{k−1}))                          warm start
    U^p   = combination of U^{p−1} and the proposals U_i^{p*}   (the combination rule)
    stop  when the rule's residual ≤ its tolerance, or p = p_max
    u(k)  = first block of U^p                           the command

A `Combiner` holds this bookkeeping (warm start, live agents, the failure policy, p, the
command) for every combination rule; a rule is one subclass that implements ``_combine`` (and,
if it needs them, ``_start``/``_dropped``), registered in `COMBINERS`. The coordinator node uses
only the public members below. Two rules exist:

- `JacobiCombiner` (``--combine jacobi``): the paper's eq. 34, U_i^p = ω_i U_i^{p*} + (1 − ω_i)
  U_i^{p−1}, residual ρ_i = ‖U_i^p − U_i^{p−1}‖ with the stop ρ_i ≤ ε for all i;
- `SubspaceCombiner` (``--combine subspace``, the default): the exact
  minimiser of the cooperative cost over the agents' directions and the previous step, from the
  gradient and Hessian-direction products each agent sends with its proposal (section 6).

A dead agent's rows follow the failure policy (``zero``: 0 V, the paper's failed controller of
Table VI; ``hold``: the last command) and stay fixed while the live agents iterate. A late one
(alive, but its proposal missed a deadline) keeps its last accepted plan, shifted each step like
the warm start, for at most ``plan_steps`` steps (the horizon), then the failure policy too.
Every rule keeps each U^p inside the box, so any iterate can be applied.
"""
from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
import scipy.sparse as sp

from numerics.free_set import COARSE_CORRECTIONS, box_gap, free_set_newton  # noqa: F401 (registry)
from numerics.small_qp import box_qp, coefficient_qp

FAILURE_POLICIES = ("zero", "hold")


class Combination(NamedTuple):
    """What one call of `Combiner.combine` produced."""

    U: np.ndarray          # (m, Nu) V, the accepted U^p
    rho: dict              # {agent id: its residual this iteration} (the rule's measure)
    done: bool             # stop now: converged or p = p_max


class Combiner:
    """Algorithm 1's bookkeeping, free of any bus or model (docs/design.md section 6).

    ``agent_inputs``: {agent id: (m_i,) global actuator indices}; ``n_moves``: Nu;
    ``shift_moves``: how many moves one sampling period shifts the trajectory by (1 when every
    block is one period long, the whole horizon for the paper's free moves, 0 when blocks are
    longer than a period: the blocks do not allow a shift and U^0 = U(t_{k−1})); ``shift_map``
    (uneven blocks, `shift_map_for`): the shift as a matrix instead; ``plan_steps``:
    how many steps a late agent's rows follow its last plan before the failure policy (the
    horizon in sampling periods; 0: the policy at once).

    Public state the coordinator reads: ``agents`` (sorted ids), ``agent_inputs``, ``U`` (the
    accepted U^p), ``p`` (iterations of this step), ``live`` {id: bool}, ``converged`` (the last
    combination met the tolerance) and ``residual`` (its largest residual).
    """

    name = "base"

    def __init__(self, agent_inputs: dict, n_inputs: int, n_moves: int, *, pmax: int = 15,
                 policy: str = "zero", u_min: float = 0.0, u_max: float = 150.0,
                 shift_moves: int = 0, plan_steps: int = 0,
                 shift_map: np.ndarray | None = None):
        if policy not in FAILURE_POLICIES:
            raise ValueError(f"failure policy must be one of {FAILURE_POLICIES}, not {policy!r}")
        if pmax < 1:
            raise ValueError(f"pmax must be ≥ 1, not {pmax}")
        self.agent_inputs = {int(i): np.asarray(v, dtype=int) for i, v in agent_inputs.items()}
        self.agents = tuple(sorted(self.agent_inputs))
        self.pmax, self.policy = int(pmax), policy
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.n_moves, self.shift_moves = int(n_moves), int(shift_moves)
        self.plan_steps = int(plan_steps)
        self.shift_map = None if shift_map is None else np.asarray(shift_map, dtype=float)
        self.U = np.zeros((n_inputs, self.n_moves))           # accepted U^p
        self.previous = self.U                                # U(t_{k−1}), unshifted
        self.last_command = np.zeros(n_inputs)
        self.live = {i: True for i in self.agents}
        self.k = -1
        self.p = 0
        self.converged = False
        self.residual = 0.0

    # -- one step ---------------------------------------------------------------------------
    def start_step(self, k: int, live: dict, following=()) -> np.ndarray:
        """Warm start U^0 for step k with the given live mask; returns U^0 (m, Nu). Agents not
        live and in ``following`` (late ones within ``plan_steps`` of their last answer) keep
        their rows of the shifted warm start, the others not live the failure policy."""
        self.k, self.p = int(k), 0
        self.converged, self.residual = False, 0.0
        self.live = {i: bool(live.get(i, False)) for i in self.agents}
        U = self.previous = self.U                            # U(t_{k−1}), before the shift
        if self.shift_map is not None:
            U = U @ self.shift_map.T
        elif self.shift_moves >= self.n_moves:
            U = np.repeat(U[:, -1:], self.n_moves, axis=1)
        elif self.shift_moves > 0:
            U = np.concatenate([U[:, self.shift_moves:],
                                np.repeat(U[:, -1:], self.shift_moves, axis=1)], axis=1)
        self.U = U.copy()
        for i in self.dead_agents():
            if i not in following:
                self.U[self.agent_inputs[i]] = self._failed_value(i)
        self._start()
        return self.U.copy()

    def _failed_value(self, i: int) -> np.ndarray:
        rows = self.agent_inputs[i]
        if self.policy == "hold":
            return np.repeat(self.last_command[rows][:, None], self.n_moves, axis=1)
        return np.zeros((rows.size, self.n_moves))

    def dead_agents(self) -> list:
        return [i for i in self.agents if not self.live[i]]

    def live_agents(self) -> list:
        return [i for i in self.agents if self.live[i]]

    def drop_agent(self, i: int, keep_plan: bool = False) -> None:
        """Agent i died (the failure policy now) or, ``keep_plan``, missed its deadline within
        the step (its rows keep U_i^{p−1}); the others iterate with those rows fixed."""
        if self.live.get(i):
            self.live[i] = False
            if not keep_plan:
                self.U[self.agent_inputs[i]] = self._failed_value(i)
            self._dropped(i)

    def combine(self, proposals: dict) -> Combination:
        """One iteration from the proposals {agent id: proposal} of the live agents (a proposal
        is the agent's message, bus_schemas.messages.Proposal, or for rules that need only the
        trajectory an (m_i, Nu) array). Agents without a proposal keep U_i^{p−1}."""
        self.p += 1
        before = self.U.copy()
        rho, self.converged = self._combine(proposals)
        if not np.isfinite(self.U).all():         # never a non-finite or out-of-box iterate,
            self.U, self.converged = before, False   # whatever a proposal held
        np.clip(self.U, self.u_min, self.u_max, out=self.U)
        self.residual = max(rho.values(), default=0.0)
        return Combination(self.U.copy(), rho, self.p >= self.pmax or self.converged)

    def command(self) -> np.ndarray:
        """u(k|k): the first move of every actuator (m,), remembered for the ``hold`` policy."""
        self.last_command = np.clip(self.U[:, 0], self.u_min, self.u_max)
        return self.last_command.copy()

    def stats(self) -> dict:
        """The rule's own numbers of the last iteration, for telemetry (numbers only)."""
        return {}

    # -- what a rule provides ----------------------------------------------------------------
    def _combine(self, proposals: dict) -> tuple[dict, bool]:
        """Update ``self.U`` in place; return ({id: residual}, converged)."""
        raise NotImplementedError

    def _start(self) -> None:
        """Called at the end of `start_step` (a rule's per-step state)."""

    def _dropped(self, i: int) -> None:
        """Called when agent i is dropped within the step."""

    def _clipped(self, i: int, proposal) -> np.ndarray:
        """Agent i's proposed U_i* (m_i, Nu), clipped to the box (it already is, to round-off)."""
        U = getattr(proposal, "U", proposal)
        rows = self.agent_inputs[i]
        U = np.asarray(U, dtype=float).reshape(rows.size, self.n_moves)
        return np.minimum(np.maximum(U, self.u_min), self.u_max)   # np.clip's numbers, cheaper


class JacobiCombiner(Combiner):
    """The paper's convex combination, eq. 34, with the stop all ρ_i ≤ ε (section 6).

    ``omega``: ω_i, a number or {id: number} in (0, 1] (default 1/S); ``eps``: ε ≥ 0 on
    ρ_i = ‖U_i^p − U_i^{p−1}‖ (Frobenius, V).
    """

    name = "jacobi"

    def __init__(self, agent_inputs: dict, n_inputs: int, n_moves: int, *, omega=None,
                 eps: float = 1e-8, **kw):
        super().__init__(agent_inputs, n_inputs, n_moves, **kw)
        if not eps >= 0:
            raise ValueError(f"eps must be ≥ 0, not {eps}")
        S = len(self.agents)
        omega = 1.0 / S if omega is None else omega
        self.omega = {i: float(omega[i] if isinstance(omega, dict) else omega) for i in self.agents}
        for i, w in self.omega.items():
            if not 0.0 < w <= 1.0:
                raise ValueError(f"omega of agent {i} must be in (0, 1], not {w}")
        self.eps = float(eps)

    def _combine(self, proposals: dict) -> tuple[dict, bool]:
        rho = {}
        for i in self.live_agents():
            rows = self.agent_inputs[i]
            if i not in proposals:
                rho[i] = 0.0
                continue
            new = self.omega[i] * self._clipped(i, proposals[i]) + (1.0 - self.omega[i]) * self.U[rows]
            rho[i] = float(np.linalg.norm(new - self.U[rows]))
            self.U[rows] = new
        return rho, bool(rho) and all(r <= self.eps for r in rho.values())


#: The paper's name for Algorithm 1's bookkeeping with eq. 34 (kept for callers and tests).
CooperativeIteration = JacobiCombiner


def shift_moves_for(settings) -> int:
    """Moves one sampling period shifts by, for MPCSettings-like ``settings`` (section 6, step 2)."""
    if settings.moves == "free":
        return settings.n_moves
    if shift_map_for(settings) is not None:
        return 0                                  # uneven blocks: the map shifts them
    periods = int(round(settings.horizon / settings.ts))
    block_periods = -(-periods // settings.blocks)
    return 1 if block_periods == 1 else 0



def shift_map_for(settings) -> np.ndarray | None:
    """The warm start's shift of uneven blocks (``settings.block_periods``, section 6, step 2)
    as the (Nu, Nu) matrix S of U^0 = U(t_{k−1}) Sᵀ: block b of U^0 is the mean of U(t_{k−1})
    over block b's periods one period later (past the horizon, its last period again). None
    for even blocks (`shift_moves_for`)."""
    periods = tuple(int(p) for p in getattr(settings, "block_periods", ()) or ())
    if settings.moves == "free" or len(set(periods)) <= 1:
        return None
    n, n_per = len(periods), sum(periods)
    owner = np.repeat(np.arange(n), periods)                 # period -> its block
    first = np.concatenate([[0], np.cumsum(periods)[:-1]])
    S = np.zeros((n, n))
    for b in range(n):
        for q in range(first[b] + 1, first[b] + periods[b] + 1):
            S[b, owner[min(q, n_per - 1)]] += 1.0 / periods[b]
    return S


class SubspaceCombiner(Combiner):
    """Exact minimisation of the cooperative cost over the agents' directions, the warm start's
    alternative and the previous step (docs/design.md section 6).

    With a shared cost Φ(U) = ½ Uᵀ G U + fᵀ U + c (every agent's Φ_i is the same function: the
    top level with interaction ``all`` and the cooperative cost, where Φ_i = Φ_CMPC / S), agent i
    answers the accepted U^{p−1} with its best response U_i* and, in the same message, the data
    that make Φ known on a subspace: its own-block gradient g_i = ∇_i Φ(U^{p−1}), for its
    direction d_i = U_i* − U_i^{p−1} split by actuator j the products w_ij = G_{:,j} d_ij, and
    Φ(U^{p−1}) (``cost_accepted``). The directions are

        d_ij            one per live actuator (its agent's best response, that row only);
        e_i             the best response of agent i's extended block (its actuators and the
                        ``--overlap`` K of others most coupled to them) with G e_i (``ext``,
                        ``gext``), scaled to a largest move of 1 V; left out if it moves a row
                        that is fixed this iteration (a dead, late or silent agent's). The
                        overlap carries the sectors' coupling: one iteration per step nearly
                        always (docs/design.md sections 5–6);
        δ_i  (p = 1)    U_i(t_{k−1}) − U_i^0 with G δ_i from the agent (``gshift``): the shift
                        of the warm start is right in a transient and wrong in steady state
                        (the finite horizon's end effect moves a block earlier);
        s_i  (p > 1)    the previous step U^{p−1} − U^{p−2} on agent i's rows, one per agent,
                        and the step before that as one direction, G s kept from the last
                        products; once an iteration gained less than ``_TAIL`` · Φ, the
                        previous step as one direction only (near the optimum the split
                        pieces are mostly rounding). Split, the iteration remembers each
                        sector's own progress, and needs fewer iterations from rest than
                        with the joint step alone (docs/performance.md).

    With D the stacked directions and W their G-products, Φ(U^{p−1} + Dᵀx) − Φ(U^{p−1}) =
    bᵀx + ½ xᵀHx, H = D Wᵀ, b = D g: the coordinator minimises it exactly subject to the box of
    U (`coefficient_qp`, from x = 0, i.e. U^{p−1}); with the d_ij alone the constraint is a box
    in x (each d_ij moves one row: `box_qp`). Φ is convex, so every iterate is in the box and
    Φ never increases (what the
    cooperative-MPC stability argument needs, Stewart et al. 2010); the directions span the
    block Jacobi step of eq. 34 for every ω, so the iterate is at least as good as Jacobi's.

    Stop (``stop``, both relative to Φ = Φ(U^{p−1}); ``tol`` None: the stop's default in
    `DEFAULT_TOL`):

    - ``gap`` (the default): the estimated distance to the optimum, Φ(U^p) − Φ* ≈ Δ_p r/(1 − r)
      with Δ_p = Φ(U^{p−1}) − Φ(U^p) the iteration's predicted decrease and r = Δ_p/Δ_{p−1}
      (at most ``_RATIO_MAX``) its contraction, the geometric tail of the decreases (Aitken's
      extrapolation), ≤ ``tol`` · Φ: the accepted trajectories' predicted mean-square shape error
      over the horizon is within that fraction of the CMPC optimum's (default 1e-4: 0.01 %).
      At p = 1 this step has no Δ_0: r is then the first contraction Δ_2/Δ_1 of the last step
      that took a second iteration, at least ``_RATIO_FLOOR``, for ``_RATIO_REFRESH`` steps,
      after which a step takes a second iteration to measure it again (none measured yet: p = 1
      stops only if Δ_1 = 0). A relative decrease is loose
      exactly where the tail is slow (the saturated transient: r ≈ 0.8, the gap 4 Δ_p) and strict
      where it is fast; the estimate spends the iterations where the gap is (the measured
      iterations per step and distance to the CMPC: docs/performance.md).
    - ``decrease``: Δ_p ≤ ``tol`` · Φ, i.e. the iteration improved the predicted mean-square shape
      error over the horizon by less than that fraction (default 1.2e-3: 0.12 %, 0.06 % of the
      RMS): simpler, and loose where the tail of the decreases is slow.

    With the coarse level (``hessian``) either stop is also met when the Frank–Wolfe gap at
    U^p, a certified bound on Φ(U^p) − Φ* from the gradient there (numerics/free_set.py
    `box_gap`), is ≤ ``tol`` · Φ: once the coarse rounds have reached the optimum, the step
    ends at p = 1 without a second iteration to measure a contraction.

    ``tol`` = 1e-8 with either stop is an ε-style tolerance for a run to the paper's precision
    (the paper's ε on ρ_i itself is ``--combine jacobi --eps``). One agent: its best response is
    the CMPC optimum, taken at once (the first iteration stops).

    Where the agents' costs differ (levels 1 and 2, ``--cost local``, interaction other than
    ``all``, or a restarted agent whose estimate has not yet met the others'), no single merit
    function is known to the coordinator: an iteration whose proposals report different
    Φ(U^{p−1}) (relative spread > ``shared_rtol``), or that lack the data, is a Jacobi step
    with ω = 1/S (eq. 34) counted in ``fallbacks``; the launcher picks ``jacobi`` outright
    where the costs differ by construction (launcher/system.py).
    """

    name = "subspace"

    def __init__(self, agent_inputs: dict, n_inputs: int, n_moves: int, *,
                 tol: float | None = None, stop: str = "gap", shared_rtol: float = 1e-6,
                 hessian: np.ndarray | None = None, **kw):
        super().__init__(agent_inputs, n_inputs, n_moves, **kw)
        n = n_inputs * n_moves
        if hessian is not None and np.shape(hessian) != (n, n):
            raise ValueError(f"hessian must be ({n}, {n}), not {np.shape(hessian)}")
        self.hessian = hessian          # the shared G: the coarse correction (None: none)
        self.coarse_decrease = 0.0      # the coarse correction's share of predicted_decrease
        if stop not in STOP_RULES:
            raise ValueError(f"stop must be one of {STOP_RULES}, not {stop!r}")
        tol = DEFAULT_TOL[stop] if tol is None else tol
        if not (np.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol must be a finite number ≥ 0, not {tol}")
        self.stop = stop
        self.tol, self.shared_rtol = float(tol), float(shared_rtol)
        self.fallbacks = 0              # iterations that were Jacobi steps (costs differ)
        self.stalls = 0                 # coefficient QPs that did worse than the Jacobi step
        self.predicted_decrease = 0.0   # Φ(U^{p−1}) − Φ(U^p) of the last iteration (agent units)
        self.gap_estimate = np.inf      # Φ(U^p) − Φ* estimated (``gap``; inf before p = 2)
        self._last_decrease = None      # Δ_{p−1} of this step (None: no earlier iteration)
        self._first_ratio = None        # Δ_2/Δ_1 of the last step with a second iteration
        self._ratio_age = 0             # steps since (`_stopped`)
        self._parts = None              # (slots, S, G S): the last step's pieces by agent
        self._older = None              # the same for the step before
        self._slot = {i: a for a, i in enumerate(self.agents)}
        self._layouts = {}              # {live ids: `_layout`}
        self._cols = {i: (r[:, None] * n_moves + np.arange(n_moves)).ravel()
                      for i, r in self.agent_inputs.items()}   # agent i's flattened moves
        self._phi = 0.0                 # Φ(U^{p−1}) of the last iteration
        _load_kernels()     # compiled on a machine's first run (~10 s), loaded: not in step 0

    def _start(self) -> None:
        self._parts = self._older = None
        self._last_decrease, self.gap_estimate = None, np.inf

    def stats(self) -> dict:
        gap = self.gap_estimate if np.isfinite(self.gap_estimate) else -1.0
        return {"predicted_decrease": self.predicted_decrease, "gap_estimate": gap,
                "fallbacks": self.fallbacks}

    def _dropped(self, i: int) -> None:
        self._parts = self._older = None    # the previous steps moved rows now fixed
        self._last_decrease = None          # and the decreases before do not extrapolate
        self._first_ratio = None

    def _combine(self, proposals: dict) -> tuple[dict, bool]:
        ids = [i for i in self.live_agents() if i in proposals]
        rho = {i: 0.0 for i in self.live_agents()}
        if not ids:
            return rho, False
        if len(self.agents) == 1:                # the CMPC: its best response is the optimum
            rows = self.agent_inputs[ids[0]]
            new = self._clipped(ids[0], proposals[ids[0]])
            rho[ids[0]] = float(np.abs(new - self.U[rows]).max())
            self.U[rows] = new
            return rho, True
        if any(getattr(proposals[i], "grad", None) is None or
               (getattr(proposals[i], "gd", None) is None and self.hessian is None) for i in ids):
            return self._jacobi_step(ids, proposals, rho)      # a proposal without the data
        costs = [float(proposals[i].cost_accepted) for i in ids]
        if max(costs) - min(costs) > self.shared_rtol * max(max(map(abs, costs)), 1e-300):
            return self._jacobi_step(ids, proposals, rho)      # the agents' costs differ
        phi = abs(sum(costs) / len(costs))       # Φ(U^{p−1}), the agents' mean
        shape = self.U.shape
        U = self.U.ravel()
        _, cols, owner, starts = self._layout(tuple(ids))
        # per live actuator (rows of these stacks): its proposed moves, its G d_ij, its slot
        row_max, keep, D, Wd, g = _directions(
            U, np.concatenate([proposals[i].U.ravel() for i in ids]), cols,
            np.concatenate([proposals[i].grad.ravel() for i in ids]),
            np.concatenate([self._own_products(i, proposals[i], U) for i in ids]),
            self.u_min, self.u_max)
        for i, r in zip(ids, np.maximum.reduceat(row_max, starts)):
            rho[i] = float(r)
        owner = owner[keep]
        n_d = owner.size                         # the d_ij; then the extended blocks' directions
        D, Wd, owner = self._with_extended(ids, proposals, D, Wd, owner, cols)
        extra = self._unshift(ids, proposals) if self.p == 1 else self._memory()
        if not owner.size and extra is None:
            self.predicted_decrease = 0.0
            self._parts = self._older = None
            return rho, True
        if extra is not None or owner.size > n_d:     # the box of U, from x = 0 (U^{p−1})
            dirs, Gdirs = D, Wd
            if extra is not None:
                dirs, Gdirs = np.concatenate([D, extra.E]), np.concatenate([Wd, extra.GE])
            H, b = _span_terms(dirs, Gdirs, g)
            try:
                x = coefficient_qp(H, b, dirs, U, self.u_min, self.u_max,
                                   np.zeros(len(dirs)))
            except np.linalg.LinAlgError:        # (nearly) dependent active constraints
                extra, dirs = None, None
        else:
            dirs = None
        if dirs is None:                         # the d_ij alone: a box in x
            D, Wd, owner = D[:n_d], Wd[:n_d], owner[:n_d]
            dirs, Gdirs = D, Wd
            lo, hi = _segment_bounds(U, D, self.u_min, self.u_max)
            H, b = _span_terms(D, Wd, g)
            x = box_qp(H, b, lo, hi)
        jacobi = np.zeros(len(dirs))              # eq. 34 with ω = 1/S: in the span and the box
        jacobi[:n_d] = 1.0 / len(self.agents)
        decrease, x_decrease = -_quad(H, b, jacobi), -_quad(H, b, x)
        if x_decrease < decrease:                 # the QP stalled (degenerate bounds): never
            x, x_decrease = jacobi, decrease      # take less than the Jacobi step's decrease
            self.stalls += 1
        self.U = np.clip(U + x @ dirs, self.u_min, self.u_max).reshape(shape)
        self.coarse_decrease = 0.0
        if self.hessian is not None:             # the coarse level: Newton on the free moves
            movable = np.zeros(U.size, dtype=bool)
            movable[cols] = True
            coarse = free_set_newton(self.hessian, g + x @ Gdirs, self.U.ravel(), self.u_min,
                                     self.u_max, movable)
            if coarse.decrease > 0.0:
                self.U = (self.U.ravel() + coarse.s).reshape(shape)
                self.coarse_decrease = coarse.decrease
                x_decrease += coarse.decrease
            certified = box_gap(coarse.gradient, self.U.ravel(), self.u_min, self.u_max,
                                movable)
        self.predicted_decrease = x_decrease
        self._remember(owner, x, D, Wd, extra)
        self._phi = phi
        stopped = self._stopped(self.predicted_decrease, phi)
        if self.hessian is not None and certified <= self.tol * phi:
            self.gap_estimate, stopped = certified, True    # Φ(U^p) − Φ* ≤ certified
        return rho, stopped

    def _stopped(self, decrease: float, phi: float) -> bool:
        """The stop test of ``stop`` for this iteration's predicted decrease Δ_p and Φ(U^{p−1})
        (class docstring)."""
        if self.stop == "decrease":
            return decrease <= self.tol * phi
        last, self._last_decrease = self._last_decrease, decrease
        if decrease <= 0.0:                      # nothing left along the directions
            self.gap_estimate = 0.0
            return True
        if last is None:                         # p = 1: the last measured first contraction
            r, self._ratio_age = self._first_ratio, self._ratio_age + 1
            if r is None or self.p != 1 or self._ratio_age > _RATIO_REFRESH:
                self.gap_estimate = np.inf       # (re)measure it: a second iteration
                return False
            r = max(r, _RATIO_FLOOR)
        elif last <= 0.0:
            self.gap_estimate = np.inf
            return False
        else:
            r = min(decrease / last, _RATIO_MAX)
            if self.p == 2:
                self._first_ratio, self._ratio_age = r, 0
        self.gap_estimate = decrease * r / (1.0 - r)
        return self.gap_estimate <= self.tol * phi

    def _layout(self, ids: tuple) -> tuple:
        """(rows, cols, owner, starts) of the live agents ``ids``: their actuators' global rows,
        their flattened moves, each row's agent slot, and where each agent's rows start."""
        lay = self._layouts.get(ids)
        if lay is None:
            sizes = [self.agent_inputs[i].size for i in ids]
            lay = self._layouts[ids] = (
                np.concatenate([self.agent_inputs[i] for i in ids]),
                np.concatenate([self._cols[i] for i in ids]),
                np.repeat([self._slot[i] for i in ids], sizes),
                np.cumsum([0] + sizes[:-1]))
        return lay

    def _memory(self) -> "_Extra | None":
        """The extra directions at p > 1: the last step split by agent and the step before as
        one direction; once the last iteration's gain was below ``_TAIL`` of Φ, the last step
        as one direction only (tiny split pieces carry more rounding than step)."""
        if self._parts is None:
            return None
        if self.predicted_decrease <= _TAIL * self._phi:
            return _Extra.joint(self._parts)
        slots, S, GS = self._parts
        split = _Extra(S, GS, slots, None)
        return split if self._older is None else split.then(_Extra.joint(self._older))

    def _remember(self, owner, x, D, Wd, extra: "_Extra | None") -> None:
        """Split this iteration's step by agent: the d_ij by their owner's slot, the extra
        directions by their pieces (`_split_by_agent`)."""
        n, N = owner.size, D.shape[1]
        E, GE, slots, pieces = _NO_EXTRA if extra is None else extra
        n_split = slots.size                  # one row per slot: no slot twice
        joint = float(x[-1]) if pieces is not None else 0.0
        p_slots, Sm, GSm = pieces if pieces is not None else (_NO_EXTRA.slots, _NO_EXTRA.E,
                                                               _NO_EXTRA.E)
        moved, S, GS = _split_by_agent(owner, x, D, Wd, len(self.agents), slots,
                                       E[:n_split].reshape(n_split, N),
                                       GE[:n_split].reshape(n_split, N), x[n:n + n_split],
                                       p_slots, Sm.reshape(-1, N), GSm.reshape(-1, N), joint)
        self._older = self._parts if self.p > 1 else None
        self._parts = (moved, S, GS) if moved.size else None

    def _with_extended(self, ids, proposals, D, Wd, owner, cols) -> tuple:
        """D, Wd, owner with the agents' extended-block directions (``ext``, ``gext``) appended,
        each scaled to a largest move of 1 V, owned by its agent's slot; a direction that moves
        a row of an agent outside ``ids`` (dead, late, or silent this iteration: its rows are
        fixed) is left out."""
        have = [i for i in ids if getattr(proposals[i], "ext", None) is not None]
        if not have:
            return D, Wd, owner
        E = np.concatenate([proposals[i].ext.reshape(1, -1) for i in have])
        fixed = np.ones(E.shape[1], dtype=bool)   # the rows of agents not in this iteration
        fixed[cols] = False                      # (cols: the moves of ``ids``, `_layout`)
        scale = np.abs(E).max(axis=1)
        moved = (scale > 0) & ~(E[:, fixed] != 0).any(axis=1)   # on the free rows only
        if not moved.any():
            return D, Wd, owner
        scale = scale[moved, None]
        GE = np.concatenate([self._product(proposals[i].ext, proposals[i].gext)
                             for i in have])[moved] / scale
        slots = np.array([self._slot[i] for i in have], dtype=np.int64)[moved]
        return (np.concatenate([D, E[moved] / scale]), np.concatenate([Wd, GE]),
                np.concatenate([owner, slots]))

    def _unshift(self, ids, proposals) -> "_Extra | None":
        """δ_i and G δ_i for every agent i that sent ``gshift`` = G_{:,i} δ_i, δ_i = U_i(t_{k−1})
        − U_i^0 (flattened, global rows), one split direction per agent whose δ_i ≠ 0."""
        if self.hessian is None:
            ids = tuple(i for i in ids if getattr(proposals[i], "gshift", None) is not None)
        if not ids:
            return None
        _, cols, _, starts = self._layout(tuple(ids))
        E, moved = _agent_pieces((self.previous - self.U).ravel(), cols, starts, self.n_moves)
        if not moved.size:
            return None
        GE = np.concatenate([self._product(e, getattr(proposals[ids[a]], "gshift", None))
                             for e, a in zip(E, moved)])
        return _Extra(E, GE, np.array([self._slot[ids[a]] for a in moved], dtype=np.int64), None)

    def _product(self, v: np.ndarray, sent: np.ndarray | None) -> np.ndarray:
        """G v (1, N) for a direction v: the agent's ``sent`` product, or with the shared G
        formed here on v's support (O(N) per moved entry)."""
        if sent is not None and self.hessian is None:
            return sent.reshape(1, -1)
        v = np.asarray(v, dtype=float).ravel()
        nz = np.flatnonzero(v)
        return (self.hessian[:, nz] @ v[nz]).reshape(1, -1)

    def _own_products(self, i: int, prop, U: np.ndarray) -> np.ndarray:
        """G_{:,j} d_ij (m_i, N) per own actuator j of agent i, d_i = clip(U_i*) − U_i^{p−1}:
        the agent's ``gd``, or with the shared G formed here."""
        if self.hessian is None:
            return prop.gd.reshape(-1, U.size)
        cols = self._cols[i]
        d = self._clipped(i, prop).ravel() - U[cols]
        m_i = self.agent_inputs[i].size
        Gc = self.hessian[:, cols].reshape(U.size, m_i, self.n_moves)
        return np.einsum("nmk,mk->mn", Gc, d.reshape(m_i, self.n_moves))

    def _jacobi_step(self, ids, proposals, rho) -> tuple[dict, bool]:
        """Eq. 34 with ω = 1/S: the costs differ, no merit function is shared."""
        self.fallbacks += 1
        self._parts = self._older = None
        self._last_decrease, self.gap_estimate = None, np.inf
        w = 1.0 / len(self.agents)
        for i in ids:
            rows = self.agent_inputs[i]
            d = self._clipped(i, proposals[i]) - self.U[rows]
            rho[i] = float(np.abs(d).max())
            self.U[rows] += w * d
        self.predicted_decrease = 0.0
        return rho, max(rho.values()) == 0.0


#: Below this gain relative to Φ the last step is offered whole, not split by agent (the
#: split pieces of a step that small are sums that cancelled: their G-products carry more
#: rounding than step, and the box-QP tests' tail stalled 1e-4 V from the optimum).
_TAIL = 1e-6

#: The subspace rule's stops (``--stop``) and their default ``tol`` (`SubspaceCombiner`).
STOP_RULES = ("gap", "decrease")
DEFAULT_TOL = {"gap": 1e-4, "decrease": 1.2e-3}

#: The largest contraction r the ``gap`` stop extrapolates with (a decrease that did not shrink
#: counts as r = 0.95: the remaining gap is taken as 19 Δ_p, not infinite).
_RATIO_MAX = 0.95

#: The gap stop at p = 1 extrapolates with Δ_2/Δ_1 of the last step that took a second
#: iteration, for at most this many steps; the next step then takes one to measure it again.
_RATIO_REFRESH = 10

#: ... and with at least this contraction (a step whose first iteration was exact, r = 0, says
#: little about the next one's).
_RATIO_FLOOR = 0.01


class _Extra(NamedTuple):
    """The subspace rule's directions beyond the d_ij: E (n, N) and their G-products GE; the
    first ``slots.size`` rows are split pieces, row a on the rows of agent slot ``slots[a]``;
    ``pieces`` (slots, S, G S): the last row is the sum of these pieces (a joint direction)."""

    E: np.ndarray
    GE: np.ndarray
    slots: np.ndarray
    pieces: tuple | None

    @classmethod
    def joint(cls, pieces) -> "_Extra":
        """The one direction that is the sum of its pieces (slots, S, G S)."""
        return cls(pieces[1].sum(axis=0)[None], pieces[2].sum(axis=0)[None],
                   np.zeros(0, dtype=int), pieces)

    def then(self, joint: "_Extra") -> "_Extra":
        """These split pieces followed by one joint direction."""
        return _Extra(np.vstack([self.E, joint.E]), np.vstack([self.GE, joint.GE]), self.slots,
                      joint.pieces)


@numba.njit(cache=True)
def _agent_pieces(delta, cols, starts, nm):
    """The pieces of ``delta`` (N,) on each agent's moves (``cols``, ``nm`` per actuator, agent
    a's actuators from ``starts[a]`` on): (E (n_moved, N), the agents a whose piece is not 0)."""
    n = starts.size
    ends = np.append(starts[1:], cols.size // nm) * nm
    starts = starts * nm
    moved = np.zeros(n, dtype=np.bool_)
    for a in range(n):
        for t in range(starts[a], ends[a]):
            if delta[cols[t]] != 0.0:
                moved[a] = True
                break
    idx = np.flatnonzero(moved)
    E = np.zeros((idx.size, delta.size))
    for r in range(idx.size):
        for t in range(starts[idx[r]], ends[idx[r]]):
            E[r, cols[t]] = delta[cols[t]]
    return E, idx


def _load_kernels() -> None:
    """Call each numba kernel of the subspace rule once with the argument types it gets in a
    run: each is compiled (a machine's first run) or loaded from numba's cache now."""
    one, ones, cols = np.ones((1, 1)), np.ones(1), np.zeros(1, dtype=np.int64)
    coefficient_qp(np.eye(1), ones, one, ones, 0.0, 2.0, np.zeros(1))
    _directions(ones, ones, cols, ones, one, 0.0, 2.0)
    _agent_pieces(ones, cols, cols, 1)
    _split_by_agent(cols, ones, one, one, 1, cols, one, one, ones, cols, one, one, 1.0)


#: `_remember`'s stand-in for no extra directions.
_NO_EXTRA = _Extra(np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0, dtype=np.int64), None)


@numba.njit(cache=True)
def _split_by_agent(owner, x, D, Wd, n_slots, slots, E, GE, x_split, p_slots, Sm, GSm, joint):
    """This iteration's step U^p − U^{p−1} = xᵀ dirs and its G-product, split by agent slot:
    S[a] = Σ_{j: owner j = a} x_j D_j + x_split[s] E[s] where slots[s] = a, + ``joint`` Sm[t]
    where p_slots[t] = a (the joint direction's pieces); GS the same with Wd, GE, GSm.
    Returns (moved slots, S, GS) of the slots that moved."""
    N = D.shape[1]
    S, GS = np.zeros((n_slots, N)), np.zeros((n_slots, N))
    for j in range(owner.size):
        if x[j] != 0.0:
            S[owner[j]] += x[j] * D[j]
            GS[owner[j]] += x[j] * Wd[j]
    for s in range(slots.size):
        S[slots[s]] += x_split[s] * E[s]
        GS[slots[s]] += x_split[s] * GE[s]
    if joint != 0.0:
        for t in range(p_slots.size):
            S[p_slots[t]] += joint * Sm[t]
            GS[p_slots[t]] += joint * GSm[t]
    moved = np.zeros(n_slots, dtype=np.bool_)
    for a in range(n_slots):
        for c in range(N):
            if S[a, c] != 0.0:
                moved[a] = True
                break
    idx = np.flatnonzero(moved)
    return idx, S[idx], GS[idx]


def _quad(H: np.ndarray, b: np.ndarray, x: np.ndarray) -> float:
    """bᵀx + ½ xᵀHx: the change of Φ along the directions with coefficients x."""
    return float(b @ x + 0.5 * x @ (H @ x))


def _segment_bounds(U: np.ndarray, D: np.ndarray, lo: float, hi: float):
    """Per direction a, the interval [t_lo, t_hi] ∋ 0 of t with U + t D_a in [lo, hi] (each
    direction moves one agent's rows; t_hi ≥ 1 when U + D_a is in the box)."""
    with np.errstate(all="ignore"):
        up = np.where(D > 0, (hi - U) / D, np.where(D < 0, (lo - U) / D, np.inf))
        down = np.where(D > 0, (U - lo) / D, np.where(D < 0, (U - hi) / D, np.inf))
    return -np.maximum(down.min(axis=1), 0.0), np.maximum(up.min(axis=1), 0.0)


@numba.njit(cache=True)
def _directions(U, proposed, cols, grads, Wd_all, lo, hi):
    """The live agents' proposals as subspace directions (`SubspaceCombiner._combine`).

    U (N,) is U^{p−1} flattened; per live actuator a (the rows of ``Wd_all``, its G d_a
    (n_rows, N)), ``cols[a nm:(a+1) nm]`` are its moves in U, ``proposed`` the same slice its
    proposed moves and ``grads`` ∇Φ(U^{p−1}) there. Returns (row_max (n_rows,) = max |d_a|,
    keep = row_max > 0, D (n_keep, N) the kept d_a = clip(proposed) − U on their moves, their
    G d_a (n_keep, N), g (N,) the gradient on the live moves, 0 elsewhere)."""
    n_rows, N = Wd_all.shape[0], U.size
    nm = cols.size // n_rows
    d = np.empty((n_rows, nm))
    row_max = np.zeros(n_rows)
    for a in range(n_rows):
        for m in range(nm):
            t = a * nm + m
            v = min(max(proposed[t], lo), hi) - U[cols[t]]
            d[a, m] = v
            row_max[a] = max(row_max[a], abs(v))
    keep = row_max > 0
    D = np.zeros((int(keep.sum()), N))
    Wd = np.empty((D.shape[0], N))
    j = 0
    for a in range(n_rows):
        if keep[a]:
            for m in range(nm):
                D[j, cols[a * nm + m]] = d[a, m]
            Wd[j] = Wd_all[a]
            j += 1
    g = np.zeros(N)
    for t in range(cols.size):
        g[cols[t]] = grads[t]
    return row_max, keep, D, Wd, g


def _span_terms(dirs, Gdirs, g):
    """(H, b) of Φ(U + dirsᵀx) − Φ(U) = bᵀx + ½ xᵀHx: H = ½ (dirs Gdirsᵀ + its transpose)
    (n, n), b = dirs g (n,), from the directions (n, N), their G-products and ∇Φ(U) (N,)."""
    if np.count_nonzero(dirs) < 0.25 * dirs.size:    # most directions move a few agents
        H = np.asarray(sp.csr_matrix(dirs) @ Gdirs.T)  # O(nnz · n) instead of O(n² N)
    else:
        H = dirs @ Gdirs.T
    return 0.5 * (H + H.T), dirs @ g


def make_combiner(rule: str, agent_inputs: dict, n_inputs: int, n_moves: int, **kw) -> Combiner:
    """The combiner of ``rule`` (a key of `COMBINERS`) with the rule's options ``kw``."""
    if rule not in COMBINERS:
        raise ValueError(f"combination rule must be one of {tuple(COMBINERS)}, not {rule!r}")
    return COMBINERS[rule](agent_inputs, n_inputs, n_moves, **kw)


#: Every combination rule by its ``--combine`` name, the default first: a new rule is one
#: `Combiner` subclass in this module and one entry here.
COMBINERS = {"subspace": SubspaceCombiner, "jacobi": JacobiCombiner}
