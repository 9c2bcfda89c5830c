"""The cooperative iteration, Algorithm 1 of the paper (docs/design.md section 6).

State: the accepted trajectories U^p (m, Nu) [V] of all m actuators, where agent i owns the rows
``agent_inputs[i]``. One sampling step:

    U^0   = shift(U(t_{k−1}))                          warm start
    U_i^p = ω_i U_i^{p*} + (1 − ω_i) U_i^{p−1}          eq. 34, live agents only
    ρ_i   = ‖U_i^p − U_i^{p−1}‖                          stop when all ρ_i ≤ ε or p = p_max
    u(k)  = first block of U^p                           the command

A dead agent's rows follow the failure policy (``zero``: 0 V, the paper's failed controller of
Table VI; ``hold``: the last command) and stay fixed while the live agents iterate. Every U^p is
a convex combination of box-feasible trajectories, so it stays in the box.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FAILURE_POLICIES = ("zero", "hold")


@dataclass
class StepOutcome:
    """What one step's iteration produced."""

    k: int
    command: np.ndarray        # (m,) V
    iterations: int
    converged: bool
    rho_history: list = field(default_factory=list)   # max_i ρ_i per iteration


class CooperativeIteration:
    """Algorithm 1's bookkeeping, free of any bus or model (docs/design.md section 6).

    ``agent_inputs``: {agent id: (m_i,) global actuator indices}; ``n_moves``: Nu;
    ``shift_moves``: how many moves one sampling period shifts the trajectory by (1 when every
    block is one period long, the whole horizon for the paper's free moves, 0 when blocks are
    longer than a period: the blocks do not allow a shift and U^0 = U(t_{k−1})).
    """

    def __init__(self, agent_inputs: dict, n_inputs: int, n_moves: int, *, omega=None,
                 eps: float = 1e-8, pmax: int = 15, policy: str = "zero",
                 u_min: float = 0.0, u_max: float = 150.0, shift_moves: int = 0):
        if policy not in FAILURE_POLICIES:
            raise ValueError(f"failure policy must be one of {FAILURE_POLICIES}, not {policy!r}")
        if pmax < 1:
            raise ValueError(f"pmax must be ≥ 1, not {pmax}")
        if not eps >= 0:
            raise ValueError(f"eps must be ≥ 0, not {eps}")
        self.agent_inputs = {int(i): np.asarray(v, dtype=int) for i, v in agent_inputs.items()}
        self.agents = tuple(sorted(self.agent_inputs))
        S = len(self.agents)
        omega = 1.0 / S if omega is None else omega
        self.omega = {i: float(omega[i] if isinstance(omega, dict) else omega) for i in self.agents}
        for i, w in self.omega.items():
            if not 0.0 < w <= 1.0:
                raise ValueError(f"omega of agent {i} must be in (0, 1], not {w}")
        self.eps, self.pmax, self.policy = float(eps), int(pmax), policy
        self.u_min, self.u_max = float(u_min), float(u_max)
        self.n_moves, self.shift_moves = int(n_moves), int(shift_moves)
        self.U = np.zeros((n_inputs, self.n_moves))           # accepted U^p
        self.last_command = np.zeros(n_inputs)
        self.live = {i: True for i in self.agents}
        self.k = -1
        self.p = 0

    # -- one step ---------------------------------------------------------------------------
    def start_step(self, k: int, live: dict) -> np.ndarray:
        """Warm start U^0 for step k with the given live mask; returns U^0 (m, Nu)."""
        self.k, self.p = int(k), 0
        self.live = {i: bool(live.get(i, False)) for i in self.agents}
        U = self.U
        if self.shift_moves >= self.n_moves:
            U = np.repeat(U[:, -1:], self.n_moves, axis=1)
        elif self.shift_moves > 0:
            U = np.concatenate([U[:, self.shift_moves:],
                                np.repeat(U[:, -1:], self.shift_moves, axis=1)], axis=1)
        self.U = U.copy()
        for i in self.dead_agents():
            self.U[self.agent_inputs[i]] = self._failed_value(i)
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

    def drop_agent(self, i: int) -> None:
        """Agent i died or missed its deadline within the step: apply the failure policy now."""
        if self.live.get(i):
            self.live[i] = False
            self.U[self.agent_inputs[i]] = self._failed_value(i)

    def combine(self, proposals: dict) -> tuple[np.ndarray, dict, bool]:
        """Eq. 34 for the proposals {agent id: U_i* (m_i, Nu)} of the live agents.

        Agents without a proposal this iteration keep U_i^{p−1}. Returns (U^p, ρ, done) where
        done means all ρ_i ≤ ε or p = p_max.
        """
        self.p += 1
        rho = {}
        for i in self.live_agents():
            rows = self.agent_inputs[i]
            if i not in proposals:
                rho[i] = 0.0
                continue
            Ui = np.clip(np.asarray(proposals[i], dtype=float).reshape(rows.size, self.n_moves),
                         self.u_min, self.u_max)
            new = self.omega[i] * Ui + (1.0 - self.omega[i]) * self.U[rows]
            rho[i] = float(np.linalg.norm(new - self.U[rows]))
            self.U[rows] = new
        done = self.p >= self.pmax or all(r <= self.eps for r in rho.values())
        return self.U.copy(), rho, done

    def command(self) -> np.ndarray:
        """u(k|k): the first move of every actuator (m,), remembered for the ``hold`` policy."""
        self.last_command = np.clip(self.U[:, 0], self.u_min, self.u_max)
        return self.last_command.copy()


def shift_moves_for(settings) -> int:
    """Moves one sampling period shifts by, for MPCSettings-like ``settings`` (section 6, step 2)."""
    if settings.moves == "free":
        return settings.n_moves
    periods = int(round(settings.horizon / settings.ts))
    block_periods = -(-periods // settings.blocks)
    return 1 if block_periods == 1 else 0
