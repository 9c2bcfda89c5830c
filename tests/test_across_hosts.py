"""Roles on several "hosts": network namespaces joined by veth pairs (tests/netns.py),
each role started by hand with ``ip netns exec NS python launch.py ROLE ...`` as a user would on
several machines. Addresses exist only inside the namespaces (10.77.x.y/24, no route out).

What the kernel here cannot do (no ``netem``): delay, jitter, loss or a rate limit on a link;
a link is only up or down.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from launcher.config import RunConfig
from launcher.run import execute
from launcher.system import build_system
from netns import lab  # noqa: F401  (the fixture)

PORT = 7447            # each namespace has its own ports: no free-port search needed


def _cache(tmp_path, cfg: RunConfig):
    """The offline matrices once for all the hand-started roles (as `launch.py run` does)."""
    cache = tmp_path / "offline"
    system = build_system(cfg, cache_dir=cache)
    for i in system.agent_ids:
        system.reduced[i]
    system.warm_cache()
    return cache


def _common(tmp_path, cfg_args: list, ns: str, cache) -> list:
    return [*cfg_args, "--no-multicast", "--insecure", "--namespace", ns, "--idle-timeout", "90",
            "--offline-cache", cache]


def _start_roles(lab, tmp_path, common: list, plant: tuple, coordinator: tuple, agents: tuple,
                 n_agents: int = 6) -> dict:
    """{name: process} of plant, coordinator and agents 1..n_agents started in the lab; each of
    ``plant``, ``coordinator``, ``agents`` is (host, options after ``common``); a role writes
    its files to tmp_path/<its host>."""
    def start(name, role, host_options):
        host, options = host_options
        return lab.start(host, name, [*role, *common, "--out", tmp_path / host, *options])

    procs = {"plant": start("plant", ["plant"], plant),
             "coordinator": start("coordinator", ["coordinator"], coordinator)}
    for i in range(1, n_agents + 1):
        procs[f"agent-{i}"] = start(f"agent-{i}", ["agent", "--id", i], agents)
    return procs


def _json(path):
    return json.loads(path.read_text())


def _ended(lab, procs: dict, timeout: float) -> dict:
    return {name: lab.wait(p, timeout) for name, p in procs.items()}


SIM = ["--steps", "8", "--estimator", "truth"]


def _reference_rms(steps=8):
    _, _, ref = execute(RunConfig(steps=steps, estimator="truth"))
    return ref["rms_m"]


def test_plant_on_one_host_the_rest_on_another_equals_one_machine(lab, tmp_path):
    """plant | coordinator + 6 agents: the plant listens (the run's router), the others only
    connect (clients); the RMS history is the one-machine run's (clock sim)."""
    cache = _cache(tmp_path, RunConfig(steps=8, estimator="truth"))
    lab.host("a"), lab.host("b")
    a, _ = lab.link("a", "b")
    common = _common(tmp_path, SIM, "twohosts", cache)
    ep = f"tcp/{a}:{PORT}"
    procs = _start_roles(lab, tmp_path, common, ("a", ["--listen", ep]),
                         ("b", ["--connect", ep]), ("b", ["--connect", ep]))
    codes = _ended(lab, procs, 240)
    assert codes == dict.fromkeys(procs, 0), (codes, lab.log("plant")[-2000:])
    traj = np.load(tmp_path / "a" / "plant.npz")
    np.testing.assert_allclose(traj["rms_m"], _reference_rms(), rtol=0, atol=1e-9)
    coord = _json(tmp_path / "b" / "coordinator.json")
    assert coord["why"] == "done"
    assert all(r["live"] == [1] * 6 for r in coord["records"] if r["kind"] == "step")


@pytest.mark.slow
def test_plant_host_as_hub_for_hosts_that_reach_only_it(lab, tmp_path):
    """hub H (plant) with links to B (coordinator) and C (agents); B and C cannot reach each
    other (no route, no forwarding). Everything goes through the plant's router (slow: the
    same roles across hosts as the two-host run of the default suite)."""
    cache = _cache(tmp_path, RunConfig(steps=8, estimator="truth"))
    for h in "hbc":
        lab.host(h)
    hb, b = lab.link("h", "b")
    hc, c = lab.link("h", "c")
    assert lab.run("b", ["ping", "-c", "1", "-W", "1", c]).returncode != 0   # really apart
    common = _common(tmp_path, SIM, "hub", cache)
    procs = _start_roles(lab, tmp_path, common,
                         ("h", ["--listen", f"tcp/{hb}:{PORT}", "--listen", f"tcp/{hc}:{PORT}"]),
                         ("b", ["--connect", f"tcp/{hb}:{PORT}"]),
                         ("c", ["--connect", f"tcp/{hc}:{PORT}"]))
    codes = _ended(lab, procs, 240)
    assert codes == dict.fromkeys(procs, 0), (codes, lab.log("coordinator")[-2000:])
    traj = np.load(tmp_path / "h" / "plant.npz")
    np.testing.assert_allclose(traj["rms_m"], _reference_rms(), rtol=0, atol=1e-9)


@pytest.mark.slow
def test_several_routers_a_site_behind_the_coordinators_router(lab, tmp_path):
    """H (plant, router) - B (coordinator, a router too: --mode router, listens and connects)
    - C (agents, reach only B): agent → B's router → H's router; same RMS as one machine."""
    cache = _cache(tmp_path, RunConfig(steps=8, estimator="truth"))
    for h in "hbc":
        lab.host(h)
    hb, _ = lab.link("h", "b")
    bc, c = lab.link("b", "c")
    assert lab.run("c", ["ping", "-c", "1", "-W", "1", hb]).returncode != 0
    common = _common(tmp_path, SIM, "routers", cache)
    procs = _start_roles(lab, tmp_path, common, ("h", ["--listen", f"tcp/{hb}:{PORT}"]),
                         ("b", ["--mode", "router", "--listen", f"tcp/{bc}:{PORT}",
                                "--connect", f"tcp/{hb}:{PORT}"]),
                         ("c", ["--connect", f"tcp/{bc}:{PORT}"]))
    codes = _ended(lab, procs, 240)
    assert codes == dict.fromkeys(procs, 0), codes
    traj = np.load(tmp_path / "h" / "plant.npz")
    np.testing.assert_allclose(traj["rms_m"], _reference_rms(), rtol=0, atol=1e-9)


@pytest.mark.slow
def test_link_local_addresses_work_for_clients_of_the_router_and_are_warned_of(lab, tmp_path):
    """On 169.254/16 peers never linked (Zenoh does not advertise link-local
    addresses) and nothing said why. Clients connect to the router's address explicitly, so
    the run works; every role warns about the link-local endpoint."""
    cache = _cache(tmp_path, RunConfig(steps=8, estimator="truth"))
    lab.host("a"), lab.host("b")
    a, _ = lab.link("a", "b", net="169.254.77")
    common = _common(tmp_path, SIM, "linklocal", cache)
    ep = f"tcp/{a}:{PORT}"
    procs = _start_roles(lab, tmp_path, common, ("a", ["--listen", ep]),
                         ("b", ["--connect", ep]), ("b", ["--connect", ep]))
    codes = _ended(lab, procs, 240)
    assert codes == dict.fromkeys(procs, 0), codes
    np.testing.assert_allclose(np.load(tmp_path / "a" / "plant.npz")["rms_m"], _reference_rms(),
                               rtol=0, atol=1e-9)
    for name in procs:
        assert "Zenoh does not advertise link-local addresses" in lab.log(name), name


def test_a_role_pointed_at_an_unreachable_endpoint_says_so_and_exits_2(lab, tmp_path):
    lab.host("a"), lab.host("b")
    a, _ = lab.link("a", "b")                       # nothing listens on a
    for mode in ("auto", "peer"):                   # auto = client here
        p = lab.start("b", f"agent-{mode}", ["agent", "--id", 1, *SIM, "--no-multicast",
                                             "--insecure", "--mode", mode, "--connect",
                                             f"tcp/{a}:{PORT}", "--connect-timeout", "3"])
        assert lab.wait(p, 120) == 2
        err = [line for line in lab.log(f"agent-{mode}").splitlines() if "error" in line]
        assert len(err) == 1 and "cannot reach any of the --connect endpoints" in err[0], err
        assert f"tcp/{a}:{PORT}" in err[0] and "within 3 s" in err[0]
    # a standalone router (and `launch.py run`, whose router session is built the same way)
    # says the timeout it was given, not the default 30 s
    p = lab.start("b", "router", ["router", "--insecure", "--no-multicast", "--listen",
                                  "tcp/127.0.0.1:7448", "--connect", f"tcp/{a}:{PORT}",
                                  "--connect-timeout", "3"])
    assert lab.wait(p, 60) == 2
    assert "cannot reach any of the --connect endpoints" in lab.log("router")
    assert "within 3 s" in lab.log("router"), lab.log("router")


@pytest.mark.slow
def test_hosts_that_never_see_each_other_are_an_error_not_a_0_v_run(lab, tmp_path):
    """The issue's failure: coordinator and agents each reach only the plant's host, forced to
    peer mode (peers are not forwarded between): the coordinator never sees an agent. Every
    role says so (ERROR), exits 1 and names who never joined; the plant never steps."""
    cache = _cache(tmp_path, RunConfig(steps=8, estimator="truth"))
    for h in "hbc":
        lab.host(h)
    hb, _ = lab.link("h", "b")
    hc, _ = lab.link("h", "c")
    common = _common(tmp_path, SIM, "apart", cache) + ["--ready-timeout", "8", "--mode", "peer"]
    procs = _start_roles(lab, tmp_path, common,
                         ("h", ["--listen", f"tcp/{hb}:{PORT}", "--listen", f"tcp/{hc}:{PORT}"]),
                         ("b", ["--connect", f"tcp/{hb}:{PORT}"]),
                         ("c", ["--connect", f"tcp/{hc}:{PORT}"]), n_agents=1)
    # agents 2..6 never started at all
    codes = _ended(lab, procs, 180)
    assert codes == dict.fromkeys(procs, 1), codes
    coord = _json(tmp_path / "b" / "coordinator.json")
    assert coord["why"] == "not-ready" and coord["never_joined"] == [f"agent-{i}" for i in range(1, 7)]
    assert "ERROR" in lab.log("coordinator") and "never joined" in lab.log("coordinator")
    plant = _json(tmp_path / "h" / "plant.json")
    assert plant["why"] == "not-ready"
    assert set(plant["never_joined"]) == {"coordinator", *(f"agent-{i}" for i in range(2, 7))}
    assert len(np.load(tmp_path / "h" / "plant.npz")["rms_m"]) == 0      # not one step at 0 V
    assert "ERROR" in lab.log("plant")
    agent = _json(tmp_path / "c" / "agent-1.json")
    assert agent["why"] == "not-ready" and "ERROR" in lab.log("agent-1")


HOSTS24 = "abcd"     # four agent hosts of six agents each; the plant and coordinator on "h"
STEPS24 = 6


@pytest.mark.slow
def test_paper24_over_four_agent_hosts_with_a_router_each_equals_one_host(lab, tmp_path):
    """paper24 (24 agents) across five hosts: agents 1-6, 7-12, 13-18, 19-24 on hosts a-d, the
    plant and the coordinator on h; the agent hosts reach only h (one veth link each, no
    forwarding). One router per host (`launch.py router --keys`: mutual TLS, the run's ACL):
    h's listens on its links, each agent host's connects to it and listens on its own loopback;
    every role is a client of its own host's router, so agent i's proposal travels agent →
    its host's router → h's router → coordinator. Clock sim: the same RMS history and commands
    as the in-process run of the same config (1e-9), every agent in every step."""
    from bus_schemas.keystore import create_keystore
    from launcher.inproc import run_inproc_loop

    cfg = RunConfig(scenario="paper24", steps=STEPS24, estimator="truth")
    assert cfg.n_agents == 24
    cache = _cache(tmp_path, cfg)
    keys = create_keystore(tmp_path / "keys", cfg.n_agents).path
    lab.host("h")
    hub = {}
    for x in HOSTS24:
        lab.host(x)
        hub[x], _ = lab.link("h", x)
    assert lab.run("a", ["ping", "-c", "1", "-W", "1", lab.addresses("b")["h"]]).returncode != 0
    bus = ["--no-multicast", "--namespace", "hosts24", "--keys", keys, "--connect-timeout", "300"]
    local = f"tls/127.0.0.1:{PORT}"
    routers = [lab.start("h", "router-h", ["router", *bus, "--listen", local,
                                           *[a for x in HOSTS24 for a in ("--listen", f"tls/{hub[x]}:{PORT}")]])]
    for x in HOSTS24:
        routers.append(lab.start(x, f"router-{x}", ["router", *bus, "--listen", local,
                                                    "--connect", f"tls/{hub[x]}:{PORT}"]))
    common = ["--scenario", "paper24", "--steps", STEPS24, "--estimator", "truth", *bus,
              "--idle-timeout", "300", "--ready-timeout", "900", "--offline-cache", cache,
              "--iteration-deadline", "600", "--connect", local]   # (a loaded host: no agent late)
    procs = {name: lab.start("h", name, [name, *common, "--out", tmp_path / "h"])
             for name in ("plant", "coordinator")}
    for i in range(1, cfg.n_agents + 1):
        x = HOSTS24[(i - 1) // 6]
        procs[f"agent-{i}"] = lab.start(x, f"agent-{i}", ["agent", "--id", i, *common,
                                                          "--out", tmp_path / x])
    codes = _ended(lab, procs, 1500)
    assert codes == dict.fromkeys(procs, 0), (codes, lab.log("coordinator")[-2000:])
    for r in routers:
        assert r.poll() is None              # the routers serve until told to stop
    coord = _json(tmp_path / "h" / "coordinator.json")
    assert coord["why"] == "done"
    assert all(r["live"] == [1] * 24 for r in coord["records"] if r["kind"] == "step")
    traj = np.load(tmp_path / "h" / "plant.npz")
    ref = run_inproc_loop(build_system(cfg, cache_dir=cache))["plant"].trajectory()
    assert len(traj["rms_m"]) == STEPS24 + 1
    np.testing.assert_allclose(traj["rms_m"], ref["rms_m"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj["u"], ref["u"], rtol=0, atol=1e-9)
    for x in HOSTS24:                        # each agent host's roles really were its own
        assert sorted(p.name for p in (tmp_path / x).glob("agent-*.json")) == sorted(
            f"agent-{i}.json" for i in range(HOSTS24.index(x) * 6 + 1, HOSTS24.index(x) * 6 + 7))
    assert "mutual TLS + ACL" in lab.log("router-a")


RT_STEPS = 500       # 10 s: 150 steps before the cut, 3 s cut, 200 after the heal


def _realtime_roles(lab, tmp_path, hosts: dict, ns: str):
    """Start plant, coordinator and agents 1-6 in real time, each in ``hosts[name]``; the plant
    listens on every address of its host, the others connect to it (clients)."""
    cache = _cache(tmp_path, RunConfig(steps=RT_STEPS, clock="realtime"))
    common = _common(tmp_path, ["--steps", RT_STEPS, "--clock", "realtime"], ns, cache)
    plant_host = hosts["plant"]
    eps = {h: f"tcp/{addr}:{PORT}" for h, addr in lab.addresses(plant_host).items()}
    procs = {"plant": lab.start(plant_host, "plant", [
        "plant", *common, "--out", tmp_path / plant_host,
        *[x for ep in eps.values() for x in ("--listen", ep)]])}
    for name in ["coordinator"] + [f"agent-{i}" for i in range(1, 7)]:
        host = hosts[name]
        ep = eps[host] if host != plant_host else next(iter(eps.values()))
        role = ["agent", "--id", name.split("-")[1]] if name.startswith("agent") else [name]
        procs[name] = lab.start(host, name, [*role, *common, "--out", tmp_path / host,
                                             "--connect", ep])
    return procs, lab.start_probe(plant_host, next(iter(eps.values())), ns)


def _gaps(traj) -> np.ndarray:
    return np.diff(traj["t_published_s"])


# Tolerances of the partition tests (measured numbers in docs/hosts.md)
MAX_GAP_S = 0.25           # the plant publishes every period: no gap over this
OUT_WITHIN_STEPS = 3       # a cut-off agent is out of the loop (failure policy) within this
REJOIN_STEPS = 50          # ... and live again within this many steps (1 s) of the link's return
STALL_STEPS = 25           # agents on the healthy side are never out longer than this in a row
RMS_FACTOR, RMS_SLACK_M = 2.0, 5e-6   # the last 50 steps against the 50 before the cut
                                      # (4-6 left on the failure policy: ~2.8 x on a quiet host)


def _cut_steps(traj, t_cut: float, t_heal: float) -> tuple[int, int]:
    """The first measurement published after the link went down, and after it came back."""
    k_cut, k_heal = np.searchsorted(traj["t_published_s"], [t_cut, t_heal])
    return int(k_cut), int(k_heal)


def _longest_run(flags) -> int:
    best = run = 0
    for f in flags:
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def _cut(lab, a: str, b: str, seconds: float) -> tuple[float, float]:
    """Link a-b down for ``seconds``; the perf_counter times (the plant's clock) of both ends."""
    import time

    lab.down(a, b)
    t_cut = time.perf_counter()
    time.sleep(seconds)
    lab.up(a, b)
    return t_cut, time.perf_counter()


@pytest.mark.slow
def test_an_agent_host_cut_off_for_3_s_is_dropped_and_rejoins(lab, tmp_path):
    """Real time: plant (the router), coordinator, agents 1-3 on A; agents 4-6 and a monitor on
    B, all clients of the plant; the A-B link down for 3 s. The plant publishes every period
    (no gap over 0.25 s); the coordinator takes 4-6 out of the loop within one deadline (their
    actuators on the failure policy) and goes on with 1-3 (never out more than 25 steps in a
    row: before the router's rx workers were raised, Zenoh held its one worker on the stuck
    links and 1-3 were cut off from the coordinator for the whole partition); every one of
    4-6 is live again within 50 steps of the link's return, no process restarted; the monitor
    follows to the end; the RMS of the last 50 steps is that of the run before the cut."""
    lab.host("a"), lab.host("b")
    lab.link("a", "b")
    hosts = {"plant": "a", "coordinator": "a", **{f"agent-{i}": "a" if i <= 3 else "b"
                                                   for i in range(1, 7)}}
    procs, probe = _realtime_roles(lab, tmp_path, hosts, "cut")
    probe.wait_step(150, 240)
    # a monitor on the cut host too: its telemetry (DROP, low priority) must not hold anybody
    monitor = lab.start("b", "monitor", ["monitor", "--once", "--duration", "14", "--insecure",
                                         "--no-multicast", "--namespace", "cut", "--connect",
                                         f"tcp/{lab.addresses('a')['b']}:{PORT}"])
    __import__("time").sleep(1.0)
    t_cut, t_heal = _cut(lab, "a", "b", 3.0)
    codes = _ended(lab, procs, 120)
    assert codes == dict.fromkeys(procs, 0), codes
    assert lab.wait(monitor, 60) == 0, lab.log("monitor")[-2000:]
    traj = np.load(tmp_path / "a" / "plant.npz")
    assert len(traj["rms_m"]) == RT_STEPS + 1
    assert _gaps(traj).max() <= MAX_GAP_S, _gaps(traj).max()
    k_cut, k_heal = _cut_steps(traj, t_cut, t_heal)
    assert k_heal - k_cut >= 140                              # 3 s at Ts = 20 ms
    coord = _json(tmp_path / "a" / "coordinator.json")
    assert coord["why"] == "done"
    steps = {r["k"]: r for r in coord["records"] if r["kind"] == "step"}
    window = [k for k in range(k_cut, k_heal + REJOIN_STEPS) if k in steps]
    assert len(window) >= 0.9 * (k_heal + REJOIN_STEPS - k_cut)       # the loop went on
    for i in (4, 5, 6):
        out = next(k for k in window if not steps[k]["live"][i - 1])
        assert out <= k_cut + OUT_WITHIN_STEPS, (i, out, k_cut)
        back = next((k for k in window if k > k_heal and steps[k]["live"][i - 1]), None)
        assert back is not None and back <= k_heal + REJOIN_STEPS, (i, back, k_heal)
    for i in (1, 2, 3):
        out = [not steps[k]["live"][i - 1] for k in window]
        assert _longest_run(out) <= STALL_STEPS, (i, _longest_run(out))
    rms = traj["rms_m"]
    assert rms[-50:].mean() <= RMS_FACTOR * rms[k_cut - 50:k_cut].mean() + RMS_SLACK_M, (
        rms[-50:].mean(), rms[k_cut - 50:k_cut].mean())


@pytest.mark.slow
def test_the_plant_cut_off_from_the_coordinator_holds_then_resumes(lab, tmp_path):
    """Real time: the plant alone on A, coordinator and agents on B; the link down for 3 s.
    The plant publishes every period; it applies its coordinator-loss policy (hold) once the
    coordinator's token is gone (the lease: 1 s) and *resumes* when it is back: a
    coordinator-back event within 50 steps of the link's return, and from then on the
    coordinator's commands are applied again (the coordinator starts its next step from the
    newest measurement, warm-started from its last accepted trajectory)."""
    lab.host("a"), lab.host("b")
    lab.link("a", "b")
    hosts = {"plant": "a", "coordinator": "b", **{f"agent-{i}": "b" for i in range(1, 7)}}
    procs, probe = _realtime_roles(lab, tmp_path, hosts, "plantcut")
    probe.wait_step(150, 240)
    t_cut, t_heal = _cut(lab, "a", "b", 3.0)
    codes = _ended(lab, procs, 120)
    assert codes == dict.fromkeys(procs, 0), codes
    traj = np.load(tmp_path / "a" / "plant.npz")
    assert len(traj["rms_m"]) == RT_STEPS + 1 and _gaps(traj).max() <= MAX_GAP_S
    k_cut, k_heal = _cut_steps(traj, t_cut, t_heal)
    plant = _json(tmp_path / "a" / "plant.json")
    kinds = [e["event"] for e in plant["events"]]
    assert kinds.count("coordinator-lost") == 1 and kinds.count("coordinator-back") == 1, kinds
    k_lost = next(e["k"] for e in plant["events"] if e["event"] == "coordinator-lost")
    k_back = next(e["k"] for e in plant["events"] if e["event"] == "coordinator-back")
    assert k_cut <= k_lost <= k_cut + 75, (k_cut, k_lost)          # lease 1 s (+ 0.5 s)
    assert k_heal <= k_back <= k_heal + REJOIN_STEPS, (k_heal, k_back)
    held = traj["u"][k_lost + 2:k_back]                      # hold: the last command, unchanged
    assert np.all(held == held[0])
    assert not np.all(traj["u"][k_back + 10:] == traj["u"][k_back])  # commands applied again
    coord = _json(tmp_path / "b" / "coordinator.json")
    assert coord["why"] == "done"
    assert max(r["k"] for r in coord["records"] if r["kind"] == "step") >= RT_STEPS - 5
