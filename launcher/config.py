"""Run configuration: the options of `launch.py run` (docs/design.md section 10), validated once.

`RunConfig` is a frozen dataclass; `add_run_arguments` declares the CLI options and
`config_from_args` turns parsed arguments into a RunConfig with clear errors for bad values.
"""
from __future__ import annotations

import argparse
import math
import re
from dataclasses import asdict, dataclass, field

from plant.simulator import DEFAULT_SUBSTEPS

CONTROLLERS = ("dmpc", "cmpc", "ls", "pso")
ESTIMATORS = ("kalman", "truth")
TRANSPORTS = ("zenoh", "inproc")
CLOCKS = ("sim", "realtime")


class ConfigError(ValueError):
    """A run option is invalid; the message names the option and the problem."""


@dataclass(frozen=True)
class AgentEvent:
    """``--kill I@K`` / ``--restart I@K``: agent I (1..S) before step K."""

    agent: int
    step: int

    @classmethod
    def parse(cls, text: str, option: str) -> "AgentEvent":
        m = re.fullmatch(r"\s*(\d+)\s*@\s*(\d+)\s*", text)
        if not m:
            raise ConfigError(f"{option} {text!r}: expected I@K, e.g. 1@50 (agent 1 before step 50)")
        return cls(int(m.group(1)), int(m.group(2)))


@dataclass(frozen=True)
class RunConfig:
    """Everything a closed-loop run needs besides the model (defaults: docs/design.md sections 3–7)."""

    scenario: str = "paper"
    steps: int = 200
    controller: str = "dmpc"
    agents: int = 6
    level: str = "top"
    interaction: str = "all"
    cost: str = "cooperative"
    exterior: str = "condensed"
    horizon: float | None = None      # None: 0.16 s (blocks) or Ts (free moves)
    points: int = 10
    blocks: int = 1
    moves: str = "blocks"
    omega: float | None = None        # None: 1/S
    pmax: int = 15
    eps: float = 1e-8
    policy: str = "zero"
    solver: str = "active-set"
    qu: float = 9e13
    qv: float = 1e8
    r: float = 0.01
    ts: float = 0.02
    estimator: str = "kalman"
    noise: float = 1e-5
    seed: int = 0
    plant_integrator: str = "dissipative"
    plant_substeps: int = DEFAULT_SUBSTEPS
    kill: tuple = field(default_factory=tuple)
    restart: tuple = field(default_factory=tuple)
    transport: str = "inproc"         # the CLI's default is zenoh; library callers opt in
    clock: str = "sim"

    def __post_init__(self):
        def bad(opt, problem):
            raise ConfigError(f"--{opt}: {problem}")

        if self.steps < 1:
            bad("steps", f"must be ≥ 1, got {self.steps}")
        if self.controller not in CONTROLLERS:
            bad("controller", f"must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.agents < 1:
            bad("agents", f"must be ≥ 1, got {self.agents}")
        if self.level != "top" and not (self.level.isdigit() and int(self.level) >= 1):
            bad("level", f"must be 1, 2, ... or top, got {self.level!r}")
        for opt, value in (("eps", self.eps), ("noise", self.noise)):
            if not (math.isfinite(value) and value >= 0):
                bad(opt, f"must be a finite number ≥ 0, got {value}")
        if self.omega is not None and not 0 < self.omega <= 1:
            bad("omega", f"must be in (0, 1], got {self.omega}")
        if self.pmax < 1:
            bad("pmax", f"must be ≥ 1, got {self.pmax}")
        if self.estimator not in ESTIMATORS:
            bad("estimator", f"must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.transport not in TRANSPORTS:
            bad("transport", f"must be one of {TRANSPORTS}, got {self.transport!r}")
        if self.clock not in CLOCKS:
            bad("clock", f"must be one of {CLOCKS}, got {self.clock!r}")
        if self.horizon is not None and not (math.isfinite(self.horizon) and self.horizon > 0):
            bad("horizon", f"must be a positive number of seconds, got {self.horizon}")
        if self.points < 1 or self.blocks < 1:
            bad("points" if self.points < 1 else "blocks", "must be ≥ 1")
        if self.plant_substeps < 1:
            bad("plant-substeps", f"must be ≥ 1, got {self.plant_substeps}")
        n_agents = 1 if self.controller == "cmpc" else self.agents
        for opt, events in (("kill", self.kill), ("restart", self.restart)):
            if events and self.controller not in ("dmpc", "cmpc"):
                bad(opt, f"needs an MPC controller, not {self.controller}")
            for ev in events:
                if not 1 <= ev.agent <= n_agents:
                    bad(opt, f"agent {ev.agent} is not one of 1..{n_agents}")
                if not 0 <= ev.step < self.steps:
                    bad(opt, f"step {ev.step} is not within 0..{self.steps - 1}")

    @property
    def n_agents(self) -> int:
        return 1 if self.controller == "cmpc" else self.agents

    @property
    def resolved_horizon(self) -> float:
        if self.horizon is not None:
            return self.horizon
        return self.ts if self.moves == "free" else 0.16

    def as_dict(self) -> dict:
        d = asdict(self)
        d["kill"] = [f"{e.agent}@{e.step}" for e in self.kill]
        d["restart"] = [f"{e.agent}@{e.step}" for e in self.restart]
        d["horizon"] = self.resolved_horizon
        return d


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 1, got {v}")
    return v


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number ≥ 0, got {text}")
    return v


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (also used by the role options)."""
    v = _nonneg_float(text)
    if v == 0:
        raise argparse.ArgumentTypeError("expected a number > 0")
    return v


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `launch.py run` (docs/design.md section 10)."""
    d = RunConfig()
    p.add_argument("--scenario", default=d.scenario, help="scenario name or FILE.toml (default: paper)")
    p.add_argument("--steps", type=_positive_int, default=d.steps, help="sampling steps (default 200)")
    p.add_argument("--controller", choices=CONTROLLERS, default=d.controller)
    p.add_argument("--agents", type=_positive_int, default=d.agents, help="number of agents S (default 6)")
    p.add_argument("--level", default=d.level, help="decomposition level of the models: 1, 2, ... or top")
    p.add_argument("--interaction", choices=("all", "neighbors", "none"), default=d.interaction)
    p.add_argument("--cost", choices=("cooperative", "local"), default=d.cost)
    p.add_argument("--exterior", choices=("condensed", "free"), default=d.exterior)
    p.add_argument("--horizon", type=positive_float, default=None,
                   help="prediction horizon T [s] (default 0.16; Ts with --moves free)")
    p.add_argument("--points", type=_positive_int, default=d.points, help="prediction points N (default 10)")
    p.add_argument("--blocks", type=_positive_int, default=d.blocks, help="input blocks Nu (default 1)")
    p.add_argument("--moves", choices=("blocks", "free"), default=d.moves)
    p.add_argument("--omega", type=positive_float, default=None, help="convex weight ω (default 1/S)")
    p.add_argument("--pmax", type=_positive_int, default=d.pmax, help="max iterations per step (15)")
    p.add_argument("--eps", type=_nonneg_float, default=d.eps, help="convergence threshold ε (1e-8)")
    p.add_argument("--policy", choices=("zero", "hold"), default=d.policy,
                   help="what a failed agent's actuators do (default zero: 0 V)")
    p.add_argument("--solver", choices=("active-set", "lemke"), default=d.solver,
                   help="box-QP method (lemke = the paper's LCP)")
    p.add_argument("--estimator", choices=ESTIMATORS, default=d.estimator)
    p.add_argument("--noise", type=_nonneg_float, default=d.noise, help="DIC noise σ [m] (1e-5)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--plant-integrator", choices=("dissipative", "paper"), default=d.plant_integrator)
    p.add_argument("--kill", action="append", default=[], metavar="I@K",
                   help="kill agent I before step K (repeatable)")
    p.add_argument("--restart", action="append", default=[], metavar="I@K",
                   help="restart agent I before step K (repeatable)")
    p.add_argument("--transport", choices=TRANSPORTS, default="zenoh",
                   help="zenoh: one OS process per role (default); inproc: one process")
    p.add_argument("--clock", choices=CLOCKS, default=d.clock)
    p.add_argument("--out", default=None, help="run directory (default runs/<timestamp>)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def config_from_args(args: argparse.Namespace) -> RunConfig:
    return RunConfig(
        scenario=args.scenario, steps=args.steps, controller=args.controller, agents=args.agents,
        level=str(args.level), interaction=args.interaction, cost=args.cost,
        exterior=args.exterior, horizon=args.horizon, points=args.points, blocks=args.blocks,
        moves=args.moves, omega=args.omega, pmax=args.pmax, eps=args.eps, policy=args.policy,
        solver=args.solver, estimator=args.estimator, noise=args.noise, seed=args.seed,
        plant_integrator=args.plant_integrator,
        kill=tuple(AgentEvent.parse(s, "--kill") for s in args.kill),
        restart=tuple(AgentEvent.parse(s, "--restart") for s in args.restart),
        transport=args.transport, clock=args.clock)
