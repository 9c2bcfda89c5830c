"""The role server (launcher/role_server.py): `launch.py run` forks its role processes from
one process that imported the code and loaded the run's offline objects once; each role is
still its own process, the launcher's child, on Zenoh with TLS."""
import json
import logging
import os
import re
import shutil

import numpy as np
import pytest

from bus_schemas.zenoh_transport import BusOptions
from launcher import role_server, roles
from launcher.config import RunConfig, write_run_config
from launcher.run import execute
from launcher.system import OFFLINE_COUNTS, build_system, load_run_model


def _roles(run_dir):
    return {f.stem: json.loads(f.read_text()) for f in (run_dir / "roles").glob("*.json")}


def test_roles_forked_from_the_server_build_and_load_nothing(tmp_path):
    """Every role of a run forked from the server takes its offline objects from it: none
    builds or loads a model, an agent's prediction model, cost matrices or an estimator
    (`OFFLINE_COUNTS` empty in every role's file), and each says so in its log; the run is
    secure (mutual TLS) and ends cleanly."""
    summary, _, _ = execute(RunConfig(steps=2, transport="zenoh"), run_dir=tmp_path,
                            bus=BusOptions(namespace="rserver", multicast_scouting=False))
    assert summary["steps"] == 2 and summary["security"]["tls"] is True
    assert not summary["crashed_roles"] and not summary["lost_roles"]
    files = _roles(tmp_path)
    assert sorted(files) == ["agent-1", "agent-2", "agent-3", "agent-4", "agent-5", "agent-6",
                             "coordinator", "plant"]
    for name, role in files.items():
        assert role["why"] == "done", name
        assert role["offline"] == {}, (name, role["offline"])
        text = (tmp_path / "logs" / f"{name}.log").read_text()
        assert "offline objects from the role server" in text, name
        assert re.search(r" ready \(\d+\.\d\d CPU-s since the process started\)", text), name
    # the server's log: what its start cost, and every role forked in one request
    log = (tmp_path / "logs" / "role-server.log").read_text()
    for line in ("role server: imports and numba's kernels: ", "role server: the run's offline "
                 "objects: ", "role server: forked 8 roles: "):
        assert line in log and "CPU-s)" in log.split(line)[1].splitlines()[0], (line, log)
    # every start-up phase is said, the first one before the keys and the bus exist
    phases = summary["startup"]["phases_s"]
    said = ["opening the bus", "building the FE model", "offline matrices for 6 agents",
            "starting the processes", "agents joined 6 of 6"]
    assert list(phases)[0] == said[0] and [p for p in phases if p in said] == said, phases
    assert list(phases.values()) == sorted(phases.values())


def test_without_the_server_each_role_loads_the_cache_and_rebuilds_nothing(tmp_path,
                                                                            monkeypatch):
    """``REFLECTOR_ROLE_SERVER=0``: each role is started with subprocess and loads its objects
    from the launcher's offline cache: the model and each agent's prediction model, cost
    matrices and estimator loaded, none built."""
    monkeypatch.setenv(role_server.ENV, "0")
    summary, _, _ = execute(RunConfig(steps=2, transport="zenoh"), run_dir=tmp_path,
                            bus=BusOptions(namespace="rserver0", multicast_scouting=False))
    assert summary["steps"] == 2
    assert not (tmp_path / "logs" / "role-server.log").exists()
    for name, role in _roles(tmp_path).items():
        counts = role["offline"]
        assert counts["system"] == 1 and counts["model_loaded"] == 1, (name, counts)
        assert not [k for k in counts if k.endswith("_built")], (name, counts)
        if name.startswith("agent"):
            assert counts["reduced_loaded"] >= 1 and counts["cost_loaded"] == 1, counts
            assert counts["kalman_loaded"] == 1, counts


def test_a_server_that_cannot_load_the_run_leaves_the_roles_to_subprocess(tmp_path):
    """A load the server cannot do (here: no run-config.json) is False, with the reason in
    its log; the server is gone and `spawn` answers None (the launcher then starts the role
    with subprocess)."""
    server = role_server.RoleServer()
    try:
        assert server.usable
        assert server.load(tmp_path / "missing.json", tmp_path / "cache",
                           tmp_path / "role-server.log") is False
        assert not server.usable
        assert server.spawn(["agent", "--id", "1"], tmp_path / "agent-1.log") is None
        assert "missing.json" in (tmp_path / "role-server.log").read_text()
    finally:
        server.release()


def test_the_server_checks_what_it_loads_and_recomputes_a_damaged_entry(tmp_path, monkeypatch,
                                                                        caplog):
    """The server's load (`load_for_roles`) reads the cache as a role does: a damaged entry
    (an agent's prediction model with altered arrays) is recomputed with a warning, to the
    numbers of a clean build; the others are loaded."""
    cfg = RunConfig(steps=5)
    cache = tmp_path / "cache"
    model = load_run_model(cfg, cache)
    clean = build_system(cfg, model, cache_dir=cache)
    clean.warm_cache()
    entry = clean._model_entry(1)
    first = sorted(entry.arrays_dir.glob("*.npy"))[0]
    np.save(first, np.load(first) + 1.0)
    write_run_config(cfg, tmp_path / "run-config.json")
    monkeypatch.setattr(roles, "PRELOADED", None)
    OFFLINE_COUNTS.clear()
    with caplog.at_level(logging.WARNING, logger="launcher.system"):
        system = role_server.load_for_roles(str(tmp_path / "run-config.json"), str(cache))
    assert any("recomputing" in r.getMessage() for r in caplog.records)
    assert OFFLINE_COUNTS["reduced_built"] == 1 and OFFLINE_COUNTS["reduced_loaded"] == 5
    assert OFFLINE_COUNTS["model_loaded"] == 1 and "model_built" not in OFFLINE_COUNTS
    np.testing.assert_array_equal(system.reduced[1].K, clean.reduced[1].K)
    assert roles.PRELOADED.system is system and roles.PRELOADED.cfg == cfg


def test_a_role_takes_the_servers_objects_only_for_its_own_run(tmp_path, monkeypatch):
    """`roles._system` takes the preloaded System only for the same RunConfig and cache
    directory; any other run builds its own."""
    cfg = RunConfig(steps=5)
    marker = object()
    monkeypatch.setattr(roles, "PRELOADED", roles.Preloaded(cfg, str(tmp_path), marker))

    class Args:
        role, offline_cache = "agent", str(tmp_path)
    assert roles._system(cfg, Args) is marker
    other = RunConfig(steps=6)
    assert roles._system(other, Args) is not marker
    Args.offline_cache = str(tmp_path / "elsewhere")
    assert roles._system(cfg, Args) is not marker


@pytest.mark.parametrize("argv, started", [(["run"], True), (["--steps", "3"], True),
                                           (["run", "--transport", "inproc"], False),
                                           (["run", "--controller", "ls"], False),
                                           (["model-info"], False)])
def test_only_a_run_that_forks_roles_starts_the_server_early(monkeypatch, argv, started):
    """`launch.py` starts the role server at once for a run that will fork roles (a run on
    Zenoh: the default); not for an in-process run, a static baseline or another command."""
    import launch

    calls = []
    monkeypatch.setattr(role_server, "start_early", lambda: calls.append(True))
    monkeypatch.setattr(launch, "_resolve", lambda handler: lambda args: 0)
    assert launch.main(argv) == 0
    assert bool(calls) is started


@pytest.mark.parametrize("argv, forks", [
    (["run"], True), (["run", "--steps", "3"], True), (["run", "--transport", "zenoh"], True),
    (["run", "--transport", "inproc"], False), (["run", "--transport=inproc"], False),
    (["run", "--controller", "pso"], False), (["run", "--controller=ls"], False),
    (["run", "--help"], False), (["model-info"], False), (["agent", "--id", "1"], False)])
def test_the_raw_command_line_says_whether_a_run_forks_roles(argv, forks):
    """`launch.py`'s check of the unparsed arguments (the server starts before the parser's
    modules are imported): a run over Zenoh of dmpc or cmpc forks roles, nothing else."""
    import launch

    assert launch.forks_roles(argv) is forks


def test_the_server_starts_before_the_parser_is_built(monkeypatch):
    """The role server is started before launch.py builds its parser (whose modules take a
    second to import): the two processes import side by side."""
    import launch

    order = []
    build = launch.build_parser
    monkeypatch.setattr(role_server, "start_early", lambda: order.append("server"))
    monkeypatch.setattr(launch, "build_parser", lambda: order.append("parser") or build())
    monkeypatch.setattr(launch, "_resolve", lambda handler: lambda args: 0)
    assert launch.main(["--steps", "3"]) == 0
    assert order[:2] == ["server", "parser"]
