"""Tests of plant/model.py (build) and plant/statics.py on the paper scenario."""
import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.optimize import lsq_linear

from plant.mesh import hexagon_mesh, sector_rotation
from plant.model import THETA_X, THETA_Y, W, build_model, clamped_nodes, rayleigh_coefficients
from plant.scenario import MeshSpec, ScenarioError, load_scenario
from plant.statics import (
    bounded_least_squares, modal_damping_ratios, natural_frequencies, static_displacement,
    static_influence_matrix, uniform_voltage_response,
)

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper")


@pytest.fixture(scope="module")
def model(scenario):
    return build_model(scenario)


@pytest.fixture(scope="module")
def G(model):
    return static_influence_matrix(model)


@pytest.fixture(scope="module")
def coarse(scenario):
    return build_model(dataclasses.replace(scenario, mesh=MeshSpec(8)))


def test_sizes(model):
    assert model.nodes.shape == (817, 2) and model.triangles.shape == (1536, 3)
    assert model.n_dof == 3 * (817 - 7) == 2430  # centre + first ring clamped
    assert model.n_inputs == 30 and model.n_subsystems == 6
    assert model.D.shape == (2430, 30) and model.Cobs.shape == (model.n_obs, 2430)
    assert model.levels == (((1, 2), (3, 4), (5, 6)), ((1, 2, 3, 4, 5, 6),))
    assert (model.u_min, model.u_max) == (0.0, 150.0)


def test_mass_and_stiffness_symmetric_positive_definite(model):
    for A in (model.K, model.M):
        assert abs(A - A.T).max() == 0.0
    import scipy.sparse.linalg as spla

    for A in (model.K, model.M):  # symmetric LU without pivoting = LDLᵀ: SPD ⇔ all pivots > 0
        lu = spla.splu(sp.csc_matrix(A), diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        assert np.array_equal(lu.perm_r, lu.perm_c) and np.all(lu.U.diagonal() > 0)
    Md = model.M.diagonal()
    assert abs(model.M - sp.diags(Md)).max() == 0.0  # lumped
    assert np.all(Md > 0)


def test_mass_totals(model, scenario):
    lam, pzt = scenario.laminate, scenario.pzt
    area = 2 * np.sqrt(3) * 0.327**2
    total = lam.density_kg_m3 * lam.thickness_m * area + 30 * pzt.mass_kg
    w_mass = model.M.diagonal()[model.dof_kinds == W].sum()
    # lumped A/3 per element corner: each of the 7 clamped hub nodes touches 6 elements (2 A_e each)
    h = 0.327 / np.cos(np.pi / 6) / 16
    hub = lam.density_kg_m3 * lam.thickness_m * (np.sqrt(3) / 4 * h**2) * 7 * 2
    np.testing.assert_allclose(w_mass, total - hub, rtol=1e-9)
    rot = model.M.diagonal()[model.dof_kinds == THETA_X]
    np.testing.assert_allclose(rot.sum(), lam.density_kg_m3 * lam.thickness_m**3 / 12 * (area - hub / (lam.density_kg_m3 * lam.thickness_m)), rtol=1e-9)


def test_substructures_sum_to_global(model):
    Ks = sum(model.K_sub[1:], model.K_sub[0])
    Ms = sum(model.M_sub[1:], model.M_sub[0])
    assert abs(Ks - model.K).max() <= 1e-12 * abs(model.K).max()
    assert abs(Ms - model.M).max() <= 1e-12 * abs(model.M).max()
    sector_dofs = []
    for s, Kk in enumerate(model.K_sub, start=1):
        assert abs(Kk - Kk.T).max() == 0.0
        nodes = np.unique(model.triangles[model.element_subsystem == s])
        touched = np.unique(model.dof_nodes[np.unique(Kk.nonzero()[0])])
        assert set(touched) <= set(nodes)  # only its own elements' nodes
        sector_dofs.append(touched)
    # a random vector gives xᵀ K_s x >= 0 (each sector's stiffness is PSD)
    x = np.random.default_rng(0).standard_normal(model.n_dof)
    assert all(x @ (Kk @ x) > 0 for Kk in model.K_sub)


def test_clamp_rule(model):
    r = np.hypot(*model.nodes.T)
    free_nodes = np.unique(model.dof_nodes)
    clamped = np.setdiff1d(np.arange(model.nodes.shape[0]), free_nodes)
    assert clamped.size == 7 and r[clamped].max() <= 0.0237
    mesh = hexagon_mesh(0.327, 40)  # h = 9.4 mm: the 0.03 m radius clamps three rings
    mask = clamped_nodes(mesh, 0.03, 1)
    rr = np.hypot(*mesh.nodes.T)
    assert np.all(rr[mask] <= 0.03 + 1e-12) and np.all(rr[~mask] > 0.03)
    assert mask.sum() == 37  # hexagonal rings 0..3 (1 + 6 + 12 + 18) all inside 0.03 m


def test_actuator_layout(model, scenario):
    assert np.array_equal(model.actuator_subsystem, np.repeat(np.arange(1, 7), 5))
    xy = model.nodes[model.actuator_nodes]  # (30, 2, 2)
    length = np.linalg.norm(xy[:, 1] - xy[:, 0], axis=1)
    assert np.all((length > 0.08) & (length < 0.1))
    # sector k is sector 1 rotated by (k-1)·60°, exactly
    for k in range(2, 7):
        np.testing.assert_allclose(xy[5 * (k - 1):5 * k] , xy[:5] @ sector_rotation(k).T, atol=1e-12)
    # the nominal points of the paper scenario are nodes of the default mesh
    nominal = np.array([[a.start, a.end] for a in scenario.actuators.layout])
    np.testing.assert_allclose(xy[:5], nominal, atol=1e-5)


def test_load_matrix_is_end_moments(model, scenario):
    fe = scenario.pzt.force_per_volt * scenario.pzt.eccentricity_m
    D = model.D
    for j, (a, b) in enumerate(model.actuator_nodes):
        col = D[:, j]
        nz = np.flatnonzero(col)
        assert set(model.dof_nodes[nz]) <= {a, b} and np.all(model.dof_kinds[nz] != W)
        for kind in (THETA_X, THETA_Y):  # equal and opposite moments: no net moment
            assert abs(col[model.dof_kinds == kind].sum()) <= 1e-18
        t = model.nodes[b] - model.nodes[a]
        t /= np.linalg.norm(t)
        mb = np.array([col[(model.dof_nodes == b) & (model.dof_kinds == k)][0] for k in (THETA_X, THETA_Y)])
        np.testing.assert_allclose(mb, fe * np.array([t[1], -t[0]]), rtol=1e-12)  # θx = ∂w/∂y, θy = −∂w/∂x
        np.testing.assert_allclose(np.linalg.norm(mb), 9.5267e-5, rtol=1e-4)  # F·e per volt


def test_static_response_linear_in_voltage(model):
    rng = np.random.default_rng(1)
    u1, u2 = rng.uniform(0, 150, 30), rng.uniform(0, 150, 30)
    x1, x2 = static_displacement(model, u1), static_displacement(model, u2)
    x12 = static_displacement(model, 2.0 * u1 - 0.5 * u2)
    np.testing.assert_allclose(x12, 2.0 * x1 - 0.5 * x2, rtol=1e-9, atol=1e-9 * np.abs(x12).max())
    np.testing.assert_allclose(model.K @ x1, model.D @ u1, rtol=1e-8, atol=1e-12)


def test_positive_voltage_curves_up(model, G):
    import scipy.sparse.linalg as spla

    widx = -np.ones(model.nodes.shape[0], dtype=int)
    widx[model.dof_nodes[model.dof_kinds == W]] = np.flatnonzero(model.dof_kinds == W)
    X = spla.splu(sp.csc_matrix(model.K)).solve(model.D)  # (n, m): 1 V on each actuator
    for j, (a, b) in enumerate(model.actuator_nodes):
        mid = model.nodes[[a, b]].mean(axis=0)
        k = np.argmin(np.linalg.norm(model.nodes - mid, axis=1))  # node at (or nearest) the midpoint
        sag = X[widx[k], j] - 0.5 * (X[widx[a], j] + X[widx[b], j])
        assert sag < 0, f"actuator {j + 1}: 1 V does not curve the plate concave up"
    y = G @ np.full(30, 100.0)  # all actuators together: upward, paraboloid-like
    assert np.mean(y) > 0 and np.corrcoef(y, model.target)[0, 1] > 0.5


def test_observation_points(model):
    r = np.hypot(*model.nodes[model.obs_nodes].T)
    assert 100 <= model.n_obs <= 200 and model.n_obs == 168
    assert np.all(r <= 0.327 + 1e-9) and np.all(r > 0.03)
    assert np.array_equal(model.dof_nodes[model.obs_dofs], model.obs_nodes)
    assert np.all(model.dof_kinds[model.obs_dofs] == W)
    np.testing.assert_allclose(model.target, r**2 / 400.0, rtol=1e-12)
    counts = np.bincount(model.obs_subsystem, minlength=7)[1:]
    assert np.all(counts >= 25)
    rms = np.sqrt(np.mean(model.target**2))
    np.testing.assert_allclose(rms, 158.37e-6, rtol=0.06)  # paper's uncontrolled RMS
    np.testing.assert_allclose(rms, 0.327**2 / (4 * 100 * np.sqrt(3)), rtol=0.03)  # uniform disc: a²/(4f√3)


def test_bounded_least_squares_limit(model, G):
    res = bounded_least_squares(model, G)
    assert res.success and np.all((res.u >= 0) & (res.u <= 150))
    assert res.residual_rms_m <= 0.2 * res.uncontrolled_rms_m
    np.testing.assert_allclose(res.residual, G @ res.u - model.target, rtol=1e-12)
    # agreement with an independent method (trust-region reflective)
    trf = lsq_linear(G * 1e4, model.target * 1e4, bounds=(0, 150), method="trf", tol=1e-13, max_iter=5000)
    r_trf = np.sqrt(np.mean((G @ trf.x - model.target) ** 2))
    np.testing.assert_allclose(res.residual_rms_m, r_trf, rtol=1e-4)
    assert res.residual_rms_m <= r_trf * (1 + 1e-9)
    assert 15 <= res.n_saturated <= 30


def test_uniform_voltage_response(model, G):
    r30, m30 = uniform_voltage_response(model, 30.0, G)
    r70, _ = uniform_voltage_response(model, 70.0, G)
    np.testing.assert_allclose(r70, r30 * 70 / 30, rtol=1e-12)
    assert 0 < r30 <= m30
    r0, m0 = uniform_voltage_response(model, 0.0, G)
    assert r0 == 0.0 and m0 == 0.0


def test_frequencies_and_rayleigh_damping(coarse, scenario):
    f = natural_frequencies(coarse, 6)
    w2 = sla.eigh(coarse.K.toarray(), coarse.M.toarray(), eigvals_only=True, subset_by_index=[0, 5])
    np.testing.assert_allclose(f, np.sqrt(w2) / (2 * np.pi), rtol=1e-6)
    zeta = modal_damping_ratios(coarse, 10)
    np.testing.assert_allclose(zeta[[0, 9]], scenario.damping.zeta, rtol=1e-7)
    assert np.all(zeta[1:9] < scenario.damping.zeta) and np.all(zeta > 0.005)
    g, b = rayleigh_coefficients(2.0, 8.0, 0.02)
    np.testing.assert_allclose([g / 4 + b * 1.0, g / 16 + b * 4.0], [0.02, 0.02], rtol=1e-12)


def test_default_frequencies(model):
    f = natural_frequencies(model, 5)
    assert np.all(np.diff(f) > 0) and 1.0 < f[0] < 20.0


def test_actuator_snapping(scenario):
    from plant.scenario import ActuatorSpec, Actuators

    # an end inside the hub snaps to the nearest unclamped node
    sc = dataclasses.replace(scenario, actuators=Actuators("sector", (ActuatorSpec((0.0, 0.0), (0.1, 0.0)),)))
    m = build_model(sc)
    assert m.n_inputs == 6 and np.all(np.isin(m.actuator_nodes, m.dof_nodes))
    # both ends on one node: rejected
    bad = dataclasses.replace(scenario, actuators=Actuators("sector", (ActuatorSpec((0.2, 0.0), (0.201, 0.0)),)))
    with pytest.raises(ScenarioError, match="actuator 1 has both ends on node"):
        build_model(bad)
    # global frame: subsystem = sector of the midpoint
    sc = dataclasses.replace(scenario, actuators=Actuators("global", (ActuatorSpec((0.0, 0.2), (0.0, 0.3)),
                                                                      ActuatorSpec((0.2, 0.0), (0.3, 0.0)))))
    m = build_model(sc)
    assert m.actuator_subsystem.tolist() == [3, 1]


def _run(*args):
    return subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_model_info_command():
    p = _run("model-info")
    assert p.returncode == 0, p.stderr
    out = p.stdout
    for text in ("2430", "817 / 1536", "158.37", "57.9", "135.1", "270.2", "Table III cannot be matched", "bounded LS"):
        assert text in out, text
    q = _run("model-info", "--scenario", "no_such_scenario")
    assert q.returncode == 2 and "no such scenario" in q.stderr


def test_layout_figure(model, tmp_path):
    pytest.importorskip("matplotlib")        # optional (extras plot, dev)
    from plant.figures import layout_figure

    out = layout_figure(model, tmp_path / "layout.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
