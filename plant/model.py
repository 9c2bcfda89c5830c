"""The reflector FE model as the rest of the project sees it.

States: nodal DOFs x (n,) over the free (unclamped) DOFs, three per node
(w [m], θx [rad], θy [rad]); inputs: actuator voltages u (m,) [V];
outputs: z-displacements of the r observation points [m].

    M ẍ + C ẋ + K x = D u,   C = γ M + β K   (docs/design.md section 3)
    y = Cobs x

Besides the `ReflectorModel` contract this module holds `build_model`
(scenario → assembled model: mesh, DKT stiffness, lumped mass, hub clamp,
actuator loads, observation points, Rayleigh fit) and the exchange format
`save_model` / `load_model` (Matrix Market + model.json, validated, errors as
`ModelFormatError`). docs/model.md describes the model and the format.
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
# (docs/design.md section 3; mesh in plant/mesh.py, element in plant/dkt.py, laminate in
# plant/laminate.py, scenario in plant/scenario.py)


class ModelFormatError(ValueError):
    """An exported model directory is missing a file or holds a bad or inconsistent one."""


def clamped_nodes(mesh, hub_radius_m: float, min_rings: int) -> np.ndarray:
    """Boolean mask (n_nodes,) of the hub clamp (docs/design.md section 3): nodes with
    r ≤ ``hub_radius_m`` plus the nodes of the first ``min_rings`` rings of the
    lattice around the centre (hexagonal ring distance max(|p|, |q|, |p + q|))."""
    p, q = mesh.lattice[:, 0], mesh.lattice[:, 1]
    ring = np.maximum(np.maximum(np.abs(p), np.abs(q)), np.abs(p + q))
    r = np.hypot(mesh.nodes[:, 0], mesh.nodes[:, 1])
    return (r <= hub_radius_m * (1 + 1e-12)) | (ring <= min_rings)


def _rotate_lattice(pq: np.ndarray, steps: int) -> np.ndarray:
    """Rotate lattice coordinates (k, 2) by ``steps`` × 60° counter-clockwise:
    e1 → e2, e2 → e2 − e1, i.e. (p, q) → (−q, p + q) (exact, integers)."""
    pq = np.asarray(pq, dtype=np.int64)
    for _ in range(steps % 6):
        pq = np.stack([-pq[:, 1], pq[:, 0] + pq[:, 1]], axis=1)
    return pq


def actuator_layout(scenario, mesh, clamped: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Actuator end nodes (m, 2) and subsystems (m,) 1..S (docs/design.md section 3).

    Frame "sector": the layout's nominal end points (sector-1 = global
    coordinates) are snapped to the nearest unclamped mesh nodes (``clamped``
    (n_nodes,) bool mask) once, and the snapped
    nodes are rotated by (k − 1)·60° on the integer lattice for sector k, so
    the six sectors are exact rotated copies (ties in snapping cannot break the
    symmetry); actuators numbered sector by sector. Frame "global": each end
    snapped on its own, subsystem = sector of the nominal midpoint.

    With s = ``scenario.subsystems_per_sector`` > 1 the subsystem is
    (k − 1)·s + j, j the part of the sector holding the nominal midpoint
    (``scenario.actuators.parts``); in frame "sector" the actuators of a sector
    are numbered by part, then in layout order, so each subsystem's actuators
    are consecutive and the ids ascend with the input index.
    """
    from plant.mesh import N_SECTORS, sector_of_points

    from scipy.spatial import cKDTree

    layout = np.array([[a.start, a.end] for a in scenario.actuators.layout], dtype=float)  # (k, 2, 2)
    free_ids = np.flatnonzero(~clamped)
    snapped = free_ids[cKDTree(mesh.nodes[free_ids]).query(layout.reshape(-1, 2))[1]]
    parts = getattr(scenario, "subsystems_per_sector", 1)
    act_parts = scenario.actuators.parts
    if parts > 1 and len(act_parts) != layout.shape[0]:  # layout replaced in code: classify it now
        from plant.scenario import actuator_parts

        act_parts = actuator_parts(scenario)
    if scenario.actuators.frame == "global":
        if parts > 1:
            return snapped.reshape(-1, 2), np.asarray(act_parts, dtype=np.int64)
        return snapped.reshape(-1, 2), sector_of_points(layout.mean(axis=1))
    lookup = {(int(p), int(q)): i for i, (p, q) in enumerate(mesh.lattice)}
    base = mesh.lattice[snapped]
    order = np.arange(layout.shape[0])
    local_part = np.ones(layout.shape[0], dtype=np.int64)
    if parts > 1:
        local_part = np.asarray(act_parts, dtype=np.int64)
        order = np.argsort(local_part, kind="stable")
        base = base.reshape(-1, 2, 2)[order].reshape(-1, 2)
    nodes = [np.array([lookup[(int(p), int(q))] for p, q in _rotate_lattice(base, k)]) for k in range(N_SECTORS)]
    ends = np.concatenate(nodes).reshape(-1, 2)
    sub = (np.arange(N_SECTORS)[:, None] * parts + local_part[order][None, :]).reshape(-1)
    return ends, sub


def actuator_load_matrix(nodes: np.ndarray, actuator_nodes: np.ndarray, dof_index: np.ndarray,
                         force_per_volt: float, eccentricity: float) -> np.ndarray:
    """Load per volt D (n, m) of eccentric induced-strain actuators (docs/design.md section 3).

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
    (docs/design.md section 3; ζ(ω) = γ/(2ω) + βω/2): γ = 2ζ ω_i ω_j/(ω_i + ω_j),
    β = 2ζ/(ω_i + ω_j)."""
    return 2 * zeta * omega_i * omega_j / (omega_i + omega_j), 2 * zeta / (omega_i + omega_j)


def observation_nodes(mesh, sensors, clamped: np.ndarray) -> np.ndarray:
    """DIC observation nodes (docs/design.md section 3): the regular sub-lattice of
    mesh nodes with stride k = max(1, round(``sensors.grid_spacing_m`` / h))
    (a triangular grid of side k·h through the centre, aligned with the mesh;
    h = mesh edge), r ≤ ``sensors.max_radius_m``, clamped nodes left out.
    Node ids (r,) ordered by radius, then angle."""
    from plant.mesh import sublattice_nodes

    stride = max(1, int(round(sensors.grid_spacing_m / mesh.edge_length)))
    ids = sublattice_nodes(mesh, stride, sensors.max_radius_m)
    return ids[~clamped[ids]]


def build_model(scenario) -> ReflectorModel:
    """Assemble the reflector FE model of a scenario (`assemble_model`); a scenario whose
    numbers pass their ranges (plant/scenario.py) and still break the geometry or the modal
    analysis (degenerate elements, a singular or indefinite matrix) is a `ScenarioError`
    naming it, never a traceback."""
    from scipy.sparse.linalg import ArpackError

    from plant.dkt import ElementGeometryError
    from plant.scenario import Scenario, ScenarioError, load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    try:
        return assemble_model(sc)
    except (ElementGeometryError, np.linalg.LinAlgError, ArpackError) as e:
        raise ScenarioError(f"{sc.source}: the FE model cannot be built from this scenario "
                            f"({type(e).__name__}: {e})") from None


def assemble_model(scenario) -> ReflectorModel:
    """Assemble the reflector FE model of a scenario (docs/design.md section 3).

    ``scenario``: a `plant.scenario.Scenario` or a name/path for
    `plant.scenario.load_scenario`. DKT stiffness with the laminate's bending
    stiffness D, lumped mass (ρh translational, ρh³/12 rotary, plus the
    actuators' mass if ``pzt.lumped_mass``), hub clamp (`clamped_nodes`; its
    DOFs removed), per-substructure K_sub / M_sub in free-DOF numbering (the
    6·s element sets of `plant.mesh.element_subsystems`, s =
    ``decomposition.subsystems_per_sector``; K = Σ K_sub exactly as assembled), actuators (`actuator_load_matrix`, ends snapped to
    the nearest nodes), observation points (`observation_nodes`), target
    z = r²/(4f), Rayleigh γ, β (fitted to ζ at two modes or given).
    Observation points belong to the sector of `sector_of_points` (s = 1) or
    to the subsystem of `plant.mesh.node_subsystems` (s > 1).
    """
    from plant.dkt import assemble, dkt_stiffness, plate_mass
    from plant.laminate import laminate_bending_stiffness
    from plant.mesh import element_subsystems, hexagon_mesh, node_subsystems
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
    act_nodes, act_sub = actuator_layout(sc, mesh, clamped)
    for j, (a, b) in enumerate(act_nodes):
        if a == b:
            raise ScenarioError(f"{sc.source}: actuators: actuator {j + 1} has both ends on node {a} (mesh too coarse)")
    pairs = {tuple(sorted(p)) for p in act_nodes.tolist()}
    if len(pairs) != act_nodes.shape[0]:
        raise ScenarioError(f"{sc.source}: actuators: two actuators snap to the same pair of nodes")

    parts = sc.subsystems_per_sector
    element_subsystem = element_subsystems(mesh, parts)
    if parts > 1:
        _check_actuator_subsystems(sc, mesh, element_subsystem, act_nodes, act_sub)

    K_sub, M_sub = [], []
    for s in range(1, sc.n_subsystems + 1):
        sel = element_subsystem == s
        Ks = assemble(Ke[sel], mesh.triangles[sel], n_nodes)
        Ms = assemble(Me[sel], mesh.triangles[sel], n_nodes)
        if pzt.lumped_mass and pzt.mass_kg > 0:
            mine = act_nodes[act_sub == s].ravel()
            madd = np.zeros(3 * n_nodes)
            np.add.at(madd, 3 * mine, 0.5 * pzt.mass_kg)
            Ms = (Ms + sp.diags(madd)).tocsr()
        K_sub.append(_symmetric_part(Ks[free][:, free]))
        M_sub.append(_symmetric_part(Ms[free][:, free]))
    K = _sum_csr(K_sub)
    M = _sum_csr(M_sub)

    Dmat = actuator_load_matrix(mesh.nodes, act_nodes, dof_index, pzt.force_per_volt, pzt.eccentricity_m)

    obs = observation_nodes(mesh, sc.sensors, clamped)
    if obs.size == 0:
        raise ScenarioError(f"{sc.source}: sensors: no observation point outside the hub")
    from plant.mesh import sector_of_points

    obs_xy = mesh.nodes[obs]
    obs_subsystem = sector_of_points(obs_xy) if parts == 1 else node_subsystems(mesh, element_subsystem, obs, parts)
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
        element_subsystem=element_subsystem,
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
        obs_subsystem=obs_subsystem,
        target=target,
        levels=sc.levels,
        u_min=pzt.voltage_min_v,
        u_max=pzt.voltage_max_v,
        noise_sigma_m=sc.sensors.noise_sigma_m,
    )


def _check_actuator_subsystems(sc, mesh, element_subsystem: np.ndarray, act_nodes: np.ndarray,
                               act_sub: np.ndarray) -> None:
    """Every subsystem 1..S has an actuator, and both snapped end nodes of each
    actuator are nodes of its subsystem's elements (its lumped mass and the
    substructure matrices then agree); `ScenarioError` otherwise."""
    from plant.scenario import ScenarioError

    S = sc.n_subsystems
    missing = sorted(set(range(1, S + 1)) - set(np.asarray(act_sub).tolist()))
    if missing:
        raise ScenarioError(f"{sc.source}: actuators: subsystem {missing[0]} has no actuator")
    touched = np.zeros((mesh.n_nodes, S + 1), dtype=bool)
    touched[mesh.triangles.reshape(-1), np.repeat(element_subsystem, 3)] = True
    ok = touched[act_nodes, np.asarray(act_sub)[:, None]]  # (m, 2)
    if not ok.all():
        j, e = (int(v) for v in np.argwhere(~ok)[0])
        raise ScenarioError(
            f"{sc.source}: actuators: actuator {j + 1} (subsystem {int(act_sub[j])}) has its "
            f"{'end' if e else 'start'} on node {int(act_nodes[j, e])} outside its subsystem; "
            "keep each actuator inside one subsystem (or refine the mesh)")


def _symmetric_part(A) -> sp.csr_matrix:
    """(A + Aᵀ)/2 as sorted CSR: removes assembly round-off asymmetry exactly,
    so that K_sub, M_sub and their sums K, M are bitwise symmetric."""
    S = (0.5 * (A + A.T)).tocsr()
    S.sort_indices()
    return S


def _sum_csr(mats) -> sp.csr_matrix:
    total = mats[0].copy()
    for A in mats[1:]:
        total = total + A
    total = total.tocsr()
    total.sort_indices()
    return total


# =========================================================================== export / import
# docs/design.md section 3 ("users can bring their own model"): Matrix Market + JSON.

FORMAT_NAME = "reflector-dmpc-model"
FORMAT_VERSION = 1
UNITS = {
    "length": "m", "rotation": "rad", "voltage": "V", "force": "N", "moment": "N*m", "mass": "kg",
    "time": "s", "K": "N/m, N, N*m per unit DOF", "D": "N/V on w DOFs, N*m/V on rotation DOFs",
    "target": "m",
}
_SYM_RTOL = 1e-10


def save_model(model: ReflectorModel, directory) -> "Path":
    """Write ``model`` to ``directory`` (created if needed): M.mtx, K.mtx, D.mtx
    (n × m), Cobs.mtx (r × n), K_sub<i>.mtx / M_sub<i>.mtx (i = 1..S) in Matrix
    Market coordinate format (exact decimal round trip), and model.json (node
    coordinates, triangles, element subsystems, DOF map, actuators, observation
    points, Rayleigh γ and β, target [m], voltage bounds, levels, units, format
    version). Returns the directory."""
    import json
    from pathlib import Path

    import scipy.io as sio

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    sio.mmwrite(out / "M.mtx", sp.coo_matrix(model.M))
    sio.mmwrite(out / "K.mtx", sp.coo_matrix(model.K))
    sio.mmwrite(out / "D.mtx", sp.coo_matrix(np.asarray(model.D)))
    sio.mmwrite(out / "Cobs.mtx", sp.coo_matrix(model.Cobs))
    for i, (Ks, Ms) in enumerate(zip(model.K_sub, model.M_sub), start=1):
        sio.mmwrite(out / f"K_sub{i}.mtx", sp.coo_matrix(Ks))
        sio.mmwrite(out / f"M_sub{i}.mtx", sp.coo_matrix(Ms))
    doc = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "name": model.name,
        "units": UNITS,
        "n_dof": model.n_dof,
        "n_inputs": model.n_inputs,
        "n_obs": model.n_obs,
        "n_subsystems": model.n_subsystems,
        "nodes": np.asarray(model.nodes, dtype=float).tolist(),
        "triangles": np.asarray(model.triangles, dtype=np.int64).tolist(),
        "element_subsystem": np.asarray(model.element_subsystem, dtype=np.int64).tolist(),
        "dofs": {"node": model.dof_nodes.tolist(), "kind": model.dof_kinds.tolist(),
                 "kind_codes": {"w": W, "theta_x": THETA_X, "theta_y": THETA_Y}},
        "actuators": [
            {"id": j + 1, "nodes": [int(a), int(b)], "subsystem": int(s)}
            for j, ((a, b), s) in enumerate(zip(model.actuator_nodes, model.actuator_subsystem))
        ],
        "observations": [
            {"node": int(nd), "dof": int(d), "subsystem": int(s), "target_m": float(t)}
            for nd, d, s, t in zip(model.obs_nodes, model.obs_dofs, model.obs_subsystem, model.target)
        ],
        "rayleigh": {"gamma": float(model.rayleigh_gamma), "beta": float(model.rayleigh_beta)},
        "u_bounds_v": [float(model.u_min), float(model.u_max)],
        "noise_sigma_m": float(model.noise_sigma_m),
        "levels": [[list(g) for g in level] for level in model.levels],
    }
    (out / "model.json").write_text(json.dumps(doc, indent=1))
    return out


class _FormatCtx:
    """Error factory for `load_model` (matches plant.scenario's ctx protocol)."""

    def __init__(self, file):
        self.file = str(file)

    def error(self, key: str, problem: str) -> ModelFormatError:
        return ModelFormatError(f"{self.file}: {key}: {problem}")


def _read_mtx(path, shape: tuple, *, symmetric: bool = False) -> sp.csr_matrix:
    import scipy.io as sio

    if not path.is_file():
        raise ModelFormatError(f"{path}: missing file")
    try:
        A = sio.mmread(path)
    except Exception as exc:  # scipy raises ValueError/OSError/... on malformed files
        raise ModelFormatError(f"{path}: not a readable Matrix Market file: {exc}") from None
    A = sp.csr_matrix(A, dtype=float)
    if A.shape != shape:
        raise ModelFormatError(f"{path}: shape {A.shape}, expected {shape}")
    if not np.all(np.isfinite(A.data)):
        raise ModelFormatError(f"{path}: holds NaN or infinite values")
    A.sum_duplicates()
    A.sort_indices()
    if symmetric:
        scale = float(np.max(np.abs(A.data))) if A.nnz else 0.0
        asym = abs(A - A.T)
        if asym.nnz and float(asym.max()) > _SYM_RTOL * scale:
            raise ModelFormatError(f"{path}: matrix is not symmetric (max |A − Aᵀ| = {float(asym.max()):.3g})")
        if np.any(A.diagonal() <= 0):
            raise ModelFormatError(f"{path}: diagonal entry <= 0 at DOF {int(np.flatnonzero(A.diagonal() <= 0)[0])} (matrix not positive definite)")
    return A


def _int_array(ctx, key, v, shape_tail=(), lo=None, hi=None) -> np.ndarray:
    try:
        a = np.asarray(v)
    except Exception:
        raise ctx.error(key, "not an array") from None
    if a.size == 0:
        a = np.zeros((0,) + shape_tail, dtype=np.int64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or (a.size and not np.issubdtype(a.dtype, np.integer)):
        raise ctx.error(key, f"must be an integer array of shape (k{''.join(', ' + str(t) for t in shape_tail)}), got {a.dtype} {a.shape}")
    a = a.astype(np.int64)
    if a.size and lo is not None and a.min() < lo:
        raise ctx.error(key, f"id {int(a.min())} out of range (min {lo})")
    if a.size and hi is not None and a.max() > hi:
        raise ctx.error(key, f"id {int(a.max())} out of range (max {hi})")
    return a


def _float_value(ctx, key, v) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
        raise ctx.error(key, f"must be a finite number, got {v!r}")
    return float(v)


def load_model(directory) -> ReflectorModel:
    """Read a model directory written by `save_model` (or by hand / another FE
    code in the same format) and validate it; raises `ModelFormatError` naming
    the file and the problem (missing file, bad JSON, wrong shapes, NaN,
    non-symmetric K or M, sub-matrices not summing to K / M, ids out of range,
    inconsistent observation map)."""
    import json
    from pathlib import Path

    from plant.scenario import ScenarioError, parse_levels

    d = Path(directory)
    if not d.is_dir():
        raise ModelFormatError(f"{d}: not a directory")
    jpath = d / "model.json"
    ctx = _FormatCtx(jpath)
    if not jpath.is_file():
        raise ModelFormatError(f"{jpath}: missing file")
    try:
        doc = json.loads(jpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFormatError(f"{jpath}: not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ctx.error("(top level)", "must be a JSON object")
    required = ("format", "version", "name", "n_dof", "n_inputs", "n_obs", "n_subsystems", "nodes", "triangles",
                "element_subsystem", "dofs", "actuators", "observations", "rayleigh", "u_bounds_v", "levels")
    for key in required:
        if key not in doc:
            raise ctx.error(key, "missing key")
    if doc["format"] != FORMAT_NAME:
        raise ctx.error("format", f"expected {FORMAT_NAME!r}, got {doc['format']!r}")
    if doc["version"] != FORMAT_VERSION:
        raise ctx.error("version", f"unsupported version {doc['version']!r} (this code reads {FORMAT_VERSION})")
    sizes = {}
    for key in ("n_dof", "n_inputs", "n_obs", "n_subsystems"):
        v = doc[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ctx.error(key, f"must be a positive integer, got {v!r}")
        sizes[key] = v
    n, m, r, S = sizes["n_dof"], sizes["n_inputs"], sizes["n_obs"], sizes["n_subsystems"]
    if not isinstance(doc["name"], str):
        raise ctx.error("name", "must be a string")

    try:
        nodes = np.asarray(doc["nodes"], dtype=float)
    except (TypeError, ValueError):
        raise ctx.error("nodes", "must be a list of [x, y] numbers") from None
    if nodes.ndim != 2 or nodes.shape[1] != 2 or nodes.shape[0] < 1:
        raise ctx.error("nodes", f"must have shape (n_nodes, 2), got {nodes.shape}")
    if not np.all(np.isfinite(nodes)):
        raise ctx.error("nodes", "holds NaN or infinite coordinates")
    n_nodes = nodes.shape[0]
    tri = _int_array(ctx, "triangles", doc["triangles"], (3,), 0, n_nodes - 1)
    esub = _int_array(ctx, "element_subsystem", doc["element_subsystem"], (), -1, S)
    if esub.shape[0] != tri.shape[0]:
        raise ctx.error("element_subsystem", f"length {esub.shape[0]} != number of triangles {tri.shape[0]}")
    if np.any(esub == 0):
        raise ctx.error("element_subsystem", f"ids must be 1..{S} (or -1), got 0")

    dofs = doc["dofs"]
    if not isinstance(dofs, dict) or "node" not in dofs or "kind" not in dofs:
        raise ctx.error("dofs", "must be an object with lists 'node' and 'kind'")
    dof_nodes = _int_array(ctx, "dofs.node", dofs["node"], (), 0, n_nodes - 1)
    dof_kinds = _int_array(ctx, "dofs.kind", dofs["kind"], (), 0, 2)
    if dof_nodes.shape != (n,) or dof_kinds.shape != (n,):
        raise ctx.error("dofs", f"node and kind must have length n_dof = {n}, got {dof_nodes.shape[0]}, {dof_kinds.shape[0]}")
    if np.unique(dof_nodes * 3 + dof_kinds).size != n:
        raise ctx.error("dofs", "a (node, kind) pair appears twice")

    acts = doc["actuators"]
    if not isinstance(acts, list) or len(acts) != m or not all(isinstance(a, dict) for a in acts):
        raise ctx.error("actuators", f"must be a list of n_inputs = {m} objects")
    try:
        act_nodes_raw = [a["nodes"] for a in acts]
        act_sub_raw = [a["subsystem"] for a in acts]
    except KeyError as exc:
        raise ctx.error("actuators", f"every actuator needs key {exc}") from None
    act_nodes = _int_array(ctx, "actuators[].nodes", act_nodes_raw, (2,), 0, n_nodes - 1)
    act_sub = _int_array(ctx, "actuators[].subsystem", act_sub_raw, (), 1, S)

    obs = doc["observations"]
    if not isinstance(obs, list) or len(obs) != r or not all(isinstance(o, dict) for o in obs):
        raise ctx.error("observations", f"must be a list of n_obs = {r} objects")
    try:
        obs_nodes = _int_array(ctx, "observations[].node", [o["node"] for o in obs], (), 0, n_nodes - 1)
        obs_dofs = _int_array(ctx, "observations[].dof", [o["dof"] for o in obs], (), 0, n - 1)
        obs_sub = _int_array(ctx, "observations[].subsystem", [o["subsystem"] for o in obs], (), 1, S)
        target = np.array([_float_value(ctx, "observations[].target_m", o["target_m"]) for o in obs])
    except KeyError as exc:
        raise ctx.error("observations", f"every observation needs key {exc}") from None
    bad = (dof_nodes[obs_dofs] != obs_nodes) | (dof_kinds[obs_dofs] != W)
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0])
        raise ctx.error("observations", f"observation {k}: dof {int(obs_dofs[k])} is not the w DOF of node {int(obs_nodes[k])}")

    ray = doc["rayleigh"]
    if not isinstance(ray, dict) or "gamma" not in ray or "beta" not in ray:
        raise ctx.error("rayleigh", "must be an object with gamma and beta")
    gamma, beta = _float_value(ctx, "rayleigh.gamma", ray["gamma"]), _float_value(ctx, "rayleigh.beta", ray["beta"])
    if gamma < 0 or beta < 0:
        raise ctx.error("rayleigh", f"gamma and beta must be >= 0, got {gamma}, {beta}")
    ub = doc["u_bounds_v"]
    if not (isinstance(ub, list) and len(ub) == 2):
        raise ctx.error("u_bounds_v", f"must be [u_min, u_max], got {ub!r}")
    u_min, u_max = _float_value(ctx, "u_bounds_v", ub[0]), _float_value(ctx, "u_bounds_v", ub[1])
    if not u_max > u_min:
        raise ctx.error("u_bounds_v", f"u_max must exceed u_min, got {ub!r}")
    noise = _float_value(ctx, "noise_sigma_m", doc.get("noise_sigma_m", 1e-5))
    if noise < 0:
        raise ctx.error("noise_sigma_m", f"must be >= 0, got {noise}")
    try:
        levels = parse_levels(ctx, doc["levels"], S)
    except ScenarioError as exc:  # pragma: no cover - ctx raises ModelFormatError
        raise ModelFormatError(str(exc)) from None

    M = _read_mtx(d / "M.mtx", (n, n), symmetric=True)
    K = _read_mtx(d / "K.mtx", (n, n), symmetric=True)
    Dmat = _read_mtx(d / "D.mtx", (n, m)).toarray()
    Cobs = _read_mtx(d / "Cobs.mtx", (r, n))
    expect = sp.csr_matrix((np.ones(r), (np.arange(r), obs_dofs)), shape=(r, n))
    if (abs(Cobs - expect)).nnz and float(abs(Cobs - expect).max()) > 0:
        raise ModelFormatError(f"{d / 'Cobs.mtx'}: does not pick the w DOFs of the observation nodes listed in model.json")
    K_sub, M_sub = [], []
    for i in range(1, S + 1):
        K_sub.append(_read_mtx(d / f"K_sub{i}.mtx", (n, n), symmetric=False))
        M_sub.append(_read_mtx(d / f"M_sub{i}.mtx", (n, n), symmetric=False))
    for name, total, subs in (("K", K, K_sub), ("M", M, M_sub)):
        diff = abs(_sum_csr(subs) - total)
        scale = float(np.max(np.abs(total.data)))
        if diff.nnz and float(diff.max()) > _SYM_RTOL * scale:
            raise ModelFormatError(
                f"{d}: {name}_sub1..{name}_sub{S}.mtx do not sum to {name}.mtx (max deviation {float(diff.max()):.3g})"
            )

    return ReflectorModel(
        name=doc["name"], nodes=nodes, triangles=tri, element_subsystem=esub, dof_nodes=dof_nodes, dof_kinds=dof_kinds,
        M=M, K=K, K_sub=tuple(K_sub), M_sub=tuple(M_sub), rayleigh_gamma=gamma, rayleigh_beta=beta, D=Dmat,
        actuator_nodes=act_nodes, actuator_subsystem=act_sub, obs_nodes=obs_nodes, obs_dofs=obs_dofs,
        obs_subsystem=obs_sub, target=target, levels=levels, u_min=u_min, u_max=u_max, noise_sigma_m=noise,
    )
