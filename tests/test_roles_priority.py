"""--clock realtime roles ask for a CPU priority (launcher/roles.py `_realtime_priority`): the
SCHED_RR policy, else a nice value; run in child processes, so the test process keeps its own."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBE = ("import os, logging; logging.basicConfig();"
         "from launcher.roles import _realtime_priority;"
         "before = os.getpriority(os.PRIO_PROCESS, 0); _realtime_priority('plant');"
         "print(before, os.getpriority(os.PRIO_PROCESS, 0), os.sched_getscheduler(0),"
         " os.sched_getparam(0).sched_priority)")


def _probe(nice: str, rr: str = "0"):
    env = dict(os.environ, REFLECTOR_RT_NICE=nice, REFLECTOR_RT_RR=rr, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=60)


def test_the_round_robin_policy_is_taken_or_refused_in_one_warning():
    """Taken where the process may (CAP_SYS_NICE: root on this project's machines), with
    exactly the priority asked for; else one warning line and the normal policy."""
    out = _probe("0", rr="5")
    assert out.returncode == 0, out.stderr
    before, after, policy, prio = map(int, out.stdout.split())
    assert after == before
    if policy == os.SCHED_RR:
        assert prio == 5 and not out.stderr.strip()
    else:
        assert policy == os.SCHED_OTHER
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and "cannot take SCHED_RR priority 5" in lines[0]


def test_nice_value_is_applied():
    """The nice value asked for is taken as it is (an absolute value, not an increment):
    raising it needs no privilege; lowering it (pytest itself started under ``nice -n 10``)
    needs CAP_SYS_NICE, and without that the role keeps its value and says so in one line."""
    out = _probe("7")
    assert out.returncode == 0, out.stderr
    before, after, policy, _ = map(int, out.stdout.split())
    assert policy == os.SCHED_OTHER
    if before <= 7 or after == 7:
        assert after == 7 and not out.stderr.strip()
    else:                                    # started nicer than 7, without the privilege
        lines = out.stderr.strip().splitlines()
        assert after == before and len(lines) == 1 and "cannot take nice 7" in lines[0]


def test_zero_keeps_the_priority():
    out = _probe("0")
    before, after, policy, _ = map(int, out.stdout.split())
    assert after == before and policy == os.SCHED_OTHER


def test_bad_value_is_a_config_error():
    out = _probe("high")
    assert out.returncode != 0 and "REFLECTOR_RT_NICE must be an integer" in out.stderr
    for bad in ("fast", "120", "-1"):
        out = _probe("0", rr=bad)
        assert out.returncode != 0 and "REFLECTOR_RT_RR must be an integer SCHED_RR" in out.stderr
