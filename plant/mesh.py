"""Structured triangulation of the flat hexagonal reflector (docs/design.md section 3).

The regular hexagon (inscribed-circle radius a, i.e. apothem a; circumradius
R = a / cos 30°) is cut into 6 triangular sectors, from the centre to each
edge. Sector k (k = 1..6, counter-clockwise) is centred on the direction
φ_k = (k − 1)·60° (the normal of its outer edge; sector 1 on +x) and spans
φ_k ± 30° (its two corners are hexagon vertices). Each sector is an
equilateral triangle of side R; with ``divisions`` = n it is split regularly
into n² equilateral triangles of side h = R / n, so the whole mesh is one
triangular lattice with 1 + 3 n (n + 1) nodes and 6 n² elements, nodes shared
across sector boundaries.

Lattice coordinates: node = p·e1 + q·e2 with e1 = h (cos −30°, sin −30°),
e2 = h (cos 30°, sin 30°), integers (p, q). Node ids are sorted by (p, q).

Units: metres. Elements are counter-clockwise.

Splitting the sectors (``subsystems_per_sector`` s = 1, 2, 4 or 8; docs/design.md
sections 3–4): level-1 substructure (subsystem) ids are (k − 1)·s + j for part
j = 1..s of sector k, so ids run counter-clockwise sector by sector.

- s = 1: the sector itself (the paper's six subsystems).
- s = 2: the sector's two 30° halves either side of its centre line, j = 1 the
  clockwise half (sector-local y' < 0), j = 2 the counter-clockwise half
  (y' > 0). The centre line cuts a strip of elements in two; of those, the
  "up" triangles go to half 1 and the "down" triangles to half 2, so both
  halves hold n²/2 elements (n even).
- s = 4: the midpoint subdivision of the sector triangle into four
  equilateral quarters of side R/2 (n even), along lattice lines: j = 1 the
  inner quarter at the hub, j = 2 the clockwise outer corner, j = 3 the middle
  (inverted) quarter, j = 4 the counter-clockwise outer corner.

`element_subsectors` assigns elements with exact integer lattice arithmetic;
`subsector_of_local_points` classifies points (e.g. nominal actuator
midpoints) by the same regions in continuous geometry and flags points on an
internal boundary; `node_subsystems` gives each node one subsystem among those
of its incident elements (used for the observation points).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_SECTORS = 6
SUBSYSTEMS_PER_SECTOR = (1, 2, 4, 8)  # supported splits of a sector into level-1 substructures
_DEG = np.pi / 180.0
# Lattice directions to the 6 hexagon vertices at −30° + 60°·k, in (p, q).
_VERTEX_DIRS = np.array([(1, 0), (0, 1), (-1, 1), (-1, 0), (0, -1), (1, -1)], dtype=np.int64)


class MeshError(ValueError):
    """Invalid mesh parameters."""


@dataclass(frozen=True, eq=False)
class HexMesh:
    """The triangulated hexagon.

    ``nodes`` (n_nodes, 2) m; ``lattice`` (n_nodes, 2) integer (p, q);
    ``triangles`` (n_elem, 3) node ids, counter-clockwise;
    ``element_sector`` (n_elem,) 1..6; ``apothem`` a [m]; ``divisions`` n;
    ``edge_length`` h = R / n [m].
    """

    nodes: np.ndarray
    lattice: np.ndarray
    triangles: np.ndarray
    element_sector: np.ndarray
    apothem: float
    divisions: int

    @property
    def circumradius(self) -> float:
        """R = a / cos 30° [m] (= side of the hexagon)."""
        return self.apothem / np.cos(30.0 * _DEG)

    @property
    def edge_length(self) -> float:
        """h = R / n [m]."""
        return self.circumradius / self.divisions

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.triangles.shape[0])

    def element_xy(self) -> np.ndarray:
        """Corner coordinates of every element, (n_elem, 3, 2) m."""
        return self.nodes[self.triangles]

    def element_centroids(self) -> np.ndarray:
        """Element centroids, (n_elem, 2) m."""
        return self.nodes[self.triangles].mean(axis=1)

    def nearest_nodes(self, xy: np.ndarray) -> np.ndarray:
        """Id of the mesh node nearest to each point ``xy`` (k, 2) m → (k,) (k-d tree)."""
        xy = np.atleast_2d(np.asarray(xy, dtype=float))
        from scipy.spatial import cKDTree

        _, idx = cKDTree(self.nodes).query(xy)
        return np.asarray(idx, dtype=np.int64)


def lattice_basis(apothem: float, divisions: int) -> np.ndarray:
    """Lattice vectors (e1, e2) as rows, (2, 2) m; |e1| = |e2| = h = R / n."""
    h = apothem / np.cos(30.0 * _DEG) / divisions
    return h * np.array([[np.cos(-30 * _DEG), np.sin(-30 * _DEG)], [np.cos(30 * _DEG), np.sin(30 * _DEG)]])


def sector_of_points(xy: np.ndarray) -> np.ndarray:
    """Sector id 1..6 (= level-1 subsystem, docs/design.md section 3) of points
    ``xy`` (k, 2) m → (k,) int.

    Sector k spans polar angles [φ_k − 30°, φ_k + 30°), φ_k = (k − 1)·60°; a point
    on the line between sectors k and k + 1 belongs to k + 1 (angles are nudged
    by 1e-9 rad counter-clockwise so round-off cannot split a boundary line);
    the centre belongs to sector 1.
    """
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    ang = np.arctan2(xy[:, 1], xy[:, 0]) + 1e-9
    sector = np.floor(np.mod(ang + 30 * _DEG, 2 * np.pi) / (60 * _DEG)).astype(np.int64) % N_SECTORS + 1
    sector[np.hypot(xy[:, 0], xy[:, 1]) < 1e-12] = 1
    return sector


def sector_rotation(sector: int) -> np.ndarray:
    """Rotation (2, 2) from sector-local to global coordinates: local x' along the
    sector's centre line φ_k = (k − 1)·60°, y' 90° counter-clockwise from it."""
    phi = (sector - 1) * 60.0 * _DEG
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


def hexagon_mesh(apothem: float, divisions: int) -> HexMesh:
    """Structured mesh of the hexagon of inscribed-circle radius ``apothem`` [m],
    each of the 6 sectors divided into ``divisions``² triangles (docs/design.md
    section 3; numbering in the module docstring). Returns a `HexMesh`.

    Vectorised: no Python loop over nodes or elements (only over the 6 sectors).
    """
    if not (isinstance(apothem, (int, float)) and np.isfinite(apothem) and apothem > 0):
        raise MeshError(f"apothem must be a positive number of metres, got {apothem!r}")
    if not (isinstance(divisions, (int, np.integer)) and not isinstance(divisions, bool) and divisions >= 1):
        raise MeshError(f"divisions per sector side must be an integer >= 1, got {divisions!r}")
    n = int(divisions)
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = (i + j) <= n
    i, j = i[keep], j[keep]  # sector-local grid, (n+1)(n+2)/2 points
    local_index = -np.ones((n + 1, n + 1), dtype=np.int64)
    local_index[i, j] = np.arange(i.size)
    # up triangles (i,j),(i+1,j),(i,j+1) for i+j <= n-1; down (i+1,j),(i+1,j+1),(i,j+1) for i+j <= n-2
    ui, uj = i[(i + j) <= n - 1], j[(i + j) <= n - 1]
    di, dj = i[(i + j) <= n - 2], j[(i + j) <= n - 2]
    local_tri = np.concatenate(
        [
            np.stack([local_index[ui, uj], local_index[ui + 1, uj], local_index[ui, uj + 1]], axis=1),
            np.stack([local_index[di + 1, dj], local_index[di + 1, dj + 1], local_index[di, dj + 1]], axis=1),
        ]
    )
    pq_all, tri_all, sec_all = [], [], []
    offset = 0
    for k in range(N_SECTORS):
        dA, dB = _VERTEX_DIRS[k], _VERTEX_DIRS[(k + 1) % N_SECTORS]
        pq_all.append(i[:, None] * dA + j[:, None] * dB)
        tri_all.append(local_tri + offset)
        sec_all.append(np.full(local_tri.shape[0], k + 1, dtype=np.int64))
        offset += i.size
    pq = np.concatenate(pq_all)
    key = (pq[:, 0] + n) * (2 * n + 1) + (pq[:, 1] + n)
    ukey, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    lattice = pq[first]
    triangles = inverse.reshape(-1)[np.concatenate(tri_all)]
    nodes = lattice.astype(float) @ lattice_basis(float(apothem), n)
    return HexMesh(
        nodes=nodes,
        lattice=lattice,
        triangles=triangles.astype(np.int64),
        element_sector=np.concatenate(sec_all),
        apothem=float(apothem),
        divisions=n,
    )


def sublattice_nodes(mesh: HexMesh, stride: int, max_radius: float) -> np.ndarray:
    """DIC observation grid (docs/design.md section 3): nodes of the regular
    sub-lattice of every ``stride``-th node along both
    lattice directions (p ≡ q ≡ 0 mod stride: a triangular grid of side
    stride·h through the centre) with r ≤ ``max_radius`` [m]: ids (k,),
    ordered by radius, then polar angle in [0, 2π)."""
    if not (isinstance(stride, (int, np.integer)) and stride >= 1):
        raise MeshError(f"sub-lattice stride must be an integer >= 1, got {stride!r}")
    p, q = mesh.lattice[:, 0], mesh.lattice[:, 1]
    r = np.hypot(mesh.nodes[:, 0], mesh.nodes[:, 1])
    ids = np.flatnonzero((p % stride == 0) & (q % stride == 0) & (r <= max_radius * (1 + 1e-9)))
    ang = np.mod(np.arctan2(mesh.nodes[ids, 1], mesh.nodes[ids, 0]) + 1e-12, 2 * np.pi)
    return ids[np.lexsort((ang, np.round(r[ids], 9)))]


# --------------------------------------------------------------------------- splitting the sectors


def _check_parts(parts) -> int:
    if isinstance(parts, bool) or not isinstance(parts, (int, np.integer)) or int(parts) not in SUBSYSTEMS_PER_SECTOR:
        raise MeshError(f"subsystems per sector must be one of {SUBSYSTEMS_PER_SECTOR}, got {parts!r}")
    return int(parts)


def to_sector_lattice(pq: np.ndarray, sector) -> np.ndarray:
    """Lattice coordinates (k, 2) rotated by −(k − 1)·60° into sector 1's frame,
    where sector k's local grid point (i, j) (node i·dA + j·dB, dA and dB the
    lattice directions to its clockwise and counter-clockwise corners) is
    (p, q) = (i, j). ``sector`` a scalar or (k,) ids 1..6. Exact integers:
    one 60° clockwise step is (p, q) → (p + q, −p)."""
    pq = np.array(pq, dtype=np.int64, copy=True).reshape(-1, 2)
    steps = np.broadcast_to(np.asarray(sector, dtype=np.int64) - 1, (pq.shape[0],)) % N_SECTORS
    for _ in range(N_SECTORS - 1):
        todo = steps > 0
        if not todo.any():
            break
        p, q = pq[todo, 0].copy(), pq[todo, 1].copy()
        pq[todo, 0], pq[todo, 1] = p + q, -p
        steps = steps - todo
    return pq


def element_subsectors(mesh: HexMesh, parts: int) -> np.ndarray:
    """Part j = 1..``parts`` of its sector for every element, (n_elem,) int
    (module docstring; docs/design.md section 4, level-1 substructures).

    Exact: with (P, Q) the sum of the element's three corners in its sector's
    local lattice coordinates (3 × the centroid; an "up" triangle (i, j),
    (i+1, j), (i, j+1) has P ≡ 1 mod 3, a "down" one P ≡ 2), halves are P > Q
    → 1, P < Q → 2, P = Q → 1 if up else 2; quarters (m = n/2) are
    P + Q < 3m → 1, P > 3m → 2, Q > 3m → 4, else 3; eighths (r = n/4) cut
    quarter q into 2q − 1 (P + Q < 3r for q = 1, < 9r otherwise) and 2q.
    ``parts`` 2 and 4 need an even number of divisions, 8 a multiple of 4
    (`MeshError` otherwise).
    """
    parts = _check_parts(parts)
    if parts == 1:
        return np.ones(mesh.n_elements, dtype=np.int64)
    n = mesh.divisions
    if n % 2:
        raise MeshError(f"{parts} subsystems per sector need an even number of divisions, got {n}")
    if parts == 8 and n % 4:
        raise MeshError(f"{parts} subsystems per sector need a number of divisions divisible by 4, got {n}")
    sec = np.repeat(mesh.element_sector, 3)
    local = to_sector_lattice(mesh.lattice[mesh.triangles.reshape(-1)], sec).reshape(-1, 3, 2).sum(axis=1)
    P, Q = local[:, 0], local[:, 1]
    if parts == 2:
        up = P % 3 == 1
        return np.where((P > Q) | ((P == Q) & up), 1, 2).astype(np.int64)
    m3 = 3 * (n // 2)
    part = np.full(P.shape, 3, dtype=np.int64)
    part[P + Q < m3] = 1
    part[P > m3] = 2
    part[Q > m3] = 4
    if parts == 8:
        ring = np.where(part == 1, 3 * (n // 4), 9 * (n // 4))   # 3 × (i + j) of the cut
        part = 2 * part - (P + Q < ring)
    return part


def element_subsystems(mesh: HexMesh, parts: int) -> np.ndarray:
    """Level-1 substructure id (k − 1)·parts + j of every element, (n_elem,) in
    1..6·parts (module docstring); ``parts`` = 1 gives ``mesh.element_sector``."""
    return (mesh.element_sector - 1) * _check_parts(parts) + element_subsectors(mesh, parts)


def subsector_of_local_points(xy: np.ndarray, apothem: float, parts: int, tol: float = 1e-6) -> np.ndarray:
    """Part 1..``parts`` of the points ``xy`` (k, 2) [m] given in sector-local
    coordinates (x' along the sector's centre line, y' 90° counter-clockwise)
    of a sector of a hexagon with inscribed radius ``apothem`` [m], by the
    regions of the module docstring in continuous geometry. Returns (k,) int:
    the part, 0 for a point within ``tol`` (relative to the sector size) of an
    internal boundary between two parts, −1 for a point outside the closed
    sector triangle.

    Barycentric coordinates: λ_A + λ_B = x'/a toward the clockwise and
    counter-clockwise corners, λ_B − λ_A = 2 y'/R (R = a / cos 30°). Halves:
    sign of y'. Quarters: λ_A + λ_B < ½ inner, λ_A > ½ clockwise corner,
    λ_B > ½ counter-clockwise corner, else middle. Eighths: quarter q's
    piece 2q − 1 below the cut x'/a = ¼ (q = 1) or ¾ (q = 2, 3, 4), 2q above it.
    """
    parts = _check_parts(parts)
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    R = apothem / np.cos(30.0 * _DEG)
    s, d = xy[:, 0] / apothem, 2.0 * xy[:, 1] / R
    lam_a, lam_b = 0.5 * (s - d), 0.5 * (s + d)
    outside = (lam_a < -tol) | (lam_b < -tol) | (s > 1 + tol)
    if parts == 1:
        part = np.ones(xy.shape[0], dtype=np.int64)
    elif parts == 2:
        part = np.where(xy[:, 1] < 0, 1, 2).astype(np.int64)
        part[np.abs(d) <= tol] = 0
    else:
        part = np.full(xy.shape[0], 3, dtype=np.int64)
        part[s < 0.5] = 1
        part[lam_a > 0.5] = 2
        part[lam_b > 0.5] = 4
        on = (np.abs(s - 0.5) <= tol) | (np.abs(lam_a - 0.5) <= tol) | (np.abs(lam_b - 0.5) <= tol)
        if parts == 8:
            cut = np.where(part == 1, 0.25, 0.75)
            on |= np.abs(s - cut) <= tol
            part = 2 * part - (s < cut)
        part[on] = 0
    part[outside] = -1
    return part


def node_subsystems(mesh: HexMesh, element_subsystem: np.ndarray, node_ids: np.ndarray, parts: int) -> np.ndarray:
    """One level-1 subsystem per node (k,) for the nodes ``node_ids`` (k,):
    its sector by `sector_of_points` (a node on the line between sectors k and
    k + 1 belongs to k + 1), then, among the incident elements of that sector,
    the subsystem holding most of them, ties to the highest id (a node on the
    line between two parts goes to the counter-clockwise half, or to the
    middle or the counter-clockwise corner quarter; this spreads the
    observation points more evenly than the lowest id). The node is thus
    always a node of its subsystem's elements; with ``parts`` = 1 the
    result is `sector_of_points`. ``element_subsystem`` (n_elem,) from
    `element_subsystems`. A node with no incident element in its sector (only
    the centre can be one) raises `MeshError`.
    """
    parts = _check_parts(parts)
    node_ids = np.asarray(node_ids, dtype=np.int64).reshape(-1)
    sector = sector_of_points(mesh.nodes[node_ids])
    if parts == 1:
        return sector
    n_sub = N_SECTORS * parts
    import scipy.sparse as sp

    n_el = mesh.n_elements
    inc = sp.csr_matrix((np.ones(3 * n_el), (mesh.triangles.reshape(-1), np.repeat(element_subsystem - 1, 3))),
                        shape=(mesh.n_nodes, n_sub)).toarray()[node_ids]  # (k, n_sub) incident-element counts
    own_sector = (np.arange(n_sub)[None, :] // parts) == (sector[:, None] - 1)
    counts = np.where(own_sector, inc, 0)
    if np.any(counts.max(axis=1) == 0):
        bad = int(node_ids[np.flatnonzero(counts.max(axis=1) == 0)[0]])
        raise MeshError(f"node {bad} has no element in its sector")
    return (n_sub - np.argmax(counts[:, ::-1], axis=1)).astype(np.int64)  # reversed argmax: highest id on ties
