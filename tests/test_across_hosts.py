"""Roles on several "hosts" (issue 13): network namespaces joined by veth pairs (tests/netns.py),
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
    procs = {"plant": lab.start("a", "plant", ["plant", *common, "--out", tmp_path / "a",
                                               "--listen", ep])}
    procs["coordinator"] = lab.start("b", "coordinator", ["coordinator", *common, "--out",
                                                          tmp_path / "b", "--connect", ep])
    for i in range(1, 7):
        procs[f"agent-{i}"] = lab.start("b", f"agent-{i}", ["agent", "--id", i, *common, "--out",
                                                            tmp_path / "b", "--connect", ep])
    codes = _ended(lab, procs, 240)
    assert codes == dict.fromkeys(procs, 0), (codes, lab.log("plant")[-2000:])
    traj = np.load(tmp_path / "a" / "plant.npz")
    np.testing.assert_allclose(traj["rms_m"], _reference_rms(), rtol=0, atol=1e-9)
    coord = _json(tmp_path / "b" / "coordinator.json")
    assert coord["why"] == "done"
    assert all(r["live"] == [1] * 6 for r in coord["records"] if r["kind"] == "step")


def test_plant_host_as_hub_for_hosts_that_reach_only_it(lab, tmp_path):
    """hub H (plant) with links to B (coordinator) and C (agents); B and C cannot reach each
    other (no route, no forwarding). Everything goes through the plant's router."""
    cache = _cache(tmp_path, RunConfig(steps=8, estimator="truth"))
    for h in "hbc":
        lab.host(h)
    hb, b = lab.link("h", "b")
    hc, c = lab.link("h", "c")
    assert lab.run("b", ["ping", "-c", "1", "-W", "1", c]).returncode != 0   # really apart
    common = _common(tmp_path, SIM, "hub", cache)
    procs = {"plant": lab.start("h", "plant", ["plant", *common, "--out", tmp_path / "h",
                                               "--listen", f"tcp/{hb}:{PORT}",
                                               "--listen", f"tcp/{hc}:{PORT}"])}
    procs["coordinator"] = lab.start("b", "coordinator", [
        "coordinator", *common, "--out", tmp_path / "b", "--connect", f"tcp/{hb}:{PORT}"])
    for i in range(1, 7):
        procs[f"agent-{i}"] = lab.start("c", f"agent-{i}", [
            "agent", "--id", i, *common, "--out", tmp_path / "c", "--connect", f"tcp/{hc}:{PORT}"])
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
    procs = {"plant": lab.start("h", "plant", ["plant", *common, "--out", tmp_path / "h",
                                               "--listen", f"tcp/{hb}:{PORT}"])}
    procs["coordinator"] = lab.start("b", "coordinator", [
        "coordinator", *common, "--out", tmp_path / "b", "--mode", "router",
        "--listen", f"tcp/{bc}:{PORT}", "--connect", f"tcp/{hb}:{PORT}"])
    for i in range(1, 7):
        procs[f"agent-{i}"] = lab.start("c", f"agent-{i}", [
            "agent", "--id", i, *common, "--out", tmp_path / "c", "--connect", f"tcp/{bc}:{PORT}"])
    codes = _ended(lab, procs, 240)
    assert codes == dict.fromkeys(procs, 0), codes
    traj = np.load(tmp_path / "h" / "plant.npz")
    np.testing.assert_allclose(traj["rms_m"], _reference_rms(), rtol=0, atol=1e-9)


@pytest.mark.slow
def test_link_local_addresses_work_for_clients_of_the_router_and_are_warned_of(lab, tmp_path):
    """Issue 13: on 169.254/16 peers never linked (Zenoh does not advertise link-local
    addresses) and nothing said why. Clients connect to the router's address explicitly, so
    the run works; every role warns about the link-local endpoint."""
    cache = _cache(tmp_path, RunConfig(steps=8, estimator="truth"))
    lab.host("a"), lab.host("b")
    a, _ = lab.link("a", "b", net="169.254.77")
    common = _common(tmp_path, SIM, "linklocal", cache)
    ep = f"tcp/{a}:{PORT}"
    procs = {"plant": lab.start("a", "plant", ["plant", *common, "--out", tmp_path / "a",
                                               "--listen", ep])}
    procs["coordinator"] = lab.start("b", "coordinator", ["coordinator", *common, "--out",
                                                          tmp_path / "b", "--connect", ep])
    for i in range(1, 7):
        procs[f"agent-{i}"] = lab.start("b", f"agent-{i}", ["agent", "--id", i, *common, "--out",
                                                            tmp_path / "b", "--connect", ep])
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
    procs = {"plant": lab.start("h", "plant", ["plant", *common, "--out", tmp_path / "h",
                                               "--listen", f"tcp/{hb}:{PORT}",
                                               "--listen", f"tcp/{hc}:{PORT}"])}
    procs["coordinator"] = lab.start("b", "coordinator", [
        "coordinator", *common, "--out", tmp_path / "b", "--connect", f"tcp/{hb}:{PORT}"])
    procs["agent-1"] = lab.start("c", "agent-1", [
        "agent", "--id", 1, *common, "--out", tmp_path / "c", "--connect", f"tcp/{hc}:{PORT}"])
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


RT_STEPS = 400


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


@pytest.mark.slow
def test_an_agent_host_cut_off_for_3_s_is_dropped_and_rejoins(lab, tmp_path):
    """Real time: plant, coordinator, agents 1-3 on A; agents 4-6 and a monitor on B; the A-B
    link down for 3 s. The plant publishes every period (no gap over 0.25 s), the coordinator keeps stepping
    (never stalls), drops cut agents whose link Zenoh closes (lease 1 s) and takes every one
    back within a few steps of the link's return; no role is restarted and every one ends
    normally. (Measured: Zenoh closes some of the three cut links at the lease, others only
    when the link is back; docs/hosts.md.)"""
    lab.host("a"), lab.host("b")
    lab.link("a", "b")
    hosts = {"plant": "a", "coordinator": "a", **{f"agent-{i}": "a" if i <= 3 else "b"
                                                   for i in range(1, 7)}}
    procs, probe = _realtime_roles(lab, tmp_path, hosts, "cut")
    probe.wait_step(100, 240)
    # a monitor on the cut host too: its telemetry (DROP, low priority) must not hold anybody
    monitor = lab.start("b", "monitor", ["monitor", "--once", "--duration", "12", "--insecure",
                                         "--no-multicast", "--namespace", "cut", "--connect",
                                         f"tcp/{lab.addresses('a')['b']}:{PORT}"])
    __import__("time").sleep(1.0)
    lab.down("a", "b")
    t_cut = __import__("time").perf_counter()
    __import__("time").sleep(3.0)
    lab.up("a", "b")
    t_heal = __import__("time").perf_counter()
    codes = _ended(lab, procs, 120)
    assert codes == dict.fromkeys(procs, 0), codes
    assert lab.wait(monitor, 60) == 0, lab.log("monitor")[-2000:]
    traj = np.load(tmp_path / "a" / "plant.npz")
    assert len(traj["rms_m"]) == RT_STEPS + 1
    assert _gaps(traj).max() <= 0.25, _gaps(traj).max()
    k_cut, k_heal = np.searchsorted(traj["t_published_s"], [t_cut, t_heal])
    coord = _json(tmp_path / "a" / "coordinator.json")
    ev = [(e["event"], e["agent"], e["k"]) for e in coord["events"] if e["event"] != "agent-late"]
    dead = {i: [k for kind, a, k in ev if kind == "agent-dead" and a == i] for i in (4, 5, 6)}
    assert any(k_cut <= k <= k_heal + 20 for ks in dead.values() for k in ks), (ev, k_cut)
    for i in (4, 5, 6):
        assert all(k >= k_cut for k in dead[i]), (i, ev, k_cut)               # not before
        if dead[i]:                                                           # and back
            back = [k for kind, a, k in ev if kind == "agent-alive" and a == i and k >= 0]
            assert back and dead[i][-1] <= back[-1] <= k_heal + 100, (i, ev, k_heal)
    steps = {r["k"]: r for r in coord["records"] if r["kind"] == "step"}
    assert len(steps) >= 0.8 * RT_STEPS                                      # never stalled
    assert steps[max(steps)]["live"] == [1] * 6
    assert all(steps[k]["live"][:3] == [1, 1, 1] for k in steps)          # 1-3 never dropped


@pytest.mark.slow
def test_the_plant_cut_off_from_the_coordinator_holds_then_resumes(lab, tmp_path):
    """Real time: the plant alone on A, coordinator and agents on B; the link down for 3 s.
    The plant applies its coordinator-loss policy (hold) and publishes every period; when the
    coordinator is back, its commands are applied again (resumes) and the run ends normally."""
    lab.host("a"), lab.host("b")
    lab.link("a", "b")
    hosts = {"plant": "a", "coordinator": "b", **{f"agent-{i}": "b" for i in range(1, 7)}}
    procs, probe = _realtime_roles(lab, tmp_path, hosts, "plantcut")
    probe.wait_step(100, 240)
    lab.down("a", "b")
    __import__("time").sleep(3.0)
    lab.up("a", "b")
    codes = _ended(lab, procs, 120)
    assert codes == dict.fromkeys(procs, 0), codes
    traj = np.load(tmp_path / "a" / "plant.npz")
    assert len(traj["rms_m"]) == RT_STEPS + 1 and _gaps(traj).max() <= 0.25
    plant = _json(tmp_path / "a" / "plant.json")
    kinds = [e["event"] for e in plant["events"]]
    assert kinds.count("coordinator-lost") == 1 and kinds.count("coordinator-back") == 1, kinds
    k_lost = next(e["k"] for e in plant["events"] if e["event"] == "coordinator-lost")
    k_back = next(e["k"] for e in plant["events"] if e["event"] == "coordinator-back")
    assert 100 <= k_lost < k_back <= k_lost + 250
    held = traj["u"][k_lost + 2:k_back]                      # hold: the last command, unchanged
    assert np.all(held == held[0])
    assert not np.all(traj["u"][k_back + 10:] == traj["u"][k_back])  # commands applied again
    coord = _json(tmp_path / "b" / "coordinator.json")
    assert coord["why"] == "done"
    assert max(r["k"] for r in coord["records"] if r["kind"] == "step") >= RT_STEPS - 5
