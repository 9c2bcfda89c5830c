"""Tests of plant/scenario.py: the TOML scenario format and its validation."""
import copy
import tomllib

import pytest

from plant.scenario import SCENARIO_DIR, ScenarioError, available_scenarios, load_scenario, parse_scenario

PAPER = SCENARIO_DIR / "paper.toml"


@pytest.fixture(scope="module")
def doc():
    with PAPER.open("rb") as fh:
        return tomllib.load(fh)


def test_paper_scenario_values():
    sc = load_scenario("paper")
    assert sc.name == "paper" and sc.source == str(PAPER)
    assert sc.geometry.apothem_m == pytest.approx(0.327, rel=1e-12)
    assert sc.laminate.angles_deg == (0, 45, -45, 90, 90, -45, 45, 0)
    assert sc.laminate.thickness_m == pytest.approx(1e-3, rel=1e-12)
    assert sc.pzt.force_per_volt == pytest.approx(26.53e9 * 113.10e-6 * 635e-12 / 0.10, rel=1e-12)
    assert sc.pzt.force_per_volt == pytest.approx(0.019, rel=0.01)
    assert sc.pzt.eccentricity_m == pytest.approx(0.005, rel=1e-12)
    assert (sc.pzt.voltage_min_v, sc.pzt.voltage_max_v) == (0.0, 150.0)
    assert len(sc.actuators.layout) == 5 and sc.actuators.frame == "sector"
    assert sc.sensors.noise_sigma_m == pytest.approx(1e-5, rel=1e-12)
    assert sc.target.focal_length_m == 100.0
    assert sc.levels == (((1, 2), (3, 4), (5, 6)), ((1, 2, 3, 4, 5, 6),))
    assert sc.damping.zeta == pytest.approx(0.015) and sc.damping.fit_modes == (1, 10)


def test_every_built_in_scenario_parses_with_an_actuator_in_every_subsystem():
    """paper, paper12, paper24 (5 actuators per subsystem) and paper48 (2 or 3)."""
    per_subsystem = {"paper": {5}, "paper12": {5}, "paper24": {5}, "paper48": {2, 3}}
    assert set(available_scenarios()) >= set(per_subsystem)
    for name, sizes in per_subsystem.items():
        sc = load_scenario(name)
        S, s = sc.n_subsystems, sc.subsystems_per_sector
        assert sc.levels[-1] == (tuple(range(1, S + 1)),), name
        parts = sc.actuators.parts or (1,) * len(sc.actuators.layout)
        counts = [parts.count(j) for j in range(1, s + 1)]     # per part of the sector
        assert set(counts) == sizes and sum(counts) * 6 == {6: 30, 12: 60, 24: 120, 48: 120}[S], name


def test_load_by_path_equals_by_name(tmp_path):
    assert load_scenario(PAPER) == load_scenario("paper")
    p = tmp_path / "mine.toml"
    p.write_bytes(PAPER.read_bytes())
    sc = load_scenario(str(p))
    assert sc.source == str(p) and sc.levels == load_scenario("paper").levels


def _mutate(doc, path, value=None, delete=False):
    d = copy.deepcopy(doc)
    node = d
    for k in path[:-1]:
        node = node[k]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


@pytest.mark.parametrize(
    "path, value, delete, words",
    [
        (("mesh", "divisionz"), 4, False, ["mesh.divisionz", "unknown key"]),
        (("colour",), "red", False, ["colour", "unknown"]),
        (("mesh", "divisions"), None, True, ["mesh.divisions", "missing key"]),
        (("pzt",), None, True, ["[pzt]", "missing section"]),
        (("mesh", "divisions"), "16", False, ["mesh.divisions", "integer"]),
        (("mesh", "divisions"), 16.0, False, ["mesh.divisions", "integer"]),
        (("pzt", "eccentricity_m"), -0.005, False, ["pzt.eccentricity_m", "> 0"]),
        (("pzt", "lumped_mass"), 1, False, ["pzt.lumped_mass", "true or false"]),
        (("pzt", "voltage_max_v"), -1.0, False, ["pzt.voltage_max_v", "exceed"]),
        (("laminate", "E1_pa"), True, False, ["laminate.E1_pa", "number"]),
        (("laminate", "angles_deg"), [], False, ["laminate.angles_deg"]),
        (("geometry", "inscribed_diameter_m"), float("nan"), False, ["geometry.inscribed_diameter_m", "finite"]),
        (("sensors", "max_radius_m"), 0.4, False, ["sensors.max_radius_m", "inscribed circle"]),
        (("support", "hub_radius_m"), 0.5, False, ["support.hub_radius_m", "apothem"]),
        (("target", "kind"), "sphere", False, ["target.kind", "paraboloid"]),
        (("actuators", "frame"), "polar", False, ["actuators.frame"]),
        (("actuators", "layout"), [{"start": [0.1, 0.0]}], False, ["actuators.layout[0].end", "missing"]),
        (("actuators", "layout"), [{"start": [0.1, 0.0], "end": [0.1]}], False, ["actuators.layout[0].end", "pair"]),
        (("actuators", "layout"), [{"start": [0.1, 0.0], "end": [0.1, 0.0]}], False, ["actuators.layout[0]", "coincide"]),
        (("damping", "gamma"), 0.5, False, ["[damping]", "either"]),
        (("damping", "fit_modes"), [3, 1], False, ["damping.fit_modes", "increasing"]),
        (("decomposition", "levels"), [[[1, 2], [3, 4], [5, 6]]], False, ["decomposition.levels", "single group"]),
        (("decomposition", "levels"), [[[1, 2, 3], [3, 4, 5, 6]], [[1, 2, 3, 4, 5, 6]]], False, ["level 2", "partition"]),
        (("decomposition", "levels"), [[[1, 2], [3, 4], [5, 7]], [[1, 2, 3, 4, 5, 6]]], False, ["level 2", "out of range"]),
        (("decomposition", "levels"), [[[1, 2], [3, 4], [5, 6]], [[1, 3], [2, 4, 5, 6]], [[1, 2, 3, 4, 5, 6]]], False,
         ["level 3", "splits a group"]),
    ],
)
def test_invalid_documents_name_file_key_and_problem(doc, path, value, delete, words):
    bad = _mutate(doc, path, value, delete)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(bad, "some/file.toml")
    msg = str(exc.value)
    assert msg.startswith("some/file.toml: ")
    for w in words:
        assert w in msg, msg


def test_gamma_beta_damping_accepted(doc):
    d = copy.deepcopy(doc)
    d["damping"] = {"gamma": 0.5, "beta": 1e-4}
    sc = parse_scenario(d, "x.toml")
    assert (sc.damping.gamma, sc.damping.beta, sc.damping.zeta) == (0.5, 1e-4, None)


def test_file_errors(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario 'nosuch'.*paper"):
        load_scenario("nosuch")
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "absent.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("name = 'x'\n[mesh\ndivisions = 3\n")
    with pytest.raises(ScenarioError, match=r"broken\.toml: not valid TOML"):
        load_scenario(broken)
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("divisions = 16", "divisions = 1"))
    with pytest.raises(ScenarioError, match=r"bad\.toml: mesh\.divisions: must be >= 2"):
        load_scenario(bad)
