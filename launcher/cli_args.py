"""The shared bus options of every command that opens a bus (``--connect``, ``--listen``,
``--zenoh-config``, ``--namespace``, ``--no-multicast``, ``--keys``, ``--insecure``,
``--connect-timeout``, ``--mode``, ``--force``; docs/design.md sections 9-10), validated at parse time.

`add_bus_arguments` adds them to a parser; `process_options` turns the parsed options into the
options of the process transport (`bus_options_from_args`: Zenoh's ``BusOptions``).
"""
from __future__ import annotations

import argparse
import os

from bus_schemas.keys import DEFAULT_NAMESPACE, InvalidKey, validate_namespace
from bus_schemas.transport import PROCESS_TRANSPORT
from bus_schemas.zenoh_transport import (DEFAULT_CONNECT_TIMEOUT_S, MODES, BusConfigError,
                                         BusOptions, resolve_mode, validate_endpoint)

__all__ = ["add_bus_arguments", "bus_options_from_args", "process_options", "PROCESS_OPTIONS"]


def _endpoint_arg(listen: bool):
    def parse(text: str) -> str:
        try:
            return validate_endpoint(text, listen=listen)
        except BusConfigError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    parse.__name__ = "endpoint"
    return parse


def _namespace_arg(text: str) -> str:
    try:
        return validate_namespace(text)
    except InvalidKey as e:
        raise argparse.ArgumentTypeError(str(e)) from None


_namespace_arg.__name__ = "namespace"


def _seconds_arg(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (0 <= v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a number of seconds ≥ 0, got {text!r}")
    return v


_seconds_arg.__name__ = "seconds"


def _config_file_arg(text: str) -> str:
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"Zenoh config file {text!r} does not exist")
    return text


_config_file_arg.__name__ = "config file"


FORCE_HELP = ("use keystore private keys that others can read (refused otherwise, as ssh "
              "does)")


def add_bus_arguments(parser: argparse.ArgumentParser,
                      force_help: str = FORCE_HELP) -> argparse.ArgumentParser:
    """Add the shared bus options to ``parser`` (validated at parse time); ``force_help``: the
    help of ``--force`` where it means more than accepting open private keys."""
    g = parser.add_argument_group("bus (Zenoh)")
    g.add_argument("--connect", metavar="EP", action="append", default=[],
                   type=_endpoint_arg(False),
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", metavar="EP", action="append", default=[],
                   type=_endpoint_arg(True),
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None, type=_config_file_arg,
                   help="Zenoh json5 configuration file, loaded before the options above "
                        "(TLS, authentication, access control)")
    g.add_argument("--namespace", metavar="NS", default=DEFAULT_NAMESPACE, type=_namespace_arg,
                   help=f"key prefix of this run (default: {DEFAULT_NAMESPACE})")
    g.add_argument("--no-multicast", action="store_true",
                   help="disable Zenoh multicast scouting (then give --connect/--listen)")
    g.add_argument("--keys", metavar="DIR", default=None,
                   help="keystore from `launch.py keys`: mutual TLS on every link and the run's "
                        "access control, with this process's role certificate (run: an "
                        "ephemeral keystore when not given)")
    g.add_argument("--force", action="store_true", help=force_help)
    g.add_argument("--insecure", action="store_true",
                   help="plain TCP, no authentication, no access control: anybody who can "
                        "reach the bus can drive the actuators")
    g.add_argument("--connect-timeout", metavar="S", type=_seconds_arg,
                   default=DEFAULT_CONNECT_TIMEOUT_S,
                   help="link to at least one --connect endpoint within S seconds, else say so "
                        f"and exit 2 (default {DEFAULT_CONNECT_TIMEOUT_S:g}; 0 = wait for ever)")
    g.add_argument("--mode", choices=("auto", *MODES), default="auto",
                   help="Zenoh mode of this process's session (default auto: router when it "
                        "only listens (--listen, no --connect): the run's meeting point, which "
                        "forwards between the roles linked to it; client when it only connects: "
                        "all its traffic goes through that router, so it works where hosts "
                        "reach only the router's host, and a cut-off host never stalls it; peer "
                        "when it does both: direct links to every role it can reach)")
    return parser


def bus_options_from_args(args) -> BusOptions:
    """BusOptions from parsed command-line options (an ``argparse.Namespace`` with the
    attributes that ``launcher.cli_args.add_bus_arguments`` defines)."""
    mode = resolve_mode(getattr(args, "mode", "auto"), args.connect, args.listen,
                        args.zenoh_config)
    keystore = getattr(args, "keys", None)
    if keystore is not None and getattr(args, "insecure", False):
        raise BusConfigError("--keys and --insecure exclude each other")
    return BusOptions(namespace=args.namespace, connect=tuple(args.connect),
                      listen=tuple(args.listen), config_file=args.zenoh_config,
                      multicast_scouting=not args.no_multicast, mode=mode,
                      connect_timeout_s=getattr(args, "connect_timeout", DEFAULT_CONNECT_TIMEOUT_S),
                      keys=keystore, cert=_cert_of(args) if keystore is not None else None,
                      open_keys_ok=bool(getattr(args, "force", False)))


def _cert_of(args) -> str:
    """The keystore certificate of the process these arguments start: its role's
    (``agent --id 3`` → agent-3), ``launcher`` for `launch.py run`, ``monitor`` for the
    monitor."""
    from bus_schemas.keystore import cert_name_for     # cryptography: only with --keys

    role = getattr(args, "role", None) or getattr(args, "command", None) or "monitor"
    return cert_name_for(role, getattr(args, "id", None))


#: Transport kind -> the options of a session of it, from the parsed command line: a new
#: process transport (bus_schemas/transport.py `TRANSPORTS`) adds the meaning of the bus
#: options for it here.
PROCESS_OPTIONS = {"zenoh": bus_options_from_args}


def process_options(args):
    """The options of this process's session of the process transport (`PROCESS_TRANSPORT`)
    from its command line (`add_bus_arguments`); a ValueError names a bad option."""
    return PROCESS_OPTIONS[PROCESS_TRANSPORT](args)
