"""DKT plate element (plant/dkt.py): rigid-body modes, patch test, analytic
plate deflections (Timoshenko & Woinowsky-Krieger), convergence rate, mass,
load and assembly.  Mesh generators are local to this file."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import Delaunay

from plant.dkt import (
    ElementGeometryError,
    assemble,
    dkt_curvature_matrix,
    dkt_stiffness,
    element_areas,
    element_dofs,
    orient_counterclockwise,
    plate_mass,
    uniform_pressure_load,
)
from plant.laminate import (
    isotropic_bending_stiffness,
    laminate_bending_stiffness,
    rotated_ply_stiffness,
)

NU = 0.3
D_ISO = isotropic_bending_stiffness(1.0, NU, (12.0 * (1.0 - NU**2)) ** (1.0 / 3.0))  # D = 1 N·m
D_LAM = laminate_bending_stiffness([0, 45, -45, 90, 90, -45, 45, 0], 0.125e-3, 263e9, 11e9, 5.28e9, 0.3)

# Reference centre deflections w0 = coeff · q a⁴ / D for a square plate of side a.
# Clamped: 0.00126532 (Taylor & Govindjee 2004, high-precision series; Timoshenko
# tabulates 0.00126).  Simply supported: Navier series, computed below.
CLAMPED_SQUARE = 0.00126532


def navier_ss_square_centre(n_terms: int = 401) -> float:
    """Navier series for the centre of a simply supported square plate under
    uniform load: w0 D/(q a⁴) = 16/π⁶ Σ_{m,n odd} (−1)^((m+n)/2 − 1) / (mn (m²+n²)²)."""
    m = np.arange(1, n_terms + 1, 2, dtype=float)
    M, N = np.meshgrid(m, m)
    sign = (-1.0) ** ((M + N) / 2.0 - 1.0)
    return float(16.0 / np.pi**6 * np.sum(sign / (M * N * (M**2 + N**2) ** 2)))


# ---------------------------------------------------------------- meshes


def square_mesh(n: int, a: float = 1.0):
    """Square [0, a]² with n × n cells, each split into two right triangles with
    alternating diagonals (a symmetric pattern).  Returns nodes (N, 2), tris (E, 3)."""
    g = np.linspace(0.0, a, n + 1)
    X, Y = np.meshgrid(g, g)
    nodes = np.column_stack([X.ravel(), Y.ravel()])
    j, i = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    p = (j * (n + 1) + i).ravel()
    q, r = p + 1, p + n + 1
    s = r + 1
    even = ((i + j) % 2 == 0).ravel()
    t1 = np.where(even[:, None], np.column_stack([p, q, s]), np.column_stack([p, q, r]))
    t2 = np.where(even[:, None], np.column_stack([p, s, r]), np.column_stack([q, s, r]))
    return nodes, np.vstack([t1, t2])


def disk_mesh(n_rings: int, radius: float = 1.0):
    """Disk of the given radius: centre node plus rings of 6k nodes, Delaunay
    triangulated and oriented counter-clockwise.  Returns nodes, tris, boundary mask."""
    pts = [np.zeros((1, 2))]
    for k in range(1, n_rings + 1):
        phi = 2.0 * np.pi * np.arange(6 * k) / (6 * k)
        pts.append(radius * k / n_rings * np.column_stack([np.cos(phi), np.sin(phi)]))
    nodes = np.vstack(pts)
    tris = orient_counterclockwise(nodes, Delaunay(nodes).simplices)
    boundary = np.zeros(len(nodes), bool)
    boundary[-6 * n_rings :] = True
    return nodes, tris, boundary


def irregular_patch(seed: int = 3):
    """Unit square with boundary nodes and randomly placed interior nodes
    (Delaunay, counter-clockwise).  Returns nodes, tris, boundary mask."""
    rng = np.random.default_rng(seed)
    s = np.array([0.0, 0.31, 0.55, 0.8, 1.0])
    edge = np.vstack(
        [
            np.column_stack([s, np.zeros_like(s)]),
            np.column_stack([np.ones_like(s[1:]), s[1:]]),
            np.column_stack([s[:-1][::-1], np.ones_like(s[:-1])]),
            np.column_stack([np.zeros_like(s[1:-1]), s[1:-1][::-1]]),
        ]
    )
    interior = 0.15 + 0.7 * rng.random((7, 2))
    nodes = np.vstack([edge, interior])
    tris = orient_counterclockwise(nodes, Delaunay(nodes).simplices)
    boundary = np.zeros(len(nodes), bool)
    boundary[: len(edge)] = True
    return nodes, tris, boundary


def solve_plate(nodes, tris, D, fixed_dofs, q=1.0):
    """Static solve K u = F with the given DOFs fixed to zero; returns u (3N,)."""
    n = len(nodes)
    xy = nodes[tris]
    K = assemble(dkt_stiffness(xy, D), tris, n)
    F = uniform_pressure_load(xy, tris, n, q)
    free = np.setdiff1d(np.arange(3 * n), fixed_dofs)
    u = np.zeros(3 * n)
    u[free] = spla.spsolve(K[free][:, free].tocsc(), F[free])
    return u


def square_centre_deflection(n: int, support: str) -> float:
    """Centre w · D / (q a⁴) of the unit square, D = 1, q = 1."""
    nodes, tris = square_mesh(n)
    x, y = nodes[:, 0], nodes[:, 1]
    on_x_edge = np.isclose(y, 0.0) | np.isclose(y, 1.0)  # edges parallel to x
    on_y_edge = np.isclose(x, 0.0) | np.isclose(x, 1.0)  # edges parallel to y
    on = on_x_edge | on_y_edge
    fixed = [3 * np.flatnonzero(on)]
    if support == "clamped":
        fixed += [3 * np.flatnonzero(on) + 1, 3 * np.flatnonzero(on) + 2]
    else:  # hard simple support: w = 0 and the tangential rotation = 0
        fixed += [3 * np.flatnonzero(on_x_edge) + 2, 3 * np.flatnonzero(on_y_edge) + 1]
    u = solve_plate(nodes, tris, D_ISO, np.unique(np.concatenate(fixed)))
    centre = int(np.argmin(np.sum((nodes - 0.5) ** 2, axis=1)))
    np.testing.assert_allclose(nodes[centre], [0.5, 0.5], atol=1e-14)
    return float(u[3 * centre])


def quadratic_field(nodes, a, b, c):
    """Nodal DOFs (3N,) of w = a x² + b xy + c y², θx = ∂w/∂y, θy = −∂w/∂x."""
    x, y = nodes[:, 0], nodes[:, 1]
    w = a * x**2 + b * x * y + c * y**2
    return np.column_stack([w, b * x + 2 * c * y, -(2 * a * x + b * y)]).ravel()


# ---------------------------------------------------------------- element


def well_shaped_triangles(n: int, seed: int = 0) -> np.ndarray:
    """n random, well-shaped, counter-clockwise triangles of size ~1 m: a
    perturbed reference triangle, randomly rotated and shifted.  (n, 3, 2)."""
    rng = np.random.default_rng(seed)
    ref = np.array([[0.0, 0.0], [1.0, 0.0], [0.4, 0.8]])
    xy = ref + 0.2 * (rng.random((n, 3, 2)) - 0.5)
    phi = 2 * np.pi * rng.random(n)
    R = np.stack([np.stack([np.cos(phi), -np.sin(phi)], -1), np.stack([np.sin(phi), np.cos(phi)], -1)], -2)
    return np.einsum("eij,ekj->eki", R, xy) + rng.normal(size=(n, 1, 2))


def test_rigid_body_modes_exactly_three_and_spsd():
    xy = np.concatenate([np.array([[[0.0, 0.0], [1.0, 0.2], [0.3, 0.9]]]), well_shaped_triangles(6)])
    for D in (D_ISO, D_LAM):
        Ke = dkt_stiffness(xy, D)
        np.testing.assert_allclose(Ke, Ke.transpose(0, 2, 1), rtol=0, atol=1e-13 * np.abs(Ke).max())
        for e in range(xy.shape[0]):
            lam = np.linalg.eigvalsh(Ke[e])
            scale = lam.max()
            assert np.sum(np.abs(lam) < 1e-10 * scale) == 3, lam / scale
            assert lam.min() > -1e-10 * scale
            assert np.sort(lam)[3] > 1e-6 * scale  # a clear gap above the null space
            X, Y = xy[e, :, 0], xy[e, :, 1]
            one, zero = np.ones(3), np.zeros(3)
            modes = [
                np.column_stack([one, zero, zero]),  # translation
                np.column_stack([Y, one, zero]),  # rotation about x: w = y, θx = 1
                np.column_stack([X, zero, -one]),  # rotation about y: w = x, θy = −1
            ]
            for mode in modes:
                np.testing.assert_allclose(Ke[e] @ mode.ravel(), 0.0, atol=1e-11 * scale)


def test_corner_permutation_gives_the_same_element():
    xy = np.array([[[0.0, 0.0], [1.0, 0.2], [0.3, 0.9]]])
    K0 = dkt_stiffness(xy, D_LAM)[0]
    perm = [1, 2, 0]
    K1 = dkt_stiffness(xy[:, perm], D_LAM)[0]
    dof = np.concatenate([3 * p + np.arange(3) for p in perm])
    np.testing.assert_allclose(K1, K0[np.ix_(dof, dof)], rtol=1e-12, atol=1e-12 * np.abs(K0).max())


def test_rotating_element_and_laminate_together_is_invariant():
    """Anisotropic D (D16, D26 ≠ 0): an element and its laminate rotated together
    by φ are the same physical element, so Ke = Tᵀ Ke' T, with T rotating each
    node's (θx, θy) by φ (they form a vector) and leaving w alone.  The rotated
    laminate's stiffness in the x axes is Q̄(D, +φ) (plant.laminate convention:
    material axis 1 at +φ)."""
    xy = well_shaped_triangles(4, seed=5)
    phi = 37.0
    c, s = np.cos(np.deg2rad(phi)), np.sin(np.deg2rad(phi))
    R = np.array([[c, -s], [s, c]])
    K = dkt_stiffness(xy, D_LAM)
    T = np.zeros((9, 9))
    for a in range(3):
        T[3 * a, 3 * a] = 1.0
        T[3 * a + 1 : 3 * a + 3, 3 * a + 1 : 3 * a + 3] = R
    K_rot = dkt_stiffness(xy @ R.T, rotated_ply_stiffness(D_LAM, phi))
    np.testing.assert_allclose(
        np.einsum("ji,ejk,kl->eil", T, K_rot, T), K, rtol=1e-10, atol=1e-10 * np.abs(K).max()
    )
    # Rotating the mesh alone is a different plate: the anisotropy is felt.
    K_mesh_only = dkt_stiffness(xy @ R.T, D_LAM)
    assert not np.allclose(np.einsum("ji,ejk,kl->eil", T, K_mesh_only, T), K, rtol=1e-3)


def test_constant_curvature_is_exact_per_element():
    rng = np.random.default_rng(1)
    nodes, tris, _ = irregular_patch()
    xy = nodes[tris]
    a, b, c = 0.7, -0.4, 1.3
    u = quadratic_field(nodes, a, b, c)
    ue = u[element_dofs(tris)]  # (E, 9)
    kappa = np.array([-2 * a, -2 * c, -2 * b])
    for xi, eta in rng.random((4, 2)) * 0.5:
        B = dkt_curvature_matrix(xy, xi, eta)
        np.testing.assert_allclose(np.einsum("eij,ej->ei", B, ue), np.tile(kappa, (len(tris), 1)), rtol=1e-11, atol=1e-11)
    # exact strain energy, element by element: ½ uᵀ Ke u = ½ A κᵀ D κ
    Ke = dkt_stiffness(xy, D_LAM)
    energy = 0.5 * np.einsum("ei,eij,ej->e", ue, Ke, ue)
    np.testing.assert_allclose(energy, 0.5 * element_areas(xy) * (kappa @ D_LAM @ kappa), rtol=1e-11)


@pytest.mark.parametrize("D", [D_ISO, D_LAM], ids=["isotropic", "laminate"])
def test_patch_test_irregular_mesh(D):
    """Boundary DOFs prescribed from w = ax² + bxy + cy²: the interior solution
    is exact and the exact field has no out-of-balance interior forces."""
    nodes, tris, boundary = irregular_patch()
    n = len(nodes)
    K = assemble(dkt_stiffness(nodes[tris], D), tris, n).toarray()
    u_exact = quadratic_field(nodes, 0.7, -0.4, 1.3)
    bdofs = (3 * np.flatnonzero(boundary)[:, None] + np.arange(3)).ravel()
    idofs = np.setdiff1d(np.arange(3 * n), bdofs)
    residual = K[idofs] @ u_exact
    np.testing.assert_allclose(residual, 0.0, atol=1e-11 * np.abs(K).max())
    u_i = np.linalg.solve(K[np.ix_(idofs, idofs)], -K[np.ix_(idofs, bdofs)] @ u_exact[bdofs])
    np.testing.assert_allclose(u_i, u_exact[idofs], rtol=0, atol=1e-11)
    kappa = np.array([-1.4, -2.6, 0.8])
    area = element_areas(nodes[tris]).sum()
    assert area == pytest.approx(1.0, rel=1e-13)
    np.testing.assert_allclose(0.5 * u_exact @ K @ u_exact, 0.5 * area * kappa @ D @ kappa, rtol=1e-11)


# ---------------------------------------------------------------- plates


def test_clamped_square_plate_centre_deflection():
    w = square_centre_deflection(32, "clamped")
    assert w == pytest.approx(CLAMPED_SQUARE, rel=3e-3)
    assert w == pytest.approx(0.00126, rel=1e-2)  # Timoshenko's table value


def test_simply_supported_square_plate_centre_deflection():
    exact = navier_ss_square_centre()
    assert exact == pytest.approx(0.00406235, rel=1e-5)
    w = square_centre_deflection(32, "simple")
    assert w == pytest.approx(exact, rel=2e-3)
    assert w == pytest.approx(0.00406, rel=1e-2)


@pytest.mark.parametrize("support", ["clamped", "simple"])
def test_centre_deflection_converges_like_h_squared(support):
    """DKT is a non-conforming element whose curvatures are only linear: the
    energy error is O(h) in the energy norm and the deflection converges as
    O(h²) (Batoz et al. 1980).  Measured on these meshes: 1.92–1.99."""
    exact = CLAMPED_SQUARE if support == "clamped" else navier_ss_square_centre()
    ns = np.array([8, 16, 32, 64])
    err = np.array([abs(square_centre_deflection(n, support) - exact) for n in ns])
    assert np.all(np.diff(err) < 0.0), err
    rate = np.polyfit(np.log(1.0 / ns), np.log(err), 1)[0]  # err ≈ C h^rate
    assert 1.7 < rate < 2.3, (rate, err)
    # The clamped reference's 6 digits (±5e-9) are far below the finest error (≈ 6e-7).


def test_clamped_circular_plate_centre_deflection():
    radius, q = 0.5, 2.0
    nodes, tris, boundary = disk_mesh(16, radius)
    bn = np.flatnonzero(boundary)
    fixed = np.concatenate([3 * bn, 3 * bn + 1, 3 * bn + 2])
    u = solve_plate(nodes, tris, D_ISO, fixed, q=q)
    exact = q * radius**4 / (64.0 * D_ISO[0, 0])
    assert u[0] == pytest.approx(exact, rel=1e-2)
    # The deflected shape w(r) = w0 (1 − r²/a²)² also holds off the centre.
    r = np.hypot(nodes[:, 0], nodes[:, 1])
    np.testing.assert_allclose(u[0::3], exact * (1 - (r / radius) ** 2) ** 2, atol=1e-2 * exact)


def test_anisotropic_clamped_disk_rotation_invariance():
    """Paper laminate on a clamped disk the size of the reflector's inscribed
    circle: rotating mesh and laminate together leaves the solution unchanged
    (the full anisotropic D, D16 and D26 included, is handled consistently)."""
    nodes, tris, boundary = disk_mesh(8, 0.327)
    bn = np.flatnonzero(boundary)
    fixed = np.concatenate([3 * bn, 3 * bn + 1, 3 * bn + 2])
    w0 = solve_plate(nodes, tris, D_LAM, fixed)[0]
    phi = 23.0
    c, s = np.cos(np.deg2rad(phi)), np.sin(np.deg2rad(phi))
    nodes_rot = nodes @ np.array([[c, -s], [s, c]]).T
    w0_rot = solve_plate(nodes_rot, tris, rotated_ply_stiffness(D_LAM, phi), fixed)[0]
    assert w0_rot == pytest.approx(w0, rel=1e-10)
    assert w0 > 0.0


# ---------------------------------------------------------------- mass, load, assembly


def test_total_mass_and_rotary_inertia():
    nodes, tris = square_mesh(6, a=0.8)
    n = len(nodes)
    rho, h = 1800.0, 1e-3
    rho_h, rho_I = rho * h, rho * h**3 / 12.0
    Me = plate_mass(nodes[tris], rho_h, rho_I)
    assert np.count_nonzero(Me - np.einsum("eii->ei", Me)[:, :, None] * np.eye(9)) == 0
    M = assemble(Me, tris, n)
    area = 0.8**2
    for comp, density in ((0, rho_h), (1, rho_I), (2, rho_I)):
        r = np.zeros(3 * n)
        r[comp::3] = 1.0
        assert r @ (M @ r) == pytest.approx(density * area, rel=1e-13)


def test_uniform_pressure_load_totals_and_node_form():
    nodes, tris, _ = irregular_patch()
    n = len(nodes)
    q = 3.5
    F = uniform_pressure_load(nodes[tris], tris, n, q)
    assert F.shape == (3 * n,)
    assert F[0::3].sum() == pytest.approx(q * 1.0, rel=1e-13)
    np.testing.assert_array_equal(F[1::3], 0.0)
    np.testing.assert_array_equal(F[2::3], 0.0)
    np.testing.assert_allclose(uniform_pressure_load(nodes, tris, n, q), F, rtol=1e-15)
    q_e = np.linspace(1.0, 2.0, len(tris))
    F_e = uniform_pressure_load(nodes, tris, n, q_e)
    assert F_e.sum() == pytest.approx(np.sum(q_e * element_areas(nodes[tris])), rel=1e-13)


def test_assemble_matches_element_loop():
    nodes, tris, _ = irregular_patch()
    n = len(nodes)
    Ke = dkt_stiffness(nodes[tris], D_LAM)
    K = assemble(Ke, tris, n)
    assert isinstance(K, sp.csr_matrix) and K.shape == (3 * n, 3 * n)
    K_loop = np.zeros((3 * n, 3 * n))
    for e, t in enumerate(tris):
        dof = np.concatenate([3 * a + np.arange(3) for a in t])
        K_loop[np.ix_(dof, dof)] += Ke[e]
    np.testing.assert_allclose(K.toarray(), K_loop, rtol=1e-14, atol=1e-14 * np.abs(K_loop).max())
    # The free patch keeps exactly three rigid-body modes after assembly.
    lam = np.linalg.eigvalsh(K_loop)
    assert np.sum(np.abs(lam) < 1e-10 * lam.max()) == 3


def test_geometry_errors():
    good = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    with pytest.raises(ElementGeometryError, match="clockwise"):
        dkt_stiffness(good[:, [0, 2, 1]], D_ISO)
    with pytest.raises(ElementGeometryError, match="degenerate"):
        dkt_stiffness(np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]]), D_ISO)
    with pytest.raises(ValueError, match="shape"):
        dkt_stiffness(good[0], D_ISO)
    with pytest.raises(ValueError, match="symmetric"):
        dkt_stiffness(good, np.triu(np.ones((3, 3))))
    with pytest.raises(ValueError, match="node ids"):
        assemble(np.zeros((1, 9, 9)), np.array([[0, 1, 5]]), 3)
    with pytest.raises(ValueError, match="shape"):
        assemble(np.zeros((2, 9, 9)), np.array([[0, 1, 2]]), 3)
    assert issubclass(ElementGeometryError, ValueError)


def test_orient_counterclockwise_fixes_clockwise_connectivity():
    nodes, tris = square_mesh(3)
    flipped = tris.copy()
    flipped[::2] = flipped[::2][:, [0, 2, 1]]
    with pytest.raises(ElementGeometryError, match="clockwise"):
        element_areas(nodes[flipped])
    fixed = orient_counterclockwise(nodes, flipped)
    np.testing.assert_allclose(element_areas(nodes[fixed]), element_areas(nodes[tris]), rtol=1e-15)
    np.testing.assert_array_equal(np.sort(fixed, axis=1), np.sort(tris, axis=1))
