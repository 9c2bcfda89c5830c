"""Runs on this machine, for a monitor started with no options (docs/runtime.md, issue 10).

`launch.py run` records its run in a small JSON file while it lives: its pid, namespace, the
loopback endpoint of its bus (the launcher's router session, tcp/127.0.0.1:<port>), the run
directory, the step total, the number of agents and what it is doing before step 0 (building
the model, the offline matrices, starting the processes). `launch.py monitor` without
--connect/--listen/--zenoh-config reads these files, attaches to the newest live run (of its
--namespace, when given) over loopback, with multicast scouting off, and shows the start-up
phase from the file until the run's first step.

The directory is ``$REFLECTOR_RUNS_DIR``, else ``$XDG_RUNTIME_DIR/reflector-dmpc``, else
``<tmp>/reflector-dmpc-<uid>``; it is created private (0700), and a directory or file not
owned by this user is not trusted (ignored). Files are JSON data only; a record whose process
is gone is removed by the next reader.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

ENV = "REFLECTOR_RUNS_DIR"


def runs_dir() -> Path:
    if os.environ.get(ENV):
        return Path(os.environ[ENV])
    if os.environ.get("XDG_RUNTIME_DIR"):
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "reflector-dmpc"
    return Path(tempfile.gettempdir()) / f"reflector-dmpc-{os.getuid()}"


def _trusted(path: Path) -> bool:
    try:
        st = path.lstat()
    except OSError:
        return False
    return st.st_uid == os.getuid() and not path.is_symlink()


def _alive(pid) -> bool:
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class RunRecord:
    """This process's entry in the directory (`update` rewrites it, `remove` deletes it)."""

    def __init__(self, **fields):
        self.path = None
        self.data = {"pid": os.getpid(), "started": time.time(), **fields}
        d = runs_dir()
        try:
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
            if not _trusted(d):
                return
            self.path = d / f"run-{os.getpid()}.json"
            self._write()
        except OSError:
            self.path = None              # no record: the monitor needs --connect then

    def update(self, **fields) -> None:
        self.data.update(fields)
        if self.path is not None:
            try:
                self._write()
            except OSError:
                pass

    def _write(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(self.data, f)
        tmp.replace(self.path)

    def remove(self) -> None:
        if self.path is not None:
            try:
                self.path.unlink()
            except OSError:
                pass
            self.path = None


def read_record(path: Path) -> dict | None:
    """A record's data, or None (unreadable, not ours, or its process is gone: removed)."""
    if not _trusted(path):
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(data, dict) or not _alive(data.get("pid")):
        try:
            path.unlink()
        except OSError:
            pass
        return None
    data["_path"] = str(path)
    return data


def local_runs(namespace: str | None = None) -> list[dict]:
    """The live runs recorded on this machine, newest first (of ``namespace`` if given)."""
    d = runs_dir()
    if not d.is_dir() or not _trusted(d):
        return []
    out = []
    for p in d.glob("run-*.json"):
        rec = read_record(p)
        if rec is not None and (namespace is None or rec.get("namespace") == namespace):
            out.append(rec)
    started = lambda r: r.get("started") if isinstance(r.get("started"), (int, float)) else 0
    return sorted(out, key=started, reverse=True)
