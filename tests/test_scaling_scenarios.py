"""Tests of the larger reflectors: sectors split into 2, 4 or 8 level-1
substructures (plant/mesh.py, plant/scenario.py, plant/model.py), scenarios paper12 and
paper24 (12 / 24 subsystems of 5 actuators) and paper48 (paper24's plate and actuators in
48 subsystems of 2 or 3), and the controller stack running on them."""
import copy
import tomllib

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from controllers.substructuring import DecompositionTree, multilevel_solve
from plant.mesh import (
    MeshError, element_subsectors, element_subsystems, hexagon_mesh, node_subsystems, sector_of_points,
    sector_rotation, subsector_of_local_points, to_sector_lattice,
)
from plant.model import W, build_model
from plant.scenario import SCENARIO_DIR, ScenarioError, load_scenario, parse_scenario
from plant.statics import bounded_least_squares, static_influence_matrix

A = 0.327  # apothem [m]
R = A / np.cos(np.pi / 6)


@pytest.fixture(scope="module")
def models():
    return {s: build_model(name) for s, name in ((2, "paper12"), (4, "paper24"))}


# --------------------------------------------------------------------------- mesh: the regions


def test_to_sector_lattice_inverts_the_sector_rotation():
    mesh = hexagon_mesh(A, 6)
    sec = sector_of_points(mesh.nodes)
    local = to_sector_lattice(mesh.lattice, sec)
    basis = np.array([[np.cos(-np.pi / 6), np.sin(-np.pi / 6)], [np.cos(np.pi / 6), np.sin(np.pi / 6)]]) * mesh.edge_length
    # rotating the sector-1 position back by (k-1)·60° gives the node: exact lattice rotation
    back = np.einsum("kij,kj->ki", np.stack([sector_rotation(int(k)) for k in sec]), local @ basis)
    np.testing.assert_allclose(back, mesh.nodes, atol=1e-12)
    assert np.array_equal(to_sector_lattice(mesh.lattice, 1), mesh.lattice)


@pytest.mark.parametrize("parts", [1, 2, 4])
@pytest.mark.parametrize("n", [2, 8, 16])
def test_element_parts_balanced_and_match_geometry(parts, n):
    mesh = hexagon_mesh(A, n)
    ids = element_subsystems(mesh, parts)
    assert ids.min() == 1 and ids.max() == 6 * parts
    assert np.array_equal(np.bincount(ids)[1:], np.full(6 * parts, n * n // parts))  # equal element counts
    assert np.array_equal((ids - 1) // parts + 1, mesh.element_sector)  # each part inside its sector
    # the exact lattice rule agrees with the continuous regions wherever a centroid is off the boundaries
    c = mesh.element_centroids()
    local = np.einsum("kji,kj->ki", np.stack([sector_rotation(int(k)) for k in mesh.element_sector]), c)
    geo = subsector_of_local_points(local, A, parts)
    part = element_subsectors(mesh, parts)
    assert np.all(geo >= 0)
    assert np.array_equal(part[geo > 0], geo[geo > 0])
    if parts == 4:
        assert np.all(geo > 0)  # quarters follow lattice lines: no centroid on a boundary
    if parts == 2:
        assert np.sum(geo == 0) == 6 * n  # the strip of elements cut by the centre lines


# elements of the eight parts per sector, in units of n²/16: the pieces of side R/4 (1, 3, 6, 7)
# and the trapezoids of three times their area
EIGHTHS = np.array([1, 3, 1, 3, 3, 1, 1, 3])


@pytest.mark.parametrize("n", [4, 8, 16, 32])
def test_eighths_follow_lattice_lines_and_match_geometry(n):
    mesh = hexagon_mesh(A, n)
    ids = element_subsystems(mesh, 8)
    assert np.array_equal(np.bincount(ids)[1:], np.tile(EIGHTHS * n * n // 16, 6))
    assert np.array_equal((ids - 1) // 8 + 1, mesh.element_sector)
    quarter = element_subsectors(mesh, 4)
    assert np.array_equal((element_subsectors(mesh, 8) + 1) // 2, quarter)  # each quarter cut in two
    c = mesh.element_centroids()
    local = np.einsum("kji,kj->ki", np.stack([sector_rotation(int(k)) for k in mesh.element_sector]), c)
    geo = subsector_of_local_points(local, A, 8)
    assert np.all(geo > 0)          # the cuts are lattice lines too: no centroid on a boundary
    assert np.array_equal(element_subsectors(mesh, 8), geo)
    # the cuts: i + j = n/4 in the inner quarter, 3n/4 in the others (sector-local lattice)
    lat = to_sector_lattice(mesh.lattice[mesh.triangles.reshape(-1)], np.repeat(mesh.element_sector, 3))
    ring = lat.sum(axis=1).reshape(-1, 3).mean(axis=1) * 4 / n    # 4 (i + j) / n of the centroid
    part = element_subsectors(mesh, 8)
    assert np.all(ring[part == 1] < 1) and np.all((ring[part == 2] > 1) & (ring[part == 2] < 2))
    assert np.all(ring[np.isin(part, (3, 5, 7))] < 3) and np.all(ring[np.isin(part, (4, 6, 8))] > 3)


def test_element_parts_need_even_divisions_and_known_split():
    with pytest.raises(MeshError, match="even number of divisions"):
        element_subsectors(hexagon_mesh(A, 5), 2)
    with pytest.raises(MeshError, match="one of"):
        element_subsectors(hexagon_mesh(A, 4), 3)
    with pytest.raises(MeshError, match="divisible by 4"):
        element_subsectors(hexagon_mesh(A, 6), 8)


def test_point_regions_hand_checked():
    pts = np.array([
        [0.2, -0.01], [0.2, 0.01], [0.2, 0.0],               # halves: cw, ccw, on the centre line
        [0.05, 0.0], [0.3, -0.15], [0.25, 0.0], [0.3, 0.15],  # quarters: inner, cw corner, middle, ccw corner
        [A / 2, 0.0], [0.4, 0.0],                             # on the inner/middle line; outside the hexagon
    ])
    assert subsector_of_local_points(pts[:3], A, 2).tolist() == [1, 2, 0]
    assert subsector_of_local_points(pts[3:], A, 4).tolist() == [1, 2, 3, 4, 0, -1]
    assert subsector_of_local_points(pts, A, 1).tolist() == [1] * 8 + [-1]
    eighths = np.array([
        [0.04, 0.0], [0.12, 0.0],               # inner quarter: below / above x'/a = 1/4
        [0.2, -0.09], [0.29, -0.14],            # clockwise corner: below / above 3/4
        [0.2, 0.0], [0.3, 0.0],                 # middle
        [0.2, 0.09], [0.29, 0.14],              # counter-clockwise corner
        [A / 4, 0.0], [0.75 * A, -0.12], [0.75 * A, 0.0],   # on the cuts
    ])
    assert subsector_of_local_points(eighths, A, 8).tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 0, 0, 0]
    assert ((subsector_of_local_points(eighths[:8], A, 8) + 1) // 2).tolist() == \
        subsector_of_local_points(eighths[:8], A, 4).tolist()


def test_node_subsystem_is_one_of_its_elements():
    mesh = hexagon_mesh(A, 8)
    for parts in (1, 2, 4, 8):
        es = element_subsystems(mesh, parts)
        ids = np.arange(1, mesh.n_nodes)  # all but the centre
        sub = node_subsystems(mesh, es, ids, parts)
        touched = np.zeros((mesh.n_nodes, 6 * parts + 1), dtype=bool)
        touched[mesh.triangles.reshape(-1), np.repeat(es, 3)] = True
        assert np.all(touched[ids, sub])
        assert np.array_equal((sub - 1) // parts + 1, sector_of_points(mesh.nodes[ids]))
    assert np.array_equal(node_subsystems(mesh, element_subsystems(mesh, 1), ids, 1), sector_of_points(mesh.nodes[ids]))


# --------------------------------------------------------------------------- scenario files


@pytest.mark.parametrize("name, parts", [("paper", 1), ("paper12", 2), ("paper24", 4)])
def test_scenarios_parse(name, parts):
    sc = load_scenario(name)
    assert sc.subsystems_per_sector == parts and sc.n_subsystems == 6 * parts
    assert len(sc.actuators.layout) == 5 * parts
    S = 6 * parts
    assert sc.levels[-1] == (tuple(range(1, S + 1)),)
    if parts > 1:
        assert sc.mesh.divisions == 32
        assert sorted(sc.actuators.parts) == sorted(list(range(1, parts + 1)) * 5)
        assert sc.levels[0] == tuple(tuple(range(parts * k + 1, parts * (k + 1) + 1)) for k in range(6))  # sectors
    paper = load_scenario("paper")
    for field in ("geometry", "laminate", "pzt", "support", "damping", "sensors", "target"):
        assert getattr(sc, field) == getattr(paper, field), field  # only mesh, layout, decomposition differ


@pytest.fixture(scope="module")
def doc12():
    with (SCENARIO_DIR / "paper12.toml").open("rb") as fh:
        return tomllib.load(fh)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda d: d["decomposition"].update(subsystems_per_sector=3), ["subsystems_per_sector", "one of 1, 2, 4, 8"]),
        (lambda d: d["decomposition"].update(subsystems_per_sector=True), ["subsystems_per_sector", "integer"]),
        (lambda d: d["mesh"].update(divisions=31), ["mesh.divisions", "even"]),
        (lambda d: d["decomposition"].update(subsystems_per_sector=8) or d["mesh"].update(divisions=30),
         ["mesh.divisions", "multiple of 4"]),
        (lambda d: d["actuators"]["layout"].__setitem__(2, {"start": [0.1, -0.02], "end": [0.1, 0.02]}),
         ["actuators.layout[2]", "boundary"]),
        (lambda d: d["actuators"]["layout"].__setitem__(2, {"start": [0.1, -0.2], "end": [0.1, -0.1]}),
         ["actuators.layout[2]", "outside"]),
        (lambda d: d["actuators"].update(layout=d["actuators"]["layout"][:5]), ["actuators.layout", "part of the sector 2"]),
        (lambda d: d["decomposition"].update(levels=[[[1, 2, 3, 4, 5, 6]]]), ["level 2", "partition"]),
        (lambda d: d["decomposition"].update(levels=[[[1, 2], [3, 4], [5, 6], [7, 8], [9, 10], [11, 13]], [list(range(1, 13))]]),
         ["level 2", "out of range 1..12"]),
    ],
)
def test_scenario_errors(doc12, edit, words):
    d = copy.deepcopy(doc12)
    edit(d)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(d, "paper12.toml")
    for w in words:
        assert w in str(exc.value), (w, str(exc.value))


def test_global_frame_with_split_sectors(doc12):
    d = copy.deepcopy(doc12)
    d["actuators"]["frame"] = "global"
    d["actuators"]["layout"] = d["actuators"]["layout"][:5]  # five actuators in sector 1's cw half only
    with pytest.raises(ScenarioError, match="subsystem 2 has no actuator"):
        parse_scenario(d, "x.toml")


def test_actuator_crossing_into_another_subsystem_is_rejected(doc12):
    d = copy.deepcopy(doc12)
    # midpoint y > 0 (half 2), start one row into half 1: crosses the centre line
    d["actuators"]["layout"][4] = {"start": [0.16350, -0.01180], "end": [0.16350, 0.05]}
    sc = parse_scenario(d, "x.toml")
    with pytest.raises(ScenarioError, match="outside its subsystem"):
        build_model(sc)


# --------------------------------------------------------------------------- the built models


@pytest.mark.parametrize("parts", [2, 4])
def test_counts_and_numbering(models, parts):
    m = models[parts]
    S = 6 * parts
    assert m.n_subsystems == S and len(m.M_sub) == S and m.n_inputs == 5 * S
    assert np.array_equal(m.actuator_subsystem, np.repeat(np.arange(1, S + 1), 5))  # 5 each, consecutive
    assert m.n_dof == 3 * (3169 - 19) == 9450 and m.n_obs == 168  # the paper's observation points
    np.testing.assert_allclose(np.sqrt(np.mean(m.target**2)), 150.58e-6, rtol=1e-3)
    # element sets partition the mesh, equally
    assert m.element_subsystem.shape == (m.triangles.shape[0],)
    assert np.array_equal(np.bincount(m.element_subsystem, minlength=S + 1)[1:], np.full(S, 6144 // S))
    # observation points: each in a subsystem whose elements hold its node, within its own sector
    counts = np.bincount(m.obs_subsystem, minlength=S + 1)[1:]
    assert counts.sum() == 168 and counts.min() >= 5
    touched = np.zeros((m.nodes.shape[0], S + 1), dtype=bool)
    touched[m.triangles.reshape(-1), np.repeat(m.element_subsystem, 3)] = True
    assert np.all(touched[m.obs_nodes, m.obs_subsystem])
    assert np.all(touched[m.actuator_nodes, m.actuator_subsystem[:, None]])  # both ends inside
    assert np.array_equal((m.obs_subsystem - 1) // parts + 1, sector_of_points(m.nodes[m.obs_nodes]))


@pytest.mark.parametrize("parts", [2, 4])
def test_layout_is_rotated_copies_on_nodes(models, parts):
    m = models[parts]
    sc = load_scenario({2: "paper12", 4: "paper24"}[parts])
    xy = m.nodes[m.actuator_nodes]  # (m, 2, 2)
    k = 5 * parts
    for sector in range(2, 7):
        np.testing.assert_allclose(xy[k * (sector - 1):k * sector], xy[:k] @ sector_rotation(sector).T, atol=1e-12)
    order = np.argsort(sc.actuators.parts, kind="stable")
    nominal = np.array([[a.start, a.end] for a in sc.actuators.layout])[order]
    np.testing.assert_allclose(xy[:k], nominal, atol=1e-5)  # every nominal end point is a node
    pairs = {tuple(sorted(p)) for p in m.actuator_nodes.tolist()}
    assert len(pairs) == m.n_inputs  # no two actuators on the same pair of nodes


@pytest.mark.parametrize("parts", [2, 4])
def test_substructure_matrices_sum_to_global(models, parts):
    m = models[parts]
    for total, subs in ((m.K, m.K_sub), (m.M, m.M_sub)):
        diff = abs(sum(subs[1:], subs[0]) - total)
        assert diff.nnz == 0 or diff.max() <= 1e-12 * abs(total).max()
    rng = np.random.default_rng(0)
    x = rng.standard_normal(m.n_dof)
    for s, Ks in enumerate(m.K_sub, start=1):
        assert abs(Ks - Ks.T).max() == 0.0 and x @ (Ks @ x) > 0
        nodes = np.unique(m.triangles[m.element_subsystem == s])
        assert set(m.dof_nodes[np.unique(Ks.nonzero()[0])]) <= set(nodes)  # only its own elements
    # lumped actuator masses: subsystem s holds the 5 masses of its own actuators
    mass = np.array([Ms.diagonal()[m.dof_kinds == W].sum() for Ms in m.M_sub])
    bare = np.array([_free_plate_mass(m, s) for s in range(1, m.n_subsystems + 1)])
    np.testing.assert_allclose(mass - bare, 5 * 8000 * 113.10e-6 * 0.10, rtol=1e-9)


def _free_plate_mass(m, s):
    """Lumped plate mass of subsystem s on free w DOFs: ρh·area/3 per unclamped corner [kg]."""
    tri = m.triangles[m.element_subsystem == s]
    xy = m.nodes[tri]
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    free_corners = np.isin(tri, m.dof_nodes).sum(axis=1)
    return 1800 * 1e-3 * float(np.sum(area / 3 * free_corners))


@pytest.mark.parametrize("parts", [2, 4])
def test_decomposition_tree(models, parts):
    m = models[parts]
    S = 6 * parts
    tree = DecompositionTree.from_model(m)
    assert tree.n_substructures == S and tree.n_levels == 4
    assert tree.groups(2) == tuple(tuple(range(parts * k + 1, parts * (k + 1) + 1)) for k in range(6))
    assert tree.groups("top") == (tuple(range(1, S + 1)),)
    adj = np.array([[j in tree.neighbors(i) for j in range(1, S + 1)] for i in range(1, S + 1)])
    assert np.array_equal(adj, adj.T)
    for level in (2, 3):  # every group of every level is connected in the level-1 adjacency graph
        for g in tree.groups(level):
            seen, todo = {g[0]}, [g[0]]
            while todo:
                i = todo.pop()
                for j in tree.neighbors(i):
                    if j in g and j not in seen:
                        seen.add(j)
                        todo.append(j)
            assert seen == set(g), (level, g)
    if parts == 2:  # a half touches its mirror half, the neighbouring sector's half, and the hub's halves
        assert {2, 12} <= set(tree.neighbors(1))
    else:  # the middle quarter touches the three other quarters of its sector
        assert {1, 2, 4} <= set(tree.neighbors(3))
    # the multilevel solve over the new tree equals a direct sparse solve (eqs. 22–26)
    F = m.D @ np.full(m.n_inputs, 100.0)
    x_ml = multilevel_solve(m.K_sub, F, tree)
    x = spla.spsolve(sp.csc_matrix(m.K), F)
    np.testing.assert_allclose(x_ml, x, rtol=1e-8, atol=1e-10 * np.abs(x).max())


@pytest.mark.parametrize("parts, limit", [(2, 0.15), (4, 0.06)])
def test_positive_voltage_curves_up_and_bvls_limit(models, parts, limit):
    m = models[parts]
    G = static_influence_matrix(m)
    y = G @ np.full(m.n_inputs, 100.0)
    assert np.mean(y) > 0 and np.corrcoef(y, m.target)[0, 1] > 0.5  # all actuators together: paraboloid-like
    # each actuator alone (1 V) bends the plate concave up between its ends
    widx = -np.ones(m.nodes.shape[0], dtype=int)
    widx[m.dof_nodes[m.dof_kinds == W]] = np.flatnonzero(m.dof_kinds == W)
    X = spla.splu(sp.csc_matrix(m.K)).solve(m.D)
    for j, (a, b) in enumerate(m.actuator_nodes):
        k = np.argmin(np.linalg.norm(m.nodes - m.nodes[[a, b]].mean(axis=0), axis=1))
        assert X[widx[k], j] - 0.5 * (X[widx[a], j] + X[widx[b], j]) < 0, f"actuator {j + 1}"
    res = bounded_least_squares(m, G)
    assert res.success and res.residual_rms_m < limit * res.uncontrolled_rms_m  # paper: 0.18 (27.6 / 150.6 µm)
    paper = bounded_least_squares(build_model("paper"))
    assert res.residual_rms_m < paper.residual_rms_m  # more actuators, lower static limit


# --------------------------------------------------------------------------- the controller stack


@pytest.mark.parametrize("parts", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_closed_loop_runs(models, parts):
    from launcher.config import ConfigError, RunConfig
    from launcher.run import execute

    m = models[parts]
    S = 6 * parts
    cfg = RunConfig(scenario={2: "paper12", 4: "paper24"}[parts], agents=S, steps=5, estimator="truth",
                    transport="inproc")
    summary, records, traj = execute(cfg, model=m)
    assert summary["agents"] == S and summary["steps"] == 5 and not summary["failed_agents"]
    u = traj["u"]
    assert u.shape[1] == 5 * S and np.all(np.isfinite(u))
    assert np.all(u >= m.u_min) and np.all(u <= m.u_max)
    assert summary["voltage_min_v"] >= 0.0 and summary["voltage_max_v"] <= 150.0
    assert summary["voltage_max_v"] > 100.0  # the actuators are used
    assert summary["rms_final_m"] < 0.7 * summary["rms_initial_m"]  # already well on the way down after 5 steps
    np.testing.assert_allclose(summary["bvls_limit_rms_m"], bounded_least_squares(m).residual_rms_m, rtol=1e-9)
    with pytest.raises(ConfigError, match=f"has {S} \\(agents 1..{S}\\)"):
        execute(RunConfig(scenario=cfg.scenario, agents=6, steps=1, estimator="truth"), model=m)


def test_layout_replaced_in_code_is_classified():
    import dataclasses

    from plant.scenario import ActuatorSpec, Actuators

    sc = load_scenario("paper12")
    layout = sc.actuators.layout[5:] + sc.actuators.layout[:5]  # halves swapped, parts not given
    m = build_model(dataclasses.replace(sc, actuators=Actuators("sector", layout)))
    assert np.array_equal(m.actuator_subsystem, np.repeat(np.arange(1, 13), 5))
    bad = Actuators("sector", (ActuatorSpec((0.1, -0.02), (0.1, 0.02)),) + layout[1:])
    with pytest.raises(ScenarioError, match="boundary"):
        build_model(dataclasses.replace(sc, actuators=bad))


@pytest.mark.parametrize("parts", [2, pytest.param(4, marks=pytest.mark.slow)])
def test_dmpc_follows_the_cmpc_at_scale(models, parts):
    """12 agents (24 in the slow suite): the default DMPC (two-level iteration) stops by its
    tolerance in ≤ 3 iterations per step on average and its RMS history is within 1 % of the
    CMPC's from step 10; its proposals carry no G-products."""
    from launcher.config import RunConfig
    from launcher.inproc import run_inproc_loop
    from launcher.system import build_system

    scenario = {2: "paper12", 4: "paper24"}[parts]
    rms, recs = {}, {}
    for controller in ("dmpc", "cmpc"):
        cfg = RunConfig(scenario=scenario, controller=controller, steps=25, estimator="truth",
                        transport="inproc", seed=0)
        system = build_system(cfg, models[parts])
        nodes = run_inproc_loop(system)
        rms[controller] = np.array([h["rms_m"] for h in nodes["plant"].history])
        recs[controller] = [r for r in nodes["coordinator"].records if r["kind"] == "step"]
        if controller == "dmpc":
            assert not system.settings.products
            sizes = [v[1] / v[0] for k, v in nodes["published"].items() if k.endswith("/proposal")]
            assert max(sizes) < 4096          # U_i*, its gradient, its extended block's rows
    off = np.abs(rms["dmpc"] - rms["cmpc"]) / rms["cmpc"]
    assert off[10:].max() < 0.01
    iterations = [r["iterations"] for r in recs["dmpc"]]
    assert np.mean(iterations) <= 3.0
    assert np.mean([r["converged"] for r in recs["dmpc"]]) >= 0.95


# --------------------------------------------------------------------------- 48 subsystems


@pytest.fixture(scope="module")
def model48():
    return build_model("paper48")


def test_paper48_is_paper24_with_each_quarter_cut_in_two():
    sc, sc24 = load_scenario("paper48"), load_scenario("paper24")
    assert sc.subsystems_per_sector == 8 and sc.n_subsystems == 48
    assert sc.actuators.layout == sc24.actuators.layout          # the same 120 actuators
    for field in ("geometry", "mesh", "laminate", "pzt", "support", "damping", "sensors", "target"):
        assert getattr(sc, field) == getattr(sc24, field), field
    # each of paper24's quarters (part q) holds parts 2q - 1 and 2q: 2 and 3 of its 5 actuators
    assert [(p + 1) // 2 for p in sc.actuators.parts] == list(sc24.actuators.parts)
    assert np.array_equal(np.bincount(sc.actuators.parts)[1:], [2, 3, 2, 3, 3, 2, 2, 3])
    assert sc.levels[0] == tuple((2 * q - 1, 2 * q) for q in range(1, 25))    # quarters
    above = tuple(tuple(tuple(sorted({(i + 1) // 2 for i in g})) for g in level) for level in sc.levels[1:])
    assert above == sc24.levels                          # sectors, pairs, all: paper24's, in quarters


def test_paper48_model_is_paper24s_plant(models, model48):
    m, m24 = model48, models[4]
    S = 48
    assert m.n_subsystems == S and len(m.K_sub) == S and m.n_inputs == 120
    assert m.n_dof == 9450 and m.n_obs == 168
    assert np.array_equal(np.bincount(m.actuator_subsystem, minlength=S + 1)[1:],
                          np.tile([2, 3, 2, 3, 3, 2, 2, 3], 6))
    assert np.all(np.diff(m.actuator_subsystem) >= 0)           # each subsystem's inputs consecutive
    assert np.array_equal((m.element_subsystem + 1) // 2, m24.element_subsystem)
    assert np.array_equal(np.bincount(m.element_subsystem)[1:], np.tile(EIGHTHS * 64, 6))
    # every actuator of paper48 is one of paper24's, on the same nodes, in the same quarter
    where = {tuple(p): j for j, p in enumerate(np.sort(m24.actuator_nodes, axis=1).tolist())}
    j24 = np.array([where[tuple(p)] for p in np.sort(m.actuator_nodes, axis=1).tolist()])
    assert sorted(j24.tolist()) == list(range(120))
    assert np.array_equal((m.actuator_subsystem + 1) // 2, m24.actuator_subsystem[j24])
    np.testing.assert_allclose(m.D, m24.D[:, j24], rtol=0, atol=1e-15 * abs(m24.D).max())
    for a, b in ((m.K, m24.K), (m.M, m24.M)):                   # the same sums, another order
        assert abs(a - b).max() <= 1e-12 * abs(b).max()
    assert np.array_equal(m.obs_nodes, m24.obs_nodes) and np.array_equal(m.target, m24.target)
    touched = np.zeros((m.nodes.shape[0], S + 1), dtype=bool)
    touched[m.triangles.reshape(-1), np.repeat(m.element_subsystem, 3)] = True
    assert np.all(touched[m.obs_nodes, m.obs_subsystem])
    assert np.all(touched[m.actuator_nodes, m.actuator_subsystem[:, None]])  # both ends inside
    assert np.array_equal((m.obs_subsystem - 1) // 8 + 1, sector_of_points(m.nodes[m.obs_nodes]))


def test_paper48_decomposition_tree(model48):
    m = model48
    tree = DecompositionTree.from_model(m)
    assert tree.n_substructures == 48 and tree.n_levels == 5
    assert tree.groups(2) == tuple((2 * q - 1, 2 * q) for q in range(1, 25))
    assert all(2 * q in tree.neighbors(2 * q - 1) for q in range(1, 25))   # a quarter's two parts touch
    F = m.D @ np.full(m.n_inputs, 100.0)
    x_ml = multilevel_solve(m.K_sub, F, tree)
    x = spla.spsolve(sp.csc_matrix(m.K), F)
    np.testing.assert_allclose(x_ml, x, rtol=1e-8, atol=1e-10 * np.abs(x).max())


@pytest.mark.slow
def test_48_agents_in_one_process_run_inside_the_box(model48):
    """48 agents (paper48), in process: the system builds and its first steps command
    voltages inside [0, 150] V that bring the RMS down."""
    from launcher.config import RunConfig
    from launcher.run import execute

    m = model48
    cfg = RunConfig(scenario="paper48", steps=3, estimator="truth", transport="inproc")
    assert cfg.n_agents == 48
    summary, records, traj = execute(cfg, model=m)
    assert summary["agents"] == 48 and summary["steps"] == 3 and not summary["failed_agents"]
    u = traj["u"]
    assert u.shape[1] == 120 and np.all(np.isfinite(u))
    assert np.all(u >= m.u_min) and np.all(u <= m.u_max) and u.max() > 100.0
    assert np.all(np.diff(traj["rms_m"]) < 0)                   # every step lowers the RMS
    steps = [r for r in records if r.get("kind") == "step"]
    assert len(steps) == 3 and all(r["live"] == [1] * 48 for r in steps)
