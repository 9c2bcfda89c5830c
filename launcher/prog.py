"""The program's name in its messages: ``reflector-dmpc`` where the installed console script
runs (pyproject.toml [project.scripts]), ``launch.py`` in a checkout; ``INVOCATION`` is how a
user types it (``python launch.py`` in a checkout)."""
from __future__ import annotations

import os
import sys

PROG = ("reflector-dmpc" if os.path.basename(sys.argv[0]).startswith("reflector-dmpc")
        else "launch.py")
INVOCATION = PROG if PROG == "reflector-dmpc" else "python launch.py"
