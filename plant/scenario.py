"""Scenario files: the physical set-up of a reflector run (docs/design.md section 3).

A scenario is a TOML file (read with the standard library's ``tomllib``) with
the sections ``[geometry]``, ``[mesh]``, ``[laminate]``, ``[pzt]``,
``[actuators]``, ``[support]``, ``[damping]``, ``[sensors]``, ``[target]`` and
``[decomposition]``, and an optional ``[run]`` of run options for the scenario (keys are the
option names of launcher/config.py, which validates them); ``scenarios/paper.toml`` is the built-in "paper" scenario
and documents every key. ``decomposition.subsystems_per_sector`` (1, 2, 4 or 8;
default 1) splits every sector into that many level-1 substructures (plant/mesh.py
holds the regions and the numbering), for reflectors with 6·s agents:
``scenarios/paper12.toml`` (s = 2) and ``paper24.toml`` (s = 4), 5 actuators each, and
``paper48.toml`` (s = 8: paper24's plate and actuators, 2 or 3 per subsystem). Units are SI and part of the key names
(``_m``, ``_pa``, ``_v``, ``_kg_m3``, ...).

`load_scenario(name_or_path)` parses and validates a file into frozen
dataclasses. Unknown keys, missing keys, wrong types and out-of-range values
raise `ScenarioError` naming the file, the key and the problem; every number has a range
(`RANGES`, and relations such as a laminate thinner than a tenth of the apothem), so that no
value reaches the mesh or the element matrices that could break them. Nothing is cached.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from plant.mesh import N_SECTORS, SUBSYSTEMS_PER_SECTOR


def _scenario_dir() -> Path:
    """The built-in scenarios: ``scenarios/`` of the source tree (a checkout, an editable
    install), shipped in a wheel as the package data ``plant/scenarios/`` (pyproject.toml maps
    the package ``plant.scenarios`` to the top-level ``scenarios/`` directory)."""
    here = Path(__file__).resolve().parent
    installed = here / "scenarios"
    return installed if installed.is_dir() else here.parent / "scenarios"


SCENARIO_DIR = _scenario_dir()


class ScenarioError(ValueError):
    """A scenario file is missing, unreadable or invalid (message names file and key)."""


@dataclass(frozen=True)
class Geometry:
    """Flat regular hexagon; ``inscribed_diameter_m`` = 2 × apothem [m]."""

    inscribed_diameter_m: float

    @property
    def apothem_m(self) -> float:
        return 0.5 * self.inscribed_diameter_m


@dataclass(frozen=True)
class MeshSpec:
    """``divisions``: element divisions per sector side (6 n² triangles)."""

    divisions: int


@dataclass(frozen=True)
class Laminate:
    """Ply stack (listed from the top ply) and ply constants [Pa, kg/m³, m].

    E3, G13, G23 are the transverse properties of the paper's table; the
    Kirchhoff (DKT) bending model does not use them.
    """

    angles_deg: tuple
    ply_thickness_m: float
    E1_pa: float
    E2_pa: float
    E3_pa: float
    G12_pa: float
    G13_pa: float
    G23_pa: float
    nu12: float
    density_kg_m3: float

    @property
    def thickness_m(self) -> float:
        return self.ply_thickness_m * len(self.angles_deg)


@dataclass(frozen=True)
class Pzt:
    """PZT stack actuator constants and amplifier range.

    ``eccentricity_m``: distance of the actuator axis below the plate
    mid-plane; ``lumped_mass``: add the actuator's mass ρe·Ae·le, half to
    each end node's w DOF.
    """

    youngs_modulus_pa: float
    area_m2: float
    length_m: float
    d33_m_per_v: float
    density_kg_m3: float
    voltage_min_v: float
    voltage_max_v: float
    eccentricity_m: float
    lumped_mass: bool

    @property
    def force_per_volt(self) -> float:
        """Blocked force per volt F/V = Ee·Ae·d33/le [N/V] (docs/design.md section 3)."""
        return self.youngs_modulus_pa * self.area_m2 * self.d33_m_per_v / self.length_m

    @property
    def mass_kg(self) -> float:
        return self.density_kg_m3 * self.area_m2 * self.length_m


@dataclass(frozen=True)
class ActuatorSpec:
    """One actuator's nominal end points (x, y) [m]: in sector-local coordinates
    (x along the sector's centre line, y 90° counter-clockwise) when the layout
    frame is "sector", global otherwise. Snapped to mesh nodes by the model."""

    start: tuple
    end: tuple


@dataclass(frozen=True)
class Actuators:
    """``frame`` "sector": ``layout`` is repeated in every sector, rotated by
    (k − 1)·60°, actuators of sector k numbered after those of k − 1 and
    belonging to subsystem k; "global": ``layout`` lists every actuator in
    global coordinates, subsystem = sector of its midpoint.

    With s = ``subsystems_per_sector`` > 1, ``parts`` (len(layout),) holds the
    part 1..s of the sector (frame "sector") or the subsystem 1..6s (frame
    "global") of each actuator's nominal midpoint; () when s = 1."""

    frame: str
    layout: tuple
    parts: tuple = ()


@dataclass(frozen=True)
class Support:
    """Hub clamp: every DOF of the nodes within ``hub_radius_m`` of the centre
    and of the first ``min_rings`` rings of nodes around it."""

    hub_radius_m: float
    min_rings: int


@dataclass(frozen=True)
class Damping:
    """Rayleigh damping C = γM + βK: either given (``gamma``, ``beta``), or
    fitted so that modes ``fit_modes`` (1-based) get exactly ``zeta``."""

    zeta: float | None = None
    fit_modes: tuple | None = None
    gamma: float | None = None
    beta: float | None = None


@dataclass(frozen=True)
class Sensors:
    """DIC observation points: the regular triangular grid of side
    ``grid_spacing_m`` (aligned with the mesh) inside r ≤ ``max_radius_m``,
    each snapped to the nearest mesh node, clamped nodes left out; Gaussian
    measurement noise ``noise_sigma_m``."""

    grid_spacing_m: float
    max_radius_m: float
    noise_sigma_m: float


@dataclass(frozen=True)
class Target:
    """Paraboloid z = r²/(4 f) relative to the clamped hub, f = ``focal_length_m``."""

    kind: str
    focal_length_m: float


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; ``levels`` is the decomposition tree above level 1
    (one tuple of groups of level-1 ids 1..6s per level 2, 3, ...);
    ``subsystems_per_sector`` s splits each sector into s level-1
    substructures (plant/mesh.py)."""

    name: str
    description: str
    source: str
    geometry: Geometry
    mesh: MeshSpec
    laminate: Laminate
    pzt: Pzt
    actuators: Actuators
    support: Support
    damping: Damping
    sensors: Sensors
    target: Target
    levels: tuple
    subsystems_per_sector: int = 1
    run: dict = field(default_factory=dict, compare=False, hash=False)

    @property
    def n_subsystems(self) -> int:
        """Number S = 6·s of level-1 substructures (subsystems, agents)."""
        return N_SECTORS * self.subsystems_per_sector


# --------------------------------------------------------------------------- parsing helpers


class _Ctx:
    def __init__(self, file: str):
        self.file = file

    def error(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.file}: {key}: {problem}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(ctx, key, v, *, positive=False, nonneg=False, lo=None, hi=None) -> float:
    if not _is_number(v):
        raise ctx.error(key, f"must be a number, got {type(v).__name__} {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ctx.error(key, f"must be finite, got {v!r}")
    if positive and not v > 0:
        raise ctx.error(key, f"must be > 0, got {v!r}")
    if nonneg and v < 0:
        raise ctx.error(key, f"must be >= 0, got {v!r}")
    if lo is not None and v < lo:
        raise ctx.error(key, f"must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise ctx.error(key, f"must be <= {hi}, got {v!r}")
    return v


def _integer(ctx, key, v, *, lo=None, hi=None) -> int:
    if not isinstance(v, int) or isinstance(v, bool):
        raise ctx.error(key, f"must be an integer, got {type(v).__name__} {v!r}")
    if lo is not None and v < lo:
        raise ctx.error(key, f"must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise ctx.error(key, f"must be <= {hi}, got {v!r}")
    return int(v)


def _string(ctx, key, v, *, choices=None) -> str:
    if not isinstance(v, str):
        raise ctx.error(key, f"must be a string, got {type(v).__name__} {v!r}")
    if choices is not None and v not in choices:
        raise ctx.error(key, f"must be one of {sorted(choices)}, got {v!r}")
    return v


def _boolean(ctx, key, v) -> bool:
    if not isinstance(v, bool):
        raise ctx.error(key, f"must be true or false, got {type(v).__name__} {v!r}")
    return v


def _point(ctx, key, v) -> tuple:
    if not (isinstance(v, list) and len(v) == 2 and all(_is_number(c) for c in v)):
        raise ctx.error(key, f"must be a pair of numbers [x, y] in metres, got {v!r}")
    return tuple(_number(ctx, key, c) for c in v)


def _table(ctx, doc: dict, section: str, required: set, optional: set = frozenset()) -> dict:
    if section not in doc:
        raise ctx.error(f"[{section}]", "missing section")
    tab = doc[section]
    if not isinstance(tab, dict):
        raise ctx.error(f"[{section}]", f"must be a table, got {type(tab).__name__}")
    unknown = sorted(set(tab) - required - set(optional))
    if unknown:
        raise ctx.error(f"{section}.{unknown[0]}", f"unknown key (allowed: {', '.join(sorted(required | set(optional)))})")
    missing = sorted(required - set(tab))
    if missing:
        raise ctx.error(f"{section}.{missing[0]}", "missing key")
    return tab


#: The range of each kind of scenario number: wide enough for any reflector one would model,
#: narrow enough that the mesh, the element matrices (areas ~ length², stiffness ~ E·t³) and
#: the modal analysis stay inside double precision. A value outside is a one-line
#: ScenarioError, never a failure deep inside the model build.
RANGES = {
    "length": {"positive": True, "lo": 1e-6, "hi": 1e3},     # m: diameters, thickness, radii
    "area": {"positive": True, "lo": 1e-12, "hi": 1.0},      # m²
    "modulus": {"positive": True, "lo": 1e3, "hi": 1e13},    # Pa (soft foam … diamond)
    "density": {"positive": True, "lo": 1e-3, "hi": 1e5},    # kg/m³
    "d33": {"positive": True, "lo": 1e-15, "hi": 1e-6},      # m/V
    "voltage": {"lo": -1e5, "hi": 1e5},        # V
}
_LAMINATE_KINDS = {"ply_thickness_m": "length", "density_kg_m3": "density",
                   **{k: "modulus" for k in ("E1_pa", "E2_pa", "E3_pa", "G12_pa", "G13_pa", "G23_pa")}}
MAX_PLIES = 1000

_SECTIONS = ("geometry", "mesh", "laminate", "pzt", "actuators", "support", "damping", "sensors", "target", "decomposition")


def parse_scenario(doc: dict, source: str = "<scenario>") -> Scenario:
    """Validate a parsed TOML document ``doc`` (dict) into a `Scenario`;
    ``source`` names the file in error messages."""
    ctx = _Ctx(source)
    top_unknown = sorted(set(doc) - set(_SECTIONS) - {"name", "description", "run"})
    if top_unknown:
        raise ctx.error(top_unknown[0], f"unknown key or section (allowed: name, description, {', '.join(_SECTIONS)}, run)")
    run = doc.get("run", {})
    if not isinstance(run, dict):
        raise ctx.error("[run]", f"must be a table of run options, got {type(run).__name__}")
    if "name" not in doc:
        raise ctx.error("name", "missing key")
    name = _string(ctx, "name", doc["name"])
    description = _string(ctx, "description", doc.get("description", ""))

    t = _table(ctx, doc, "geometry", {"inscribed_diameter_m"})
    geometry = Geometry(_number(ctx, "geometry.inscribed_diameter_m", t["inscribed_diameter_m"], **RANGES["length"]))

    t = _table(ctx, doc, "mesh", {"divisions"})
    mesh = MeshSpec(_integer(ctx, "mesh.divisions", t["divisions"], lo=2, hi=200))

    t = _table(
        ctx, doc, "laminate",
        {"angles_deg", "ply_thickness_m", "E1_pa", "E2_pa", "E3_pa", "G12_pa", "G13_pa", "G23_pa", "nu12", "density_kg_m3"},
    )
    angles = t["angles_deg"]
    if not (isinstance(angles, list) and angles and all(_is_number(a) for a in angles)):
        raise ctx.error("laminate.angles_deg", f"must be a non-empty list of ply angles in degrees, got {angles!r}")
    if len(angles) > MAX_PLIES:
        raise ctx.error("laminate.angles_deg", f"at most {MAX_PLIES} plies, got {len(angles)}")
    for a in angles:
        _number(ctx, "laminate.angles_deg", a, lo=-360.0, hi=360.0)
    lam_vals = {k: _number(ctx, f"laminate.{k}", t[k], **RANGES[_LAMINATE_KINDS[k]]) for k in
                ("ply_thickness_m", "E1_pa", "E2_pa", "E3_pa", "G12_pa", "G13_pa", "G23_pa", "density_kg_m3")}
    laminate = Laminate(
        angles_deg=tuple(float(a) for a in angles),
        nu12=_number(ctx, "laminate.nu12", t["nu12"], lo=-1.0, hi=10.0),
        **lam_vals,
    )
    if laminate.thickness_m > 0.1 * geometry.apothem_m:
        raise ctx.error("laminate.ply_thickness_m", f"the laminate ({laminate.thickness_m:g} m) must be thinner than a tenth of "
                        f"the apothem {geometry.apothem_m:g} m (a Kirchhoff plate)")
    if laminate.nu12 ** 2 * laminate.E2_pa / laminate.E1_pa >= 1.0:
        raise ctx.error("laminate.nu12", "ply is not positive definite (nu12² E2/E1 >= 1)")

    t = _table(
        ctx, doc, "pzt",
        {"youngs_modulus_pa", "area_m2", "length_m", "d33_m_per_v", "density_kg_m3", "voltage_min_v",
         "voltage_max_v", "eccentricity_m", "lumped_mass"},
    )
    pzt = Pzt(
        youngs_modulus_pa=_number(ctx, "pzt.youngs_modulus_pa", t["youngs_modulus_pa"], **RANGES["modulus"]),
        area_m2=_number(ctx, "pzt.area_m2", t["area_m2"], **RANGES["area"]),
        length_m=_number(ctx, "pzt.length_m", t["length_m"], **RANGES["length"]),
        d33_m_per_v=_number(ctx, "pzt.d33_m_per_v", t["d33_m_per_v"], **RANGES["d33"]),
        density_kg_m3=_number(ctx, "pzt.density_kg_m3", t["density_kg_m3"], nonneg=True, hi=RANGES["density"]["hi"]),
        voltage_min_v=_number(ctx, "pzt.voltage_min_v", t["voltage_min_v"], **RANGES["voltage"]),
        voltage_max_v=_number(ctx, "pzt.voltage_max_v", t["voltage_max_v"], **RANGES["voltage"]),
        eccentricity_m=_number(ctx, "pzt.eccentricity_m", t["eccentricity_m"], **RANGES["length"]),
        lumped_mass=_boolean(ctx, "pzt.lumped_mass", t["lumped_mass"]),
    )
    if not pzt.voltage_max_v > pzt.voltage_min_v:
        raise ctx.error("pzt.voltage_max_v", f"must exceed voltage_min_v = {pzt.voltage_min_v}, got {pzt.voltage_max_v}")

    t = _table(ctx, doc, "actuators", {"frame", "layout"})
    frame = _string(ctx, "actuators.frame", t["frame"], choices={"sector", "global"})
    layout_raw = t["layout"]
    if not (isinstance(layout_raw, list) and layout_raw):
        raise ctx.error("actuators.layout", "must be a non-empty list of {start = [x, y], end = [x, y]} tables")
    layout = []
    for idx, item in enumerate(layout_raw):
        key = f"actuators.layout[{idx}]"
        if not isinstance(item, dict):
            raise ctx.error(key, f"must be a table {{start = [x, y], end = [x, y]}}, got {item!r}")
        extra = sorted(set(item) - {"start", "end"})
        if extra:
            raise ctx.error(f"{key}.{extra[0]}", "unknown key (allowed: start, end)")
        for k in ("start", "end"):
            if k not in item:
                raise ctx.error(f"{key}.{k}", "missing key")
        start, end = _point(ctx, f"{key}.start", item["start"]), _point(ctx, f"{key}.end", item["end"])
        for k, pt in (("start", start), ("end", end)):
            if math.hypot(*pt) > 2.0 * geometry.apothem_m:
                raise ctx.error(f"{key}.{k}", f"{pt} lies outside the reflector (more than twice its "
                                f"apothem {geometry.apothem_m:g} m from the centre)")
        if math.dist(start, end) <= 0:
            raise ctx.error(key, "start and end coincide")
        layout.append(ActuatorSpec(start, end))
    actuators = Actuators(frame=frame, layout=tuple(layout))

    t = _table(ctx, doc, "support", {"hub_radius_m", "min_rings"})
    support = Support(
        hub_radius_m=_number(ctx, "support.hub_radius_m", t["hub_radius_m"], nonneg=True),
        min_rings=_integer(ctx, "support.min_rings", t["min_rings"], lo=0, hi=mesh.divisions - 1),
    )
    if support.hub_radius_m >= geometry.apothem_m:
        raise ctx.error("support.hub_radius_m", f"must be below the apothem {geometry.apothem_m} m")

    t = _table(ctx, doc, "damping", set(), {"zeta", "fit_modes", "gamma", "beta"})
    if set(t) == {"zeta", "fit_modes"}:
        fm = t["fit_modes"]
        if not (isinstance(fm, list) and len(fm) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in fm)
                and 1 <= fm[0] < fm[1] <= 50):
            raise ctx.error("damping.fit_modes", f"must be two increasing mode numbers [i, j] in 1..50, got {fm!r}")
        damping = Damping(zeta=_number(ctx, "damping.zeta", t["zeta"], positive=True, hi=1.0), fit_modes=tuple(fm))
    elif set(t) == {"gamma", "beta"}:
        damping = Damping(
            gamma=_number(ctx, "damping.gamma", t["gamma"], nonneg=True, hi=1e6),
            beta=_number(ctx, "damping.beta", t["beta"], nonneg=True, hi=1.0),
        )
    else:
        raise ctx.error("[damping]", f"give either zeta and fit_modes, or gamma and beta; got keys {sorted(t)}")

    t = _table(ctx, doc, "sensors", {"grid_spacing_m", "max_radius_m", "noise_sigma_m"})
    sensors = Sensors(
        grid_spacing_m=_number(ctx, "sensors.grid_spacing_m", t["grid_spacing_m"], **RANGES["length"]),
        max_radius_m=_number(ctx, "sensors.max_radius_m", t["max_radius_m"], **RANGES["length"]),
        noise_sigma_m=_number(ctx, "sensors.noise_sigma_m", t["noise_sigma_m"], nonneg=True, hi=1.0),
    )
    if sensors.grid_spacing_m > geometry.apothem_m:
        raise ctx.error("sensors.grid_spacing_m", f"must not exceed the apothem {geometry.apothem_m:g} m")
    if sensors.max_radius_m > geometry.apothem_m * (1 + 1e-12):
        raise ctx.error("sensors.max_radius_m", f"must lie inside the inscribed circle (<= {geometry.apothem_m} m)")

    t = _table(ctx, doc, "target", {"kind", "focal_length_m"})
    target = Target(
        kind=_string(ctx, "target.kind", t["kind"], choices={"paraboloid"}),
        focal_length_m=_number(ctx, "target.focal_length_m", t["focal_length_m"], lo=1e-3, hi=1e9),
    )

    t = _table(ctx, doc, "decomposition", {"levels"}, {"subsystems_per_sector"})
    parts = 1
    if "subsystems_per_sector" in t:
        parts = _integer(ctx, "decomposition.subsystems_per_sector", t["subsystems_per_sector"])
        if parts not in SUBSYSTEMS_PER_SECTOR:
            raise ctx.error("decomposition.subsystems_per_sector",
                            f"must be one of {', '.join(map(str, SUBSYSTEMS_PER_SECTOR))}, got {parts}")
        if parts > 1 and mesh.divisions % 2:
            raise ctx.error("mesh.divisions", f"must be even with subsystems_per_sector = {parts}, got {mesh.divisions}")
        if parts == 8 and mesh.divisions % 4:
            raise ctx.error("mesh.divisions", f"must be a multiple of 4 with subsystems_per_sector = 8, got {mesh.divisions}")
    levels = parse_levels(ctx, t["levels"], N_SECTORS * parts)
    if parts > 1:
        actuators = Actuators(frame, actuators.layout, _actuator_parts(ctx, actuators, geometry, parts))

    return Scenario(
        name=name, description=description, source=source, geometry=geometry, mesh=mesh, laminate=laminate,
        pzt=pzt, actuators=actuators, support=support, damping=damping, sensors=sensors, target=target,
        levels=levels, subsystems_per_sector=parts, run=dict(run),
    )


def actuator_parts(scenario: "Scenario") -> tuple:
    """``scenario.actuators.parts`` recomputed and validated for a scenario
    built or edited in code (e.g. by ``dataclasses.replace``): part of the
    sector (frame "sector") or subsystem (frame "global") of every actuator's
    nominal midpoint; () when ``subsystems_per_sector`` is 1."""
    if scenario.subsystems_per_sector == 1:
        return ()
    return _actuator_parts(_Ctx(scenario.source), scenario.actuators, scenario.geometry, scenario.subsystems_per_sector)


def _actuator_parts(ctx, actuators: Actuators, geometry: Geometry, parts: int) -> tuple:
    """Part 1..``parts`` (frame "sector") or subsystem 1..6·parts (frame
    "global") of every actuator's nominal midpoint (plant/mesh.py regions);
    a midpoint on an internal boundary, or outside the sector in frame
    "sector", and a part or subsystem left without an actuator are errors."""
    import numpy as np

    from plant.mesh import sector_of_points, sector_rotation, subsector_of_local_points

    mid = np.array([[(a.start[0] + a.end[0]) / 2, (a.start[1] + a.end[1]) / 2] for a in actuators.layout])
    if actuators.frame == "sector":
        local, sector = mid, np.ones(len(mid), dtype=np.int64)
    else:
        sector = sector_of_points(mid)
        local = np.einsum("kji,kj->ki", np.stack([sector_rotation(int(k)) for k in sector]), mid)
    part = subsector_of_local_points(local, geometry.apothem_m, parts)
    for idx, pj in enumerate(part):
        if pj == 0:
            raise ctx.error(f"actuators.layout[{idx}]", f"midpoint {tuple(mid[idx])} lies on a boundary between "
                            f"two of the sector's {parts} subsystems; move it inside one")
        if pj < 0:
            raise ctx.error(f"actuators.layout[{idx}]", f"midpoint {tuple(mid[idx])} lies outside the sector triangle")
    if actuators.frame == "sector":
        ids, expect = part, parts
    else:
        ids, expect = (sector - 1) * parts + part, N_SECTORS * parts
    missing = sorted(set(range(1, expect + 1)) - set(int(i) for i in ids))
    if missing:
        what = "part of the sector" if actuators.frame == "sector" else "subsystem"
        raise ctx.error("actuators.layout", f"{what} {missing[0]} has no actuator (every subsystem needs its own)")
    return tuple(int(i) for i in ids)


def parse_levels(ctx, raw, n_sub: int) -> tuple:
    """Validate the decomposition tree above level 1 (docs/design.md section 4).

    ``raw``: list (levels 2, 3, ...) of lists of groups of level-1 ids 1..n_sub.
    Each level must partition 1..n_sub, each group must be a union of groups of
    the level below, and the last level must be one group (the whole reflector).
    Returns a tuple of tuples of sorted int tuples.
    """
    key = "decomposition.levels"
    if not (isinstance(raw, list) and raw):
        raise ctx.error(key, "must be a non-empty list of levels, each a list of groups of subsystem ids")
    everything = set(range(1, n_sub + 1))
    levels = []
    below = [frozenset([i]) for i in everything]
    for li, level in enumerate(raw):
        lkey = f"{key}[{li}] (level {li + 2})"
        if not (isinstance(level, list) and level):
            raise ctx.error(lkey, f"must be a non-empty list of groups, got {level!r}")
        groups = []
        for group in level:
            if not (isinstance(group, list) and group and all(isinstance(g, int) and not isinstance(g, bool) for g in group)):
                raise ctx.error(lkey, f"each group must be a non-empty list of integer ids, got {group!r}")
            bad = [g for g in group if g not in everything]
            if bad:
                raise ctx.error(lkey, f"subsystem id {bad[0]} out of range 1..{n_sub}")
            if len(set(group)) != len(group):
                raise ctx.error(lkey, f"group {group} repeats an id")
            groups.append(frozenset(group))
        flat = [g for grp in groups for g in grp]
        if len(flat) != len(set(flat)) or set(flat) != everything:
            raise ctx.error(lkey, f"groups must partition the subsystems 1..{n_sub} (each id exactly once)")
        for grp in groups:
            if not all(b <= grp or not (b & grp) for b in below):
                raise ctx.error(lkey, f"group {sorted(grp)} splits a group of the level below")
        levels.append(tuple(tuple(sorted(g)) for g in groups))
        below = groups
    if len(levels[-1]) != 1:
        raise ctx.error(key, "the last level must be a single group: the whole reflector")
    return tuple(levels)


def scenario_path(name_or_path: str | Path) -> Path:
    """Path of a scenario: a name of a file in ``scenarios/`` ("paper") or a path."""
    s = str(name_or_path)
    p = Path(s)
    if p.suffix == ".toml" or p.exists() or "/" in s or "\\" in s:
        return p
    return SCENARIO_DIR / f"{s}.toml"


def available_scenarios() -> list[str]:
    """Names of the built-in scenarios (files in ``scenarios/``)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario by built-in name ("paper") or TOML path."""
    path = scenario_path(name_or_path)
    if path.is_dir():
        raise ScenarioError(f"{path}: is a directory, not a scenario file (a model directory in the "
                            "export-model format is run with `launch.py run --model DIR`)")
    if not path.is_file():
        if path.parent == SCENARIO_DIR and path.suffix == ".toml" and not str(name_or_path).endswith(".toml"):
            raise ScenarioError(
                f"{path}: no such scenario {str(name_or_path)!r} (built-in: {', '.join(available_scenarios())}; or give a .toml path)"
            )
        raise ScenarioError(f"{path}: file not found")
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    return parse_scenario(doc, str(path))
