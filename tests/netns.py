"""Several "hosts" on one machine: Linux network namespaces joined by veth pairs.

`Lab` builds namespaces (the hosts) and point-to-point links between them, with addresses
that exist only inside those namespaces (10.77.<link>.1 and .2, /24, no default route, no
forwarding): a host reaches exactly the hosts it has a link to. Roles are started in them by
hand, as a user would on several machines: ``ip netns exec NS python launch.py ROLE ...``.
Everything the lab made is removed again (processes stopped by pid, then the namespaces, which
takes their veth ends with them), also when a test fails.

Needs root (CAP_SYS_ADMIN + CAP_NET_ADMIN) and the ``ip`` tool; `skip_reason()` says why a
lab cannot be built here. The kernel of the development machine has no ``netem`` queueing
discipline, so links can only be up or down: no delay, jitter, loss or rate limit.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

from harness import stop

ROOT = Path(__file__).resolve().parent.parent


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    argv = ["ip", *(("netns", "exec", ns, "ip") if ns else ()), *args]
    return subprocess.run(argv, capture_output=True, text=True, timeout=20, check=check)


_PROBE: list = []


def skip_reason() -> str | None:
    """None when namespaces can be made here, else why not (checked once per process)."""
    if _PROBE:
        return _PROBE[0]
    reason = None
    if not sys.platform.startswith("linux"):
        reason = "network namespaces need Linux"
    elif shutil.which("ip") is None:
        reason = "the `ip` tool (iproute2) is not installed"
    elif os.geteuid() != 0:
        reason = "network namespaces need root (CAP_SYS_ADMIN, CAP_NET_ADMIN)"
    else:
        name = f"dm13probe{os.getpid()}"
        try:
            r = _ip("netns", "add", name, check=False)
            if r.returncode != 0:
                reason = f"cannot create a network namespace: {r.stderr.strip()}"
            else:
                r = _ip("link", "add", "p0", "type", "veth", "peer", "name", "p1", ns=name,
                        check=False)
                if r.returncode != 0:
                    reason = f"cannot create a veth pair: {r.stderr.strip()}"
        except (OSError, subprocess.SubprocessError) as e:
            reason = f"cannot create a network namespace: {e}"
        finally:
            _ip("netns", "del", name, check=False)
    _PROBE.append(reason)
    return reason


class Lab:
    """Hosts (network namespaces) and links (veth pairs) for one test; a context manager.

    ``host(name)`` makes a namespace with only its loopback up; ``link(a, b)`` joins two hosts
    and returns their addresses on that link (a gets .1, b gets .2 of 10.77.<n>.0/24); a host
    with several links is a hub, and since nothing forwards, its neighbours still cannot reach
    each other. ``down`` / ``up`` cut and restore a link (the veth end in host a).
    """

    def __init__(self, log_dir: Path):
        self.tag = uuid.uuid4().hex[:6]
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.hosts: dict[str, str] = {}      # host name -> namespace
        self.links: list[tuple] = []         # (a, b, ifname in a, ifname in b)
        self.procs: list[tuple] = []         # (name, Popen, log file)

    # -- topology ----------------------------------------------------------------------------
    def host(self, name: str) -> str:
        ns = f"dm13{self.tag}{name}"
        _ip("netns", "add", ns)
        self.hosts[name] = ns
        _ip("link", "set", "lo", "up", ns=ns)
        return ns

    def link(self, a: str, b: str, net: str | None = None) -> tuple[str, str]:
        """Join hosts a and b; their addresses are ``net``.1 and ``net``.2 /24 (default
        10.77.<n>, n = the link's number; e.g. net="169.254.77" for link-local ones)."""
        n = len(self.links) + 1
        ia, ib = f"v{n}{a}"[:15], f"v{n}{b}"[:15]
        _ip("link", "add", ia, "netns", self.hosts[a], "type", "veth", "peer", "name", ib,
            "netns", self.hosts[b])
        net = net or f"10.77.{n}"
        addr = (f"{net}.1", f"{net}.2")
        for host, ifname, ip in ((a, ia, addr[0]), (b, ib, addr[1])):
            _ip("addr", "add", f"{ip}/24", "dev", ifname, ns=self.hosts[host])
            _ip("link", "set", ifname, "up", ns=self.hosts[host])
        self.links.append((a, b, ia, ib, addr))
        return addr

    def addresses(self, host: str) -> dict[str, str]:
        """{neighbour: this host's address on the link to it}."""
        out = {}
        for a, b, _, _, addr in self.links:
            if host == a:
                out[b] = addr[0]
            elif host == b:
                out[a] = addr[1]
        return out

    def run(self, host: str, argv: list, timeout: float = 20) -> subprocess.CompletedProcess:
        """Run a short command in ``host`` (e.g. ping) and return its result."""
        return subprocess.run(["ip", "netns", "exec", self.hosts[host], *map(str, argv)],
                              capture_output=True, text=True, timeout=timeout)

    def _link(self, a: str, b: str) -> tuple:
        for la, lb, ia, ib, _ in self.links:
            if {la, lb} == {a, b}:
                return (la, ia)
        raise KeyError(f"no link {a}-{b}")

    def down(self, a: str, b: str) -> None:
        host, ifname = self._link(a, b)
        _ip("link", "set", ifname, "down", ns=self.hosts[host])

    def up(self, a: str, b: str) -> None:
        host, ifname = self._link(a, b)
        _ip("link", "set", ifname, "up", ns=self.hosts[host])

    # -- processes ---------------------------------------------------------------------------
    def start(self, host: str, name: str, args: list, env: dict | None = None) -> subprocess.Popen:
        """``ip netns exec NS python launch.py ARGS`` in the repository, output to
        ``<log_dir>/<name>.log`` (``ip netns exec`` execs the command: the pid is python's)."""
        log = open(self.log_dir / f"{name}.log", "wb")
        argv = ["ip", "netns", "exec", self.hosts[host], sys.executable, str(ROOT / "launch.py"),
                *map(str, args)]
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env={**os.environ, **(env or {})})
        self.procs.append((name, proc, log))
        return proc

    def start_probe(self, host: str, endpoint: str, namespace: str) -> "Probe":
        """A bus listener in ``host`` (``python tests/netns.py probe EP NS``) that logs every
        measurement's step, so that a test can act at a step of the run (`Probe.wait_step`)."""
        log = open(self.log_dir / "probe.log", "wb")
        argv = ["ip", "netns", "exec", self.hosts[host], sys.executable, __file__, "probe",
                endpoint, namespace]
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        self.procs.append(("probe", proc, log))
        return Probe(self.log_dir / "probe.log")

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def wait(self, proc: subprocess.Popen, timeout: float) -> int:
        """The exit code; on timeout the process is killed and AssertionError names it."""
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            name = next(n for n, p, _ in self.procs if p is proc)
            stop(proc, signal.SIGTERM, grace_s=5.0)
            raise AssertionError(f"{name} did not end within {timeout:.0f} s:\n"
                                 f"{self.log(name)[-3000:]}") from None

    def close(self) -> None:
        for _, proc, _ in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        t_end = time.monotonic() + 5.0
        for _, proc, log in self.procs:
            try:
                proc.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
            log.close()
        for ns in self.hosts.values():
            _ip("netns", "del", ns, check=False)
        self.hosts.clear()

    def __enter__(self) -> "Lab":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Probe:
    """Reads the log of `probe_main`: lines ``k <step> <wall time>``."""

    def __init__(self, path: Path):
        self.path = path

    def steps(self) -> list[tuple[int, float]]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text(errors="replace").splitlines():
            parts = line.split()
            if len(parts) == 3 and parts[0] == "k":
                out.append((int(parts[1]), float(parts[2])))
        return out

    def wait_step(self, k: int, timeout: float) -> float:
        """Wall time (time.time()) when measurement ``k`` was seen; AssertionError on timeout."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for step, t in self.steps():
                if step >= k:
                    return t
            time.sleep(0.05)
        raise AssertionError(f"the run did not reach step {k} within {timeout:.0f} s")


def probe_main(endpoint: str, namespace: str) -> None:
    """Print ``k <step> <time.time()>`` for every measurement on the bus (a client session)."""
    sys.path.insert(0, str(ROOT))
    from bus_schemas import keys
    from bus_schemas.zenoh_transport import BusOptions, ZenohTransport

    bus = ZenohTransport(BusOptions(namespace=namespace, connect=(endpoint,), mode="client",
                                    multicast_scouting=False))
    bus.subscribe(keys.measurement(namespace))
    signal.signal(signal.SIGTERM, lambda *_: os._exit(0))
    while True:
        item = bus.receive(0.5)
        if item is None:
            continue
        try:
            k = _k_of(item.payload)
        except (ValueError, KeyError, TypeError):
            continue
        print(f"k {k} {time.time():.6f}", flush=True)


def _k_of(payload: bytes) -> int:
    import msgpack

    return int(msgpack.unpackb(payload, raw=False)["k"])


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "probe":
    probe_main(sys.argv[2], sys.argv[3])


try:                                    # the fixture, for test modules that import it
    import pytest

    @pytest.fixture
    def lab(tmp_path):
        """A `Lab` in ``tmp_path/lab``; skipped (with the reason) where namespaces cannot be
        made; everything it made is removed at the end of the test."""
        reason = skip_reason()
        if reason is not None:
            pytest.skip(f"no network namespaces here: {reason}")
        with Lab(tmp_path / "lab") as the_lab:
            yield the_lab
except ImportError:                     # `python tests/netns.py probe ...` needs no pytest
    pass
