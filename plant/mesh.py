"""Structured triangulation of the flat hexagonal reflector (DESIGN.md section 3).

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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_SECTORS = 6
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
    """Sector id 1..6 (= level-1 subsystem, DESIGN.md section 3) of points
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
    each of the 6 sectors divided into ``divisions``² triangles (DESIGN.md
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
    """DIC observation grid (DESIGN.md section 3): nodes of the regular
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
