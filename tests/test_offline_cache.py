"""The offline cache of a Zenoh run (launcher/system.py): the launcher computes every agent's
estimator and MPC matrices once; the agent processes map them read-only instead of recomputing.
Entries are a directory of .npy + json keyed by a content hash of their inputs; nothing read can
run code."""
from __future__ import annotations

import json
import logging
import pickle
import shutil

import numpy as np
import pytest

import launcher.system as system_mod
from launcher.config import RunConfig
from launcher.system import build_system, load_run_model


@pytest.fixture(scope="module")
def model():
    return load_run_model(RunConfig(steps=5))


@pytest.fixture(scope="module")
def warm(model, tmp_path_factory):
    """(a cache directory the launcher filled for RunConfig(steps=5), the first agent's G and F
    computed without a cache): built once, copied by the tests that damage it."""
    d = tmp_path_factory.mktemp("warm")
    build_system(RunConfig(steps=5), model, cache_dir=d).warm_cache()
    return d, _first_mpc(build_system(RunConfig(steps=5), model))


def test_agents_load_the_launchers_matrices_instead_of_recomputing(model, tmp_path, monkeypatch):
    cfg = RunConfig(steps=5)
    launcher_side = build_system(cfg, model, cache_dir=tmp_path)
    launcher_side.warm_cache()
    files = sorted(p.name.split("-")[0] for p in tmp_path.glob("*.json"))
    assert files.count("mpc") >= 1 and files.count("kalman") >= 1

    def must_not_run(*a, **k):
        raise AssertionError("recomputed although the cache holds it")

    monkeypatch.setattr(system_mod, "prediction_matrices", must_not_run)
    monkeypatch.setattr(system_mod, "cost_matrices", must_not_run)
    agent_side = build_system(cfg, model, cache_dir=tmp_path)    # another process's view
    for i in agent_side.agent_ids:
        got, want = agent_side.make_mpc(i), launcher_side.make_mpc(i)
        for name in ("G", "F", "c"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        np.testing.assert_array_equal(got.cost_terms.HQH, want.cost_terms.HQH)
        z = np.linspace(-1e-4, 1e-4, got.F.shape[1])
        got.set_state(z), want.set_state(z)
        U = np.full((model.n_inputs, got.settings.n_moves), 70.0)
        assert got.solve(U).U.tolist() == want.solve(U).U.tolist()


def test_the_cache_is_keyed_by_what_the_matrices_depend_on(model, tmp_path):
    """Another cost weight (or any setting) must not reuse a stale file."""
    build_system(RunConfig(steps=5), model, cache_dir=tmp_path).warm_cache()
    before = {p.name for p in tmp_path.glob("mpc-*.json")}
    other = build_system(RunConfig(steps=5, r=0.02), model, cache_dir=tmp_path)
    other.make_mpc(1)
    after = {p.name for p in tmp_path.glob("mpc-*.json")}
    assert after > before


def _first_mpc(system):
    m = system.make_mpc(1)
    return m.G.copy(), m.F.copy()


@pytest.mark.parametrize("damage", ["truncate-array", "garbage-json", "other-inputs",
                                    "altered-array", "pickle-in-array", "missing-array"])
def test_a_damaged_entry_is_recomputed_with_a_warning(model, warm, tmp_path, damage, caplog):
    cfg = RunConfig(steps=5)
    shutil.copytree(warm[0], tmp_path, dirs_exist_ok=True)      # the launcher's cache
    want = warm[1]                                               # no cache: the truth
    for meta in tmp_path.glob("*.json"):
        arrays = sorted(meta.with_suffix("").glob("*.npy"))
        assert arrays, meta
        first = arrays[0]
        if damage == "truncate-array":
            first.write_bytes(first.read_bytes()[:100])
        elif damage == "garbage-json":
            meta.write_text("{not json")
        elif damage == "other-inputs":
            d = json.loads(meta.read_text())
            d["inputs_sha256"] = "0" * 64
            meta.write_text(json.dumps(d))
        elif damage == "altered-array":
            np.save(first, np.load(first) + 1.0)
        elif damage == "pickle-in-array":                        # an object array: a pickle
            np.save(first, np.array([{"x": 1}], dtype=object), allow_pickle=True)
        else:
            first.unlink()
    with caplog.at_level(logging.WARNING, logger="launcher.system"):
        got = _first_mpc(build_system(cfg, model, cache_dir=tmp_path))
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    assert any("recomputing" in r.getMessage() for r in caplog.records), damage
    # rewritten: the next load is clean
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="launcher.system"):
        _first_mpc(build_system(cfg, model, cache_dir=tmp_path))
    assert not [r for r in caplog.records if "recomputing" in r.getMessage()]


def test_the_agents_of_one_host_map_one_copy_of_their_shared_matrices(model, tmp_path):
    """Top level: every agent's matrices are the same, so one entry serves them all, and what
    an agent holds is a read-only map of the file (no private copy), while its filter's state is
    its own: two agents' estimates evolve apart."""
    cfg = RunConfig(steps=5)
    build_system(cfg, model, cache_dir=tmp_path).warm_cache()
    assert len(list(tmp_path.glob("mpc-*.json"))) == 1 and len(list(tmp_path.glob("kalman-*.json"))) == 1
    agent_side = build_system(cfg, model, cache_dir=tmp_path)
    m1, m2 = agent_side.make_mpc(1), agent_side.make_mpc(2)
    o1, o2 = agent_side.make_observer(1), agent_side.make_observer(2)
    for a in (m1.G, m1.F, m1.cost_terms.HQH, o1.estimator.A, o1.estimator.gain):
        assert isinstance(a.base, np.memmap) and not a.flags.writeable
    assert np.shares_memory(m1.F, m2.F) and np.shares_memory(o1.estimator.A, o2.estimator.A)
    y = np.full(o1.obs_rows.size, 1e-5)
    o1.estimator.update(y)
    assert np.abs(o1.estimator.state).max() > 0 and np.abs(o2.estimator.state).max() == 0


class _Boom:
    def __reduce__(self):
        import os
        return (os.mkdir, (str(BOOM_DIR),))


BOOM_DIR = None


def test_nothing_read_from_the_cache_runs_code(model, warm, tmp_path):
    """A crafted pickle in the cache directory (the old format's files, or under the new
    names) is never unpickled: the marker directory its __reduce__ would create stays absent."""
    global BOOM_DIR
    BOOM_DIR = tmp_path / "pwned"
    cfg = RunConfig(steps=5)
    shutil.copytree(warm[0], tmp_path, dirs_exist_ok=True)
    payload = pickle.dumps(_Boom())
    for npy in list(tmp_path.glob("*/*.npy")):
        npy.write_bytes(payload)
        npy.with_suffix(".pkl").write_bytes(payload)
        npy.parent.with_suffix(".npz").write_bytes(payload)    # the old format's name
    build_system(cfg, model, cache_dir=tmp_path).warm_cache()
    assert not BOOM_DIR.exists()


# ------------------------------------------------------------------ the model, kept as well
def test_the_model_is_kept_in_the_cache_and_loaded_bit_for_bit(model, tmp_path, monkeypatch,
                                                               caplog):
    """A scenario's model is stored once as a model directory keyed by the scenario file and
    the code, then loaded (no build, no modal analysis) with every array bit for bit; a
    damaged entry is rebuilt with a warning; another code gives another entry."""
    import dataclasses

    import scipy.sparse as sp

    cfg = RunConfig(steps=5)
    first = load_run_model(cfg, tmp_path)
    entry = system_mod.model_cache_dir(cfg.scenario, tmp_path)
    assert (entry / "model.json").is_file()
    import launcher.sources as sources

    def no_build(name):
        raise AssertionError("built again")
    monkeypatch.setattr(sources, "load_source_model", no_build)
    again = load_run_model(cfg, tmp_path)
    for f in dataclasses.fields(model):
        a, b = getattr(model, f.name), getattr(again, f.name)
        for x, y in zip(a, b) if isinstance(a, tuple) and a and sp.issparse(a[0]) else [(a, b)]:
            if sp.issparse(x):
                assert x.shape == y.shape and (x != y).nnz == 0, f.name
            elif isinstance(x, np.ndarray):
                assert np.array_equal(x, y), f.name
            else:
                assert x == y, f.name
    monkeypatch.undo()
    (entry / "K.mtx").write_text("%%MatrixMarket matrix coordinate real general\n1 1 1\n")
    with caplog.at_level(logging.WARNING):
        rebuilt = load_run_model(cfg, tmp_path)
    assert "unusable" in caplog.text and (rebuilt.K != first.K).nnz == 0
    monkeypatch.setattr(system_mod, "code_digest", lambda: "other code")
    assert system_mod.model_cache_dir(cfg.scenario, tmp_path) != entry


def test_the_agents_load_their_prediction_models_from_the_launchers_cache(model, tmp_path,
                                                                           monkeypatch):
    """The launcher stores every agent's prediction model (`warm_cache`); a role process
    (``cached_models``) loads it, every field equal, without the multilevel reduction; a
    damaged entry is rebuilt."""
    import dataclasses

    cfg = RunConfig(steps=5)
    launcher_side = build_system(cfg, model, cache_dir=tmp_path)
    launcher_side.warm_cache()
    monkeypatch.setattr(system_mod, "build_prediction_model",
                        lambda *a, **k: (_ for _ in ()).throw(AssertionError("built")))
    agent_side = build_system(cfg, model, cache_dir=tmp_path, cached_models=True)
    for i in (1, 4):
        got, want = agent_side.reduced[i], launcher_side.reduced[i]
        for f in dataclasses.fields(want):
            a, b = getattr(want, f.name), getattr(got, f.name)
            assert (np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b), f.name
            assert type(b) is type(a) or isinstance(a, np.ndarray), f.name
    monkeypatch.undo()
    entry = agent_side._model_entry(2)
    np.save(entry.arrays_dir / "K.npy", np.zeros((2, 2)))
    fresh = build_system(cfg, model, cache_dir=tmp_path, cached_models=True)
    assert np.array_equal(fresh.reduced[2].K, launcher_side.reduced[2].K)


def test_the_cache_says_when_it_holds_every_entry_the_roles_load(model, warm, tmp_path):
    """`System.cached_for_roles`: True for a cache the launcher filled (the role server then
    loads it while the launcher checks it), False for an empty one, for another cost weight
    (its matrices are not there yet) and for one entry gone; it creates no file."""
    d, _ = warm
    cfg = RunConfig(steps=5)
    assert build_system(cfg, model, cache_dir=d).cached_for_roles() is True
    assert build_system(cfg, model, cache_dir=tmp_path / "empty").cached_for_roles() is False
    assert build_system(RunConfig(steps=5, r=0.02), model, cache_dir=d).cached_for_roles() is False
    assert build_system(cfg, model).cached_for_roles() is False        # no cache
    copy = tmp_path / "copy"
    shutil.copytree(d, copy)
    next(copy.glob("kalman-*.json")).unlink()
    names = sorted(p.name for p in copy.rglob("*"))
    assert build_system(cfg, model, cache_dir=copy).cached_for_roles() is False
    assert sorted(p.name for p in copy.rglob("*")) == names
