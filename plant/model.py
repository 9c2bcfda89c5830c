"""The reflector FE model as the rest of the project sees it.

States: nodal DOFs x (n,) over the free (unclamped) DOFs, three per node
(w [m], θx [rad], θy [rad]); inputs: actuator voltages u (m,) [V];
outputs: z-displacements of the r observation points [m].

    M ẍ + C ẋ + K x = D u,   C = γ M + β K   (DESIGN.md section 3)
    y = Cobs x
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

W, THETA_X, THETA_Y = 0, 1, 2  # dof_kinds codes


@dataclass(frozen=True, eq=False)
class ReflectorModel:
    """Assembled FE model over the free DOFs (clamped DOFs removed).

    Arrays: ``nodes`` (n_nodes, 2) m; ``triangles`` (n_elem, 3) node ids;
    ``element_subsystem`` (n_elem,) ids 1..S (−1 for a user model without
    elements); ``dof_nodes`` / ``dof_kinds`` (n,) node id and kind (W, THETA_X,
    THETA_Y) of each free DOF; ``M``, ``K`` (n, n) CSR; ``K_sub`` / ``M_sub``
    one (n, n) CSR per level-1 substructure, index s-1 for substructure s,
    summing to K and M; ``D`` (n, m) load per volt [N/V, N·m/V];
    ``actuator_nodes`` (m, 2) end node ids; ``actuator_subsystem`` (m,) 1..S;
    ``obs_nodes`` (r,) node ids; ``obs_dofs`` (r,) indices into the free DOFs
    (the w DOF of each observation node); ``obs_subsystem`` (r,) 1..S;
    ``target`` (r,) desired z at the observation points [m]; ``levels`` the
    decomposition tree above level 1: one tuple per level 2, 3, ..., each a
    tuple of groups of level-1 ids, e.g. (((1, 2), (3, 4), (5, 6)),
    ((1, 2, 3, 4, 5, 6),)); the last level is the whole reflector.
    """

    name: str
    nodes: np.ndarray
    triangles: np.ndarray
    element_subsystem: np.ndarray
    dof_nodes: np.ndarray
    dof_kinds: np.ndarray
    M: sp.csr_matrix
    K: sp.csr_matrix
    K_sub: tuple
    M_sub: tuple
    rayleigh_gamma: float
    rayleigh_beta: float
    D: np.ndarray
    actuator_nodes: np.ndarray
    actuator_subsystem: np.ndarray
    obs_nodes: np.ndarray
    obs_dofs: np.ndarray
    obs_subsystem: np.ndarray
    target: np.ndarray
    levels: tuple = ()
    u_min: float = 0.0
    u_max: float = 150.0

    @property
    def C(self) -> sp.csr_matrix:
        """Rayleigh damping γM + βK, (n, n)."""
        return (self.rayleigh_gamma * self.M + self.rayleigh_beta * self.K).tocsr()

    @property
    def Cobs(self) -> sp.csr_matrix:
        """Observation map (r, n): y = Cobs x picks the w DOFs of the observation nodes."""
        r, n = self.obs_dofs.size, self.n_dof
        return sp.csr_matrix((np.ones(r), (np.arange(r), self.obs_dofs)), shape=(r, n))

    @property
    def n_dof(self) -> int:
        return int(self.M.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.D.shape[1])

    @property
    def n_obs(self) -> int:
        return int(self.obs_dofs.size)

    @property
    def n_subsystems(self) -> int:
        return len(self.K_sub)
