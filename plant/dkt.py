"""Discrete Kirchhoff Triangle (DKT) plate bending element (Batoz, Bathe & Ho
1980), its lumped mass, uniform pressure load and sparse global assembly
(docs/design.md section 3).  Every function is vectorised over elements.

Degrees of freedom, three per node, in this order:

    (w, θx, θy),   θx = ∂w/∂y,   θy = −∂w/∂x

w [m] is the transverse (+z) deflection; θx, θy [rad] are right-handed
rotations of the normal about the +x and +y axes (z up).  The work-conjugate
nodal loads are (Fz [N], Mx [N·m], My [N·m]): a moment vector along +x
lifts the +y side of the node, a moment vector along +y lowers the +x side.
Global DOF of node a, component c (0 = w, 1 = θx, 2 = θy) is 3a + c.

Element geometry: ``xy`` (n_elem, 3, 2) corner coordinates in m, corners
listed counter-clockwise.  Degenerate (zero-area) or clockwise triangles are
rejected with :class:`ElementGeometryError`; nothing is reoriented silently
(:func:`orient_counterclockwise` fixes a connectivity array explicitly).

Constitutive law: moments (Mx, My, Mxy) = D (κx, κy, 2κxy) with the full
anisotropic bending stiffness D (3, 3) N·m from :mod:`plant.laminate`
(D16, D26 ≠ 0 allowed), κx = −∂²w/∂x², κy = −∂²w/∂y², 2κxy = −2∂²w/∂x∂y.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

# Gauss rule on the reference triangle (ξ, η), exact for quadratics; the DKT
# curvature matrix is linear, so Bᵀ D B (quadratic) is integrated exactly.
_GAUSS_XI = np.array([1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0])
_GAUSS_ETA = np.array([1.0 / 6.0, 1.0 / 6.0, 2.0 / 3.0])
_GAUSS_W = np.array([1.0, 1.0, 1.0]) / 6.0  # weights sum to the reference area ½

# Relative area below which a triangle counts as degenerate: |2A| <= tol·l²max.
_DEGENERATE_RTOL = 1e-12


class ElementGeometryError(ValueError):
    """Element coordinates or connectivity are malformed, degenerate or clockwise."""


def _check_xy(xy) -> np.ndarray:
    xy = np.asarray(xy, dtype=float)
    if xy.ndim != 3 or xy.shape[1:] != (3, 2):
        raise ElementGeometryError(f"xy must have shape (n_elem, 3, 2), got {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ElementGeometryError("xy must be finite")
    return xy


def _check_D(D) -> np.ndarray:
    D = np.asarray(D, dtype=float)
    if D.shape != (3, 3):
        raise ValueError(f"bending stiffness D must have shape (3, 3), got {D.shape}")
    if not np.all(np.isfinite(D)):
        raise ValueError("bending stiffness D must be finite")
    if not np.allclose(D, D.T, rtol=1e-12, atol=1e-12 * np.abs(D).max()):
        raise ValueError("bending stiffness D must be symmetric")
    return D


def signed_areas(xy) -> np.ndarray:
    """Signed areas of triangles, positive for counter-clockwise corners.

    docs/design.md section 3.  xy (n_elem, 3, 2) m -> (n_elem,) m².
    """
    xy = _check_xy(xy)
    x21 = xy[:, 1, 0] - xy[:, 0, 0]
    y21 = xy[:, 1, 1] - xy[:, 0, 1]
    x31 = xy[:, 2, 0] - xy[:, 0, 0]
    y31 = xy[:, 2, 1] - xy[:, 0, 1]
    return 0.5 * (x21 * y31 - x31 * y21)


def element_areas(xy) -> np.ndarray:
    """Areas of counter-clockwise, non-degenerate triangles (docs/design.md section 3).

    xy (n_elem, 3, 2) m -> (n_elem,) m².  Raises ElementGeometryError naming
    the first offending elements if any triangle is degenerate or clockwise.
    """
    xy = _check_xy(xy)
    area = signed_areas(xy)
    edges = xy[:, [1, 2, 0], :] - xy[:, [0, 1, 2], :]
    lmax2 = np.max(np.sum(edges**2, axis=2), axis=1)
    degenerate = np.abs(2.0 * area) <= _DEGENERATE_RTOL * lmax2
    if np.any(degenerate):
        bad = np.flatnonzero(degenerate)
        raise ElementGeometryError(
            f"{bad.size} degenerate (zero-area) triangle(s), e.g. element(s) {bad[:5].tolist()}"
        )
    if np.any(area < 0.0):
        bad = np.flatnonzero(area < 0.0)
        raise ElementGeometryError(
            f"{bad.size} clockwise triangle(s), e.g. element(s) {bad[:5].tolist()}; "
            "list corners counter-clockwise (see orient_counterclockwise)"
        )
    return area


def element_coordinates(nodes, triangles) -> np.ndarray:
    """Gather corner coordinates: nodes (n_nodes, 2) m, triangles (n_elem, 3)
    node ids -> xy (n_elem, 3, 2) m (docs/design.md section 3)."""
    nodes = np.asarray(nodes, dtype=float)
    if nodes.ndim != 2 or nodes.shape[1] != 2:
        raise ElementGeometryError(f"nodes must have shape (n_nodes, 2), got {nodes.shape}")
    tri = _check_triangles(triangles, nodes.shape[0])
    return nodes[tri]


def orient_counterclockwise(nodes, triangles) -> np.ndarray:
    """Return a copy of ``triangles`` (n_elem, 3) with every clockwise element's
    last two corners swapped, so that all signed areas are positive.
    nodes (n_nodes, 2) m.  Degenerate elements stay degenerate (and are
    rejected later by :func:`element_areas`)."""
    tri = np.array(triangles, dtype=np.int64, copy=True)
    area = signed_areas(element_coordinates(nodes, tri))
    cw = area < 0.0
    tri[cw, 1], tri[cw, 2] = tri[cw, 2].copy(), tri[cw, 1].copy()
    return tri


def _check_triangles(triangles, n_nodes: int) -> np.ndarray:
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ElementGeometryError(f"triangles must have shape (n_elem, 3), got {tri.shape}")
    if tri.size and not np.issubdtype(tri.dtype, np.integer):
        if not np.all(np.equal(np.mod(tri, 1), 0)):
            raise ElementGeometryError("triangles must hold integer node ids")
    tri = tri.astype(np.int64)
    if tri.size and (tri.min() < 0 or tri.max() >= n_nodes):
        raise ElementGeometryError(
            f"triangle node ids must lie in [0, {n_nodes - 1}], got range [{tri.min()}, {tri.max()}]"
        )
    if tri.size and np.any(
        (tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])
    ):
        raise ElementGeometryError("a triangle repeats a node id")
    return tri


def _dkt_side_coefficients(xy: np.ndarray):
    """Batoz's side coefficients a, b, c, d, e for sides k = 4, 5, 6 (= 23, 31, 12).

    x_ij = x_i − x_j, l² = x_ij² + y_ij²:
    a = −x_ij/l², b = ¾ x_ij y_ij/l², c = (¼ x_ij² − ½ y_ij²)/l²,
    d = −y_ij/l², e = (¼ y_ij² − ½ x_ij²)/l².  Each (n_elem, 3), columns k = 4, 5, 6.
    """
    i = np.array([1, 2, 0])  # sides 23, 31, 12 (0-based corners)
    j = np.array([2, 0, 1])
    xij = xy[:, i, 0] - xy[:, j, 0]
    yij = xy[:, i, 1] - xy[:, j, 1]
    l2 = xij**2 + yij**2
    a = -xij / l2
    b = 0.75 * xij * yij / l2
    c = (0.25 * xij**2 - 0.5 * yij**2) / l2
    d = -yij / l2
    e = (0.25 * yij**2 - 0.5 * xij**2) / l2
    return a, b, c, d, e


def _shape_derivatives(xi: float, eta: float):
    """Derivatives of the six quadratic shape functions N1..N6 on the reference
    triangle (corners (0,0), (1,0), (0,1); N4, N5, N6 at mid-sides 23, 31, 12).
    Returns (dN/dξ, dN/dη), each (6,)."""
    L1 = 1.0 - xi - eta
    dxi = np.array(
        [-(4.0 * L1 - 1.0), 4.0 * xi - 1.0, 0.0, 4.0 * eta, -4.0 * eta, 4.0 * (L1 - xi)]
    )
    deta = np.array(
        [-(4.0 * L1 - 1.0), 0.0, 4.0 * eta - 1.0, 4.0 * xi, 4.0 * (L1 - eta), -4.0 * xi]
    )
    return dxi, deta


def _H_from_N(N: np.ndarray, a, b, c, d, e):
    """Batoz (1980) rotation interpolation β_x = H_xᵀ U, β_y = H_yᵀ U.

    N (..., 6) values (or derivatives) of N1..N6 broadcast against the side
    coefficients (n_elem, 3) -> Hx, Hy (n_elem, 9) for the element DOFs
    U = (w1, θx1, θy1, w2, θx2, θy2, w3, θx3, θy3).  β_x = −∂w/∂x = θy and
    β_y = −∂w/∂y = −θx at the corners (Kirchhoff constraint).
    """
    n_e = a.shape[0]
    N1, N2, N3, N4, N5, N6 = (np.broadcast_to(N[k], (n_e,)) for k in range(6))
    a4, a5, a6 = a[:, 0], a[:, 1], a[:, 2]
    b4, b5, b6 = b[:, 0], b[:, 1], b[:, 2]
    c4, c5, c6 = c[:, 0], c[:, 1], c[:, 2]
    d4, d5, d6 = d[:, 0], d[:, 1], d[:, 2]
    e4, e5, e6 = e[:, 0], e[:, 1], e[:, 2]
    Hx = np.empty((n_e, 9))
    Hy = np.empty((n_e, 9))
    Hx[:, 0] = 1.5 * (a6 * N6 - a5 * N5)
    Hx[:, 1] = b5 * N5 + b6 * N6
    Hx[:, 2] = N1 - c5 * N5 - c6 * N6
    Hx[:, 3] = 1.5 * (a4 * N4 - a6 * N6)
    Hx[:, 4] = b6 * N6 + b4 * N4
    Hx[:, 5] = N2 - c6 * N6 - c4 * N4
    Hx[:, 6] = 1.5 * (a5 * N5 - a4 * N4)
    Hx[:, 7] = b4 * N4 + b5 * N5
    Hx[:, 8] = N3 - c4 * N4 - c5 * N5
    Hy[:, 0] = 1.5 * (d6 * N6 - d5 * N5)
    Hy[:, 1] = -N1 + e5 * N5 + e6 * N6
    Hy[:, 2] = -Hx[:, 1]
    Hy[:, 3] = 1.5 * (d4 * N4 - d6 * N6)
    Hy[:, 4] = -N2 + e6 * N6 + e4 * N4
    Hy[:, 5] = -Hx[:, 4]
    Hy[:, 6] = 1.5 * (d5 * N5 - d4 * N4)
    Hy[:, 7] = -N3 + e4 * N4 + e5 * N5
    Hy[:, 8] = -Hx[:, 7]
    return Hx, Hy


def dkt_curvature_matrix(xy, xi: float, eta: float) -> np.ndarray:
    """DKT curvature–displacement matrix B at reference point (ξ, η).

    Batoz et al. (1980), docs/design.md section 3: κ = (∂βx/∂x, ∂βy/∂y,
    ∂βx/∂y + ∂βy/∂x) = B U, which equals (−w,xx, −w,yy, −2w,xy) for Kirchhoff
    fields.  x = x1 + x21 ξ + x31 η, so ∂/∂x = (y31 ∂ξ − y21 ∂η)/2A and
    ∂/∂y = (−x31 ∂ξ + x21 ∂η)/2A.

    xy (n_elem, 3, 2) m, counter-clockwise -> B (n_elem, 3, 9), 1/m per DOF.
    """
    xy = _check_xy(xy)
    area = element_areas(xy)
    return _curvature_matrix(xy, area, _dkt_side_coefficients(xy), xi, eta)


def _curvature_matrix(xy, area, coeffs, xi, eta) -> np.ndarray:
    dxi, deta = _shape_derivatives(xi, eta)
    Hx_xi, Hy_xi = _H_from_N(dxi, *coeffs)
    Hx_eta, Hy_eta = _H_from_N(deta, *coeffs)
    x21 = (xy[:, 1, 0] - xy[:, 0, 0])[:, None]
    y21 = (xy[:, 1, 1] - xy[:, 0, 1])[:, None]
    x31 = (xy[:, 2, 0] - xy[:, 0, 0])[:, None]
    y31 = (xy[:, 2, 1] - xy[:, 0, 1])[:, None]
    inv2A = (0.5 / area)[:, None]
    dHx_dx = inv2A * (y31 * Hx_xi - y21 * Hx_eta)
    dHx_dy = inv2A * (-x31 * Hx_xi + x21 * Hx_eta)
    dHy_dx = inv2A * (y31 * Hy_xi - y21 * Hy_eta)
    dHy_dy = inv2A * (-x31 * Hy_xi + x21 * Hy_eta)
    return np.stack([dHx_dx, dHy_dy, dHx_dy + dHy_dx], axis=1)


def dkt_stiffness(xy, D) -> np.ndarray:
    """DKT element stiffness matrices Ke = ∫ Bᵀ D B dA (Batoz et al. 1980).

    docs/design.md section 3.  3-point Gauss rule (exact: B is linear in ξ, η).
    xy (n_elem, 3, 2) m, corners counter-clockwise; D (3, 3) N·m, full
    anisotropic bending stiffness.  Returns Ke (n_elem, 9, 9) in N·m per
    (DOF unit)², DOF order (w1, θx1, θy1, w2, …, θy3) with θx = ∂w/∂y,
    θy = −∂w/∂x.  Each Ke is symmetric positive semi-definite with exactly the
    three rigid-body null modes (w = const and the two rotations).
    """
    xy = _check_xy(xy)
    D = _check_D(D)
    area = element_areas(xy)
    coeffs = _dkt_side_coefficients(xy)
    Ke = np.zeros((xy.shape[0], 9, 9))
    for xi, eta, wgt in zip(_GAUSS_XI, _GAUSS_ETA, _GAUSS_W):
        B = _curvature_matrix(xy, area, coeffs, xi, eta)  # (e, 3, 9)
        DB = np.einsum("ij,ejk->eik", D, B)
        Ke += (2.0 * wgt) * area[:, None, None] * np.einsum("eji,ejk->eik", B, DB)
    return 0.5 * (Ke + Ke.transpose(0, 2, 1))


def plate_mass(xy, rho_h: float, rho_I: float) -> np.ndarray:
    """Lumped (diagonal) plate element mass with rotary inertia.

    docs/design.md section 3: translational mass ρh·A/3 on each w DOF and rotary
    inertia ρI·A/3 on each θx and θy DOF, with ρh = ρ h [kg/m²] and
    ρI = ρ h³/12 [kg].  xy (n_elem, 3, 2) m, counter-clockwise.
    Returns Me (n_elem, 9, 9): kg on w, kg·m² on rotations.
    """
    xy = _check_xy(xy)
    for name, value in (("rho_h", rho_h), ("rho_I", rho_I)):
        if not np.isfinite(value) or value < 0.0:
            raise ValueError(f"{name} must be a non-negative finite density, got {value!r}")
    if rho_h <= 0.0:
        raise ValueError(f"rho_h must be positive (kg/m²), got {rho_h!r}")
    area = element_areas(xy)
    diag = np.tile(np.array([rho_h, rho_I, rho_I]), 3)  # (9,)
    Me = np.zeros((xy.shape[0], 9, 9))
    idx = np.arange(9)
    Me[:, idx, idx] = (area[:, None] / 3.0) * diag[None, :]
    return Me


def element_dofs(triangles) -> np.ndarray:
    """Global DOF numbers of each element, (n_elem, 9): 3·node + component
    for the corners in order, components (w, θx, θy) (docs/design.md section 3)."""
    tri = np.asarray(triangles, dtype=np.int64)
    return (3 * tri[:, :, None] + np.arange(3)[None, None, :]).reshape(tri.shape[0], 9)


def assemble(element_matrices, triangles, n_nodes: int) -> sp.csr_matrix:
    """Assemble element matrices into a global sparse matrix with one COO build.

    docs/design.md section 3.  element_matrices (n_elem, 9, 9), triangles
    (n_elem, 3) node ids in [0, n_nodes); global DOF of node a, component c
    is 3a + c.  Returns (3 n_nodes, 3 n_nodes) CSR with duplicates summed.
    """
    Ae = np.asarray(element_matrices, dtype=float)
    n_nodes = int(n_nodes)
    if n_nodes <= 0:
        raise ValueError(f"n_nodes must be positive, got {n_nodes}")
    tri = _check_triangles(triangles, n_nodes)
    if Ae.ndim != 3 or Ae.shape[1:] != (9, 9) or Ae.shape[0] != tri.shape[0]:
        raise ValueError(
            f"element_matrices must have shape ({tri.shape[0]}, 9, 9) to match triangles, got {Ae.shape}"
        )
    dofs = element_dofs(tri)
    rows = np.broadcast_to(dofs[:, :, None], Ae.shape).ravel()
    cols = np.broadcast_to(dofs[:, None, :], Ae.shape).ravel()
    n = 3 * n_nodes
    return sp.coo_matrix((Ae.ravel(), (rows, cols)), shape=(n, n)).tocsr()


def uniform_pressure_load(xy, triangles, n_nodes: int, pressure) -> np.ndarray:
    """Global load vector of a transverse pressure, lumped q·A/3 on each
    corner's w DOF (the rotation entries are zero).

    docs/design.md section 3.  ``xy`` is either the element coordinates
    (n_elem, 3, 2) m or the node coordinates (n_nodes, 2) m; triangles
    (n_elem, 3) node ids; pressure q [Pa = N/m², +z] scalar or (n_elem,) per
    element.  Returns F (3 n_nodes,) N; F.sum() = Σ q_e A_e.
    """
    n_nodes = int(n_nodes)
    if n_nodes <= 0:
        raise ValueError(f"n_nodes must be positive, got {n_nodes}")
    tri = _check_triangles(triangles, n_nodes)
    xy = np.asarray(xy, dtype=float)
    if xy.ndim == 2:
        if xy.shape != (n_nodes, 2):
            raise ElementGeometryError(
                f"node coordinates must have shape ({n_nodes}, 2), got {xy.shape}"
            )
        xy = xy[tri]
    elif xy.shape != (tri.shape[0], 3, 2):
        raise ElementGeometryError(
            f"xy must be (n_elem, 3, 2) = ({tri.shape[0]}, 3, 2) or (n_nodes, 2), got {xy.shape}"
        )
    area = element_areas(xy)
    q = np.broadcast_to(np.asarray(pressure, dtype=float), area.shape)
    if not np.all(np.isfinite(q)):
        raise ValueError("pressure must be finite")
    F = np.zeros(3 * n_nodes)
    np.add.at(F, 3 * tri.ravel(), np.repeat(q * area / 3.0, 3))
    return F
