"""A small synthetic ReflectorModel for the substructuring and prediction-model tests.

A hexagon meshed by a triangular lattice (``d`` divisions per sector side),
three DOFs per node (w, θx, θy), six 60° sectors around a clamped centre (the
centre node and its first ring). Each triangle contributes an anisotropic
"spring" stiffness on its edges (kron of the edge Laplacian with an SPD 3×3
block, different per sector) and a consistent mass with rotary inertia; the
result is SPD after clamping and plate-like in sparsity. Five actuators per
sector, equal-and-opposite moments at their two end nodes (one of them lies
on a sector edge), observation points = w DOFs of every other lattice node.
This file also checks the builder itself.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from plant.model import ReflectorModel

SQ3 = np.sqrt(3.0)


def _lattice(d: int):
    ij = np.array([(i, j) for i in range(-d, d + 1) for j in range(-d, d + 1)
                   if max(abs(i), abs(j), abs(i + j)) <= d])
    index = {tuple(p): k for k, p in enumerate(ij)}
    tris = []
    for (i, j) in ij:
        for tri in (((i, j), (i + 1, j), (i, j + 1)), ((i + 1, j), (i + 1, j + 1), (i, j + 1))):
            if all(t in index for t in tri):
                tris.append([index[t] for t in tri])
    return ij, np.array(tris), index


def _sector_of(xy: np.ndarray) -> np.ndarray:
    ang = np.mod(np.arctan2(xy[..., 1], xy[..., 0]) + 1e-9, 2 * np.pi)
    return np.minimum((ang // (np.pi / 3)).astype(int), 5) + 1


def synthetic_model(d: int = 8, levels=(((1, 2), (3, 4), (5, 6)), ((1, 2, 3, 4, 5, 6),)),
                    seed: int = 0) -> ReflectorModel:
    """Synthetic six-sector model; ``d`` ≥ 8 lattice divisions per sector side (n ≈ 9d²)."""
    if d < 8:
        raise ValueError("the actuator layout needs d >= 8")
    rng = np.random.default_rng(seed)
    h = 0.327 / d                                   # lattice spacing, m
    ij, tris, index = _lattice(d)
    nodes = h * np.column_stack([ij[:, 0] + 0.5 * ij[:, 1], 0.5 * SQ3 * ij[:, 1]])
    n_nodes = nodes.shape[0]
    elem_sub = _sector_of(nodes[tris].mean(axis=1))

    # element matrices (9 × 9, DOFs node-major: w, θx, θy)
    edge_lap = np.array([[2.0, -1, -1], [-1, 2, -1], [-1, -1, 2]])
    mass_pat = np.array([[2.0, 1, 1], [1, 2, 1], [1, 1, 2]]) / 12.0
    blocks = []
    for s in range(6):
        G = rng.standard_normal((3, 3))
        blocks.append(G @ G.T + np.diag([3.0, 1.0, 1.0]))
    scale = np.diag([1.0, h, h])
    area = 0.25 * SQ3 * h * h
    rho_h = 1800 * 1e-3
    Bm = np.diag([rho_h, rho_h * 1e-6 / 12 * 1e3, rho_h * 1e-6 / 12 * 1e3])
    Me = np.kron(mass_pat * area, Bm)
    dof = (3 * tris[:, :, None] + np.arange(3)[None, None, :]).reshape(len(tris), 9)
    rows = np.repeat(dof, 9, axis=1).ravel()
    cols = np.tile(dof, (1, 9)).ravel()
    Ke_all = np.stack([np.kron(edge_lap, 50.0 * scale @ blocks[s - 1] @ scale) for s in elem_sub])

    # clamp: centre node and its first ring
    clamped_nodes = np.array([index[p] for p in index if max(abs(p[0]), abs(p[1]), abs(p[0] + p[1])) <= 1])
    free_mask = np.ones(3 * n_nodes, dtype=bool)
    free_mask[(3 * clamped_nodes[:, None] + np.arange(3)).ravel()] = False
    free = np.flatnonzero(free_mask)
    n = free.size

    def assemble(vals, sel):
        A = sp.csr_matrix((vals[sel].ravel(), (rows.reshape(len(tris), 81)[sel].ravel(),
                                               cols.reshape(len(tris), 81)[sel].ravel())),
                          shape=(3 * n_nodes, 3 * n_nodes))
        return A[free, :][:, free].tocsr()

    Me_all = np.broadcast_to(Me, (len(tris), 9, 9))
    K_sub = tuple(assemble(Ke_all.reshape(len(tris), 81), elem_sub == s) for s in range(1, 7))
    M_sub = tuple(assemble(np.ascontiguousarray(Me_all).reshape(len(tris), 81), elem_sub == s)
                  for s in range(1, 7))
    K = sum(K_sub[1:], K_sub[0]).tocsr()
    M = sum(M_sub[1:], M_sub[0]).tocsr()
    dof_nodes = free // 3
    dof_kinds = free % 3
    gidx = -np.ones(3 * n_nodes, dtype=np.int64)
    gidx[free] = np.arange(n)

    # actuators: per sector (sector-local lattice steps along the bisector)
    act_nodes, act_sub = [], []
    for s in range(1, 7):
        rot = (s - 1)  # rotate lattice coordinates by (s-1)·60°: (i, j) -> (-j, i + j)

        def R(p, k=rot):
            i, j = p
            for _ in range(k):
                i, j = -j, i + j
            return (i, j)
        local = [((2, 1), (4, 1)), ((4, 2), (6, 2)), ((3, 2), (2, 3)), ((5, 1), (5, 2)), ((3, 0), (5, 0))]
        for a, b in local:
            act_nodes.append([index[R(a)], index[R(b)]])
            act_sub.append(s)
    act_nodes = np.array(act_nodes)
    m = act_nodes.shape[0]
    D = np.zeros((n, m))
    c = 0.019 * 0.005
    for j, (a, b) in enumerate(act_nodes):
        t = nodes[b] - nodes[a]
        t /= np.linalg.norm(t)
        axis = np.array([-t[1], t[0]])
        for node, sign in ((a, 1.0), (b, -1.0)):
            D[gidx[3 * node + 1], j] += sign * c * axis[0]
            D[gidx[3 * node + 2], j] += sign * c * axis[1]

    # observation points: w of every other lattice node, outside the clamp
    obs_nodes = np.array([k for k, (i, j) in enumerate(ij) if (i % 2 == 0 and j % 2 == 0)
                          and max(abs(i), abs(j), abs(i + j)) > 1])
    obs_dofs = gidx[3 * obs_nodes]
    obs_sub = _sector_of(nodes[obs_nodes])
    r2 = np.sum(nodes[obs_nodes] ** 2, axis=1)
    return ReflectorModel(
        name=f"synthetic-d{d}", nodes=nodes, triangles=tris, element_subsystem=elem_sub,
        dof_nodes=dof_nodes, dof_kinds=dof_kinds, M=M, K=K, K_sub=K_sub, M_sub=M_sub,
        rayleigh_gamma=0.5, rayleigh_beta=2e-5, D=D, actuator_nodes=act_nodes,
        actuator_subsystem=np.array(act_sub), obs_nodes=obs_nodes, obs_dofs=obs_dofs,
        obs_subsystem=obs_sub, target=r2 / 400.0, levels=levels)


def test_synthetic_model_is_consistent():
    model = synthetic_model(8)
    K, M = model.K, model.M
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()
    assert abs(sum(model.K_sub) - K).max() <= 1e-12 * abs(K).max()
    assert abs(sum(model.M_sub) - M).max() <= 1e-12 * abs(M).max()
    # SPD: symmetric LU with diagonal pivots only (P A Pᵀ = L U) has a positive diagonal
    for A in (K, M):
        lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
        np.testing.assert_array_equal(lu.perm_r, lu.perm_c)
        assert np.all(lu.U.diagonal() > 0)
    assert model.n_inputs == 30 and model.D.shape == (model.n_dof, 30)
    assert np.all(np.abs(model.D).sum(axis=0) > 0)
    assert set(np.unique(model.obs_subsystem)) == set(range(1, 7))
    # every end node of an actuator is free
    assert np.all(np.isin(model.actuator_nodes, model.dof_nodes))
