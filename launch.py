#!/usr/bin/env python3
"""reflector-dmpc command line (docs/design.md section 10).

    python launch.py                 # = run: DMPC on the paper scenario, 6 agents
    python launch.py --steps 50      # options without a command are options of run
    python launch.py run [options]   # one closed-loop run (see --help)
    python launch.py experiment NAME # a study of the paper (table3 … cooperative, all)
    python launch.py model-info      # the FE model's summary
    python launch.py export-model --out DIR
    python launch.py keys --out DIR  # CA + one certificate per role (mutual TLS, ACL)
    python launch.py router --keys DIR --listen tls/0.0.0.0:7447   # hub of hand-started roles
    python launch.py monitor [--connect EP] [--namespace NS]   # live table of a run
    python launch.py plot RUN_DIR    # PNGs of a finished run (RUN_DIR/plots/)
    python launch.py plant|coordinator|agent --id I ...        # one role, for several hosts
"""
from __future__ import annotations

import argparse
import os
import sys

# One BLAS thread per process: the roles run side by side on few cores, and their dense
# matrices are small (multithreaded OpenBLAS measured ~8× slower per call under that load).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


from launcher.prog import PROG  # noqa: E402  (after the BLAS settings)


class OneLineParser(argparse.ArgumentParser):
    """argparse with errors on one line (and exit code 2): the problem and where help is."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Physics-guided distributed MPC of a smart antenna reflector. "
                    f"With no COMMAND, {PROG} runs `run` (the main job: DMPC on the paper "
                    f"scenario, 6 agents); options given without a command are options of run "
                    f"({PROG} --steps 50 = {PROG} run --steps 50).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    from launcher.cli_args import add_bus_arguments
    from launcher.config import add_run_arguments, option_by_name
    from launcher.roles import ROLES, add_role_arguments

    p = sub.add_parser("run", help="one closed-loop run (default: DMPC, paper scenario, 6 agents)")
    add_run_arguments(p)
    from launcher.run import RUN_FORCE_HELP, add_launcher_arguments

    add_bus_arguments(p, force_help=RUN_FORCE_HELP)

    add_launcher_arguments(p)
    p.set_defaults(handler="launcher.run:run")

    for role in ROLES:
        p = sub.add_parser(role, help=f"run only the {role} role (for several hosts)")
        add_role_arguments(p, role)

    p = sub.add_parser("experiment", help="reproduce one of the paper's studies (tables, figures)")
    from launcher.experiments import NAMES as EXPERIMENT_NAMES

    p.add_argument("name", choices=EXPERIMENT_NAMES,
                   help="study to run (all = every one + REPORT.md)")
    p.add_argument("--out", default=None, help="output directory (default runs/experiments-<time>)")
    p.add_argument("--steps", type=int, default=None, help="steps per closed loop (default 200)")
    p.add_argument("--transport", choices=option_by_name("transport").choices, default="inproc",
                   help="bus of the closed loops: inproc (default, one process) or zenoh "
                        "(every role a process, as in run)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the DIC noise and of PSO (default 0; same seed, same residuals)")
    p.set_defaults(handler="launcher.experiments:experiment")

    p = sub.add_parser("keys", help="make a keystore: a CA and one certificate per role "
                                     "(mutual TLS + access control of a run)")
    p.add_argument("--out", required=True, metavar="DIR", help="new keystore directory")
    p.add_argument("--agents", type=int, default=6, help="agents S of the runs (default 6)")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="extra subjectAltName (host name or IP of a role's host; repeatable)")
    p.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    p.set_defaults(handler="launcher.keys:keys_main")

    p = sub.add_parser("router", help="the meeting point of hand-started roles on several "
                                       "hosts (forwards under the run's ACL)")
    add_bus_arguments(p)
    p.set_defaults(handler="launcher.router:router")

    p = sub.add_parser("model-info", help="build the FE model and print its summary")
    p.add_argument("--scenario", default="paper", help="scenario name or FILE.toml (default: paper)")
    p.set_defaults(handler="launcher.model_cmds:model_info")

    p = sub.add_parser("export-model", help="write the FE model as Matrix Market + model.json")
    p.add_argument("--scenario", default="paper", help="scenario name or FILE.toml (default: paper)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(handler="launcher.model_cmds:export_model")

    p = sub.add_parser("monitor", help="attach to a running system and show a live table")
    add_bus_arguments(p)
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds and print the final table")
    p.add_argument("--once", action="store_true",
                   help="no live display: gather briefly (or for --duration), print one table")
    p.add_argument("--run", metavar="PID|DIR", default=None,
                   help="which run of this machine (its launcher's pid or run directory; "
                        "default: the one started from this terminal, else the only one)")
    # a monitor is interactive: an endpoint where nothing answers is said within 5 s
    p.set_defaults(handler="launcher.monitor:monitor", connect_timeout=5.0)

    p = sub.add_parser("plot", help="PNGs of a finished run: RMS, voltages, surface, iterations "
                                     "(RUN_DIR/plots/)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (runs/<timestamp> or --out)")
    p.set_defaults(handler="launcher.plot:plot_main")

    p = sub.add_parser("bench", help="speed and scaling benchmarks: DIR/bench.json + bench.md")
    p.add_argument("--quick", action="store_true", help="a short version (for tests)")
    p.add_argument("--out", default=None, help="output directory (default runs/bench-<time>)")
    p.set_defaults(handler="benchmarks.bench:bench")
    return parser


def _resolve(handler: str):
    import importlib

    module, func = handler.split(":")
    return getattr(importlib.import_module(module), func)


def _option_value(argv: list, name: str) -> str | None:
    """The last value of option ``name`` in ``argv`` (``--name V`` or ``--name=V``), unparsed."""
    value = None
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(name + "="):
            value = a.split("=", 1)[1]
    return value


def forks_roles(argv: list) -> bool:
    """Whether ``argv`` (with its command) is a `run` whose roles are processes forked from
    the role server (launcher/role_server.py): a run over Zenoh of the dmpc or cmpc
    controller, not ``--help``. Read from the raw arguments, before the parser exists (its
    modules take a second to import), so the server starts first; the parsed options decide
    again (`main`)."""
    if not argv or argv[0] != "run" or "-h" in argv or "--help" in argv:
        return False
    return (_option_value(argv, "--transport") != "inproc"
            and _option_value(argv, "--controller") not in ("ls", "pso"))


def main(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> int:
    """launch.py's command line ``argv`` (default sys.argv[1:]); ``parser``: one
    `build_parser` made before (the role server's forks), else a new one."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in ("-h", "--help")):
        argv = ["run", *argv]                 # the main job, and its options
    if parser is None and forks_roles(argv):
        from launcher import role_server         # (its process imports while this one does;
        role_server.start_early()                # a run on Zenoh forks its roles from it)
    parser = parser or build_parser()
    args = parser.parse_args(argv)
    args.prog = PROG                          # the handlers' messages name the program
    if args.handler == "launcher.run:run" and getattr(args, "transport", None) != "inproc" \
            and getattr(args, "controller", None) not in ("ls", "pso"):
        from launcher import role_server
        role_server.start_early()
    else:
        from launcher import role_server     # (an early start the parsed options overrule)
        role_server.discard_early()
    from bus_schemas.transport import TransportConfigError
    from launcher.config import ConfigError
    from plant.model import ModelFormatError
    from plant.scenario import ScenarioError

    try:
        return int(_resolve(args.handler)(args) or 0)
    except (ConfigError, ScenarioError, ModelFormatError, TransportConfigError, OSError) as e:
        # any command's bad input (an option, a file it names, a directory it cannot write):
        # one line, exit 2 (the handlers say it themselves where they can; this is the net
        # under all of them)
        print(f"{PROG} {args.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
