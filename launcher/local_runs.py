"""Runs on this machine, for a monitor started with no options (docs/runtime.md).

`launch.py run` records its run in a small JSON file while it lives: its pid, namespace, the
loopback endpoint of its bus (the launcher's router session, tcp/127.0.0.1:<port>), the run
directory, the step total, the number of agents, what it is doing before step 0 (building
the model, the offline matrices, starting the processes), and who started it (its session id
and controlling terminal). `launch.py monitor` without --connect/--listen/--zenoh-config reads
these files and chooses a run (`choose_run`: the one ``--run PID|DIR`` names, else the newest
started from the monitor's own terminal or session, else the only one; among several others
it lists them and asks), attaches to it over loopback with its keys, multicast scouting off,
and shows the start-up phase from the file until the run's first step.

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
        self.data = {"pid": os.getpid(), "started": time.time(), **this_session(), **fields}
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


def this_session() -> dict:
    """Who asks, as a run record says who started it: the session id and the controlling
    terminal (None when there is none)."""
    return {"sid": os.getsid(0), "tty": controlling_tty()}


def controlling_tty() -> str | None:
    """The terminal of stdin, stdout or stderr (the first that is one), or None."""
    for fd in (0, 1, 2):
        try:
            return os.ttyname(fd)
        except OSError:
            continue
    return None


def same_session(record: dict, me: dict) -> bool:
    """Whether ``record`` was started from the session (or terminal) ``me`` describes."""
    tty = record.get("tty")
    if isinstance(tty, str) and tty and tty == me.get("tty"):
        return True
    sid = record.get("sid")
    return isinstance(sid, int) and not isinstance(sid, bool) and sid == me.get("sid")


def matches(record: dict, want: str) -> bool:
    """Whether ``want`` (``--run PID|DIR``) names ``record``: its pid, or its run directory."""
    if want.isdigit():
        return record.get("pid") == int(want)
    d = record.get("run_dir")
    return isinstance(d, str) and Path(d).resolve() == Path(want).resolve()


def choose_run(runs: list[dict], me: dict, want: str | None = None):
    """The run a monitor with no endpoint shows, among ``runs`` (newest first): (record,
    why) — the one ``want`` names, else the newest started from this session (``me``), else
    the only one — or (None, why) when none matches ``want``, or when there are several and
    none of them is this session's (the caller lists them and asks for --run)."""
    if want is not None:
        hit = [r for r in runs if matches(r, want)]
        return (hit[0], f"--run {want}") if hit else (None, f"no run with pid or directory {want}")
    mine = [r for r in runs if same_session(r, me)]
    if mine:
        return mine[0], "started from this terminal"
    if len(runs) == 1:
        return runs[0], "the only run on this machine"
    return None, f"{len(runs)} runs on this machine, none started from this terminal"


def describe(record: dict) -> str:
    """One line of a run: pid, start time, directory, namespace, steps and what it does."""
    started = record.get("started")
    when = (time.strftime("%H:%M:%S", time.localtime(started))
            if isinstance(started, (int, float)) else "?")
    steps = record.get("steps")
    return (f"pid {record.get('pid')}  started {when}  {record.get('run_dir') or '?'}  "
            f"namespace {record.get('namespace')}  {steps if steps else '?'} steps"
            + (f"  ({record['phase']})" if record.get("phase") else ""))
