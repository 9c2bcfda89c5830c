"""`launch.py keys --out DIR [--agents S] [--host H ...] [--days N]`: a run's keystore (a CA and
one certificate per role, bus_schemas/keystore.py); errors are one line and exit 2."""
from __future__ import annotations

import sys

from bus_schemas.keystore import KeystoreError, create_keystore


def keys_main(args) -> int:
    """``launch.py keys --out DIR [--agents S] [--host H ...] [--days N]``."""
    try:
        ks = create_keystore(args.out, args.agents, hosts=tuple(args.host), days=args.days)
    except (KeystoreError, OSError) as e:
        print(f"{getattr(args, 'prog', 'launch.py')} keys: error: {e}", file=sys.stderr)
        return 2
    print(f"keystore {ks.path}: CA and {len(ks.roles)} role certificates "
          f"({', '.join(ks.roles)}), valid {args.days} days")
    print("deploy ca.pem and only <role>.pem + <role>.key to the host of each role; "
          "keep ca.key off the lab network")
    return 0
