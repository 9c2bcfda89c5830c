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
    ((1, 2, 3, 4, 5, 6),)); the last level is the whole reflector;
    ``u_min`` / ``u_max`` amplifier range [V]; ``noise_sigma_m`` DIC noise σ [m].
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
    noise_sigma_m: float = 1e-5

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


# =========================================================================== building
# (DESIGN.md section 3; mesh in plant/mesh.py, element in plant/dkt.py, laminate in
# plant/laminate.py, scenario in plant/scenario.py)


class ModelFormatError(ValueError):
    """An exported model directory is missing a file or holds a bad or inconsistent one."""


def clamped_nodes(mesh, hub_radius_m: float, min_rings: int) -> np.ndarray:
    """Boolean mask (n_nodes,) of the hub clamp (DESIGN.md section 3): nodes with
    r ≤ ``hub_radius_m`` plus the nodes of the first ``min_rings`` rings of the
    lattice around the centre (hexagonal ring distance max(|p|, |q|, |p + q|))."""
    p, q = mesh.lattice[:, 0], mesh.lattice[:, 1]
    ring = np.maximum(np.maximum(np.abs(p), np.abs(q)), np.abs(p + q))
    r = np.hypot(mesh.nodes[:, 0], mesh.nodes[:, 1])
    return (r <= hub_radius_m * (1 + 1e-12)) | (ring <= min_rings)


def actuator_end_points(scenario) -> tuple[np.ndarray, np.ndarray]:
    """Nominal actuator end points in global coordinates, (m, 2, 2) m, and the
    subsystem (m,) 1..6 of each (DESIGN.md section 3; layout frames in
    plant/scenario.py: "sector" layouts are repeated per sector, rotated)."""
    from plant.mesh import N_SECTORS, sector_of_points, sector_rotation

    layout = np.array([[a.start, a.end] for a in scenario.actuators.layout], dtype=float)  # (k, 2, 2)
    if scenario.actuators.frame == "sector":
        ends = np.concatenate([layout @ sector_rotation(s).T for s in range(1, N_SECTORS + 1)])
        sub = np.repeat(np.arange(1, N_SECTORS + 1), layout.shape[0])
    else:
        ends = layout
        sub = sector_of_points(layout.mean(axis=1))
    return ends, sub


def actuator_load_matrix(nodes: np.ndarray, actuator_nodes: np.ndarray, dof_index: np.ndarray,
                         force_per_volt: float, eccentricity: float) -> np.ndarray:
    """Load per volt D (n, m) of eccentric induced-strain actuators (DESIGN.md section 3).

    Actuator j from node A to node B (unit vector t = (x_B − x_A)/|x_B − x_A|)
    lies a distance e below the mid-plane and, at V volts, pushes its ends
    apart with force F = (Ee Ae d33/le) V. With Kirchhoff in-plane motion
    u(z) = −z ∇w, its virtual work is F e (t·∇w_B − t·∇w_A): end moments ±F e
    about the in-plane axis ẑ × t. In plant/dkt.py's DOFs (θx = ∂w/∂y,
    θy = −∂w/∂x): load F e (t_y, −t_x) on (θx, θy) at B and the opposite at A.
    Positive voltage thus bends the plate concave up (toward the paraboloid).

    nodes (n_nodes, 2) m; actuator_nodes (m, 2) (A, B) node ids; dof_index
    (n_nodes, 3) free-DOF number of (node, kind) or −1 if clamped.
    Returns D (n, m) in N·m/V on rotational DOFs.
    """
    A, B = actuator_nodes[:, 0], actuator_nodes[:, 1]
    t = nodes[B] - nodes[A]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    fe = force_per_volt * eccentricity
    n = int(dof_index.max()) + 1
    m = actuator_nodes.shape[0]
    Dm = np.zeros((n, m))
    cols = np.arange(m)
    for node, sign in ((B, 1.0), (A, -1.0)):
        for kind, comp in ((THETA_X, t[:, 1]), (THETA_Y, -t[:, 0])):
            rows = dof_index[node, kind]
            ok = rows >= 0
            np.add.at(Dm, (rows[ok], cols[ok]), sign * fe * comp[ok])
    return Dm


def rayleigh_coefficients(omega_i: float, omega_j: float, zeta: float) -> tuple[float, float]:
    """γ, β of C = γM + βK with damping ratio ζ at ω_i and ω_j [rad/s]
    (DESIGN.md section 3; ζ(ω) = γ/(2ω) + βω/2): γ = 2ζ ω_i ω_j/(ω_i + ω_j),
    β = 2ζ/(ω_i + ω_j)."""
    return 2 * zeta * omega_i * omega_j / (omega_i + omega_j), 2 * zeta / (omega_i + omega_j)


def observation_nodes(mesh, sensors, clamped: np.ndarray) -> np.ndarray:
    """DIC observation nodes (DESIGN.md section 3): the regular sub-lattice of
    mesh nodes with stride k = max(1, round(``sensors.grid_spacing_m`` / h))
    (a triangular grid of side k·h through the centre, aligned with the mesh;
    h = mesh edge), r ≤ ``sensors.max_radius_m``, clamped nodes left out.
    Node ids (r,) ordered by radius, then angle."""
    from plant.mesh import sublattice_nodes

    stride = max(1, int(round(sensors.grid_spacing_m / mesh.edge_length)))
    ids = sublattice_nodes(mesh, stride, sensors.max_radius_m)
    return ids[~clamped[ids]]


def build_model(scenario) -> ReflectorModel:
    """Assemble the reflector FE model of a scenario (DESIGN.md section 3).

    ``scenario``: a `plant.scenario.Scenario` or a name/path for
    `plant.scenario.load_scenario`. DKT stiffness with the laminate's bending
    stiffness D, lumped mass (ρh translational, ρh³/12 rotary, plus the
    actuators' mass if ``pzt.lumped_mass``), hub clamp (`clamped_nodes`; its
    DOFs removed), per-sector K_sub / M_sub in free-DOF numbering (K = Σ K_sub
    exactly as assembled), actuators (`actuator_load_matrix`, ends snapped to
    the nearest nodes), observation points (`observation_nodes`), target
    z = r²/(4f), Rayleigh γ, β (fitted to ζ at two modes or given).
    """
    from plant.dkt import assemble, dkt_stiffness, plate_mass
    from plant.laminate import laminate_bending_stiffness
    from plant.mesh import N_SECTORS, hexagon_mesh
    from plant.scenario import Scenario, ScenarioError, load_scenario
    from plant.statics import lowest_eigenpairs

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    lam, pzt = sc.laminate, sc.pzt
    mesh = hexagon_mesh(sc.geometry.apothem_m, sc.mesh.divisions)
    n_nodes = mesh.n_nodes

    Dlam = laminate_bending_stiffness(lam.angles_deg, lam.ply_thickness_m, lam.E1_pa, lam.E2_pa, lam.G12_pa, lam.nu12)
    xy = mesh.element_xy()
    h = lam.thickness_m
    Ke = dkt_stiffness(xy, Dlam)
    Me = plate_mass(xy, lam.density_kg_m3 * h, lam.density_kg_m3 * h**3 / 12.0)

    clamped = clamped_nodes(mesh, sc.support.hub_radius_m, sc.support.min_rings)
    free_full = np.repeat(~clamped, 3)
    dof_index = -np.ones((n_nodes, 3), dtype=np.int64)
    dof_index.reshape(-1)[free_full] = np.arange(int(free_full.sum()))
    free = np.flatnonzero(free_full)

    # actuators: snap ends to nodes
    ends, act_sub = actuator_end_points(sc)
    act_nodes = mesh.nearest_nodes(ends.reshape(-1, 2)).reshape(-1, 2)
    for j, (a, b) in enumerate(act_nodes):
        if a == b:
            raise ScenarioError(f"{sc.source}: actuators: actuator {j + 1} has both ends on node {a} (mesh too coarse)")
        if clamped[a] or clamped[b]:
            raise ScenarioError(f"{sc.source}: actuators: actuator {j + 1} has an end on the clamped hub (node {a if clamped[a] else b})")
    pairs = {tuple(sorted(p)) for p in act_nodes.tolist()}
    if len(pairs) != act_nodes.shape[0]:
        raise ScenarioError(f"{sc.source}: actuators: two actuators snap to the same pair of nodes")

    K_sub, M_sub = [], []
    for s in range(1, N_SECTORS + 1):
        sel = mesh.element_sector == s
        Ks = assemble(Ke[sel], mesh.triangles[sel], n_nodes)
        Ms = assemble(Me[sel], mesh.triangles[sel], n_nodes)
        if pzt.lumped_mass and pzt.mass_kg > 0:
            mine = act_nodes[act_sub == s].ravel()
            madd = np.zeros(3 * n_nodes)
            np.add.at(madd, 3 * mine, 0.5 * pzt.mass_kg)
            Ms = (Ms + sp.diags(madd)).tocsr()
        K_sub.append(Ks[free][:, free].tocsr())
        M_sub.append(Ms[free][:, free].tocsr())
    K = _sum_csr(K_sub)
    M = _sum_csr(M_sub)

    Dmat = actuator_load_matrix(mesh.nodes, act_nodes, dof_index, pzt.force_per_volt, pzt.eccentricity_m)

    obs = observation_nodes(mesh, sc.sensors, clamped)
    if obs.size == 0:
        raise ScenarioError(f"{sc.source}: sensors: no observation point outside the hub")
    from plant.mesh import sector_of_points

    obs_xy = mesh.nodes[obs]
    target = (obs_xy[:, 0] ** 2 + obs_xy[:, 1] ** 2) / (4.0 * sc.target.focal_length_m)

    if sc.damping.gamma is not None:
        gamma, beta = sc.damping.gamma, sc.damping.beta
    else:
        i, j = sc.damping.fit_modes
        w2, _ = lowest_eigenpairs(K, M, j)
        gamma, beta = rayleigh_coefficients(np.sqrt(w2[i - 1]), np.sqrt(w2[j - 1]), sc.damping.zeta)

    return ReflectorModel(
        name=sc.name,
        nodes=mesh.nodes,
        triangles=mesh.triangles,
        element_subsystem=mesh.element_sector.copy(),
        dof_nodes=free // 3,
        dof_kinds=free % 3,
        M=M,
        K=K,
        K_sub=tuple(K_sub),
        M_sub=tuple(M_sub),
        rayleigh_gamma=float(gamma),
        rayleigh_beta=float(beta),
        D=Dmat,
        actuator_nodes=act_nodes,
        actuator_subsystem=np.asarray(act_sub, dtype=np.int64),
        obs_nodes=obs,
        obs_dofs=dof_index[obs, W],
        obs_subsystem=sector_of_points(obs_xy),
        target=target,
        levels=sc.levels,
        u_min=pzt.voltage_min_v,
        u_max=pzt.voltage_max_v,
        noise_sigma_m=sc.sensors.noise_sigma_m,
    )


def _sum_csr(mats) -> sp.csr_matrix:
    total = mats[0].copy()
    for A in mats[1:]:
        total = total + A
    total = total.tocsr()
    total.sort_indices()
    return total
