"""`launch.py router --keys DIR --listen EP`: the meeting point of a run whose roles are
started by hand on several hosts.

Zenoh's access control judges every message by the certificate of the link it came over, not
by who first sent it: a node that forwards others' messages must hold a certificate the others
accept them from. In a keystore that is only ``launcher`` (the launcher's own router session;
bus_schemas/zenoh_config.py). So a secure multi-host run meets here, not at a role: the router
presents the launcher certificate, enforces the run's ACL on everything that comes in (agent 2
cannot get a command through it either) and forwards between roles that cannot link to each
other. It publishes and subscribes nothing itself. Ends on SIGTERM / Ctrl-C (exit 0); bad
options are one line and exit 2.
"""
from __future__ import annotations

import signal
import sys
import threading

from launcher.prog import PROG


def router(args) -> int:
    from bus_schemas.keystore import LAUNCHER
    from bus_schemas.zenoh_transport import BusConfigError, BusOptions, ZenohTransport

    if not args.listen:
        print(f"{PROG} router: error: give --listen EP (where the roles connect)",
              file=sys.stderr)
        return 2
    if args.keys is None and not args.insecure:
        print(f"{PROG} router: error: give --keys DIR (the run's keystore) or --insecure",
              file=sys.stderr)
        return 2
    try:
        opts = BusOptions(namespace=args.namespace, connect=tuple(args.connect),
                          listen=tuple(args.listen), config_file=args.zenoh_config,
                          mode="router", multicast_scouting=not args.no_multicast,
                          keys=args.keys, cert=LAUNCHER if args.keys else None,
                          connect_timeout_s=args.connect_timeout)
        transport = ZenohTransport(opts)
    except BusConfigError as e:
        print(f"{PROG} router: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"{PROG} router: listening on {', '.join(args.listen)} "
          f"({'mutual TLS + ACL' if args.keys else 'INSECURE plain TCP'})", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        transport.close()
    return 0
