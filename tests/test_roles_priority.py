"""--clock realtime roles ask for a CPU priority (launcher/roles.py `_realtime_priority`); run in
child processes, so the test process keeps its own."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBE = ("import os, logging; logging.basicConfig();"
         "from launcher.roles import _realtime_priority;"
         "before = os.getpriority(os.PRIO_PROCESS, 0); _realtime_priority('plant');"
         "print(before, os.getpriority(os.PRIO_PROCESS, 0))")


def _probe(nice: str):
    env = dict(os.environ, REFLECTOR_RT_NICE=nice, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=60)


def test_nice_value_is_applied():
    out = _probe("7")                       # lowering the priority needs no privilege
    assert out.returncode == 0, out.stderr
    before, after = map(int, out.stdout.split())
    assert after == max(before, 7)


def test_zero_keeps_the_priority():
    out = _probe("0")
    before, after = map(int, out.stdout.split())
    assert after == before


def test_bad_value_is_a_config_error():
    out = _probe("high")
    assert out.returncode != 0 and "REFLECTOR_RT_NICE must be an integer" in out.stderr
