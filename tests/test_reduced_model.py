"""Tests of controllers/reduced_model.py: the agents' prediction models
(docs/design.md section 4) — static exactness of the condensed models, equality
with the direct Guyan reduction and with the centralized model, interaction
and exterior modes, and validation."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from controllers.reduced_model import (
    PredictionModelCache,
    ReducedModelError,
    build_centralized_model,
    build_prediction_model,
    build_prediction_models,
)
from controllers.substructuring import DecompositionTree, guyan_reduce_direct
from test_substructuring_synthetic import synthetic_model


@pytest.fixture(scope="module")
def model():
    return synthetic_model(8)


@pytest.fixture(scope="module")
def tree(model):
    return DecompositionTree.from_model(model)


@pytest.fixture(scope="module")
def cache(model, tree):
    return PredictionModelCache(model, tree)


@pytest.fixture(scope="module")
def full_static(model):
    """(n, m) full static response K⁻¹D per volt [m/V]."""
    return spla.splu(model.K.tocsc()).solve(model.D)


def _own(model, i):
    return np.flatnonzero(model.actuator_subsystem == i)


def _rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.mark.parametrize("level", [1, 2, "top"])
@pytest.mark.parametrize("interaction", ["all", "neighbors", "none"])
def test_condensed_model_is_statically_exact(model, tree, cache, full_static, level, interaction):
    for i in (1, 4):
        red = build_prediction_model(model, tree, i, level, "condensed", interaction, cache=cache)
        ref = full_static[model.obs_dofs[red.obs_rows]][:, red.input_ids]
        np.testing.assert_allclose(red.static_response(), ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
        # the observation points are those of the region, the own inputs those of agent i
        R = tree.region(i, level)
        np.testing.assert_array_equal(red.obs_rows, np.flatnonzero(np.isin(model.obs_subsystem, R)))
        np.testing.assert_array_equal(red.retained[red.obs_local], model.obs_dofs[red.obs_rows])
        np.testing.assert_array_equal(red.own_input_ids, _own(model, i))
        np.testing.assert_array_equal(red.target, model.target[red.obs_rows])
        assert red.level == tree.resolve_level(level) and red.agent_id == i


def test_condensed_model_equals_direct_guyan(model, tree, cache):
    red = build_prediction_model(model, tree, 2, 2, "condensed", "neighbors", cache=cache)
    K_r, M_r, T = guyan_reduce_direct(model.K, model.M, red.retained)
    assert _rel(red.K, K_r) <= 1e-9 and _rel(red.M, M_r) <= 1e-9
    assert _rel(red.D, T.T @ model.D[:, red.input_ids]) <= 1e-9
    np.testing.assert_allclose(red.C, model.rayleigh_gamma * red.M + model.rayleigh_beta * red.K, rtol=1e-15)
    # retained = region's observation DOFs + every free DOF of the predicted actuators' end nodes
    act_nodes = model.actuator_nodes[red.input_ids].ravel()
    expect = np.union1d(model.obs_dofs[red.obs_rows], np.flatnonzero(np.isin(model.dof_nodes, act_nodes)))
    np.testing.assert_array_equal(red.retained, expect)


def test_top_level_models_equal_the_centralized_one(model, tree, cache):
    central = build_centralized_model(model, tree)            # its own cache: built independently
    assert central.own_inputs.size == model.n_inputs and central.predicted_agents == (1,)
    assert np.all(central.obs_subsystem == 1) and central.n_obs == model.n_obs
    models = build_prediction_models(model, tree, cache=cache)
    for i, red in models.items():
        np.testing.assert_array_equal(red.retained, central.retained)
        np.testing.assert_array_equal(red.input_ids, central.input_ids)
        np.testing.assert_array_equal(red.obs_rows, central.obs_rows)
        np.testing.assert_array_equal(red.obs_local, central.obs_local)
        for name in ("K", "M", "C", "D"):
            a, b = getattr(red, name), getattr(central, name)
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max(), err_msg=name)
        np.testing.assert_array_equal(red.input_ids[red.own_inputs], _own(model, i))
        assert red.predicted_agents == (1, 2, 3, 4, 5, 6)
    # with one cache, the agents share a single reduction
    assert models[1].K is models[6].K


def test_interaction_modes_retain_fewer_inputs(model, tree, cache):
    for i in (1, 4, 6):
        a, nb, no = (build_prediction_model(model, tree, i, interaction=mode, cache=cache)
                     for mode in ("all", "neighbors", "none"))
        assert a.n_inputs == 30 and nb.n_inputs == 15 and no.n_inputs == 5
        assert nb.predicted_agents == tuple(sorted((i,) + tree.neighbors(i)))
        assert no.predicted_agents == (i,)
        np.testing.assert_array_equal(no.input_ids, _own(model, i))
        assert set(no.input_ids) < set(nb.input_ids) < set(a.input_ids)
        assert no.n_retained < nb.n_retained < a.n_retained
        np.testing.assert_array_equal(no.own_inputs, np.arange(5))


def test_exterior_free_level1_holds_only_its_own_elements(model, tree, cache, full_static):
    i = 1
    free = build_prediction_model(model, tree, i, 1, "free", "all", cache=cache)
    dofs = tree.dofs(i)
    # only the actuators whose end nodes (and load) lie in sector 1: its five, plus the
    # sector-2 actuator lying on the 1|2 edge; all others are dropped
    in_R = [j for j in range(model.n_inputs)
            if np.isin(np.flatnonzero(np.isin(model.dof_nodes, model.actuator_nodes[j])), dofs).all()]
    np.testing.assert_array_equal(free.input_ids, in_R)
    assert free.predicted_agents == (1, 2) and free.n_inputs == 6
    np.testing.assert_array_equal(free.own_input_ids, _own(model, i))
    # it equals the direct condensation of sector 1's own matrices, its interface free
    loc = np.searchsorted(dofs, free.retained)
    K_r, M_r, T = guyan_reduce_direct(model.K_sub[0][dofs][:, dofs], model.M_sub[0][dofs][:, dofs], loc)
    assert _rel(free.K, K_r) <= 1e-9 and _rel(free.M, M_r) <= 1e-9
    assert _rel(free.D, T.T @ model.D[dofs][:, free.input_ids]) <= 1e-9
    # missing the neighbours' stiffness, it is more compliant: for each own actuator the
    # work dᵀK⁻¹d is larger than the full structure's (energy theorem), and differs clearly
    cond = build_prediction_model(model, tree, i, 1, "condensed", "none", cache=cache)
    own_f = free.own_inputs
    work_free = np.einsum("ij,ij->j", free.D[:, own_f], np.linalg.solve(free.K, free.D[:, own_f]))
    work_cond = np.einsum("ij,ij->j", cond.D, np.linalg.solve(cond.K, cond.D))
    work_full = np.einsum("ij,ij->j", model.D[:, _own(model, i)], full_static[:, _own(model, i)])
    np.testing.assert_allclose(work_cond, work_full, rtol=1e-8)
    assert np.all(work_free > 1.01 * work_cond)
    G_free = free.static_response()[:, own_f]
    G_full = full_static[model.obs_dofs[free.obs_rows]][:, _own(model, i)]
    assert _rel(G_free, G_full) > 0.05


def test_exterior_free_levels_and_top(model, tree, cache):
    lvl2 = build_prediction_model(model, tree, 3, 2, "free", "all", cache=cache)
    R = tree.region(3, 2)
    dofs = np.union1d(tree.dofs(R[0]), tree.dofs(R[1]))
    K = sum(model.K_sub[s - 1] for s in R)[dofs][:, dofs]
    M = sum(model.M_sub[s - 1] for s in R)[dofs][:, dofs]
    K_r, M_r, _ = guyan_reduce_direct(K, M, np.searchsorted(dofs, lvl2.retained))
    assert _rel(lvl2.K, K_r) <= 1e-9 and _rel(lvl2.M, M_r) <= 1e-9
    assert set(model.actuator_subsystem[lvl2.input_ids]) <= {2, 3, 4, 5}
    assert set(_own(model, 3)) | set(_own(model, 4)) <= set(lvl2.input_ids)
    # at the top the whole structure is R: free equals condensed
    free_top = build_prediction_model(model, tree, 3, "top", "free", "all", cache=cache)
    cond_top = build_prediction_model(model, tree, 3, "top", "condensed", "all", cache=cache)
    np.testing.assert_array_equal(free_top.input_ids, cond_top.input_ids)
    np.testing.assert_allclose(free_top.K, cond_top.K, rtol=0, atol=1e-12 * np.abs(cond_top.K).max())


def test_arrays_are_read_only(model, tree, cache):
    red = build_prediction_model(model, tree, 2, cache=cache)
    for name in ("M", "C", "K", "D", "retained", "input_ids", "own_inputs", "obs_rows", "obs_local", "target"):
        with pytest.raises(ValueError):
            getattr(red, name)[0] = 0


@pytest.mark.parametrize("kwargs, message", [
    (dict(agent_id=0), "1..6"),
    (dict(agent_id=7), "1..6"),
    (dict(agent_id=1, level=4), "level"),
    (dict(agent_id=1, level="bottom"), "level"),
    (dict(agent_id=1, exterior="open"), "exterior"),
    (dict(agent_id=1, interaction="some"), "interaction"),
])
def test_bad_requests_are_rejected(model, tree, kwargs, message):
    with pytest.raises(ReducedModelError, match=message):
        build_prediction_model(model, tree, **kwargs)


def test_cache_and_tree_must_match_the_model(model, tree, cache):
    other = synthetic_model(8, seed=1)
    with pytest.raises(ReducedModelError, match="another model"):
        build_prediction_model(other, tree, 1, cache=cache)
    small = DecompositionTree([np.arange(10), np.arange(5, 20)])
    with pytest.raises(ReducedModelError, match="DOFs"):
        build_prediction_model(model, small, 1)


# -- the paper's model ----------------------------------------------------------

@pytest.fixture(scope="module")
def paper():
    scenario = pytest.importorskip("plant.scenario")
    plant_model = pytest.importorskip("plant.model")
    if not hasattr(plant_model, "build_model"):
        pytest.skip("plant.model.build_model not available yet")
    m = plant_model.build_model(scenario.load_scenario("paper"))
    t = DecompositionTree.from_model(m)
    return m, t, PredictionModelCache(m, t), spla.splu(m.K.tocsc()).solve(m.D)


def test_paper_models_static_exactness_and_centralized(paper):
    model, tree, cache, G = paper
    central = build_centralized_model(model, tree, cache=cache)
    ref = G[model.obs_dofs]
    np.testing.assert_allclose(central.static_response(), ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    for i, red in build_prediction_models(model, tree, cache=cache).items():
        np.testing.assert_allclose(red.K, central.K, rtol=0, atol=1e-12 * np.abs(central.K).max())
        np.testing.assert_allclose(red.D, central.D, rtol=0, atol=1e-12 * np.abs(central.D).max())
        np.testing.assert_array_equal(red.own_input_ids, _own(model, i))
    for level, interaction in ((1, "none"), (2, "neighbors")):
        red = build_prediction_model(model, tree, 5, level, "condensed", interaction, cache=cache)
        ref = G[model.obs_dofs[red.obs_rows]][:, red.input_ids]
        np.testing.assert_allclose(red.static_response(), ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())


def test_paper_exterior_free_is_more_compliant(paper):
    model, tree, cache, G = paper
    for i in (1, 4):
        free = build_prediction_model(model, tree, i, 1, "free", "none", cache=cache)
        np.testing.assert_array_equal(free.own_input_ids, _own(model, i))
        own = _own(model, i)
        work_free = np.einsum("ij,ij->j", free.D, np.linalg.solve(free.K, free.D))
        work_full = np.einsum("ij,ij->j", model.D[:, own], G[:, own])
        assert np.all(work_free >= work_full * (1 - 1e-9))
        assert np.max(work_free / work_full) > 1.01
