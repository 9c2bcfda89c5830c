"""What every study shares: `Options` (how this invocation runs its cases), `ExperimentResult`
(one study's table, notes, figures and findings), `ExperimentError`, and the static figures
several studies set beside their runs (the settled field under a command, the target on the
mesh, the bounded least-squares limits of docs/design.md section 8). Lengths in m unless a
name ends in ``_um``; voltages in V."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from launcher import figures, paper
from launcher.config import RunConfig
from launcher.experiments.cache import UM, RunCache

__all__ = ["UM", "DEFAULT_STEPS", "PAPER_SETTINGS", "command_line", "ExperimentError", "Options", "ExperimentResult",
           "static_field", "target_nodes", "static_limit", "bvls_limit_m", "paper_values"]

DEFAULT_STEPS = 200

#: the label of the rows and curves run with `Options.paper_config` (a "DMPC" without it is
#: the default DMPC of `launch.py run`)
PAPER_SETTINGS = "paper's settings (Nu = 1 over T = 0.16 s, N = 10, eq. 34 with ω = 1/6)"


class ExperimentError(ValueError):
    """An experiment cannot run as asked (unknown name, bad option)."""


@dataclass
class Options:
    """How to run the experiments: steps per closed loop (None: 200), transport, seed, the output
    directory; ``estimator`` / ``noise`` override the run defaults (tests use truth, 0);
    ``progress`` receives one line per case; ``runs`` the runs done so far (`RunCache`);
    ``command`` the command line that asked for them (REPORT.md's first line);
    ``mismatch_cases`` the names of plant/mismatch.py `STANDARD_MISMATCHES` that the robustness
    study and Table IV's perturbed rows run (None: robustness all of them, Table IV its own
    two); ``scaling_agents`` the agent counts of the scaling study (of 6, 12, 24)."""

    out: Path
    steps: int | None = None
    transport: str = "inproc"
    seed: int = 0
    estimator: str | None = None
    noise: float | None = None
    progress: Callable[[str], None] | None = None
    coop_iterations: int = 300
    command: str | None = None
    mismatch_cases: tuple | None = None
    scaling_agents: tuple = (6, 12, 24)
    load: tuple = field(default_factory=os.getloadavg)
    runs: RunCache = field(default_factory=RunCache)

    @property
    def n_steps(self) -> int:
        return DEFAULT_STEPS if self.steps is None else int(self.steps)

    def config(self, **overrides) -> RunConfig:
        """The run configuration of one case: the defaults of `launch.py run` (the DMPC a
        user runs), this invocation's options, overrides."""
        kw = dict(steps=self.n_steps, seed=self.seed, transport=self.transport)
        if self.estimator is not None:
            kw["estimator"] = self.estimator
        if self.noise is not None:
            kw["noise"] = self.noise
        kw.update(overrides)
        return RunConfig(**kw)

    def paper_config(self, **overrides) -> RunConfig:
        """`config` with the paper's MPC settings (launcher/paper.py `MPC`: one input block
        held over `HORIZON_S` with held blocks, N = 10, the convex combination of eq. 34):
        the rows labelled `PAPER_SETTINGS`."""
        kw = dict(paper.MPC)
        if overrides.get("moves", "blocks") == "blocks":
            kw["horizon"] = paper.HORIZON_S
        return self.config(**{**kw, **overrides})

    def say(self, line: str) -> None:
        if self.progress is not None:
            self.progress(line)


@dataclass
class ExperimentResult:
    """One study: ``rows`` (list of dicts, one per case) with ``columns`` in order, ``notes``
    (markdown sentences: how things are measured), ``figures`` (PNG paths), ``findings`` (plain
    words for REPORT.md), ``paper`` (what the paper item is)."""

    name: str
    title: str
    paper: str
    columns: list
    rows: list
    notes: list = field(default_factory=list)
    figures: list = field(default_factory=list)
    findings: list = field(default_factory=list)


def command_line(name: str, options: Options, out_given: bool = True) -> str:
    """The `experiment` command line that runs ``name`` with ``options`` (``--out`` when the
    user gave it; the other options where they differ from their defaults)."""
    import shlex

    from launcher.prog import INVOCATION

    args = ["experiment", name]
    if out_given:
        args += ["--out", str(options.out)]
    if options.steps is not None:
        args += ["--steps", str(options.steps)]
    if options.transport != "inproc":
        args += ["--transport", options.transport]
    if options.seed != 0:
        args += ["--seed", str(options.seed)]
    return f"{INVOCATION} {shlex.join(args)}"


def static_field(model, u: np.ndarray) -> np.ndarray:
    """Static z-displacement of every mesh node (n_nodes,) [m] under voltages u (m,) V
    (docs/design.md section 3 with ẍ = ẋ = 0): the settled plate under a held command."""
    from plant.statics import static_displacement

    return figures.nodal_w(model, static_displacement(model, np.asarray(u, dtype=float)))


def target_nodes(model, cfg: RunConfig) -> np.ndarray:
    """The target paraboloid z_d at every mesh node (n_nodes,) [m] of ``cfg``'s scenario."""
    from plant.scenario import load_scenario

    return figures.target_at_nodes(model, load_scenario(cfg.scenario).target.focal_length_m)


def static_limit(model, failed=()) -> tuple[float, float]:
    """Bounded least-squares limit (RMS, max |residual|) [m] with the inputs of the ``failed``
    subsystems fixed at 0 V (docs/design.md section 8; the static counterpart of Table VI)."""
    from scipy.optimize import lsq_linear
    from plant.statics import static_influence_matrix

    G = static_influence_matrix(model)
    alive = ~np.isin(model.actuator_subsystem, list(failed))
    s = 1.0 / float(np.max(np.abs(model.target)))
    sol = lsq_linear(G[:, alive] * s, model.target * s, bounds=(model.u_min, model.u_max),
                     method="bvls", tol=1e-12, max_iter=10_000)
    u = np.zeros(model.n_inputs)
    u[alive] = np.clip(sol.x, model.u_min, model.u_max)
    res = G @ u - model.target
    return float(np.sqrt(np.mean(res ** 2))), float(np.max(np.abs(res)))


def bvls_limit_m(model) -> float:
    """The model's bounded least-squares RMS limit [m] (plant/statics.py, all inputs free)."""
    from plant.statics import bounded_least_squares

    return bounded_least_squares(model).residual_rms_m


def paper_values(values) -> str:
    """The paper's values as the prose quotes them: two decimals, separated by " / "."""
    return " / ".join(f"{v:.2f}" for v in values)
