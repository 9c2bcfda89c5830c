"""Tests of controllers/substructuring.py: Schur complement (eqs. 20–22), the
decomposition tree, the multilevel solve (eqs. 24–26) against a direct sparse
solve, and the physics-guided Guyan reduction against the direct one."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from controllers.substructuring import (
    DecompositionTree,
    MultilevelCondensation,
    SubstructuringError,
    TreeError,
    condense_load,
    guyan_reduce_direct,
    guyan_reduce_multilevel,
    multilevel_solve,
    recover_interior,
    schur_complement,
)
from test_substructuring_synthetic import synthetic_model

# Newmark constants of the paper's α = 1/4, δ = 1/2 at Δt = 2 ms (docs/design.md section 3)
_DT, _ALPHA, _DELTA = 2e-3, 0.25, 0.5
C0, C1 = 1 / (_ALPHA * _DT ** 2), _DELTA / (_ALPHA * _DT)


def _kbar_subs(model):
    """K̄_sub = K_sub + c0 M_sub + c1 C_sub with C_sub = γ M_sub + β K_sub."""
    g, b = model.rayleigh_gamma, model.rayleigh_beta
    return [(Ks + C0 * Ms + C1 * (g * Ms + b * Ks)).tocsr() for Ks, Ms in zip(model.K_sub, model.M_sub)]


def _rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.fixture(scope="module")
def model():
    return synthetic_model(8)


@pytest.fixture(scope="module")
def tree3(model):
    return DecompositionTree.from_model(model)


# -- one subsystem ----------------------------------------------------------

def test_schur_complement_two_springs_by_hand():
    # chain: ground -k- x0 -k- x1 ; condensing x0 leaves a series spring k/2 at x1
    k = 3.0
    K = sp.csr_matrix(np.array([[2 * k, -k], [-k, k]]))
    K_star, f = schur_complement(K, [1], [0])
    np.testing.assert_allclose(K_star, [[k / 2]], rtol=1e-15)
    np.testing.assert_allclose(f.X, [[-0.5]], rtol=1e-15)
    # load P on x0 only: F* = 0 − (−k)(2k)⁻¹ P = P/2 at x1
    F = np.array([4.0, 0.0])
    np.testing.assert_allclose(condense_load(K, F, [1], [0], f), [2.0], rtol=1e-15)
    x1 = np.linalg.solve(K_star, condense_load(K, F, [1], [0]))
    np.testing.assert_allclose(x1, np.linalg.solve(K.toarray(), F)[1:], rtol=1e-14)
    np.testing.assert_allclose(recover_interior(K, F, x1, [1], [0]), np.linalg.solve(K.toarray(), F)[:1], rtol=1e-14)


def test_condensation_reproduces_direct_solve(model):
    rng = np.random.default_rng(1)
    K = model.K
    n = K.shape[0]
    b = np.sort(rng.choice(n, 40, replace=False))
    s = np.setdiff1d(np.arange(n), b)
    K_star, f = schur_complement(K, b, s)
    Kd = K.toarray()
    ref = Kd[np.ix_(b, b)] - Kd[np.ix_(b, s)] @ np.linalg.solve(Kd[np.ix_(s, s)], Kd[np.ix_(s, b)])
    np.testing.assert_allclose(K_star, ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    F = rng.standard_normal((n, 2))
    x = spla.spsolve(K.tocsc(), F)
    xb = np.linalg.solve(K_star, condense_load(K, F, b, s, f))
    np.testing.assert_allclose(xb, x[b], rtol=0, atol=1e-10 * np.abs(x).max())
    np.testing.assert_allclose(recover_interior(K, F, xb, b, s, f), x[s], rtol=0, atol=1e-10 * np.abs(x).max())


def test_schur_validation_errors(model):
    K = model.K
    n = K.shape[0]
    with pytest.raises(SubstructuringError, match="partition"):
        schur_complement(K, [0, 1], np.arange(1, n))
    with pytest.raises(SubstructuringError, match="partition"):
        schur_complement(K, [0], np.arange(2, n))
    with pytest.raises(SubstructuringError, match="outside"):
        schur_complement(K, [n], np.arange(n))
    with pytest.raises(SubstructuringError, match="not symmetric"):
        schur_complement(sp.csr_matrix(np.array([[2.0, 1.0], [0.0, 2.0]])), [0], [1])
    with pytest.raises(SubstructuringError, match="singular|positive definite"):
        schur_complement(sp.csr_matrix(np.array([[1.0, -1.0, 0], [-1.0, 1.0, 0], [0, 0, 1.0]])), [2], [0, 1])
    with pytest.raises(SubstructuringError, match="shape"):
        condense_load(K, np.ones(n + 1), [0], np.arange(1, n))


# -- the tree ---------------------------------------------------------------

def test_tree_from_model(model, tree3):
    assert tree3.n_substructures == 6 and tree3.n_levels == 3 and tree3.n_dof == model.n_dof
    assert tree3.groups(1) == ((1,), (2,), (3,), (4,), (5,), (6,))
    assert tree3.groups(2) == ((1, 2), (3, 4), (5, 6))
    assert tree3.groups("top") == ((1, 2, 3, 4, 5, 6),)
    assert tree3.region(4, 1) == (4,)
    assert tree3.region(4, 2) == (3, 4)
    assert tree3.region(4, "top") == (1, 2, 3, 4, 5, 6) == tree3.region(4, "3")
    # sectors touch their two neighbours only (the clamped hub separates the others)
    assert [tree3.neighbors(i) for i in range(1, 7)] == [(2, 6), (1, 3), (2, 4), (3, 5), (4, 6), (1, 5)]
    for s in range(1, 7):
        Ks = model.K_sub[s - 1].tocoo()
        np.testing.assert_array_equal(tree3.dofs(s), np.unique(Ks.row[Ks.data != 0]))
    # shared DOFs: exactly those of more than one sector
    count = sum(np.isin(np.arange(model.n_dof), tree3.dofs(s)).astype(int) for s in range(1, 7))
    np.testing.assert_array_equal(tree3.shared_dofs, np.flatnonzero(count > 1))


def test_tree_default_top_level(model):
    tree = DecompositionTree.from_matrices(model.K_sub)
    assert tree.n_levels == 2 and tree.groups(2) == ((1, 2, 3, 4, 5, 6),)
    # a given last level of several groups gets the whole structure appended
    tree = DecompositionTree.from_matrices(model.K_sub, (((1, 2, 3), (4, 5, 6)),))
    assert tree.n_levels == 3 and tree.groups("top") == ((1, 2, 3, 4, 5, 6),)


@pytest.mark.parametrize("levels, message", [
    ((((1, 2), (3, 4), (5,)),), "does not cover"),
    ((((1, 2), (2, 3), (4, 5, 6)),), "more than one group"),
    ((((1, 2), (3, 4), (5, 7)),), "outside 1..6"),
    ((((1, 2), (3, 4), (5, 6)), ((1,), (2, 3, 4, 5, 6))), "splits"),
    ((((1, 2), (3, 4), (5, 6), ()),), "empty"),
    (((),), "no groups"),
])
def test_tree_validation_errors(model, levels, message):
    with pytest.raises(TreeError, match=message):
        DecompositionTree.from_matrices(model.K_sub, levels)


def test_tree_dof_and_id_errors(model, tree3):
    with pytest.raises(TreeError, match="touched by no substructure"):
        DecompositionTree([np.arange(5), np.arange(7, 10)])
    with pytest.raises(TreeError, match="touches no DOF"):
        DecompositionTree([np.arange(5), []])
    with pytest.raises(TreeError, match="1..6"):
        tree3.region(7, 1)
    with pytest.raises(TreeError, match="level"):
        tree3.groups(4)
    with pytest.raises(TreeError, match="level"):
        tree3.groups("bottom")
    with pytest.raises(TreeError, match="shape"):
        DecompositionTree.from_matrices([model.K_sub[0], model.K_sub[1][:10, :10]])


# -- multilevel solve ---------------------------------------------------------

@pytest.mark.parametrize("levels", [
    (),                                                      # 2 levels: sectors, top
    (((1, 2), (3, 4), (5, 6)), ((1, 2, 3, 4, 5, 6),)),       # 3 levels: sectors, pairs, top
    (((1, 2), (3,), (4,), (5, 6)), ((1, 2, 3), (4, 5, 6)), ((1, 2, 3, 4, 5, 6),)),  # 4, with pass-through
])
def test_multilevel_solve_equals_spsolve(model, levels):
    Kb = _kbar_subs(model)
    tree = DecompositionTree.from_matrices(Kb, levels)
    assert tree.n_levels == 1 + max(1, len(levels))
    rng = np.random.default_rng(2)
    F = rng.standard_normal((model.n_dof, 3))
    K = sum(Kb[1:], Kb[0]).tocsc()
    x_ref = spla.spsolve(K, F)
    x = multilevel_solve(Kb, F, tree)
    np.testing.assert_allclose(x, x_ref, rtol=1e-10, atol=1e-10 * np.abs(x_ref).max())
    x1 = multilevel_solve(Kb, F[:, 0], tree)
    assert x1.shape == (model.n_dof,)
    np.testing.assert_allclose(x1, x_ref[:, 0], rtol=1e-10, atol=1e-10 * np.abs(x_ref).max())


def test_multilevel_solve_static_stiffness_and_subset(model, tree3):
    rng = np.random.default_rng(3)
    F = rng.standard_normal(model.n_dof)
    x_ref = spla.spsolve(model.K.tocsc(), F)
    np.testing.assert_allclose(multilevel_solve(model.K_sub, F, tree3), x_ref, rtol=1e-10,
                               atol=1e-10 * np.abs(x_ref).max())
    # members (3, 4) only: the subset's own elements, its interface to the rest free
    cond = MultilevelCondensation(model.K_sub, tree3, members=(3, 4))
    d = cond.dofs
    Ksub = (model.K_sub[2] + model.K_sub[3])[d][:, d].tocsc()
    x = cond.solve(F)
    np.testing.assert_allclose(x[d], spla.spsolve(Ksub, F[d]), rtol=1e-10, atol=1e-10 * np.abs(x).max())
    assert np.all(x[np.setdiff1d(np.arange(model.n_dof), d)] == 0)


def test_multilevel_rejects_bad_input(model, tree3):
    with pytest.raises(SubstructuringError, match="substructure matrices"):
        multilevel_solve(model.K_sub[:5], np.zeros(model.n_dof), tree3)
    with pytest.raises(SubstructuringError, match="shape"):
        multilevel_solve(model.K_sub, np.zeros(model.n_dof + 1), tree3)
    with pytest.raises(SubstructuringError, match="non-finite"):
        multilevel_solve(model.K_sub, np.full(model.n_dof, np.nan), tree3)
    bad = list(model.K_sub)
    bad[0] = (bad[0] + sp.csr_matrix(([1.0], ([0], [1])), shape=bad[0].shape)).tocsr()
    with pytest.raises(SubstructuringError, match="not symmetric"):
        multilevel_solve(bad, np.zeros(model.n_dof), tree3)


# -- Guyan reduction ----------------------------------------------------------

def _retained(model, rng, k=25):
    act = np.flatnonzero(np.abs(model.D).sum(axis=1))
    pick = rng.choice(model.n_dof, k, replace=False)
    return rng.permutation(np.unique(np.r_[model.obs_dofs[::3], act[:12], pick]))   # unsorted on purpose


def test_guyan_direct_is_the_schur_complement(model):
    rng = np.random.default_rng(4)
    r = _retained(model, rng)
    K_r, M_r, T = guyan_reduce_direct(model.K, model.M, r)
    np.testing.assert_array_equal(T[r], np.eye(r.size))
    Kd, Md = model.K.toarray(), model.M.toarray()
    np.testing.assert_allclose(K_r, T.T @ Kd @ T, rtol=0, atol=1e-9 * np.abs(K_r).max())
    np.testing.assert_allclose(M_r, T.T @ Md @ T, rtol=0, atol=1e-12 * np.abs(M_r).max())
    # condensed DOFs carry no residual force under T: (K T)[s] = 0
    s = np.setdiff1d(np.arange(model.n_dof), r)
    assert np.abs((model.K @ T)[s]).max() <= 1e-9 * np.abs(K_r).max()


@pytest.mark.parametrize("levels", [(), (((1, 2), (3, 4), (5, 6)), ((1, 2, 3, 4, 5, 6),))])
def test_guyan_multilevel_equals_direct(model, levels):
    tree = DecompositionTree.from_matrices(model.K_sub, levels)
    rng = np.random.default_rng(5)
    r = _retained(model, rng)
    K_r, M_r, T = guyan_reduce_direct(model.K, model.M, r)
    red = guyan_reduce_multilevel(model.K_sub, model.M_sub, r, tree)
    np.testing.assert_array_equal(red.keep, r)
    assert _rel(red.K, K_r) <= 1e-9 and _rel(red.M, M_r) <= 1e-9
    F = rng.standard_normal((model.n_dof, 4))
    assert _rel(red.reduce_load(F), T.T @ F) <= 1e-9
    xr = rng.standard_normal(r.size)
    assert _rel(red.expand(xr), T @ xr) <= 1e-9
    # statics through the reduction: x = T K_r⁻¹ TᵀF + (load on condensed DOFs), eq. 26
    x = red.expand(np.linalg.solve(red.K, red.reduce_load(F)), F)
    x_ref = spla.spsolve(model.K.tocsc(), F)
    assert _rel(x, x_ref) <= 1e-9


def test_guyan_multilevel_subset_and_shared_level1(model, tree3):
    rng = np.random.default_rng(6)
    members = (1, 2)
    cond_dofs = np.union1d(tree3.dofs(1), tree3.dofs(2))
    inside = model.obs_dofs[np.isin(model.obs_dofs, cond_dofs)]
    r = np.sort(rng.choice(inside, 12, replace=False))
    Ks = (model.K_sub[0] + model.K_sub[1])[cond_dofs][:, cond_dofs]
    Ms = (model.M_sub[0] + model.M_sub[1])[cond_dofs][:, cond_dofs]
    K_r, M_r, _ = guyan_reduce_direct(Ks, Ms, np.searchsorted(cond_dofs, r))
    cache: dict = {}
    extra = model.obs_dofs
    red = guyan_reduce_multilevel(model.K_sub, model.M_sub, r, tree3, members=members,
                                  level1_extra=extra, level1_cache=cache)
    assert _rel(red.K, K_r) <= 1e-9 and _rel(red.M, M_r) <= 1e-9
    assert len(cache) == 2
    # a second reduction keeping fewer of the level-1 extra DOFs reuses the level-1 nodes
    red2 = guyan_reduce_multilevel(model.K_sub, model.M_sub, r[:5], tree3, members=members,
                                   level1_extra=extra, level1_cache=cache)
    assert len(cache) == 2 and red2.levels[0][0] is red.levels[0][0]
    K_r2, M_r2, _ = guyan_reduce_direct(Ks, Ms, np.searchsorted(cond_dofs, r[:5]))
    assert _rel(red2.K, K_r2) <= 1e-9 and _rel(red2.M, M_r2) <= 1e-9


def test_guyan_multilevel_rejects_kept_dofs_outside_members(model, tree3):
    outside = np.setdiff1d(tree3.dofs(4), np.union1d(tree3.dofs(1), tree3.dofs(2)))[:3]
    with pytest.raises(SubstructuringError, match="outside substructures"):
        guyan_reduce_multilevel(model.K_sub, model.M_sub, outside, tree3, members=(1, 2))
    with pytest.raises(SubstructuringError, match="repeated"):
        guyan_reduce_multilevel(model.K_sub, model.M_sub, [3, 3], tree3)


# -- the paper's model (plant.model.build_model) -------------------------------

@pytest.fixture(scope="module")
def paper_model():
    scenario = pytest.importorskip("plant.scenario")
    plant_model = pytest.importorskip("plant.model")
    if not hasattr(plant_model, "build_model"):
        pytest.skip("plant.model.build_model not available yet")
    return plant_model.build_model(scenario.load_scenario("paper"))


def test_paper_model_multilevel_solve(paper_model):
    tree = DecompositionTree.from_model(paper_model)
    assert tree.n_levels == 3 and tree.n_substructures == 6
    assert [tree.neighbors(i) for i in range(1, 7)] == [(2, 6), (1, 3), (2, 4), (3, 5), (4, 6), (1, 5)]
    Kb = _kbar_subs(paper_model)
    F = paper_model.D @ np.linspace(0.0, 150.0, paper_model.n_inputs)
    x_ref = spla.spsolve(sum(Kb[1:], Kb[0]).tocsc(), F)
    x = multilevel_solve(Kb, F, tree)
    np.testing.assert_allclose(x, x_ref, rtol=1e-10, atol=1e-10 * np.abs(x_ref).max())


def test_paper_model_guyan_multilevel_equals_direct(paper_model):
    tree = DecompositionTree.from_model(paper_model)
    act = np.flatnonzero(np.abs(paper_model.D).sum(axis=1))
    r = np.unique(np.r_[paper_model.obs_dofs[::3], act])
    K_r, M_r, T = guyan_reduce_direct(paper_model.K, paper_model.M, r)
    red = guyan_reduce_multilevel(paper_model.K_sub, paper_model.M_sub, r, tree)
    assert _rel(red.K, K_r) <= 1e-9 and _rel(red.M, M_r) <= 1e-9
    assert _rel(red.reduce_load(paper_model.D), T.T @ paper_model.D) <= 1e-9
