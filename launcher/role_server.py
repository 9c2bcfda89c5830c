"""The role server: one process that imports the roles' code, loads numba's kernels and the
run's offline objects once, and forks every role process of a `launch.py run` from itself
(docs/design.md section 10).

A role started on its own (`python launch.py agent ...`) spends ~2 CPU-s before it opens its
bus session: Python, numpy, scipy, numba and zenoh imported, numba's kernels loaded from its
disk cache, the FE model and its agent's matrices mapped from the offline cache and checked.
Eight of them side by side on two cores were most of a run's start. The server does this
once: it imports and loads the kernels while the launcher computes the offline matrices, then
(``load``, asked for as soon as the cache is filled: the launcher goes on meanwhile) builds the
run's `launcher.system.System` from the offline cache, with every check the cache makes on
what it reads (a damaged entry recomputed), and forks the roles on ``spawn`` (the run's all in
one request). Its log gives the seconds and CPU seconds of each part. A fork is that role's own OS process: its own arguments (the same command line as a
role started by subprocess), log file, bus session (opened after the fork; the server never
opens one, so no Zenoh thread is ever forked) and exit status.

Each role is forked twice, the middle process exiting at once, so that the launcher, a child
subreaper (Linux ``PR_SET_CHILD_SUBREAPER``), adopts it: the role's parent is the launcher,
which waits for it and signals it, and whose death ends it (``--parent-pid``, the parent-death
signal), as with a role started by subprocess. Where that is not possible (not Linux, the
server failed to start or to load: its log, ``logs/role-server.log``, says why) or
``REFLECTOR_ROLE_SERVER=0``, the launcher starts each role with subprocess instead.

`launch.py run` starts the server first (`start_early`, from the unparsed command line:
before the launcher builds its parser, whose modules take a second to import), a run over Zenoh
takes it (`take`), any other run ends it.

Protocol: one JSON object per line on the server's stdin, one answer per line on its stdout:
``{"op": "load", "run_config": PATH, "cache": DIR, "log": PATH}`` → ``{"ok": true}`` or
``{"error": TEXT}`` (from then on the server's stderr is ``log``; before, nothing);
``{"op": "spawn", "argv": [...], "log": PATH}`` → ``{"pid": N}`` or ``{"error": TEXT}``;
``{"op": "spawn", "roles": [{"argv": [...], "log": PATH}, ...]}`` → ``{"pids": [N, ...]}``
(every role of the list forked by one middle process: the run's start).
"""
from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LAUNCH_PY = ROOT / "launch.py"
ENV = "REFLECTOR_ROLE_SERVER"
PR_SET_PDEATHSIG, PR_SET_NAME, PR_SET_CHILD_SUBREAPER = 1, 15, 36

#: what the server's process runs (its code from the launcher's tree, as launch.py's roles)
BOOT = ("import sys; sys.path.insert(0, sys.argv[1]); "
        "from launcher.role_server import serve; serve()")


def _prctl(option: int, value) -> bool:
    import ctypes

    if isinstance(value, bytes):
        value = ctypes.c_char_p(value)
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        return libc.prctl(option, value, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


# ------------------------------------------------------------------------- the launcher's side
class ForkedRole:
    """A role process forked by the server and adopted by this process: the part of
    `subprocess.Popen` that the launcher uses (``pid``, ``poll``, ``wait``, ``send_signal``,
    ``kill``, ``returncode``)."""

    def __init__(self, pid: int):
        self.pid = pid
        self.returncode = None

    def poll(self):
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:          # not ours (cannot happen once adopted)
                self.returncode = 255
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None):
        t_end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if t_end is not None and time.monotonic() > t_end:
                raise subprocess.TimeoutExpired(f"role pid {self.pid}", timeout)
            time.sleep(0.01)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:                # (a reaped pid may be another process's)
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class RoleServer:
    """The launcher's handle of a role server (started at once: it imports while the launcher
    computes). `load` and `spawn` answer None where the server cannot serve; the caller then
    starts the role with subprocess."""

    WAIT_SAY_S = 2.0

    def __init__(self):
        self.proc = None
        self._subreaper = False
        self.loaded = False
        self._load_asked = False
        if os.environ.get(ENV, "1").strip() == "0" or not sys.platform.startswith("linux"):
            return
        if not _prctl(PR_SET_CHILD_SUBREAPER, 1):
            return
        self._subreaper = True
        try:
            self.proc = subprocess.Popen([sys.executable, "-c", BOOT, str(ROOT)],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=subprocess.DEVNULL)
        except OSError:
            self.release()

    @property
    def usable(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def _ask(self, request: dict, timeout_s: float, waiting=None) -> dict | None:
        """The server's answer to ``request`` (None: it died, or no answer in ``timeout_s``);
        ``waiting()`` is called every `WAIT_SAY_S` while none has come."""
        return self._answer(timeout_s, waiting) if self._send(request) else None

    def _send(self, request: dict) -> bool:
        if not self.usable:
            return False
        try:
            self.proc.stdin.write((json.dumps(request) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:
            return False
        return True

    def _answer(self, timeout_s: float, waiting=None) -> dict | None:
        if not self.usable:
            return None
        t_end = time.monotonic() + timeout_s
        fd = self.proc.stdout.fileno()
        while time.monotonic() < t_end:
            ready, _, _ = select.select([fd], [], [], min(self.WAIT_SAY_S,
                                                          t_end - time.monotonic()))
            if ready:
                line = self.proc.stdout.readline()
                try:
                    return json.loads(line) if line else None
                except ValueError:
                    return None
            if waiting is not None:
                waiting()
        return None

    def start_load(self, run_config: Path, cache_dir, log_path: Path) -> None:
        """Ask the server to build the run's offline objects from ``cache_dir`` for the roles
        of ``run_config`` (after its own imports and numba's kernels: a machine's first run
        compiles them), logging into ``log_path``; `load` waits for it (this process works
        meanwhile)."""
        self._load_asked = self._send({"op": "load", "run_config": str(run_config),
                                       "cache": str(cache_dir), "log": str(log_path)})

    def load(self, run_config: Path, cache_dir, log_path: Path, waiting=None,
             timeout_s: float = 600.0) -> bool:
        """`start_load` (unless it was called) and its end: True when the server loaded the
        run; ``waiting()`` is called every `WAIT_SAY_S` until it answers."""
        if not self._load_asked:
            self.start_load(run_config, cache_dir, log_path)
        answer = self._answer(timeout_s, waiting) if self._load_asked else None
        self._load_asked = False
        self.loaded = bool(answer and answer.get("ok"))
        if not self.loaded:
            self.close()
        return self.loaded

    def spawn(self, argv: list, log_path: Path) -> ForkedRole | None:
        """A role forked with ``argv`` (launch.py's arguments) and its output in ``log_path``."""
        if not self.loaded:
            return None
        answer = self._ask({"op": "spawn", "argv": [str(a) for a in argv],
                            "log": str(log_path)}, 30.0)
        if not answer or not isinstance(answer.get("pid"), int):
            return None
        return ForkedRole(answer["pid"])

    def spawn_many(self, roles: list) -> list | None:
        """`spawn` of every (argv, log_path) of ``roles`` at once (one middle process forks
        them all, in this order): their ForkedRoles, or None when the server cannot."""
        if not self.loaded:
            return None
        answer = self._ask({"op": "spawn", "roles": [
            {"argv": [str(a) for a in argv], "log": str(log)} for argv, log in roles]}, 30.0)
        pids = answer.get("pids") if answer else None
        if not (isinstance(pids, list) and len(pids) == len(roles)
                and all(isinstance(p, int) for p in pids)):
            return None
        return [ForkedRole(p) for p in pids]

    def close(self) -> None:
        """End the server at once, whatever it is doing (it holds nothing to save; the roles it
        forked are the launcher's, untouched)."""
        if self.proc is not None:
            for pipe in (self.proc.stdin, self.proc.stdout):
                try:
                    pipe.close()
                except OSError:
                    pass
            if self.proc.poll() is None:
                self.proc.terminate()
            self.proc.wait()
            self.proc = None
        self.loaded = False

    def release(self) -> None:
        """`close`, and this process no longer adopts orphans (after its roles are reaped)."""
        self.close()
        if self._subreaper:
            _prctl(PR_SET_CHILD_SUBREAPER, 0)
            self._subreaper = False


_EARLY: RoleServer | None = None


def start_early() -> None:
    """Start the server of this process's run now (`launch.py run`, its options parsed)."""
    global _EARLY
    if _EARLY is None:
        import atexit

        _EARLY = RoleServer()
        atexit.register(discard_early)


def take() -> RoleServer:
    """The server `start_early` started (once), else a new one."""
    global _EARLY
    server, _EARLY = _EARLY, None
    return server if server is not None and server.usable else RoleServer()


def discard_early() -> None:
    """End the server `start_early` started, if no run took it (a run in this process)."""
    global _EARLY
    server, _EARLY = _EARLY, None
    if server is not None:
        server.release()


# ---------------------------------------------------------------------------- the server's side
_LAUNCH = None        # launch.py as a module: the roles' command line
_PARSER = None        # its parser, built once for every fork


def _preload() -> None:
    """Everything a role imports (its TLS set-up's too: cryptography's x509, ~0.5 CPU-s in
    each role otherwise), launch.py's parser, and numba's kernels (compiled on a machine's
    first run)."""
    global _LAUNCH, _PARSER
    import importlib.util

    spec = importlib.util.spec_from_file_location("_launch_roles", LAUNCH_PY)
    _LAUNCH = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(_LAUNCH)
    _PARSER = _LAUNCH.build_parser()           # (and what the parser names is imported)
    import zenoh  # noqa: F401
    import bus_schemas.keystore  # noqa: F401
    import bus_schemas.zenoh_config  # noqa: F401
    import bus_schemas.zenoh_transport  # noqa: F401
    import controllers.node  # noqa: F401
    import coordinator.node  # noqa: F401
    import launcher.hand_run  # noqa: F401
    import launcher.roles  # noqa: F401
    import launcher.system  # noqa: F401
    import plant.node  # noqa: F401
    from coordinator.iteration import _load_kernels

    _load_kernels()               # (the launcher's `warm_cache` compiles the box-QP kernel)


def load_for_roles(run_config: str, cache: str):
    """The run's System as every role would build it (`launcher.roles._system`: from the
    offline cache, each entry checked as it is read), with each agent's model, estimator and
    cost matrices, the plant's model and the box-QP kernel loaded; kept for the forks."""
    from launcher import roles
    from launcher.config import load_run_config
    from launcher.system import build_system

    cfg = load_run_config(run_config)
    system = build_system(cfg, cache_dir=cache, cached_models=True)
    for i in system.agent_ids:
        system.reduced[i]
        system._cost(i)
        system.make_observer(i)
    system.make_mpc(system.agent_ids[0])      # numba's box-QP kernel, from its disk cache
    system.plant_model()
    roles.PRELOADED = roles.Preloaded(cfg, cache, system)
    return system


def _become_role(argv: list, log_path: str, parent: int) -> None:
    """In the forked role: wait to be the launcher's child, take its log as stdout and
    stderr, and run launch.py with ``argv``; never returns."""
    rc = 1
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        t_end = time.monotonic() + 10.0
        while os.getppid() != parent and time.monotonic() < t_end:
            time.sleep(0.001)
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.close(null)
        _prctl(PR_SET_NAME, _process_name(argv))
        from launcher.system import OFFLINE_COUNTS

        OFFLINE_COUNTS.clear()                   # what this role does itself from here on
        sys.argv = [str(LAUNCH_PY), *argv]
        rc = _LAUNCH.main(argv, parser=_PARSER)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 1
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(rc or 0)


def _process_name(argv: list) -> bytes:
    """The role's name in ps and top (``dmpc-agent-3``; Linux keeps 15 bytes)."""
    name = f"dmpc-{argv[0]}" if argv else "dmpc-role"
    if "--id" in argv[:-1]:
        name += f"-{argv[argv.index('--id') + 1]}"
    return name.encode()[:15]


def _fork_roles(roles: list, parent: int) -> list:
    """Fork each role of ``roles`` [(argv, log path)] (twice: a middle process forks them
    all and exits, the launcher adopts them); their pids, in order."""
    r, w = os.pipe()
    sys.stderr.flush()
    middle = os.fork()
    if middle == 0:
        try:
            os.close(r)
            for argv, log_path in roles:
                pid = os.fork()
                if pid == 0:
                    os.close(w)
                    _become_role(argv, log_path, parent)
                os.write(w, f"{pid}\n".encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 4096):
        data += chunk
    os.close(r)
    os.waitpid(middle, 0)
    pids = [int(p) for p in data.split()]
    if len(pids) != len(roles):
        raise RuntimeError(f"forked {len(pids)} of {len(roles)} roles")
    return pids


class _Clock:
    """Wall and CPU seconds of this process between laps (its log's lines)."""

    def __init__(self):
        self.wall, self.cpu = time.monotonic(), time.process_time()

    def lap(self) -> str:
        wall, cpu = time.monotonic(), time.process_time()
        text = f"{wall - self.wall:.2f} s ({cpu - self.cpu:.2f} CPU-s)"
        self.wall, self.cpu = wall, cpu
        return text


def _log(text: str) -> None:
    """A line of the server's log (its stderr, from the run's ``load`` on)."""
    sys.stderr.write(f"{time.strftime('%H:%M:%S')} role server: {text}\n")
    sys.stderr.flush()


def serve() -> None:
    """The server's loop: requests on stdin until it closes (the launcher's `close`) or the
    launcher dies (the parent-death signal)."""
    import gc

    parent = os.getppid()
    _prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:
        os._exit(3)
    signal.signal(signal.SIGINT, signal.SIG_IGN)     # Ctrl-C: the roles and the launcher stop
    requests, answers = sys.stdin.buffer, sys.stdout.buffer
    clock = _Clock()
    try:
        _preload()
        failed = None
    except Exception:                                 # said when the launcher asks to load
        import traceback

        failed = traceback.format_exc()
    preload = clock.lap()
    for line in requests:
        req = json.loads(line)
        clock.lap()
        try:
            if req["op"] == "load":
                fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
                os.dup2(fd, 2)
                os.close(fd)
                if failed:
                    sys.stderr.write(failed)
                    raise RuntimeError(failed.strip().splitlines()[-1])
                _log(f"imports and numba's kernels: {preload}")
                load_for_roles(req["run_config"], req["cache"])
                gc.collect()
                gc.freeze()                           # the forks' pages stay shared longer
                _log(f"the run's offline objects: {clock.lap()}")
                answer = {"ok": True}
            elif req["op"] == "spawn" and "roles" in req:
                answer = {"pids": _fork_roles([(x["argv"], x["log"]) for x in req["roles"]],
                                              parent)}
                _log(f"forked {len(req['roles'])} roles: {clock.lap()}")
            elif req["op"] == "spawn":
                answer = {"pid": _fork_roles([(req["argv"], req["log"])], parent)[0]}
                _log(f"forked {req['argv'][0]}: {clock.lap()}")
            else:
                answer = {"error": f"unknown op {req['op']!r}"}
        except Exception as e:                        # said in its log and to the launcher
            import traceback

            traceback.print_exc()
            answer = {"error": f"{type(e).__name__}: {e}"}
        answers.write((json.dumps(answer) + "\n").encode())
        answers.flush()
