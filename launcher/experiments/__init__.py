"""`launch.py experiment NAME`: the paper's studies (Section V; docs/design.md sections 10, 11).

A registry `EXPERIMENTS` maps a name to a function ``(model, options) -> ExperimentResult``:

    table3  model check: uniform 30/70/140 V, max and RMS displacement (Table III, Fig. 6)
    table4  LS, PSO, CMPC, DMPC: RMS residual and on-line CPU time per step (Table IV)
    table5  DMPC with exterior free at level 1 / mixed / level 2 / top (Table V)
    table6  failed controllers {}, {1}, {1,3}, {1,2,4} as kill drills (Table VI)
    fig7    RMS residual over time and the initial / final residual fields (Fig. 7)
    fig8    voltages at convergence and one subset's voltage history (Fig. 8)
    fig9    cooperative iterations per step (Fig. 9)
    fig10   interaction modes all / neighbors / none beside CMPC (Fig. 10)
    moves   the paper's literal T = Ts with free moves against held blocks (docs/design.md section 5)
    cooperative  local vs cooperative cost and ω: iterations to reach the CMPC cost (beyond the paper)
    dynamics  settling, first-second mean, iterations of each controller (beyond the paper)
    robustness  the default DMPC on mismatched plants and under disturbances (beyond the paper)
    scaling  the default DMPC beside the CMPC at 6, 12, 24 agents: RMS histories, iterations
    all     everything, plus REPORT.md

Each result has rows (one per case) whose columns put the paper's value beside ours
(residuals in µm), notes saying how each figure is measured, PNG figures, and findings in plain
words. `write_result` writes DIR/NAME.md and DIR/NAME.csv. Closed-loop cases go through
`launcher.run.execute` (in-process bus by default; ``--transport`` is passed through); runs with
the same configuration are computed once per invocation. Residual figures are deterministic for
a given seed; CPU times are measurements and vary from run to run.

One module per study (NAME.py: its computing, table, figure and findings, the findings
formatted from the table's numbers), sharing `study` (Options, ExperimentResult, the static
limits), `cache` (the runs, through launcher.run.execute) and `report` (the files, REPORT.md);
the paper's numbers come from launcher/paper.py. A new study is one module and one line of
`EXPERIMENTS`.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from launcher.config import ConfigError
from launcher.experiments.cooperative import cooperative_iteration_study, exp_cooperative
from launcher.experiments.dynamics import exp_dynamics
from launcher.experiments.fig7 import exp_fig7
from launcher.experiments.fig8 import exp_fig8
from launcher.experiments.fig9 import exp_fig9
from launcher.experiments.fig10 import exp_fig10
from launcher.experiments.moves import exp_moves
from launcher.experiments.robustness import exp_robustness
from launcher.experiments.scaling import exp_scaling
from launcher.experiments.report import result_markdown, write_report, write_result
from launcher.experiments.study import (ExperimentError, ExperimentResult, Options, command_line,
                                        static_limit)
from launcher.experiments.table3 import exp_table3
from launcher.experiments.table4 import exp_table4
from launcher.experiments.table5 import exp_table5
from launcher.experiments.table6 import exp_table6
from launcher.prog import PROG

__all__ = ["EXPERIMENTS", "NAMES", "ExperimentError", "ExperimentResult", "Options",
           "cooperative_iteration_study", "experiment", "result_markdown", "run_experiments",
           "static_limit", "write_report", "write_result", "exp_table3", "exp_table4",
           "exp_table5", "exp_table6", "exp_fig7", "exp_fig8", "exp_fig9", "exp_fig10",
           "exp_moves", "exp_cooperative", "exp_dynamics", "exp_robustness", "exp_scaling"]

EXPERIMENTS = {
    "table3": exp_table3, "table4": exp_table4, "table5": exp_table5, "table6": exp_table6,
    "fig7": exp_fig7, "fig8": exp_fig8, "fig9": exp_fig9, "fig10": exp_fig10,
    "moves": exp_moves, "cooperative": exp_cooperative, "dynamics": exp_dynamics,
    "robustness": exp_robustness, "scaling": exp_scaling,
}
NAMES = tuple(EXPERIMENTS) + ("all",)


def run_experiments(names, options: Options, model=None) -> list:
    """Run the named experiments (``all`` expands to every one) and write their files."""
    from launcher.system import load_run_model

    if isinstance(names, str):
        names = [names]
    expanded = []
    for n in names:
        if n == "all":
            expanded += list(EXPERIMENTS)
        elif n in EXPERIMENTS:
            expanded.append(n)
        else:
            raise ExperimentError(f"unknown experiment {n!r}; choose from {', '.join(NAMES)}")
    options.out = Path(options.out)
    options.out.mkdir(parents=True, exist_ok=True)
    model = load_run_model(options.config()) if model is None else model
    t_all = time.perf_counter()
    results = []
    for name in expanded:
        t0 = time.perf_counter()
        options.say(f"[{name}] …")
        res = EXPERIMENTS[name](model, options)
        write_result(res, options.out)
        results.append(res)
        options.say(f"[{name}] done in {time.perf_counter() - t0:.1f} s → "
                    f"{options.out / (name + '.md')}")
    if "all" in names:
        write_report(results, options.out, options, model, time.perf_counter() - t_all)
    return results


def experiment(args) -> int:
    """CLI handler of `launch.py experiment NAME [--out DIR] [--steps K] [--transport T] [--seed N]`."""
    out = Path(args.out) if args.out else Path("runs") / f"experiments-{time.strftime('%Y%m%d-%H%M%S')}"

    def say(line):
        print(line, file=sys.stderr, flush=True)

    options = Options(out=out, steps=args.steps, transport=args.transport, seed=args.seed,
                      progress=say)
    options.command = command_line(args.name, options, out_given=args.out is not None)
    try:
        run_experiments([args.name], options)
    except (ConfigError, ExperimentError) as e:
        print(f"{PROG} experiment: error: {e}", file=sys.stderr)
        return 2
    print(f"results in {out}")
    return 0
