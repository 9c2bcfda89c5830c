"""The distributed step across "hosts": the paper case (6 agents, clock sim) with every
role started by hand (``ip netns exec NS python launch.py ROLE``) in Linux network namespaces
(tests/netns.py), two ways with the same commands:

  one_host    plant, coordinator and agents all in one namespace
  two_hosts   plant in namespace A, coordinator and agents in B, one veth link between them

In both the plant listens (``--mode auto``: the run's router) and the others only connect
(clients: every message goes through the plant's router, across the veth link in two_hosts).
Step time = the coordinator's measurement → command per step (its step records), median / p99
over the steps after the first. Plain TCP (``--insecure``): what the link costs, not TLS.
Needs root and ``ip``; otherwise ``{"available": False, "note": why}``.

    python benchmarks/bench_hosts.py [--steps K] [--out DIR]

`run(steps, out_dir) -> dict` is what `launch.py bench` calls.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
PORT = 7447


def _netns():
    sys.path.insert(0, str(ROOT / "tests"))
    import netns

    return netns


def _one(lab, netns_hosts: dict, steps: int, out: Path, cache: Path, ns: str) -> dict:
    from launcher.summary import distribution

    common = ["--steps", str(steps), "--no-multicast", "--insecure", "--namespace", ns,
              "--idle-timeout", "90", "--offline-cache", str(cache)]
    plant_host = netns_hosts["plant"]
    addrs = lab.addresses(plant_host)
    procs = {}
    ep_of = {h: f"tcp/{a}:{PORT}" for h, a in addrs.items()}
    listen = sorted(set(ep_of.values())) or ["tcp/127.0.0.1:7447"]
    procs["plant"] = lab.start(plant_host, f"{ns}-plant", [
        "plant", *common, "--out", out / "plant", *[x for ep in listen for x in ("--listen", ep)]])
    for name, host in netns_hosts.items():
        if name == "plant":
            continue
        ep = ep_of.get(host, listen[0])
        role = ["agent", "--id", name.split("-")[1]] if name.startswith("agent") else [name]
        procs[name] = lab.start(host, f"{ns}-{name}", [*role, *common, "--out", out / name,
                                                       "--connect", ep])
    codes = {name: lab.wait(p, 300) for name, p in procs.items()}
    if any(codes.values()):
        raise RuntimeError(f"{ns}: exit codes {codes}; see {lab.log_dir}")
    coord = json.loads((out / "coordinator" / "coordinator.json").read_text())
    steps_rec = [r for r in coord["records"] if r["kind"] == "step"][1:]
    ms = np.array([r["step_ms"] for r in steps_rec])
    rms = np.load(out / "plant" / "plant.npz")["rms_m"]
    return {"steps": len(steps_rec) + 1,
            "step_ms": distribution(ms),
            "iterations_mean": float(np.mean([r["iterations"] for r in steps_rec])),
            "rms_final_um": 1e6 * float(rms[-1])}


def run(steps: int = 200, out_dir=None) -> dict:
    netns = _netns()
    reason = netns.skip_reason()
    if reason is not None:
        return {"available": False, "note": f"no network namespaces here: {reason}"}
    from launcher.config import RunConfig
    from launcher.system import build_system

    out = Path(out_dir or tempfile.mkdtemp(prefix="bench-hosts-"))
    cache = out / "offline"
    system = build_system(RunConfig(steps=steps), cache_dir=cache)
    for i in system.agent_ids:
        system.reduced[i]
    system.warm_cache()
    res = {"available": True, "transport": "zenoh, plain TCP, clients of the plant's router",
           "clock": "sim", "agents": len(system.agent_ids)}
    rest = ["coordinator"] + [f"agent-{i}" for i in system.agent_ids]
    with netns.Lab(out / "logs") as lab:
        lab.host("a"), lab.host("b")
        lab.link("a", "b")
        res["one_host"] = _one(lab, {"plant": "a", **dict.fromkeys(rest, "a")}, steps,
                               out / "one", cache, "onehost")
        res["two_hosts"] = _one(lab, {"plant": "a", **dict.fromkeys(rest, "b")}, steps,
                                out / "two", cache, "twohosts")
    one, two = res["one_host"]["step_ms"]["median"], res["two_hosts"]["step_ms"]["median"]
    res["two_over_one_median"] = two / one if one else None
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    print(json.dumps(run(args.steps, args.out), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
