"""`launch.py plot RUN_DIR` and `run --plot` (launcher/plot.py): a short in-process run's
directory gets its four PNGs; drills and the coordinator's events become marks; a directory that
is not a run is a one-line error, exit code 2."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

from launcher.plot import FILES, PLOT_DIR, Mark, run_marks

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_run_plot_then_plot_draw_the_four_pngs_of_the_run(tmp_path):
    out = tmp_path / "r"
    proc = cli("run", "--steps", "4", "--transport", "inproc", "--estimator", "truth", "--quiet",
               "--out", str(out), "--plot")
    assert proc.returncode == 0, proc.stderr[-2000:]
    plots = out / PLOT_DIR
    assert sorted(p.name for p in plots.iterdir()) == sorted(FILES)
    for name in FILES:
        data = (plots / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name   # a drawn figure, not empty
        (plots / name).unlink()
    assert "plots:" in proc.stdout
    proc = cli("plot", str(out))                        # the same files, from the directory
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == [str(plots / name) for name in FILES]
    assert all((plots / name).stat().st_size > 10_000 for name in FILES)


def test_plot_of_a_directory_that_is_not_a_run_is_one_line(tmp_path):
    proc = cli("plot", str(tmp_path))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "not a finished run directory" in lines[0], proc.stderr


def test_drills_and_events_become_marks_joined_by_step():
    config = {"kill": ["3@40"], "restart": ["3@90"], "hang": ["5@120"]}
    records = [
        {"kind": "step", "k": 40},
        {"kind": "event", "event": "agent-alive", "k": 0, "agent": 1},      # routine: no mark
        {"kind": "event", "event": "agent-dead", "k": 41, "agent": 3},
        {"kind": "event", "event": "agent-dead", "k": 41, "agent": 1},
        {"kind": "event", "event": "agent-late", "k": 121, "agent": 5},
        {"kind": "event", "event": "killed", "k": 40, "id": 3},             # the drill's own
    ]
    marks = run_marks(config, records)
    assert [(m.k, m.label, m.drill) for m in marks] == [
        (40, "kill 3", True), (90, "restart 3", True), (120, "hang 5", True),
        (41, "agent-dead 1, 3", False), (121, "agent-late 5", False)]
    assert all(isinstance(m, Mark) for m in marks)
