"""What the end-to-end tests share: a free loopback port, a fresh bus namespace, processes that
are stopped and reaped whatever the test does, the child processes of a pid, and the role
processes of a run started by hand (`launch.py plant|coordinator|agent`), each with its log."""
from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listened on a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique_ns(prefix: str = "test") -> str:
    """A bus namespace no other test run uses (runs on one machine share its Zenoh network)."""
    return f"{prefix}/{uuid.uuid4().hex[:12]}"


def stop(proc: subprocess.Popen, sig: int | None = None, grace_s: float = 10.0) -> None:
    """End ``proc`` if it still runs: ``sig`` first when given (e.g. SIGTERM) and up to
    ``grace_s`` seconds for it to exit, then SIGKILL; reaped in every case."""
    if proc.poll() is not None:
        return
    if sig is not None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=grace_s)
            return
        except subprocess.TimeoutExpired:
            pass
    proc.kill()
    proc.wait(timeout=10)


@contextlib.contextmanager
def reaped(procs, sig: int | None = None, grace_s: float = 10.0):
    """``with reaped(proc_or_list):`` whatever the block does, none of the processes is left
    running at its end (`stop`); a list is read at the end, so processes appended inside count."""
    try:
        yield procs
    finally:
        for p in (procs if isinstance(procs, list) else [procs]):
            stop(p, sig, grace_s)


def children_of(pid: int) -> set[int]:
    """Pids of the processes whose parent is ``pid`` (from /proc)."""
    kids = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.add(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return kids


def alive(pids) -> list[int]:
    """Those of ``pids`` that still run (exist and are not zombies)."""
    out = []
    for p in pids:
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            continue
        if state != "Z":
            out.append(p)
    return out


# ------------------------------------------------------------------ a run's roles by hand

def start_roles(common: list, log_dir: Path, *, plant: list = (), others: list = (),
                agents: int = 6) -> list[subprocess.Popen]:
    """`launch.py plant`, `coordinator` and `agent --id 1..agents`, each with the options
    ``common``, the plant's followed by ``plant``, the others' by ``others``: [plant,
    coordinator, agent-1, ...]. stdout is discarded, stderr goes to ``log_dir/<name>.log``
    (a file: a chatty role never blocks on a full pipe); `log_tail` reads it."""
    log_dir.mkdir(parents=True, exist_ok=True)
    roles = [("plant", ["plant", *common, *plant]),
             ("coordinator", ["coordinator", *common, *others]),
             *[(f"agent-{i}", ["agent", "--id", str(i), *common, *others])
               for i in range(1, agents + 1)]]
    procs = []
    for name, argv in roles:
        log_path = log_dir / f"{name}.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen([sys.executable, "launch.py", *map(str, argv)], cwd=ROOT,
                                    stdout=subprocess.DEVNULL, stderr=log)
        proc.log_path = log_path
        procs.append(proc)
    return procs


def log_tail(proc: subprocess.Popen, chars: int = 2000) -> str:
    """The end of a `start_roles` process's log."""
    return proc.log_path.read_text(errors="replace")[-chars:]


def wait_roles(procs: list, plant_s: float, others_s: float) -> None:
    """The plant (first) exits 0 within ``plant_s`` seconds, then every other role within
    ``others_s``; a failure shows that role's log."""
    assert procs[0].wait(timeout=plant_s) == 0, log_tail(procs[0])
    for p in procs[1:]:
        assert p.wait(timeout=others_s) == 0, log_tail(p)
