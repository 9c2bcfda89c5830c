"""Tests of plant/mesh.py: the structured hexagon triangulation."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from plant.dkt import signed_areas
from plant.mesh import (
    MeshError, N_SECTORS, hexagon_mesh, lattice_basis, sector_of_points, sector_rotation, sublattice_nodes,
)

A = 0.327  # apothem of the paper's hexagon [m]


@pytest.mark.parametrize("n", [1, 2, 5, 16])
def test_counts_area_orientation(n):
    mesh = hexagon_mesh(A, n)
    assert mesh.n_nodes == 1 + 3 * n * (n + 1)
    assert mesh.n_elements == 6 * n * n
    area = signed_areas(mesh.element_xy())
    assert np.all(area > 0)  # counter-clockwise
    np.testing.assert_allclose(area.sum(), 2 * np.sqrt(3) * A**2, rtol=1e-12)  # hexagon area
    np.testing.assert_allclose(area, np.sqrt(3) / 4 * mesh.edge_length**2, rtol=1e-10)  # equilateral
    for s in range(1, N_SECTORS + 1):
        assert np.sum(mesh.element_sector == s) == n * n


def test_nodes_unique_inside_and_connected():
    mesh = hexagon_mesh(A, 8)
    h = mesh.edge_length
    d, _ = cKDTree(mesh.nodes).query(mesh.nodes, k=2)
    np.testing.assert_allclose(d[:, 1].min(), h, rtol=1e-10)  # no duplicate nodes
    for k in range(6):  # inside every edge's half plane: x·n_k <= a
        nk = np.array([np.cos(k * np.pi / 3), np.sin(k * np.pi / 3)])
        assert np.all(mesh.nodes @ nk <= A * (1 + 1e-12))
    used = np.unique(mesh.triangles)
    assert used.size == mesh.n_nodes
    edges = mesh.nodes[mesh.triangles[:, [1, 2, 0]]] - mesh.nodes[mesh.triangles]
    np.testing.assert_allclose(np.linalg.norm(edges, axis=2), h, rtol=1e-10)


def test_sixfold_symmetry_and_sectors():
    mesh = hexagon_mesh(A, 6)
    rot = sector_rotation(2)  # 60°
    d, _ = cKDTree(mesh.nodes).query(mesh.nodes @ rot.T)
    assert d.max() < 1e-12
    c = mesh.element_centroids()
    assert np.array_equal(sector_of_points(c), mesh.element_sector)
    # sector 1 is centred on +x, sectors counter-clockwise
    ang = np.deg2rad(np.arange(6) * 60.0 + 10.0)
    np.testing.assert_array_equal(sector_of_points(np.stack([np.cos(ang), np.sin(ang)], 1)), [1, 2, 3, 4, 5, 6])
    # a point on the boundary line between sectors k and k+1 belongs to k+1; the centre to 1
    b = np.array([[np.cos(np.pi / 6), np.sin(np.pi / 6)], [0.0, 0.0]])
    np.testing.assert_array_equal(sector_of_points(b), [2, 1])


def test_lattice_coordinates_reproduce_nodes():
    mesh = hexagon_mesh(A, 5)
    np.testing.assert_allclose(mesh.lattice @ lattice_basis(A, 5), mesh.nodes, atol=1e-15)
    p, q = mesh.lattice.T
    assert np.max(np.maximum(np.maximum(np.abs(p), np.abs(q)), np.abs(p + q))) == 5


def test_sublattice_nodes():
    mesh = hexagon_mesh(A, 16)
    ids = sublattice_nodes(mesh, 2, A)
    r = np.hypot(*mesh.nodes[ids].T)
    assert ids.size == 169 and np.all(r <= A * (1 + 1e-9))
    assert np.all(np.diff(np.round(r, 9)) >= 0)  # ordered by radius
    d, _ = cKDTree(mesh.nodes[ids]).query(mesh.nodes[ids], k=2)
    np.testing.assert_allclose(d[:, 1], 2 * mesh.edge_length, rtol=1e-10)  # regular grid of side 2h
    # the same physical grid on a 3× finer mesh
    fine = hexagon_mesh(A, 48)
    np.testing.assert_allclose(fine.nodes[sublattice_nodes(fine, 6, A)], mesh.nodes[ids], atol=1e-12)


def test_fine_mesh_size():
    mesh = hexagon_mesh(A, 40)
    assert 3 * mesh.n_nodes - 3 * 19 >= 10_000  # DOFs after a generous clamp


@pytest.mark.parametrize("args", [(0.0, 4), (-1.0, 4), (A, 0), (A, 2.5), (A, True)])
def test_bad_parameters(args):
    with pytest.raises(MeshError):
        hexagon_mesh(*args)
