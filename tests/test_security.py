"""Secure by default: the keystore, each role's Zenoh configuration, and real runs
over mutual TLS with the run's access control, attacked from outside by real Zenoh sessions.
Loopback only, free ports, multicast scouting off."""
from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bus_schemas import keys
from bus_schemas.keystore import Keystore, KeystoreError, create_keystore
from bus_schemas.messages import Accepted, Command, Limits, Measurement, Proposal, decode
from bus_schemas.zenoh_config import acl
from bus_schemas.zenoh_transport import BusConfigError, BusOptions, ZenohTransport
from harness import children_of, free_port, reaped, start_roles, stop, wait_roles
from launcher.config import RunConfig
from launcher.run import execute

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys")
    return create_keystore(d / "run", 6), create_keystore(d / "other", 6)


# ---------------------------------------------------------------------------- the keystore
def test_keystore_has_one_certificate_per_role_named_by_its_cn(stores):
    ks, other = stores
    assert ks.roles == ["launcher", "plant", "coordinator", *[f"agent-{i}" for i in range(1, 7)],
                        "monitor"]
    for name in ks.roles:
        cert, key = ks.files(name)
        assert oct(key.stat().st_mode & 0o777) == "0o600"
    assert oct(ks.path.stat().st_mode & 0o777) == "0o700"
    assert (ks.path / "ca.key").exists()
    with pytest.raises(KeystoreError, match="already holds a keystore"):
        create_keystore(ks.path, 6)
    with pytest.raises(KeystoreError, match="no certificate for 'agent-7'"):
        ks.files("agent-7")


def test_keystore_refuses_a_certificate_of_another_ca_or_a_wrong_key(stores, tmp_path):
    import shutil

    ks, other = stores
    bad = tmp_path / "bad"
    shutil.copytree(ks.path, bad)
    shutil.copy(other.path / "plant.pem", bad / "plant.pem")          # another CA's plant
    shutil.copy(other.path / "agent-1.key", bad / "agent-1.key")      # a key of another cert
    shutil.copy(ks.path / "agent-2.pem", bad / "agent-3.pem")         # agent 2 posing as 3
    b = Keystore(bad)
    with pytest.raises(KeystoreError, match="not issued by its ca.pem"):
        b.files("plant")
    with pytest.raises(KeystoreError, match="does not belong"):
        b.files("agent-1")
    with pytest.raises(KeystoreError, match="common name"):
        b.files("agent-3")
    with pytest.raises(KeystoreError, match="does not exist"):
        Keystore(tmp_path / "nothing")


def test_keys_command_makes_a_keystore_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "ks"
    cmd = [sys.executable, "launch.py", "keys", "--out", str(out), "--agents", "2",
           "--host", "10.0.0.7"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert Keystore(out).roles == ["launcher", "plant", "coordinator", "agent-1", "agent-2",
                                   "monitor"]
    assert "10.0.0.7" in json.loads((out / "keystore.json").read_text())["hosts"]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------- the per-role template
def test_each_role_gets_its_own_tls_config_over_a_users_file(stores, tmp_path):
    """A user's --zenoh-config is merged under the template: its other settings stay, its
    listen endpoint does not become every role's, TLS is the keystore's, plain TCP is refused."""
    ks, _ = stores
    user = tmp_path / "user.json5"
    user.write_text('{ listen: { endpoints: ["tls/127.0.0.1:7447"] },\n'
                    '  queries_default_timeout: 4321,\n'
                    '  access_control: { enabled: false } }')
    opts = BusOptions(namespace="cfg", connect=("tls/127.0.0.1:7000",), listen=("tls/127.0.0.1:0",),
                      config_file=str(user), keys=str(ks.path), cert="agent-2")
    conf = json.loads(str(opts.to_zenoh_config()))
    assert conf["listen"]["endpoints"] == ["tls/127.0.0.1:0"]
    assert conf["queries_default_timeout"] == 4321
    tls = conf["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True and tls["connect_certificate"].endswith("agent-2.pem")
    assert tls["root_ca_certificate"].endswith("ca.pem")
    assert conf["transport"]["link"]["protocols"] == ["tls"]
    a = conf["access_control"]
    assert a["enabled"] is True and a["default_permission"] == "deny"
    # the file's own listen endpoint, when no --listen is given, stays only for that process
    solo = BusOptions(namespace="cfg", config_file=str(user), keys=str(ks.path), cert="plant")
    assert json.loads(str(solo.to_zenoh_config()))["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    with pytest.raises(BusConfigError, match="TLS only"):
        BusOptions(namespace="cfg", connect=("tcp/127.0.0.1:7000",), keys=str(ks.path),
                   cert="plant").to_zenoh_config()
    with pytest.raises(BusConfigError, match="no certificate"):
        BusOptions(namespace="cfg", keys=str(ks.path), cert="agent-9").to_zenoh_config()


def test_acl_grants_each_role_only_its_own_keys():
    a = acl("ns", 3)
    rules = {r["id"]: r for r in a["rules"]}
    grants = {}
    for pol in a["policies"]:
        for subj in pol["subjects"]:
            for rid in pol["rules"]:
                r = rules[rid]
                if "ingress" in r["flows"]:
                    for m in r["messages"]:
                        for k in r["key_exprs"]:
                            grants.setdefault(subj, set()).add((m, k))
    puts = {s: {k for m, k in g if m in ("put", "liveliness_token")} for s, g in grants.items()}
    assert puts["agent-2"] == {"ns/agent/2/proposal", "ns/agent/2/estimate", "ns/agent/2/slice",
                               "ns/alive/agent/2"}
    assert puts["plant"] == {"ns/plant/measurement", "ns/telemetry", "ns/alive/plant/0"}
    assert puts["coordinator"] == {"ns/coordinator/accepted", "ns/plant/command",
                                   "ns/coordinator/slices", "ns/telemetry",
                                   "ns/alive/coordinator/0"}
    assert puts["monitor"] == {"ns/alive/monitor/*"}


# ------------------------------------------------------------------------ real processes
def _raw_session(endpoint, ns, tls=None, proto="tls"):
    """An outside Zenoh peer: plain (tls=None and proto tcp), TLS without a client certificate
    (tls={"ca": ...}), or TLS with (tls={"ca", "cert", "key"})."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")         # no listener: only the run's sockets
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls["ca"])))
        conf.insert_json5("transport/link/tls/verify_name_on_connect", "false")
        if "cert" in tls:
            conf.insert_json5("transport/link/tls/enable_mtls", "true")
            for side in ("connect", "listen"):
                conf.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(str(tls["cert"])))
                conf.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(str(tls["key"])))
    return zenoh.open(conf)


class Attacker(threading.Thread):
    """Joins the run's bus and, for every measurement it sees, publishes a full-voltage
    command for that step, agent 3's proposal (as agent 2 holds no right to) and the
    coordinator's token; records whether it ever linked to anybody."""

    def __init__(self, name, endpoint, ns, limits, tls=None, proto="tls"):
        super().__init__(daemon=True, name=name)
        self.endpoint, self.ns, self.limits, self.tls, self.proto = endpoint, ns, limits, tls, proto
        self.stop = threading.Event()
        self.linked = False
        self.seen_k = -1
        self.sent = {"command": 0, "proposal": 0}
        self.error = None

    def run(self):
        try:
            self._run()
        except Exception as e:          # noqa: BLE001 - reported by the test
            self.error = repr(e)

    def _run(self):
        ns, lim = self.ns, self.limits
        s = _raw_session(self.endpoint, ns, self.tls, self.proto)
        got = []
        subs = [s.declare_subscriber(keys.measurement(ns), lambda smp: got.append(
            ("m", smp.payload.to_bytes()))),
                s.declare_subscriber(keys.accepted(ns), lambda smp: got.append(
                    ("a", smp.payload.to_bytes())))]
        cmd_pub = s.declare_publisher(keys.command(ns))
        prop_pub = s.declare_publisher(keys.proposal(ns, 3))
        token = None
        n_u = lim.n_inputs
        while not self.stop.wait(0.01):
            if list(s.info.peers_zid()) or list(s.info.routers_zid()):
                self.linked = True
                if token is None:
                    token = s.liveliness().declare_token(keys.alive(ns, "coordinator", 0))
            while got:
                kind, payload = got.pop(0)
                try:
                    if kind == "m":
                        m = decode(payload, lim, Measurement)
                        self.seen_k = max(self.seen_k, m.k)
                        cmd_pub.put(Command(k=m.k, u=np.full(n_u, 150.0), iterations=1,
                                            converged=True).encode())
                        self.sent["command"] += 1
                    else:
                        a = decode(payload, lim, Accepted)
                        rows = lim.inputs_per_agent[2]
                        prop_pub.put(Proposal(k=a.k, p=a.p + 1, agent_id=3,
                                              U=np.full((rows, lim.n_moves), 150.0), cost=0.0,
                                              status="optimal", solver_iterations=0,
                                              solve_time_s=1e-4).encode())
                        self.sent["proposal"] += 1
                except Exception as e:  # noqa: BLE001 - reported by the test
                    self.error = repr(e)
        for x in subs:
            x.undeclare()
        s.close()


def _listening_ports(pids) -> list:
    """(address, port, pid) of every TCP listening socket of ``pids`` (ss -tlnpH)."""
    out = subprocess.run(["ss", "-tlnpH"], capture_output=True, text=True, timeout=10).stdout
    found = []
    for line in out.splitlines():
        for pid in map(int, re.findall(r"pid=(\d+)", line)):
            if pid in pids:
                local = line.split()[3]
                addr, port = local.rsplit(":", 1)
                found.append((addr, int(port), pid))
    return found


def test_tls_run_keeps_out_every_impostor(stores, tmp_path, monkeypatch):
    """One short run over mutual TLS + ACL (real processes), attacked all along by: a peer
    with no certificate, a peer with a *coordinator* certificate of another CA, a plain-TCP
    peer, and a peer holding agent 2's real certificate that publishes full-voltage commands,
    agent 3's proposals and the coordinator's token. The RMS history equals the clean run's
    (in process, which a clean Zenoh run equals: tests/test_zenoh_run.py); only agent 2's peer
    ever links; Zenoh's log shows its puts denied; every listening socket of the run is on
    loopback and none takes a plain-TCP Zenoh peer."""
    ks, other = stores
    cfg = RunConfig(steps=12, seed=5, transport="zenoh")
    clean, _, t_clean = execute(dataclasses.replace(cfg, transport="inproc"))

    ns, port = "sec-attack", free_port()
    ep = f"tls/127.0.0.1:{port}"
    from launcher.system import build_system

    limits = build_system(cfg).limits()
    attackers = [
        Attacker("no-cert", ep, ns, limits, tls={"ca": ks.ca_file}),
        Attacker("other-ca", ep, ns, limits, tls={"ca": other.ca_file,
                                                  "cert": other.path / "coordinator.pem",
                                                  "key": other.path / "coordinator.key"}),
        Attacker("plain-tcp", f"tcp/127.0.0.1:{port}", ns, limits, proto="tcp"),
        Attacker("agent-2", ep, ns, limits, tls={"ca": ks.ca_file,
                                                 "cert": ks.path / "agent-2.pem",
                                                 "key": ks.path / "agent-2.key"}),
    ]
    for a in attackers:
        a.start()
    sockets = {}

    def watch_sockets(item):
        # once the loop runs (a measurement past step 3), look at the run's sockets, once
        if sockets or not getattr(item, "key", "").endswith("plant/measurement"):
            return
        m = decode(item.payload, limits, Measurement)
        if m.k >= 3:
            pids = {os.getpid()} | children_of(os.getpid())
            sockets["listen"] = [x for x in _listening_ports(pids)]
            sockets["pids"] = pids
            probes = []
            for addr, p, _ in sockets["listen"]:
                if p == port:
                    continue
                s = _raw_session(f"tcp/127.0.0.1:{p}", ns, proto="tcp")
                time.sleep(0.3)
                probes.append(bool(list(s.info.peers_zid()) or list(s.info.routers_zid())))
                s.close()
            sockets["plain_links"] = probes

    monkeypatch.setenv("RUST_LOG", "error,zenoh::net::routing::interceptor::access_control=trace")
    try:
        attacked, _, t_att = execute(cfg, run_dir=tmp_path / "attacked", on_item=watch_sockets,
                                     bus=BusOptions(namespace=ns, multicast_scouting=False,
                                                    listen=(ep,), keys=str(ks.path),
                                                    cert="launcher"))
    finally:
        for a in attackers:
            a.stop.set()
        for a in attackers:
            a.join(timeout=10)
    by = {a.name: a for a in attackers}
    assert all(a.error is None for a in attackers), [a.error for a in attackers]
    assert attacked["security"]["tls"] is True and attacked["security"]["keystore"] == str(ks.path)
    np.testing.assert_allclose(t_att["rms_m"], t_clean["rms_m"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(t_att["u"], t_clean["u"], rtol=0, atol=1e-9)
    assert attacked["voltage_max_v"] == clean["voltage_max_v"]
    # who got in: only the holder of a real certificate, and it saw the run
    assert not by["no-cert"].linked and not by["other-ca"].linked and not by["plain-tcp"].linked
    assert by["no-cert"].seen_k == by["other-ca"].seen_k == by["plain-tcp"].seen_k == -1
    assert by["agent-2"].linked and by["agent-2"].seen_k >= 5
    assert by["agent-2"].sent["command"] > 5 and by["agent-2"].sent["proposal"] > 5
    # the rejections are visible in Zenoh's log: agent 2's command and agent-3 proposal puts
    # and its coordinator token, denied by certificate name
    logs = "".join(p.read_text(errors="replace") for p in (tmp_path / "attacked" / "logs").glob("*.log"))
    denied = [l for l in logs.splitlines() if "CertCommonName(agent-2)" in l and "unauthorized" in l]
    assert any(f"Put (ingress) on {ns}/plant/command" in l for l in denied), denied[:3]
    assert any(f"{ns}/agent/3/proposal" in l for l in denied), denied[:3]
    assert any(f"{ns}/alive/coordinator/0" in l for l in denied), denied[:3]
    # sockets: every listener on loopback; one per role (+ the launcher's two); no plain TCP
    listen = sockets["listen"]
    assert listen and all(addr == "127.0.0.1" for addr, _, _ in listen), listen
    assert len(listen) == 1 + 1 + 1 + 6 + 1, listen     # launcher 2, plant, coordinator, 6 agents
    assert sockets["plain_links"] and not any(sockets["plain_links"])


@pytest.mark.slow
def test_hand_started_roles_meet_at_the_secure_router(stores, tmp_path):
    """Several hosts' way with a keystore: `launch.py router --keys DIR --listen EP` is the hub
    (the launcher certificate, the only one others accept forwarded messages from); plant,
    coordinator and agents started by hand with --keys connect to it; the run completes."""
    ks, _ = stores
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    common = ["--steps", "6", "--estimator", "truth", "--no-multicast", "--namespace", "hub",
              "--out", str(tmp_path), "--idle-timeout", "60", "--keys", str(ks.path),
              "--connect", ep, "--listen", "tls/127.0.0.1:0"]
    router = subprocess.Popen([sys.executable, "launch.py", "router", "--keys", str(ks.path),
                               "--listen", ep, "--no-multicast", "--namespace", "hub"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs = []
    with reaped([router]), reaped(procs, signal.SIGTERM):
        assert "listening" in router.stdout.readline()
        procs += start_roles(common, tmp_path / "logs")
        wait_roles(procs, 240, 60)
        stop(router, signal.SIGTERM)
    assert router.returncode == 0
    assert json.loads((tmp_path / "coordinator.json").read_text())["why"] == "done"
    assert len(np.load(tmp_path / "plant.npz")["rms_m"]) == 7


def test_run_refuses_a_bad_keystore_or_plain_endpoints_in_one_line(stores, tmp_path):
    ks, _ = stores
    small = create_keystore(tmp_path / "small", 2)
    cases = [(["--keys", str(tmp_path / "none")], "does not exist"),
             (["--keys", str(ks.path), "--insecure"], "exclude"),
             (["--keys", str(small.path)], "no certificate for 'agent-3'"),
             (["--listen", "tcp/127.0.0.1:0"], "TLS only")]
    for n, (extra, words) in enumerate(cases):
        p = subprocess.run([sys.executable, "launch.py", "run", "--steps", "2", "--no-monitor",
                            "--no-multicast", "--quiet", "--out", str(tmp_path / f"run{n}"),
                            *extra], cwd=ROOT, capture_output=True, text=True, timeout=180)
        assert p.returncode == 2 and words in p.stderr, (extra, p.stderr)
        assert len(p.stderr.strip().splitlines()) == 1, p.stderr


@pytest.mark.slow
def test_insecure_run_says_so(tmp_path):
    out = tmp_path / "plain"
    p = subprocess.run([sys.executable, "launch.py", "run", "--steps", "3", "--no-monitor",
                        "--no-multicast", "--insecure", "--namespace", "plain", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["security"]["tls"] is False and "INSECURE" in s["security"]["note"]
    assert "INSECURE" in p.stdout


@pytest.mark.slow
def test_a_users_zenoh_config_with_a_listen_endpoint_is_the_launchers_only(stores, tmp_path):
    """A TLS listen endpoint in --zenoh-config made every role bind the same port.
    Now only the launcher listens there; each role has its own endpoint and the run works."""
    port = free_port()
    user = tmp_path / "zenoh.json5"
    user.write_text('{ // a site file\n listen: { endpoints: ["tls/127.0.0.1:%d"] },\n'
                    ' transport: { unicast: { accept_timeout: 9000 } } }\n' % port)
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "launch.py", "run", "--steps", "30",
                             "--no-monitor", "--no-multicast", "--quiet", "--namespace",
                             "userconf", "--out", str(out), "--zenoh-config", str(user)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reachable = False
    with reaped(proc):
        while proc.poll() is None and not reachable:      # the launcher listens there
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                reachable = True
            except OSError:
                time.sleep(0.2)
        _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-2000:]
    assert reachable
    logs = "".join(f.read_text(errors="replace") for f in (out / "logs").glob("*.log"))
    assert "Address already in use" not in logs
    assert json.loads((out / "summary.json").read_text())["steps"] == 30


@pytest.mark.slow
def test_a_listening_role_is_a_secure_meeting_point_for_clients(stores, tmp_path):
    """README's several-hosts way under a keystore: the plant only listens (so it is the
    run's router, `--mode auto`) and the others only connect (clients: everything goes through
    it). The plant process forwards with a router session of the launcher certificate, its own
    session keeps the plant's rights; the run completes and equals the in-process run."""
    ks, _ = stores
    port = free_port()
    common = ["--steps", "6", "--estimator", "truth", "--no-multicast", "--namespace", "hubrole",
              "--out", str(tmp_path), "--idle-timeout", "60", "--keys", str(ks.path)]
    procs = start_roles(common, tmp_path / "logs", plant=["--listen", f"tls/127.0.0.1:{port}"],
                        others=["--connect", f"tls/127.0.0.1:{port}"])
    with reaped(procs):
        wait_roles(procs, 240, 60)
    _, _, ref = execute(RunConfig(steps=6, estimator="truth"))
    np.testing.assert_allclose(np.load(tmp_path / "plant.npz")["rms_m"], ref["rms_m"], rtol=0,
                               atol=1e-9)


# ------------------------------------------------------------------- server-name verification
LINK_PROBE = """
import sys, time
from bus_schemas.zenoh_transport import BusOptions, ZenohProcess, ZenohTransport
ZenohProcess().init_log()
ks, port = sys.argv[1], int(sys.argv[2])
ep = f"tls/127.0.0.1:{port}"
hub = ZenohTransport(BusOptions(namespace="names", listen=(ep,), mode="router", keys=ks,
                                cert="launcher", multicast_scouting=False))
peer = ZenohTransport(BusOptions(namespace="names", connect=(ep,), listen=("tls/127.0.0.1:0",),
                                 keys=ks, cert="agent-1", multicast_scouting=False,
                                 connect_timeout_s=20))
print("linked", flush=True)
peer.close(); hub.close()
"""


@pytest.mark.parametrize("hosts", [(), ("reflector-a.example", "10.0.0.7")])
def test_tls_links_verify_server_names_where_the_keystore_names_hosts(tmp_path, hosts):
    """With hosts in the keystore (`keys --host`) every link checks the server's name (the
    loopback address is in every certificate); without, the links are made all the same and
    Zenoh's warning of every link is not printed (the role says it once)."""
    from bus_schemas.zenoh_config import verifies_server_names

    ks = create_keystore(tmp_path / "ks", 1, hosts=hosts)
    assert verifies_server_names(ks) == bool(hosts)
    opts = BusOptions(namespace="names", connect=("tls/127.0.0.1:7000",), keys=str(ks.path),
                      cert="agent-1")
    conf = json.loads(str(opts.to_zenoh_config()))
    assert conf["transport"]["link"]["tls"]["verify_name_on_connect"] is bool(hosts)
    p = subprocess.run([sys.executable, "-c", LINK_PROBE, str(ks.path), str(free_port())],
                       cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert p.returncode == 0 and "linked" in p.stdout.splitlines(), p.stderr[-2000:]
    assert "Skipping name verification" not in p.stdout + p.stderr    # (Zenoh logs on stdout)
