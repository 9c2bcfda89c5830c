"""A plant that is not the controllers' model: mismatch and disturbances (docs/model.md,
"The plant is not the model"; docs/design.md section 3).

The controllers keep the nominal `ReflectorModel`; the simulated plant may differ from it by

- `PlantMismatch`: scale factors on the stiffness K, the mass M and the damping C, a common
  actuator-authority factor and a seeded per-actuator spread of D, a first-order lag of the
  amplifiers (time constant τ [s]), a finer FE mesh of the same reflector (`refined_model`);
- `PlantDisturbance`: an initial state (the released 1-g sag, or the first mode vibrating), a
  thermal drift of the shape (a through-thickness temperature gradient: a uniform change of
  curvature, over an orbit's cycle compressed in time), an impulse on the plate, and a step of
  the target.

Pure functions of the model and the options, no bus: `perturbed_model`, `refined_model`,
`thermal_shape`,
`initial_state`, `impulse_load`, `target_scale_at`. `STANDARD_MISMATCHES` names the standard
set (docs/model.md gives the source of each figure). Units SI: m, rad, s, V, N·s.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from plant.model import W, ReflectorModel

#: standard gravity [m/s²] (the sag released on orbit)
G0 = 9.80665


@dataclass(frozen=True)
class PlantMismatch:
    """How the plant differs from the nominal model (all 1 / 0: the nominal plant).

    M' = ``mass``·M, K' = ``stiffness``·K (every substructure alike), C' = ``damping``·C
    (Rayleigh γ' = damping·γ/mass, β' = damping·β/stiffness), D' = D·diag(a) with
    a_j = ``authority``·(1 + ``authority_spread``·ξ_j), ξ_j ~ U(−1, 1) drawn from
    ``seed``; ``lag_s`` τ: each amplifier's output follows its command as a first-order lag,
    u̇_a = (u_cmd − u_a)/τ (0: none); ``divisions``: the plant's FE mesh, that many divisions
    per sector side (`refined_model`; None: the model's own mesh), the factors applied to it."""

    stiffness: float = 1.0
    mass: float = 1.0
    damping: float = 1.0
    authority: float = 1.0
    authority_spread: float = 0.0
    lag_s: float = 0.0
    seed: int = 0
    divisions: int | None = None

    def __post_init__(self):
        for name in ("stiffness", "mass", "authority"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} scale must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"damping scale must be finite and >= 0, got {self.damping!r}")
        if not (0.0 <= self.authority_spread < 1.0):
            raise ValueError(f"authority spread must lie in [0, 1), got {self.authority_spread!r}")
        if not (math.isfinite(self.lag_s) and self.lag_s >= 0):
            raise ValueError(f"actuator lag must be finite and >= 0 s, got {self.lag_s!r}")
        if self.divisions is not None and not (isinstance(self.divisions, int)
                                               and self.divisions >= 2):
            raise ValueError(f"the plant's mesh divisions must be an integer >= 2, "
                             f"got {self.divisions!r}")

    @property
    def is_nominal(self) -> bool:
        return (self.stiffness, self.mass, self.damping, self.authority, self.authority_spread,
                self.lag_s, self.divisions) == (1.0, 1.0, 1.0, 1.0, 0.0, 0.0, None)

    def authority_factors(self, m: int) -> np.ndarray:
        """a (m,): the factor of each actuator's load per volt."""
        xi = np.random.default_rng(self.seed).uniform(-1.0, 1.0, m)
        return self.authority * (1.0 + self.authority_spread * xi)


def perturbed_model(model: ReflectorModel, mm: PlantMismatch) -> ReflectorModel:
    """The plant's model: ``model`` with M, K, C and D scaled as ``mm`` says (the mesh,
    observation points, target and bounds unchanged; ``mm.divisions`` is `refined_model`'s, which
    gives the ``model`` to scale). No scaling returns ``model``."""
    if mm.is_nominal or (mm.stiffness, mm.mass, mm.damping, mm.authority,
                         mm.authority_spread) == (1.0, 1.0, 1.0, 1.0, 0.0):
        return model
    a, b, c = mm.mass, mm.stiffness, mm.damping
    return dataclasses.replace(
        model, name=f"{model.name} (perturbed)",
        M=(a * model.M).tocsr(), K=(b * model.K).tocsr(),
        M_sub=tuple((a * Ms).tocsr() for Ms in model.M_sub),
        K_sub=tuple((b * Ks).tocsr() for Ks in model.K_sub),
        rayleigh_gamma=c * model.rayleigh_gamma / a, rayleigh_beta=c * model.rayleigh_beta / b,
        D=np.asarray(model.D, dtype=float) * mm.authority_factors(model.n_inputs)[None, :])


def refined_model(scenario, model: ReflectorModel, divisions: int) -> ReflectorModel:
    """The same reflector on a finer FE mesh: the scenario (a `plant.scenario.Scenario`, name or
    TOML) of ``model`` built with ``divisions`` element divisions per sector side, whose
    observation points and actuators are ``model``'s, in ``model``'s order (the rows of y and the
    columns of D the controllers expect), and whose hub clamp and damping law are ``model``'s
    too: every DOF clamped within the radius of ``model``'s outermost clamped node (the same
    clamped hexagon on a nested lattice; the scenario's ring rule would change it with the mesh)
    and Rayleigh γ, β as fitted on ``model`` (the same C = γM + βK, not a refit on the finer
    mesh's modes). What differs is the discretisation only: the DKT field between the nodes, the
    mass lumped on more nodes. ScenarioError when the finer mesh does not put every actuator end
    and observation point of ``model`` on a node (``divisions`` not a multiple of the model's)."""
    from plant.model import build_model
    from plant.scenario import MeshSpec, Scenario, ScenarioError, load_scenario

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    clamped = np.setdiff1d(np.arange(model.nodes.shape[0]), model.dof_nodes)
    hub = float(np.max(np.hypot(*model.nodes[clamped].T))) if clamped.size else 0.0
    fine = build_model(dataclasses.replace(
        sc, mesh=MeshSpec(int(divisions)),
        support=dataclasses.replace(sc.support, hub_radius_m=hub, min_rings=0)))
    tol = 1e-9 * float(np.max(np.abs(model.nodes)))
    where = f"{sc.source}: a plant mesh of {divisions} divisions"
    p0, p1 = model.nodes[model.obs_nodes], fine.nodes[fine.obs_nodes]
    dist = np.linalg.norm(p0[:, None, :] - p1[None, :, :], axis=2)
    order = np.argmin(dist, axis=1)
    if p0.shape != p1.shape or np.any(dist[np.arange(order.size), order] > tol)             or np.unique(order).size != order.size:
        raise ScenarioError(f"{where} does not have the model's observation points")
    if fine.actuator_nodes.shape != model.actuator_nodes.shape or np.any(
            np.abs(fine.nodes[fine.actuator_nodes] - model.nodes[model.actuator_nodes]) > tol):
        raise ScenarioError(f"{where} does not put the actuators' ends on the model's points")
    return dataclasses.replace(
        fine, name=f"{model.name} (plant mesh {divisions})", obs_nodes=fine.obs_nodes[order],
        obs_dofs=fine.obs_dofs[order], obs_subsystem=fine.obs_subsystem[order],
        target=np.asarray(fine.target)[order], rayleigh_gamma=model.rayleigh_gamma,
        rayleigh_beta=model.rayleigh_beta)


def lag_factor(lag_s: float, dt: float) -> float:
    """e^(−Δt/τ): the part of the amplifier's lag left after one sub-step Δt [s] (0 for τ = 0),
    u_a ← u_cmd + (u_a − u_cmd)·e^(−Δt/τ) (exact for a command held over the sub-step)."""
    return 0.0 if lag_s <= 0 else math.exp(-dt / lag_s)


# ----------------------------------------------------------------------------- disturbances

INITIAL_STATES = ("rest", "sag", "mode1")


@dataclass(frozen=True)
class PlantDisturbance:
    """What happens to the plant besides its commands (all off by default).

    ``initial`` "rest", "sag" (the plate starts deformed: the 1-g gravity sag of its lumped
    mass, released on orbit, at rest) or "mode1" (it starts vibrating: undeformed, with the
    velocity of its first mode), scaled to an RMS of ``initial_rms_m`` at the observation points
    (of the displacement for "sag", of the vibration's amplitude for "mode1");
    ``thermal_rms_m``: the thermal drift's peak RMS at the observation points, a uniform change
    of curvature (`thermal_shape`) that follows s(t) = (1 − cos 2πt/P)/2 with P =
    ``thermal_period_s``; ``impulse_step`` / ``impulse_ns``: at the start of that period, an
    impulse J [N·s] normal to the plate at the observation point nearest ``impulse_xy``;
    ``target_step`` / ``target_scale``: from that step the target is the nominal one times
    the scale (a refocus: focal length / scale)."""

    initial: str = "rest"
    initial_rms_m: float = 20e-6
    thermal_rms_m: float = 0.0
    thermal_period_s: float = 2.0
    impulse_step: int | None = None
    impulse_ns: float = 2e-3
    impulse_xy: tuple = (0.25, 0.0)
    target_step: int | None = None
    target_scale: float = 0.9

    def __post_init__(self):
        if self.initial not in INITIAL_STATES:
            raise ValueError(f"initial state must be one of {', '.join(INITIAL_STATES)}, "
                             f"got {self.initial!r}")
        if not (self.thermal_period_s > 0 and self.initial_rms_m >= 0 and self.thermal_rms_m >= 0):
            raise ValueError("thermal period must be > 0, the RMS amplitudes >= 0")

    @property
    def is_none(self) -> bool:
        return (self.initial == "rest" and self.thermal_rms_m == 0 and self.impulse_step is None
                and self.target_step is None)

    def thermal_level(self, t: float) -> float:
        """s(t) ∈ [0, 1]: the share of the thermal shape at time t [s]."""
        return 0.5 * (1.0 - math.cos(2.0 * math.pi * t / self.thermal_period_s))

    def target_scale_at(self, k: int) -> float:
        """The target's factor at step k (1 before ``target_step``)."""
        return self.target_scale if self.target_step is not None and k >= self.target_step else 1.0


def _w_field(model: ReflectorModel, w_nodes: np.ndarray, dwdx: np.ndarray,
             dwdy: np.ndarray) -> np.ndarray:
    """A free-DOF vector (n,) from nodal w, ∂w/∂x, ∂w/∂y (plant/dkt.py: θx = ∂w/∂y,
    θy = −∂w/∂x)."""
    nd, kind = model.dof_nodes, model.dof_kinds
    return np.where(kind == W, w_nodes[nd], np.where(kind == 1, dwdy[nd], -dwdx[nd]))


def thermal_shape(model: ReflectorModel, rms_m: float) -> np.ndarray:
    """x_T (n,): the uniform-curvature shape w = κ r²/2 (θx = κy, θy = −κx) that a
    through-thickness temperature gradient ΔT gives a symmetric laminate (κ = α ΔT / h),
    κ chosen so that its RMS at the observation points is ``rms_m``. The load K x_T has
    exactly x_T as its static response (relative to the clamped hub)."""
    x, y = model.nodes[:, 0], model.nodes[:, 1]
    unit = _w_field(model, 0.5 * (x * x + y * y), x, y)
    obs_rms = float(np.sqrt(np.mean(unit[model.obs_dofs] ** 2)))
    return unit * (rms_m / obs_rms)


def thermal_curvature(model: ReflectorModel, rms_m: float) -> float:
    """κ [1/m] of `thermal_shape` with that RMS."""
    x, y = model.nodes[model.obs_nodes, 0], model.nodes[model.obs_nodes, 1]
    return rms_m / float(np.sqrt(np.mean((0.5 * (x * x + y * y)) ** 2)))


def initial_state(model: ReflectorModel, dist: PlantDisturbance) -> tuple:
    """(x0, v0) (n,) each of ``dist.initial`` (zeros for "rest")."""
    n = model.n_dof
    if dist.initial == "rest" or dist.initial_rms_m == 0:
        return np.zeros(n), np.zeros(n)
    from plant.statics import lowest_eigenpairs, spd_factor

    obs = model.obs_dofs
    if dist.initial == "sag":
        g = np.where(model.dof_kinds == W, G0, 0.0)
        x = spd_factor(model.K).solve(model.M @ g)
        return x * (dist.initial_rms_m / float(np.sqrt(np.mean(x[obs] ** 2)))), np.zeros(n)
    w2, phi = lowest_eigenpairs(model.K, model.M, 1)
    shape = phi[:, 0] * (dist.initial_rms_m / float(np.sqrt(np.mean(phi[obs, 0] ** 2))))
    return np.zeros(n), float(np.sqrt(w2[0])) * shape


def impulse_dof(model: ReflectorModel, xy) -> int:
    """The w DOF (index into the free DOFs) of the observation point nearest ``xy`` [m]."""
    d = np.hypot(*(model.nodes[model.obs_nodes] - np.asarray(xy, dtype=float)).T)
    return int(model.obs_dofs[int(np.argmin(d))])


def impulse_velocity(model: ReflectorModel, dist: PlantDisturbance) -> np.ndarray:
    """Δv = M⁻¹ J (n,): the velocity jump of the impulse ``dist.impulse_ns`` [N·s]."""
    import scipy.sparse.linalg as spla

    J = np.zeros(model.n_dof)
    J[impulse_dof(model, dist.impulse_xy)] = dist.impulse_ns
    return np.asarray(spla.spsolve(model.M.tocsc(), J), dtype=float)


#: The standard set of mismatches an FE model of such a reflector carries (docs/model.md,
#: "The plant is not the model", gives the source of each figure): name → PlantMismatch.
STANDARD_MISMATCHES = {
    "nominal": PlantMismatch(),
    "stiffness +10 %": PlantMismatch(stiffness=1.10),
    "damping ×0.5": PlantMismatch(damping=0.5),
    "authority −10 %": PlantMismatch(authority=0.90),
    "authority spread ±10 %": PlantMismatch(authority_spread=0.10),
    "actuator lag 2 ms": PlantMismatch(lag_s=0.002),
    "FE mesh ×2 (32 divisions)": PlantMismatch(divisions=32),
    "combined": PlantMismatch(stiffness=1.05, mass=1.03, damping=0.7, authority=0.95,
                              authority_spread=0.10, lag_s=0.002),
}
