"""Run directory outputs (docs/design.md section 10): summary.json, telemetry.jsonl, trajectory.npz.

The summary itself is built by launcher/summary.py. The trajectory arrays have one row per
published measurement k = 0..K (row 0 is the initial state, with u = 0 applied before it).
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import time
from pathlib import Path

import numpy as np


RUN_DIR_MARKERS = ("summary.json", "run-config.json", "telemetry.jsonl", "roles", "logs")

#: errno values that mean "the disk cannot take this file": a one-line error naming the file
DISK_ERRNOS = {errno.ENOSPC: "no space left on the device", errno.EROFS: "read-only file system",
               errno.EDQUOT: "disk quota exceeded", errno.EFBIG: "file too large"}


class ResultsWriteError(OSError):
    """A results file could not be written (full disk, read-only file system, ...): the message
    names the file, the reason and the files of the same set left unwritten (``not_written``)."""

    def __init__(self, path, code: int | None, why: str, not_written=()):
        self.path, self.why = Path(path), why
        self.not_written = tuple(str(p) for p in not_written)
        name = errno.errorcode.get(code or 0)
        text = f"cannot write {path}: {why}" + (f" ({name})" if name else "")
        if self.not_written:
            text += f"; not written: {', '.join(self.not_written)}"
        super().__init__(code, text)

    @classmethod
    def of(cls, path, e: OSError) -> "ResultsWriteError":
        code = disk_errno(e)
        return cls(path, code, DISK_ERRNOS.get(code) or e.strerror or str(e))

    def __str__(self) -> str:
        return self.strerror


_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written")


def disk_errno(e: OSError) -> int | None:
    """The errno of a failed write, with numpy's short write ("N requested and M written", no
    errno: ``ndarray.tofile`` on a regular file, which only the disk cuts short) as ENOSPC."""
    if e.errno is None and _SHORT_WRITE.search(str(e)):
        return errno.ENOSPC
    return e.errno


def write_atomic(path, write) -> None:
    """Write ``path`` as a whole or not at all: ``write(f)`` fills a temporary file beside it
    (binary), which is flushed, fsync'ed and renamed over ``path``, and the directory is
    fsync'ed; on any error the temporary file is removed and ``path`` keeps what it held (a
    reader never sees a partial or empty file). A full disk or a read-only file system raises
    `ResultsWriteError` naming ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        try:
            with open(tmp, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        _fsync_dir(path.parent)
    except ResultsWriteError:
        raise
    except OSError as e:
        if disk_errno(e) in DISK_ERRNOS:
            raise ResultsWriteError.of(path, e) from None
        raise


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_text_atomic(path, text: str) -> None:
    write_atomic(path, lambda f: f.write(text.encode()))


def write_files(files) -> None:
    """Write ``files`` [(path, write(f))] in the order given (put the small, important ones
    first: they are then complete when a later, larger one finds the disk full), each with
    `write_atomic`; the first failure raises `ResultsWriteError` naming it and every file of
    the list not written after it."""
    files = list(files)
    for n, (path, write) in enumerate(files):
        try:
            write_atomic(path, write)
        except ResultsWriteError as e:
            raise ResultsWriteError(path, e.errno, e.why, [p for p, _ in files[n:]]) from None


def json_writer(data, indent=None):
    """A `write_atomic` writer of ``data`` as JSON (numpy values too, `jsonable`)."""
    text = json.dumps(data, indent=indent, default=jsonable) + ("\n" if indent else "")
    return lambda f: f.write(text.encode())


def default_run_dir(parent="runs") -> Path:
    """A new, empty ``runs/<timestamp>`` (created and locked here, `claim_run_dir`): ``-2``,
    ``-3``, ... are appended when runs start in the same second, and the creation itself claims
    the name, so two runs never share a directory."""
    base = Path(parent) / time.strftime("%Y%m%d-%H%M%S")
    base.parent.mkdir(parents=True, exist_ok=True)
    n = 1
    while True:
        d = base if n == 1 else base.with_name(f"{base.name}-{n}")
        try:
            d.mkdir()
        except FileExistsError:
            n += 1
            continue
        _lock_run_dir(d)
        return d


_OWNED: dict = {}         # run directory -> the descriptor holding its lock (until exit)


def _lock_run_dir(d: Path) -> None:
    """Take run directory ``d``'s lock: an exclusive flock on the directory itself, held by
    this process until it exits (or `release_run_dir`); no file is added to the directory.
    ValueError when another process holds it."""
    key = Path(d).resolve()
    if key in _OWNED:
        return
    fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ValueError(f"--out {d}: in use by another run (it holds the directory's lock); "
                         "give another directory") from None
    _OWNED[key] = fd


def release_run_dir(d) -> None:
    """Give up the lock of run directory ``d`` (the process's exit does it too)."""
    fd = _OWNED.pop(Path(d).resolve(), None)
    if fd is not None:
        os.close(fd)


def claim_run_dir(out=None, replace: bool = False) -> Path:
    """The run directory, owned by this process until it exits: ``out`` (``--out``) or a new
    `default_run_dir`. The claim is atomic: ``out`` is created if need be and locked
    (`_lock_run_dir`) before it is looked at, so of two runs given the same ``--out`` at the
    same moment one gets it and the other is refused (ValueError), and ``--force`` never
    empties a directory another run holds. An existing ``out`` must be empty, so that no file
    of an older run mixes into this one; with ``replace`` (``--force``) an older run directory
    (one holding a summary.json, run-config.json, telemetry.jsonl, roles/ or logs/) is emptied
    first, never anything else. ValueError with the reason otherwise."""
    import shutil

    if out is None:
        return default_run_dir()
    d = Path(out)
    if d.exists() and not d.is_dir():
        raise ValueError(f"--out {d}: exists and is not a directory")
    d.mkdir(parents=True, exist_ok=True)
    _lock_run_dir(d)
    try:
        content = list(d.iterdir())
        if content:
            if not replace:
                raise ValueError(f"--out {d}: exists and is not empty (its files would mix with "
                                 "this run's); give a new directory, or --force to replace that "
                                 "run")
            if not any((d / m).exists() for m in RUN_DIR_MARKERS):
                raise ValueError(f"--out {d}: --force replaces only an older run directory (one "
                                 "with summary.json or run-config.json), and this is not one")
            for p in content:         # emptied, not removed: the lock is the directory's
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
    except BaseException:
        release_run_dir(d)
        raise
    return d


def discard_run_dir(d) -> None:
    """Give up run directory ``d`` and remove it if it is empty (a run that never started)."""
    release_run_dir(d)
    try:
        Path(d).rmdir()
    except OSError:
        pass


def write_run(out_dir, summary: dict, records: list, trajectory: dict) -> Path:
    """Write summary.json, telemetry.jsonl and trajectory.npz into ``out_dir`` (created), small
    before large, each atomically (`write_files`): a full disk leaves the files written
    complete and raises `ResultsWriteError` naming the first that failed and the others not
    written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def telemetry(f):
        for rec in records:
            f.write((json.dumps(rec, default=jsonable) + "\n").encode())

    def arrays(f):
        np.savez(f, t=trajectory["t"], rms_m=trajectory["rms_m"], u=trajectory["u"],
                 y=trajectory["y"], max_abs_m=trajectory["max_abs_m"])
    write_files([(out / "summary.json", json_writer(summary, indent=2)),
                 (out / "telemetry.jsonl", telemetry), (out / "trajectory.npz", arrays)])
    return out


def jsonable(o):
    """json.dumps default for numpy arrays and scalars."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def role_cpu(run_dir, steps: int) -> dict | None:
    """CPU time per step of each role process of a Zenoh run [ms] (all its threads, while it
    served its loop: ``loop.cpu_s`` of ``roles/<role>.json``, launcher/roles.py), their sum,
    and the sum over the loop's wall time of the busiest role (utilisation of the cores)."""
    roles = Path(run_dir) / "roles"
    out, wall = {}, 0.0
    for f in sorted(roles.glob("*.json")):
        try:
            loop = json.loads(f.read_text()).get("loop") or {}
        except (OSError, json.JSONDecodeError):
            continue
        if "cpu_s" in loop and steps > 0:
            out[f.stem] = 1e3 * loop["cpu_s"] / steps
            wall = max(wall, loop.get("wall_s", 0.0))
    if not out:
        return None
    agents = [v for k, v in out.items() if k.startswith("agent-")]
    total = sum(out.values())
    return {"per_role_ms_per_step": out, "agents_ms_per_step": sum(agents),
            "total_ms_per_step": total,
            "cores_busy": (total * steps / 1e3) / wall if wall > 0 else None}
