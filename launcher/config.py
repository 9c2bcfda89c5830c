"""Run configuration: every option of a closed-loop run, defined once (docs/design.md section 10).

`RunConfig` is a frozen dataclass whose fields are the run options. Each field is declared
with `option(default, help, ...)`, which records in the field's metadata everything the rest
of the program needs to know about it: its type, default, allowed values or range, help text
and which role processes use it. From that one table come

- the command line of `launch.py run` and of every role (`plant`, `coordinator`, `agent`):
  `add_run_arguments(parser, role)`; every option a role uses is also an option of `run`, which
  passes it on through ``run-config.json``;
- the ``[run]`` section of a scenario TOML (keys = field names, e.g. ``steps = 300``): default
  values for that scenario, below the command line (`config_from_args`, `run_section_values`);
- validation when a RunConfig is constructed (``RunConfig(policy="bogus")`` raises
  `ConfigError` naming ``--policy``), whoever constructs it: the CLI, a run-config.json, a
  library caller;
- ``run-config.json`` (`RunConfig.to_json` / `RunConfig.from_json`) and the summary's
  ``config`` (`RunConfig.as_dict`).

How to add an option (one entry, nothing else to touch for the CLI, TOML or JSON): add a field
to `RunConfig`, e.g.::

    tol: float = option(1e-6, "relative convergence tolerance", gt=0.0)

Keyword arguments of `option`: ``kind`` ("int", "float", "str", "bool", "events"; default:
the type of the default value), ``choices``, ``lo`` / ``hi`` (inclusive bounds), ``gt``
(exclusive lower bound), ``optional=True`` (None allowed: "a default that depends on other
options"; say which in the help), ``roles`` (the processes that use it; default all),
``flag`` (default ``--`` + the name with dashes), ``aliases`` (more flags), ``metavar``,
``cli_default`` (the command line's default when it differs from the library's), ``check``
(a function value -> problem text or None, for rules the keywords cannot say). Checks that
involve several options go in `RunConfig.__post_init__`. A field declared without `option`
still becomes an option (its type from the default, a generic help text); give it a help.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from bus_schemas.transport import PROCESS_TRANSPORT, TRANSPORTS
from controllers.estimator import FAST_STATE_NOISE_RATIO, STATE_NOISE_RATIO, SWITCH_NIS
from controllers.mpc import (COST_MODES, FREE_MOVES_POINTS, MOVE_MODES, MPCSettings,
                             default_block_periods)
from controllers.qp import QP_SOLVERS
from controllers.reduced_model import EXTERIOR_MODES, INTERACTION_MODES
from coordinator.iteration import COMBINERS, DEFAULT_TOL, FAILURE_POLICIES, STOP_RULES
from numerics.free_set import COARSE_CORRECTIONS
from plant.mismatch import INITIAL_STATES, PlantDisturbance, PlantMismatch
from plant.newmark import SETTINGS as NEWMARK_SETTINGS
from plant.node import CLOCKS, COORDINATOR_LOSS
from plant.simulator import DEFAULT_SUBSTEPS

CONTROLLERS = ("dmpc", "cmpc", "ls", "pso")
ESTIMATORS = ("kalman", "truth")
#: The role processes of a process run (launcher/roles.py starts them).
ROLES = ("plant", "coordinator", "agent")
#: The MPC's defaults, which are the run's (controllers/mpc.py).
_MPC = MPCSettings()


class ConfigError(ValueError):
    """A run option is invalid; the message names the option and the problem."""


@dataclass(frozen=True)
class DrillEvent:
    """``--kill I@K`` / ``--restart I@K`` / ``--hang I@K``: agent I (1..S) before step K;
    ``--kill coordinator@K`` / ``--kill plant@K``: that role (``agent`` is then its name)."""

    agent: int | str
    step: int

    ROLE_TARGETS = ("coordinator", "plant")

    @classmethod
    def parse(cls, text: str, option: str) -> "DrillEvent":
        m = re.fullmatch(r"\s*(\d+|coordinator|plant)\s*@\s*(\d+)\s*", str(text))
        if not m:
            raise ConfigError(f"{option} {text!r}: expected I@K, e.g. 1@50 (agent 1 before step 50)"
                              + (" or coordinator@K / plant@K" if option == "--kill" else ""))
        who = m.group(1)
        return cls(who if who in cls.ROLE_TARGETS else int(who), int(m.group(2)))

    def __str__(self) -> str:
        return f"{self.agent}@{self.step}"


_NO_DEFAULT = object()


@dataclass(frozen=True)
class Option:
    """What the program knows of one run option (see the module docstring)."""

    name: str
    default: Any
    help: str
    kind: str
    choices: tuple = ()
    lo: float | None = None
    hi: float | None = None
    gt: float | None = None
    optional: bool = False
    roles: tuple = ROLES
    flag: str = ""
    aliases: tuple = ()
    metavar: str | None = None
    cli_default: Any = _NO_DEFAULT
    check: Callable | None = None

    @property
    def flags(self) -> tuple:
        return (self.flag or "--" + self.name.replace("_", "-"), *self.aliases)

    @property
    def command_line_default(self):
        return self.default if self.cli_default is _NO_DEFAULT else self.cli_default

    def validate(self, value, where: str):
        """``value`` checked and normalized (ints given for floats become floats, "I@K" strings
        become DrillEvents); ConfigError ``where: problem`` otherwise."""
        def bad(problem):
            raise ConfigError(f"{where}: {problem}")

        if value is None:
            if self.optional:
                return None
            bad("must be given (no default)")
        k = self.kind
        if k == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                bad(f"expected an integer, got {value!r}")
        elif k == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                bad(f"expected a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                bad(f"expected a finite number, got {value}")
        elif k == "str":
            if not isinstance(value, str):
                bad(f"expected a string, got {value!r}")
        elif k == "bool":
            if not isinstance(value, bool):
                bad(f"expected true or false, got {value!r}")
        elif k == "events":
            if isinstance(value, (str, DrillEvent)):
                value = (value,)
            if not isinstance(value, (list, tuple)):
                bad(f"expected a list of I@K, got {value!r}")
            value = tuple(e if isinstance(e, DrillEvent) else DrillEvent.parse(e, self.flags[0])
                          for e in value)
        if self.choices and value not in self.choices:
            bad(f"must be one of {', '.join(map(str, self.choices))}; got {value!r}")
        if self.lo is not None and value < self.lo:
            bad(f"must be ≥ {self.lo:g}, got {value:g}")
        if self.hi is not None and value > self.hi:
            bad(f"must be ≤ {self.hi:g}, got {value:g}")
        if self.gt is not None and not value > self.gt:
            bad(f"must be > {self.gt:g}, got {value:g}")
        if self.check is not None:
            problem = self.check(value)
            if problem:
                bad(problem)
        return value

    def parse_text(self, text: str):
        """A command-line string as this option's value (argparse type)."""
        try:
            if self.kind == "int":
                try:
                    value = int(text)
                except ValueError:
                    raise ConfigError(f"expected an integer, got {text!r}") from None
            elif self.kind == "float":
                try:
                    value = float(text)
                except ValueError:
                    raise ConfigError(f"expected a number, got {text!r}") from None
            elif self.kind == "events":
                return DrillEvent.parse(text, self.flags[0])
            else:
                value = text
            return self.validate(value, "value")
        except ConfigError as e:
            raise argparse.ArgumentTypeError(str(e).removeprefix("value: ")) from None


def option(default, help: str, **kw):
    """A RunConfig field that is a run option (see the module docstring)."""
    return field(default=default, metadata={"option": kw | {"help": help}})


def _periods_check(value: str):
    parts = value.split(",")
    if not all(p.strip().isdigit() and int(p) >= 1 for p in parts):
        return f"expected whole numbers ≥ 1 separated by commas, e.g. 1,1,2,4; got {value!r}"
    return None


def _level_check(value: str):
    if value != "top" and not (value.isdigit() and int(value) >= 1):
        return f"must be 1, 2, ... or top, got {value!r}"
    return None


#: The state share of the one Kalman gain of lower-level or free-exterior models.
ONE_GAIN_STATE_NOISE_RATIO = 0.1


def kalman_defaults(exact: bool) -> dict:
    """The Kalman options' defaults (docs/design.md section 7) for agents whose models are the
    top level with the exterior condensed (``exact``: the plant's own model, condensed) or not.
    Exact: two gains (`controllers.estimator.STATE_NOISE_RATIO`, `FAST_STATE_NOISE_RATIO`; one
    gain cannot meet both the impulse and the thermal drift goals) and a disturbance walk of
    1.0 σ (a model error is the plant's, taken up in a few steps). Lower levels or a free
    exterior: one gain of 0.1 and a walk of 0.1 σ: their own large dynamic model error keeps
    the innovation above any switch (the fast gain would be used at every step) and a fast
    disturbance would chase it (docs/model.md, docs/performance.md)."""
    if exact:
        return dict(kalman_disturbance=1.0, kalman_state=STATE_NOISE_RATIO,
                    kalman_fast=FAST_STATE_NOISE_RATIO)
    return dict(kalman_disturbance=0.1, kalman_state=ONE_GAIN_STATE_NOISE_RATIO, kalman_fast=0.0)


#: The longest run: its trajectory is kept in memory (K × (inputs + observations) numbers,
#: 1.6 GB for the paper case at this K) and sent at the end.
MAX_STEPS = 1_000_000


@dataclass(frozen=True)
class RunConfig:
    """Everything a closed-loop run needs besides the model (defaults: docs/design.md sections 3–7).

    The fields are the run options (module docstring: how to add one)."""

    # -- what runs --------------------------------------------------------------------------
    scenario: str = option("paper", "scenario: a built-in name, a FILE.toml or a model "
                           "directory (export-model format)", aliases=("--model",),
                           metavar="NAME|FILE|DIR")
    steps: int = option(200, "sampling steps K", lo=1, hi=MAX_STEPS, metavar="K")
    controller: str = option("dmpc", "controller", choices=CONTROLLERS)
    agents: int | None = option(None, "number of agents S (default: the scenario's number of "
                                "subsystems)", kind="int", optional=True, lo=1, metavar="S")
    # -- the agents' models and MPC ------------------------------------------------------------
    level: str = option("top", "decomposition level of the agents' models: 1, 2, ... or top",
                        check=_level_check, roles=("agent",))
    interaction: str = option(INTERACTION_MODES[0], "whose inputs an agent predicts with",
                              choices=INTERACTION_MODES, roles=("agent",))
    cost: str = option(_MPC.cost, "agent cost: cooperative (Σ of all) or local",
                       choices=COST_MODES, roles=("agent",))
    exterior: str = option(EXTERIOR_MODES[0], "the rest of the structure in an agent's model",
                           choices=EXTERIOR_MODES, roles=("agent",))
    horizon: float | None = option(None, f"prediction horizon T [s] (default {_MPC.horizon:g}, "
                                   "above one period of the first mode; Ts with --moves free)",
                                   kind="float", optional=True, gt=0.0, metavar="T")
    points: int | None = option(None, f"prediction points N (default {_MPC.points}: η = "
                                f"{1e3 * _MPC.eta:g} ms resolves the modes up to 10 Hz; "
                                f"{FREE_MOVES_POINTS} with --moves free)", kind="int",
                                optional=True, lo=1, metavar="N")
    blocks: int | None = option(None, "NU input blocks of equal length (e.g. "
                                f"{round(_MPC.horizon / _MPC.ts)} over the default horizon: one "
                                "sampling period each; 1 = one held input); default: the uneven "
                                "blocks of --block-periods", kind="int", optional=True, lo=1,
                                metavar="NU")
    block_periods: str | None = option(None, "input blocks of uneven length, their sampling "
                                       "periods from the first, e.g. 1,1,1,1,2,2,4,4 (the "
                                       "default over the default horizon: four one-period "
                                       "blocks, then pairs of doubling length, the last cut to "
                                       "fit the horizon)", kind="str", optional=True,
                                       check=_periods_check, metavar="P,P,...")
    moves: str = option(_MPC.moves, "input parametrization (free = the paper's literal moves)",
                        choices=MOVE_MODES)
    qu: float = option(_MPC.qu, "MPC weight Qu on the displacement outputs", lo=0.0,
                       roles=("agent",))
    qv: float = option(_MPC.qv, "MPC weight Qv on the velocity outputs", lo=0.0,
                       roles=("agent",))
    r: float = option(_MPC.r, "MPC weight R on the inputs", gt=0.0, roles=("agent",))
    solver: str = option(_MPC.solver, "box-QP method (lemke = the paper's LCP)",
                         choices=tuple(QP_SOLVERS), roles=("agent",))
    overlap: int = option(_MPC.overlap, "K: each agent also solves for the K actuators of other agents "
                          "most coupled to its own (its extended block) and sends that best "
                          "response as one more direction for the subspace combination; 0 = "
                          "its own block only (the paper's proposals)", lo=0,
                          roles=("agent",), metavar="K")
    # -- the cooperative iteration (coordinator) ---------------------------------------------------
    omega: float | None = option(None, "convex weight ω (default 1/S)", kind="float", optional=True, gt=0.0,
                                 hi=1.0, roles=("coordinator",), metavar="W")
    pmax: int = option(15, "max iterations per step", lo=1, roles=("coordinator",),
                       metavar="P")
    eps: float = option(1e-8, "jacobi's convergence threshold ε on ρ_i = ‖U_i^p − U_i^{p−1}‖",
                        lo=0.0, roles=("coordinator",), metavar="E")
    combine: str = option(tuple(COMBINERS)[0], "combination rule of the cooperative iteration: subspace "
                          "(exact minimisation over the agents' directions and the previous "
                          "step) or jacobi (the paper's eq. 34 with ω)",
                          choices=tuple(COMBINERS), roles=("coordinator",))
    coarse: str = option(COARSE_CORRECTIONS[0], "subspace's coarse correction after each "
                         "combination: free-set (Newton's method on the moves inside the box, "
                         "with the shared Hessian G: the plate's long-range coupling) or none",
                         choices=COARSE_CORRECTIONS, roles=("coordinator",))
    stop: str = option(STOP_RULES[0], "subspace's stop test: gap (the estimated distance of the "
                       "predicted cost to the CMPC optimum, extrapolated from the decreases of "
                       "the last two iterations, at most TOL times the cost) or decrease (the "
                       "iteration lowered the predicted cost by less than TOL times the cost)",
                       choices=STOP_RULES, roles=("coordinator",))
    tol: float | None = option(None, "subspace's stop tolerance, relative to the predicted cost "
                               "(the predicted mean-square shape error over the horizon); "
                               f"default {DEFAULT_TOL['gap']:g} for --stop gap (within "
                               f"{100 * DEFAULT_TOL['gap']:g} percent of the optimum), "
                               f"{DEFAULT_TOL['decrease']:g} for --stop decrease; 1e-8 runs to "
                               "the paper's precision", kind="float", optional=True, lo=0.0,
                               roles=("coordinator",), metavar="TOL")
    policy: str = option(FAILURE_POLICIES[0], "what a failed agent's actuators do (zero: 0 V; "
                         "hold: last command)", choices=FAILURE_POLICIES, roles=("coordinator",))
    iteration_deadline: float | None = option(
        None, "seconds the coordinator waits for an iteration's proposals (default 1.0 in "
        "--clock sim, 0.5·Ts in --clock realtime)", kind="float", optional=True, gt=0.0,
        roles=("coordinator",), metavar="S")
    step_budget: float | None = option(
        None, "--clock realtime: the coordinator sends the command after S seconds of "
        "iterating (default 0.5·Ts)", kind="float", optional=True, gt=0.0, roles=("coordinator",),
        metavar="S")
    ready_timeout: float | None = option(
        None, "seconds the coordinator waits for every agent (default max(60, 10·S)); the "
        "plant and the agents wait that long plus 30 s for the coordinator", kind="float",
        optional=True, gt=0.0, roles=ROLES, metavar="S")
    allow_missing: bool = option(
        False, "go on without roles that never joined: the coordinator starts without the "
        "agents it has not seen by --ready-timeout (the plant follows; agents keep waiting for "
        "the coordinator); without it that is an error (exit 1, the summary names them)",
        roles=ROLES)
    # -- the plant ---------------------------------------------------------------------------
    ts: float = option(_MPC.ts, "sampling period Ts [s]", gt=0.0)
    estimator: str = option("kalman", "agents' state estimate (truth = the plant's state)",
                            choices=ESTIMATORS)
    noise: float | None = option(None, "DIC noise σ [m] (default: the scenario's "
                                 "sensors.noise_sigma_m, 1e-5 for paper)", kind="float",
                                 optional=True, lo=0.0, metavar="SIGMA")
    seed: int = option(0, "random seed (DIC noise, PSO)", metavar="N")
    kalman_disturbance: float | None = option(
        None, "the Kalman filter's output-disturbance model: std of its random walk per period "
        "as a multiple of σ (larger: a model error or drift is taken up faster, the noise passes "
        "more; docs/model.md, 'The plant is not the model'); default 1.0 with the top-level "
        "condensed models, 0.1 with lower levels or a free exterior (their own large dynamic "
        "model error, which a fast disturbance would chase)", kind="float", optional=True,
        gt=0.0, roles=("agent",), metavar="R")
    kalman_state: float | None = option(
        None, "the Kalman filter's state model (its slow gain): RMS at the observed points of "
        "the one-period response to its random load, as a multiple of σ (larger: an impulse's "
        "ringing is taken up faster, the DIC noise passes more into the commands; docs/model.md, "
        f"'The plant is not the model'); default {STATE_NOISE_RATIO:g} with the top-level "
        f"condensed models, {ONE_GAIN_STATE_NOISE_RATIO:g} with lower levels or a free exterior",
        kind="float", optional=True, gt=0.0, roles=("agent",), metavar="R")
    kalman_fast: float | None = option(
        None, "the second Kalman gain, of state-model share R (as --kalman-state), used while "
        "the innovation's mean square per point exceeds --kalman-switch σ² and for 4 steps "
        "after: an impulse taken up fast, little DIC noise passed otherwise (docs/model.md); 0: "
        f"one gain; default {FAST_STATE_NOISE_RATIO:g} with the top-level condensed models, 0 "
        "with lower levels or a free exterior (their own model error keeps the innovation "
        "above the switch)", kind="float", optional=True, lo=0.0, roles=("agent",),
        metavar="R")
    kalman_switch: float = option(
        SWITCH_NIS, "the innovation's mean square per observation point, in units of σ², above "
        "which the fast gain is used (white DIC noise: 1)", kind="float", gt=0.0,
        roles=("agent",), metavar="X")
    plant_integrator: str = option("dissipative", "the plant's Newmark rule",
                                   choices=tuple(NEWMARK_SETTINGS), roles=("plant", "agent"))
    plant_substeps: int = option(DEFAULT_SUBSTEPS, "plant integration steps per Ts", lo=1,
                                 roles=("plant", "agent"), metavar="N")
    on_coordinator_loss: str = option(COORDINATOR_LOSS[0], "what the plant's amplifier does "
                                      "if the coordinator dies", choices=COORDINATOR_LOSS,
                                      roles=("plant",))
    # -- the plant as it differs from the controllers' model (plant/mismatch.py) -------------
    plant_stiffness: float = option(1.0, "the plant's stiffness K as a multiple of the model's "
                                    "(the controllers keep the model)", gt=0.0,
                                    roles=("plant",), metavar="F")
    plant_mass: float = option(1.0, "the plant's mass M as a multiple of the model's", gt=0.0,
                               roles=("plant",), metavar="F")
    plant_damping: float = option(1.0, "the plant's damping C as a multiple of the model's",
                                  lo=0.0, roles=("plant",), metavar="F")
    plant_authority: float = option(1.0, "the plant's load per volt D as a multiple of the "
                                    "model's (every actuator)", gt=0.0, roles=("plant",),
                                    metavar="F")
    plant_authority_spread: float = option(0.0, "per-actuator spread S of the load per volt: "
                                           "actuator j's factor 1 + S·ξ_j, ξ_j ~ U(−1, 1) drawn "
                                           "from --plant-seed", lo=0.0, hi=0.9,
                                           roles=("plant",), metavar="S")
    plant_lag: float = option(0.0, "first-order lag τ [s] of the plant's amplifiers (0: none)",
                              lo=0.0, roles=("plant",), metavar="TAU")
    plant_seed: int = option(0, "seed of the plant's per-actuator authority spread",
                             roles=("plant",), metavar="N")
    plant_divisions: int | None = option(
        None, "the plant's FE mesh: N element divisions per sector side, a multiple of the "
        "scenario's (the same reflector, actuators and observation points on a finer mesh; the "
        "controllers keep the scenario's; default: the scenario's mesh)", kind="int",
        optional=True, lo=2, roles=("plant",), metavar="N")
    initial_state: str = option("rest", "the plate at step 0: at rest, deformed by its released "
                                "1-g sag, or vibrating in its first mode", choices=INITIAL_STATES,
                                roles=("plant",))
    initial_rms: float = option(20e-6, "RMS [m] at the observation points of --initial-state "
                                "(the sag's displacement, the vibration's amplitude)", lo=0.0,
                                roles=("plant",), metavar="M")
    thermal_rms: float = option(0.0, "peak RMS [m] at the observation points of the thermal "
                                "drift (a uniform change of curvature, (1 − cos 2πt/P)/2)",
                                lo=0.0, roles=("plant",), metavar="M")
    thermal_period: float = option(2.0, "period P [s] of the thermal cycle (an orbit compressed "
                                   "in time)", gt=0.0, roles=("plant",), metavar="P")
    impulse_at: int | None = option(None, "an impulse normal to the plate at the start of step "
                                    "K's period (default: none)", kind="int", optional=True,
                                    lo=0, roles=("plant",), metavar="K")
    impulse: float = option(2e-3, "the impulse J [N·s] of --impulse-at, at the observation "
                            "point nearest (0.25, 0) m", gt=0.0, roles=("plant",), metavar="J")
    target_step_at: int | None = option(None, "from step K the target is --target-scale times "
                                        "the scenario's (a refocus; default: none)", kind="int",
                                        optional=True, lo=0, roles=("plant", "agent"),
                                        metavar="K")
    target_scale: float = option(0.9, "the target's factor from --target-step-at on", gt=0.0,
                                 roles=("plant", "agent"), metavar="F")
    # -- drills and the runtime ----------------------------------------------------------------
    kill: tuple = option((), "kill agent I, or the coordinator or the plant "
                         "(coordinator@K, plant@K), before step K (repeatable)", kind="events",
                         roles=(), metavar="I@K")
    restart: tuple = option((), "restart agent I before step K (repeatable)", kind="events",
                            roles=(), metavar="I@K")
    hang: tuple = option((), "freeze agent I (SIGSTOP) before step K until the run ends (or "
                         "its --resume): a hung agent whose token stays (repeatable)",
                         kind="events", roles=(), metavar="I@K")
    resume: tuple = option((), "let agent I hung by --hang go on (SIGCONT) before step K "
                           "(repeatable)", kind="events", roles=(), metavar="I@K")
    lie: tuple = option((), "agent I turns insider from step K: its proposals are crafted "
                        "(a huge finite gradient, the far bound for its own actuators and an "
                        "extended-block direction that moves every actuator there with a zero "
                        "product) and so are its rows of the shared prior (each moved by 1e-6), "
                        "its key and token its own; with the subspace rule's shared cost the "
                        "coordinator refuses it and the other agents its rows (repeatable)", kind="events", roles=("agent",), metavar="I@K")
    transport: str = option("inproc", "zenoh: one OS process per role; inproc: one process",
                            choices=tuple(TRANSPORTS), cli_default=PROCESS_TRANSPORT,
                            roles=())
    clock: str = option(CLOCKS[0], "sim: as fast as the computation allows; realtime: every Ts",
                        choices=CLOCKS)
    idle_timeout: float = option(120.0, "a role process exits when no message arrived for S "
                                 "seconds", gt=0.0, metavar="S")

    def __post_init__(self):
        for opt in options():
            value = opt.validate(getattr(self, opt.name), opt.flags[0])
            object.__setattr__(self, opt.name, value)
        if self.blocks is not None and self.block_periods is not None:
            raise ConfigError("--blocks and --block-periods: give one of them (even blocks, or "
                              "the periods of each block)")
        if self.noise is None:
            object.__setattr__(self, "noise", scenario_noise(self.scenario))
        exact = self.level == "top" and self.exterior == "condensed"
        for name, value in kalman_defaults(exact).items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        if self.agents is None:
            object.__setattr__(self, "agents", scenario_subsystems(self.scenario))
        elif self.controller == "dmpc":
            check_agents(self.scenario, self.agents)
        n_agents = self.n_agents
        for opt, events in (("--kill", self.kill), ("--restart", self.restart),
                            ("--hang", self.hang), ("--resume", self.resume),
                            ("--lie", self.lie)):
            if events and self.controller not in ("dmpc", "cmpc"):
                raise ConfigError(f"{opt}: needs an MPC controller, not {self.controller}")
            for ev in events:
                if (isinstance(ev.agent, str) or opt in ("--hang", "--resume")) \
                        and self.transport != PROCESS_TRANSPORT:
                    raise ConfigError(f"{opt} {ev}: a process drill, needs --transport "
                                      f"{PROCESS_TRANSPORT}")
                if isinstance(ev.agent, str):
                    if opt != "--kill":
                        raise ConfigError(f"{opt} {ev}: only --kill takes a role "
                                          f"({', '.join(DrillEvent.ROLE_TARGETS)})")
                elif not 1 <= ev.agent <= n_agents:
                    raise ConfigError(f"{opt} {ev}: agent {ev.agent} is not one of 1..{n_agents}")
                if not 0 <= ev.step < self.steps:
                    raise ConfigError(f"{opt} {ev}: step {ev.step} is not within "
                                      f"0..{self.steps - 1}")
        if self.plant_divisions is not None:
            check_plant_divisions(self.scenario, self.plant_divisions, self.estimator)
        check_restarts(self.kill, self.restart)
        check_resumes(self.hang, self.resume)

    @property
    def plant_mismatch(self) -> PlantMismatch:
        """How the plant differs from the model (plant/mismatch.py)."""
        return PlantMismatch(stiffness=self.plant_stiffness, mass=self.plant_mass,
                             damping=self.plant_damping, authority=self.plant_authority,
                             authority_spread=self.plant_authority_spread,
                             lag_s=self.plant_lag, seed=self.plant_seed,
                             divisions=self.plant_divisions)

    @property
    def plant_disturbance(self) -> PlantDisturbance:
        """What happens to the plant besides its commands (plant/mismatch.py)."""
        return PlantDisturbance(initial=self.initial_state, initial_rms_m=self.initial_rms,
                                thermal_rms_m=self.thermal_rms,
                                thermal_period_s=self.thermal_period,
                                impulse_step=self.impulse_at, impulse_ns=self.impulse,
                                target_step=self.target_step_at,
                                target_scale=self.target_scale)

    def lie_from(self, agent: int) -> int | None:
        """The step from which agent ``agent`` sends crafted proposals (``--lie I@K``), or None."""
        steps = [ev.step for ev in self.lie if ev.agent == agent]
        return min(steps) if steps else None

    @property
    def shared_cost(self) -> bool:
        """Every agent minimises the same function (the CMPC's, scaled by 1/S): the top level
        with interaction ``all`` and the cooperative cost, or one agent (docs/design.md
        section 6)."""
        return self.n_agents == 1 or (
            self.level == "top" and self.interaction == "all" and self.cost == "cooperative")

    @property
    def combine_rule(self) -> str:
        """The combination rule the run uses: ``combine``, except that ``subspace`` needs a
        shared cost and falls back to ``jacobi`` without one (`combine_note` says so)."""
        return "jacobi" if self.combine == "subspace" and not self.shared_cost else self.combine

    @property
    def combine_note(self) -> str | None:
        if self.combine_rule == self.combine:
            return None
        return (f"--combine subspace needs one cost shared by all agents (level top, interaction "
                f"all, cost cooperative); level {self.level}, interaction {self.interaction}, "
                f"cost {self.cost} give each agent its own: combining by jacobi (eq. 34)")

    @property
    def n_agents(self) -> int:
        return 1 if self.controller == "cmpc" else self.agents

    @property
    def resolved_horizon(self) -> float:
        if self.horizon is not None:
            return self.horizon
        return self.ts if self.moves == "free" else _MPC.horizon

    @property
    def resolved_points(self) -> int:
        if self.points is not None:
            return self.points
        return FREE_MOVES_POINTS if self.moves == "free" else _MPC.points

    @property
    def resolved_block_periods(self) -> tuple:
        """The periods of each input block, or () for even blocks (``--blocks``), the paper's
        free moves, or a horizon that is not a whole number of periods (the MPC says so)."""
        if self.moves == "free" or self.blocks is not None:
            return ()
        if self.block_periods is not None:
            return tuple(int(p) for p in self.block_periods.split(","))
        periods = self.resolved_horizon / self.ts
        if abs(periods - round(periods)) > 1e-9 * max(1.0, periods) or round(periods) < 1:
            return ()
        return default_block_periods(round(periods))

    @property
    def resolved_blocks(self) -> int:
        """Nu: the number of input blocks (moves ``blocks``)."""
        periods = self.resolved_block_periods
        even = round(_MPC.horizon / _MPC.ts)         # one block per period of the default T
        return len(periods) if periods else (self.blocks if self.blocks is not None else even)

    def to_json(self) -> dict:
        """The options as JSON values (None: the default that depends on other options)."""
        return {opt.name: ([str(e) for e in getattr(self, opt.name)] if opt.kind == "events"
                           else getattr(self, opt.name)) for opt in options()}

    @classmethod
    def from_json(cls, d: dict, source: str) -> "RunConfig":
        """A RunConfig from `to_json` output (run-config.json); unknown keys are errors."""
        if not isinstance(d, dict):
            raise ConfigError(f"{source}: expected a JSON object of run options")
        unknown = sorted(set(d) - set(option_names()))
        if unknown:
            raise ConfigError(f"{source}: {unknown[0]}: unknown run option")
        return cls(**d)

    def as_dict(self) -> dict:
        """The summary's ``config``: `to_json` with the horizon resolved."""
        d = self.to_json()
        d["horizon"] = self.resolved_horizon
        d["points"] = self.resolved_points
        d["blocks"] = self.resolved_blocks
        d["block_periods"] = ",".join(map(str, self.resolved_block_periods)) or None
        return d


def _check_ends(begins, ends, same_step: bool, error) -> None:
    """Each drill of ``ends`` (I@K) ends a state that a drill of ``begins`` (I@J) put agent I in,
    with J ≤ K if ``same_step`` (at one step the beginning first) else J < K, and that no drill
    of ``ends`` ended since; ConfigError(``error(I, K)``) otherwise."""
    b = 0 if same_step else 1                # the rank of a beginning within one step
    order = sorted([(e.step, b, e.agent) for e in begins] +
                   [(e.step, 1 - b, e.agent) for e in ends], key=lambda x: (x[0], x[1]))
    inside = set()
    for step, rank, agent in order:
        if rank == b:
            inside.add(agent)
        elif agent in inside:
            inside.discard(agent)
        else:
            raise ConfigError(error(agent, step))


def check_restarts(kills, restarts) -> None:
    """Each ``--restart I@K`` restarts an agent that is dead by then: killed by a ``--kill I@J``
    with J ≤ K (a kill and a restart at one step: the kill first) and not restarted since;
    ConfigError otherwise (a restart of a running agent would start it twice)."""
    _check_ends(kills, restarts, True, lambda agent, step: (
        f"--restart {agent}@{step}: agent {agent} is running then; a restart needs an earlier "
        f"--kill {agent}@K (K ≤ {step})"))


def check_resumes(hangs, resumes) -> None:
    """Each ``--resume I@K`` lets go an agent hung by then: by a ``--hang I@J`` with J < K and
    not resumed since; ConfigError otherwise."""
    _check_ends(hangs, resumes, False, lambda agent, step: (
        f"--resume {agent}@{step}: agent {agent} is not hung then; a resume needs an earlier "
        f"--hang {agent}@K (K < {step})"))


@functools.cache
def options() -> tuple[Option, ...]:
    """The option table: one `Option` per RunConfig field, in declaration order."""
    out = []
    for f in dataclasses.fields(RunConfig):
        meta = dict(f.metadata.get("option") or {})
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kind = meta.pop("kind", None) or {bool: "bool", int: "int", float: "float",
                                           str: "str", tuple: "events"}.get(type(default))
        if kind is None:
            raise TypeError(f"RunConfig.{f.name}: give option(..., kind=...) for a default "
                            f"of {default!r}")
        meta.setdefault("help", f.name.replace("_", " "))
        out.append(Option(name=f.name, default=default, kind=kind, **meta))
    return tuple(out)


def option_names() -> tuple[str, ...]:
    return tuple(o.name for o in options())


def option_by_name(name: str) -> Option:
    return {o.name: o for o in options()}[name]


# ----------------------------------------------------------------- the scenario's subsystems
@functools.lru_cache(maxsize=64)
def _source_info(name: str, stamp) -> tuple:
    from launcher.sources import source_info

    return source_info(name)


def _stamp(name: str):
    from launcher.sources import source_path

    try:
        st = source_path(name).stat()
        return (st.st_mtime_ns, st.st_size)
    except OSError:
        return None


def scenario_info(name: str) -> tuple:
    """(number of subsystems, the scenario's ``[run]`` values, its DIC noise σ [m]) of a
    scenario or model directory; ConfigError (naming --scenario) when it cannot be read."""
    from plant.model import ModelFormatError
    from plant.scenario import ScenarioError

    try:
        return _source_info(name, _stamp(name))
    except (ScenarioError, ModelFormatError) as e:
        raise ConfigError(f"--scenario {name}: {e}") from None


def check_plant_divisions(scenario: str, divisions: int, estimator: str) -> None:
    """``--plant-divisions N``: ConfigError unless the scenario is a scenario (not a model
    directory: no mesh to refine), N a multiple > 1 of its ``mesh.divisions`` (the nested lattice
    keeps its nodes, so the actuators and observation points stay on nodes) and the estimator
    not truth (which reads the plant's state in the model's DOFs)."""
    from launcher.sources import is_model_dir
    from plant.scenario import ScenarioError, load_scenario

    if is_model_dir(scenario):
        raise ConfigError(f"--plant-divisions {divisions}: --scenario {scenario} is a model "
                          "directory, whose mesh cannot be refined: give a scenario")
    try:
        n = load_scenario(scenario).mesh.divisions
    except ScenarioError as e:
        raise ConfigError(f"--scenario {scenario}: {e}") from None
    if divisions % n or divisions == n:
        raise ConfigError(f"--plant-divisions {divisions}: must be a multiple of the scenario's "
                          f"{n} divisions (2×, 3×, …), so that its actuators and observation "
                          "points stay on nodes")
    if estimator == "truth":
        raise ConfigError(f"--plant-divisions {divisions}: --estimator truth reads the plant's "
                          "state in the model's DOFs; a finer plant has others (use kalman)")


def scenario_subsystems(name: str) -> int:
    return scenario_info(name)[0]


def scenario_noise(name: str) -> float:
    """The DIC noise σ [m] of a scenario (``sensors.noise_sigma_m``) or model directory."""
    return scenario_info(name)[2]


def check_agents(scenario: str, agents: int) -> None:
    """DMPC runs one agent per subsystem: ConfigError when ``agents`` is not the scenario's
    number of subsystems, saying which scenarios have that many."""
    S = scenario_subsystems(scenario)
    if agents == S:
        return
    from plant.scenario import available_scenarios

    fits = []
    for name in available_scenarios():
        try:
            if scenario_subsystems(name) == agents:
                fits.append(name)
        except ConfigError:
            continue
    hint = (f"scenario {' or '.join(fits)} has {agents}" if fits
            else "no built-in scenario has " + str(agents))
    raise ConfigError(f"--agents {agents}: DMPC runs one agent per subsystem and scenario "
                      f"{scenario!r} has {S} (agents 1..{S}); leave --agents out to follow the "
                      f"scenario ({hint})")


def run_section_values(scenario: str) -> dict:
    """The scenario's ``[run]`` section, validated against the option table."""
    return dict(scenario_info(scenario)[1])


def validate_run_section(section: dict, source: str) -> dict:
    """Check a ``[run]`` table (keys: option names) value by value; ConfigError naming
    ``source: run.key``. The scenario itself cannot be set there."""
    if not isinstance(section, dict):
        raise ConfigError(f"{source}: [run]: must be a table of run options")
    table = {o.name: o for o in options()}
    out = {}
    for key, value in section.items():
        if key not in table or key == "scenario":
            allowed = ", ".join(n for n in table if n != "scenario")
            raise ConfigError(f"{source}: run.{key}: unknown run option (allowed: {allowed})")
        out[key] = table[key].validate(value, f"{source}: run.{key}")
    return out


# ------------------------------------------------------------------------------ command line
def _help(opt: Option, role: str | None) -> str:
    text = opt.help
    default = opt.command_line_default
    if default is not None and default != () and "default" not in text:
        text += f" (default {default:g})" if isinstance(default, float) else f" (default {default})"
    if role is not None and opt.roles and role not in opt.roles:
        text += f" [used by: {', '.join(opt.roles)}]"
    return text


def add_run_arguments(p: argparse.ArgumentParser, role: str | None = None) -> None:
    """Every run option (docs/design.md section 10) on ``p``: `launch.py run` (``role`` None)
    or a hand-started role, which takes the same options as `run` so that one command line
    serves every host (the help names the roles that use each). Options not given are absent
    from the parsed namespace; `config_from_args` fills them in."""
    g = p.add_argument_group("run options (also the [run] section of a scenario TOML)")
    for opt in options():
        kw = dict(help=_help(opt, role), default=argparse.SUPPRESS, dest=opt.name)
        if opt.metavar:
            kw["metavar"] = opt.metavar
        if opt.kind == "bool":
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = opt.parse_text
        if opt.kind == "events":
            kw["action"] = "append"
        if opt.choices:
            kw["choices"] = opt.choices
            kw.pop("metavar", None)
        g.add_argument(*opt.flags, **kw)


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The RunConfig of parsed arguments: the table's (command-line) defaults, then the
    scenario's ``[run]`` section, then the options given."""
    given = {o.name: getattr(args, o.name) for o in options() if hasattr(args, o.name)}
    scenario = given.get("scenario", option_by_name("scenario").default)
    kw = {o.name: o.command_line_default for o in options()}
    kw.update(run_section_values(scenario))
    kw.update(given)
    kw["scenario"] = scenario
    return RunConfig(**kw)


def load_run_config(path) -> RunConfig:
    """RunConfig from a run-config.json written by `write_run_config`."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"--run-config {path}: {e}") from None
    return RunConfig.from_json(d, f"--run-config {path}")


def write_run_config(cfg: RunConfig, path) -> None:
    Path(path).write_text(json.dumps(cfg.to_json(), indent=2) + "\n")


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return v
