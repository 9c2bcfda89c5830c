"""The modal plant (plant/modal.py): the same Newmark recurrence per mode, used in real time."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

import plant.modal as modal
from launcher.config import RunConfig
from launcher.system import build_system
from plant.modal import ModalPlant, modal_basis, newmark_period_maps
from plant.model import build_model
from plant.newmark import DISSIPATIVE, PAPER, NewmarkConstants, NewmarkIntegrator
from plant.scenario import load_scenario
from plant.simulator import Plant, PlantError


def small_system(n=12, seed=0, diagonal_mass=True):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    K = A @ A.T + n * np.eye(n)
    if diagonal_mass:
        M = np.diag(rng.uniform(0.5, 2.0, n))
    else:
        B = rng.standard_normal((n, n))
        M = B @ B.T / n + np.eye(n)
    return M, K


@pytest.mark.parametrize("diagonal_mass", [True, False])
def test_modal_basis_diagonalises_mass_and_stiffness(diagonal_mass):
    M, K = small_system(diagonal_mass=diagonal_mass)
    w2, Phi = modal_basis(sp.csr_matrix(M), sp.csr_matrix(K))
    assert np.all(np.diff(w2) >= 0)
    np.testing.assert_allclose(Phi.T @ M @ Phi, np.eye(len(w2)), atol=1e-12)
    np.testing.assert_allclose(Phi.T @ K @ Phi, np.diag(w2), atol=1e-10 * w2.max())


@pytest.mark.parametrize("setting", [DISSIPATIVE, PAPER])
@pytest.mark.parametrize("substeps", [1, 7])
def test_period_maps_equal_newmark_substeps_in_physical_coordinates(setting, substeps):
    """T s + g f per mode == `substeps` steps of the sparse integrator with the load held."""
    M, K = small_system(seed=3)
    gamma, beta = 0.6, 1.4e-3
    C = gamma * M + beta * K
    dt = 0.02 / substeps
    integ = NewmarkIntegrator(sp.csr_matrix(M), sp.csr_matrix(C), sp.csr_matrix(K), dt,
                              setting.alpha, setting.delta)
    rng = np.random.default_rng(4)
    x, v, a, f = (rng.standard_normal(len(M)) for _ in range(4))
    xs, vs, as_ = x, v, a
    for _ in range(substeps):
        xs, vs, as_ = integ.step(xs, vs, as_, f)

    w2, Phi = modal_basis(M, K)
    T, g = newmark_period_maps(w2, gamma + beta * w2,
                               NewmarkConstants.from_setting(setting, dt), substeps)
    s0 = np.stack([Phi.T @ M @ x, Phi.T @ M @ v, Phi.T @ M @ a], axis=1)
    s1 = np.einsum("nij,nj->ni", T, s0) + g * (Phi.T @ f)[:, None]
    for got, want in zip((Phi @ s1[:, 0], Phi @ s1[:, 1], Phi @ s1[:, 2]), (xs, vs, as_)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.max(np.abs(want)))


@pytest.fixture(scope="module")
def paper_model():
    return build_model(load_scenario("paper"))


def test_modal_plant_equals_the_direct_integration(paper_model):
    """Same commands (valid, out of range, NaN, None), same seed: the same measurements to
    1e-6 of the peak (measured 5e-8: the dense eigenbasis is accurate relative to the
    stiffest mode), the same applied voltages, noise draws and command counts."""
    model = paper_model
    direct = Plant(model, seed=5)
    full = ModalPlant(model, seed=5, full_state=True)
    lean = ModalPlant(model, seed=5)
    assert lean.x is None and lean.measure().x is None
    rng = np.random.default_rng(2)
    peak = 0.0
    for k in range(40):
        if k == 10:
            u = None
        elif k == 11:
            u = np.full(model.n_inputs, np.nan)
        else:
            u = rng.uniform(-30.0, 180.0, model.n_inputs)
        want, got, got_lean = direct.step(u), full.step(u), lean.step(u)
        peak = max(peak, np.max(np.abs(want.y_true)))
        tol = 1e-6 * peak
        assert got.k == want.k == got_lean.k == k + 1
        np.testing.assert_array_equal(got.u, want.u)
        np.testing.assert_array_equal(got_lean.u, want.u)
        for meas in (got, got_lean):
            np.testing.assert_allclose(meas.y_true, want.y_true, rtol=0, atol=tol)
            np.testing.assert_allclose(meas.y - meas.y_true, want.y - want.y_true, rtol=0,
                                       atol=1e-18)
        np.testing.assert_allclose(got.x, want.x, rtol=0, atol=1e-6 * np.max(np.abs(want.x)))
        np.testing.assert_allclose(got.v, want.v, rtol=0, atol=1e-6 * np.max(np.abs(want.v)))
        assert got_lean.x is None and got_lean.v is None and got_lean.a is None
        assert lean.true_rms() == pytest.approx(direct.true_rms(), rel=1e-6)
        assert lean.max_abs_residual() == pytest.approx(direct.max_abs_residual(), rel=1e-6)
    assert lean.rejected_commands == direct.rejected_commands == 2
    assert lean.clipped_commands == direct.clipped_commands
    lean.prepare_period()                  # nothing to do, must not disturb the state
    np.testing.assert_allclose(lean.step(u).y_true, direct.step(u).y_true, rtol=0,
                               atol=1e-6 * peak)


def test_modal_plant_refuses_a_model_too_big_for_its_dense_basis(paper_model, monkeypatch):
    monkeypatch.setattr(modal, "MODAL_MAX_DOFS", 100)
    with pytest.raises(PlantError, match="above its limit of 100"):
        ModalPlant(paper_model)


def test_realtime_runs_get_the_modal_plant_and_sim_runs_the_direct_one(paper_model):
    sim = build_system(RunConfig(steps=5), paper_model)
    assert type(sim.make_plant()) is Plant
    rt = build_system(dataclasses.replace(RunConfig(steps=5), clock="realtime"), paper_model)
    plant = rt.make_plant()
    assert isinstance(plant, ModalPlant) and not plant.full_state
    truth = build_system(dataclasses.replace(RunConfig(steps=5), clock="realtime",
                                             estimator="truth"), paper_model)
    assert truth.make_plant().full_state
