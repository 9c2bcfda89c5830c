"""The offline cache of a Zenoh run (launcher/system.py): the launcher computes every agent's
estimator and MPC matrices once; the agent processes load them instead of recomputing."""
from __future__ import annotations

import numpy as np
import pytest

import launcher.system as system_mod
from launcher.config import RunConfig
from launcher.system import build_system, load_run_model


@pytest.fixture(scope="module")
def model():
    return load_run_model(RunConfig(steps=5))


def test_agents_load_the_launchers_matrices_instead_of_recomputing(model, tmp_path, monkeypatch):
    cfg = RunConfig(steps=5)
    launcher_side = build_system(cfg, model, cache_dir=tmp_path)
    launcher_side.warm_cache()
    files = sorted(p.name.split("-")[0] for p in tmp_path.glob("*.pkl"))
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
        U = np.full((model.n_inputs, 1), 70.0)
        assert got.solve(U).U.tolist() == want.solve(U).U.tolist()


def test_the_cache_is_keyed_by_what_the_matrices_depend_on(model, tmp_path):
    """Another cost weight (or any setting) must not reuse a stale file."""
    build_system(RunConfig(steps=5), model, cache_dir=tmp_path).warm_cache()
    before = {p.name for p in tmp_path.glob("mpc-*.pkl")}
    other = build_system(RunConfig(steps=5, r=0.02), model, cache_dir=tmp_path)
    other.make_mpc(1)
    after = {p.name for p in tmp_path.glob("mpc-*.pkl")}
    assert after > before
