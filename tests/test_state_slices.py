"""The agents' shared prior in row slices (controllers/state_slices.py, docs/design.md section 7):
the gathered prior is the full filter's and MPC's to 1e-9, an agent at 24 agents computes its
share only, a missing or forged slice is computed by the receiver, and in a closed loop a lying
or killed agent's slices never reach the others' estimate."""
from __future__ import annotations

import numpy as np
import pytest

from controllers.estimator import OffsetFreeKalman
from controllers.mpc import CostMatrices, InnovationTerms
from controllers.node import crafted_slice
from controllers.state_slices import PriorRows, SliceLayout, StateSlices
from launcher.config import RunConfig
from launcher.inproc import run_inproc_loop
from launcher.system import build_system

RTOL = 1e-9


def _rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.fixture(scope="module")
def paper():
    """The paper's system (6 agents), agent 1's filter and MPC in innovation form, a random
    state (z, d, u_prev) loaded and an expected command u."""
    system = build_system(RunConfig(steps=4))
    mpc, obs = system.make_mpc(1), system.make_observer(1)
    mpc.use_innovation_form(obs.gain)
    kal = obs.estimator
    rng = np.random.default_rng(4)
    z = 1e-5 * rng.standard_normal(kal.n_state)
    d = 1e-6 * rng.standard_normal(kal.n_obs)
    u_prev, u = rng.uniform(0, 150, kal.n_inputs), rng.uniform(0, 150, kal.n_inputs)
    kal.load(np.concatenate([z, d, u_prev, [0.0]]))
    rows = PriorRows(kal, mpc)
    layout = system.slice_layout()
    slices = {i: StateSlices(rows, layout, i) for i in system.agent_ids}
    return dict(system=system, mpc=mpc, kal=kal, rows=rows, layout=layout, slices=slices,
                x=rows.x(z, d, u_prev, u), d=d, u=u)


def test_the_layout_splits_the_prior_evenly_in_agent_order(paper):
    layout, rows = paper["layout"], paper["rows"]
    assert layout.n_rows == rows.n_rows == 2 * rows.nz + 2 * rows.r + rows.mu
    edges = [layout.bounds[i] for i in sorted(layout.bounds)]
    assert edges[0][0] == 0 and edges[-1][1] == layout.n_rows
    assert all(a[1] == b[0] for a, b in zip(edges, edges[1:]))
    sizes = {hi - lo for lo, hi in edges}
    assert max(sizes) - min(sizes) <= 1


def test_the_gathered_prior_is_the_full_filter_and_cost_to_1e9(paper):
    """t from the six slices: z⁻, ŷ⁻ (`OffsetFreeKalman.prior`), and f, c, Lᵀ(Pξ⁻ − q)
    (`LocalMPC.anticipate`) at it; and the same with every other slice missing (all computed
    by the receiver from the shared matrices)."""
    x, d, u, sl = paper["x"], paper["d"], paper["u"], paper["slices"]
    prior = paper["kal"].prior(u)
    f, c, g = paper["mpc"].anticipate(prior.z, d)
    own = {i: s.own(x) for i, s in sl.items()}
    for received in ({j: own[j] for j in own if j != 1}, {}):
        t, refused, computed = sl[1].gather(x, own[1], received)
        assert refused == [] and computed == ([] if received else [2, 3, 4, 5, 6])
        p = paper["rows"].split(t, d)
        assert _rel(p["z"], prior.z) < RTOL and _rel(p["y"] + d, prior.y) < RTOL
        assert _rel(p["f"], f) < RTOL and _rel(p["g"], g) < RTOL
        assert abs(p["c"] - c) <= RTOL * abs(c)


@pytest.mark.parametrize("forge", ["crafted", "scaled", "other-state", "short", "nan"])
def test_a_forged_or_foreign_slice_is_refused_and_computed_by_the_receiver(paper, forge):
    """A slice moved by 1e-6 of its size (the --lie drill's), scaled by 1 + 1e-8, computed at
    another state, of the wrong length or with a NaN fails the probe check; the receiver's t
    is then the honest one to 1e-9."""
    x, sl = paper["x"], paper["slices"]
    own = {i: s.own(x) for i, s in sl.items()}
    honest, _, _ = sl[1].gather(x, own[1], {j: own[j] for j in own if j != 1})
    bad = {"crafted": crafted_slice(own[3]), "scaled": own[3] * (1 + 1e-8),
           "other-state": sl[3].own(x * (1 + 1e-6)), "short": own[3][:-1],
           "nan": np.where(np.arange(own[3].size) == 0, np.nan, own[3])}[forge]
    received = {j: own[j] for j in own if j != 1} | {3: bad}
    t, refused, computed = sl[1].gather(x, own[1], received)
    assert refused == [3] and computed == [3]
    assert _rel(t, honest) < RTOL


def test_every_honest_slice_passes_every_other_agents_check(paper):
    """Each agent's probe is its own (drawn from the OS's entropy), and accepts the honest
    slices of all the others at once."""
    x, sl = paper["x"], paper["slices"]
    assert len({s.v.tobytes() for s in sl.values()}) == len(sl)
    for i, s in sl.items():
        for j, other in sl.items():
            assert s.accepts(j, other.own(x), x), (i, j)


def _synthetic(nz: int, r: int, m: int, nm: int, rng):
    """A filter and an MPC in innovation form with random matrices of the given sizes: what
    `PriorRows` reads of them (the sizes are what matter here)."""
    kal = OffsetFreeKalman.__new__(OffsetFreeKalman)
    kal.A = rng.standard_normal((nz, nz)) / nz
    kal.B, kal.B_prev = rng.standard_normal((nz, m)), rng.standard_normal((nz, m))
    kal.Cy = rng.standard_normal((r, nz))
    kal.n_state, kal.n_inputs, kal.n_obs = nz, m, r
    mu = m * nm
    HQH = rng.standard_normal((nz, nz))
    cm = CostMatrices(G=np.eye(mu), F=rng.standard_normal((mu, nz)),
                      c=rng.standard_normal(mu), HQH=HQH + HQH.T,
                      HQy=rng.standard_normal(nz), yQy=1.0,
                      Fd=rng.standard_normal((mu, r)), HQS=rng.standard_normal((nz, r)),
                      SQS=rng.uniform(size=r), SQy=rng.standard_normal(r))

    class _MPC:
        cost_terms = cm
        _innovation = InnovationTerms(K=None, PLt=rng.standard_normal((r, nz + r)), M=None,
                                      Lq=rng.standard_normal(r))

    return kal, _MPC()


def test_an_agent_at_24_agents_holds_and_computes_its_share_only():
    """paper24's sizes (nz = 1 632 states, r = 168 points, m = 120 inputs, Nu = 8): t has
    4 560 rows; agent 7's product matrix T holds its 190 of them over the 2 040 inputs (z, d_c,
    u_prev, u), its probes one row per agent, and its slice per step is T x: 1/24 of the
    prior's rows (the shared matrices stay the process's read-only references, touched only
    for a slice it has to compute itself)."""
    rng = np.random.default_rng(0)
    kal, mpc = _synthetic(1632, 168, 120, 8, rng)
    rows = PriorRows(kal, mpc)
    layout = SliceLayout.even(rows.n_rows, range(1, 25))
    assert rows.n_rows == 4560 and rows.n_cols == 2040
    assert {layout.size(i) for i in range(1, 25)} == {190}
    s = StateSlices(rows, layout, 10, seed=1)
    assert s.T.shape == (190, 2040) and s.c0.shape == (190,)
    assert len(s._probes) == 24 and all(p[1].shape == (2040,) for p in s._probes.values())
    lo, hi = layout.bounds[10]
    assert lo < rows.offsets["f"] < hi          # its rows are ŷ⁻'s last and f's first
    x = rng.standard_normal(rows.n_cols)
    z_prior = rows.direct(0, rows.nz, x, None)
    assert _rel(s.own(x), rows.direct(lo, hi, x, z_prior)) < RTOL


@pytest.mark.parametrize("wrong", [None, "scaled", "nan", "shape"])
def test_an_agent_takes_a_checked_GU_and_computes_a_wrong_one_itself(paper, wrong):
    """The coordinator's G U (an Accepted's GU) gives the proposal the agent's own product
    gives, bit for bit; one scaled by 1 + 1e-8, with a NaN or of another shape is refused
    (counted) and the agent's own product used."""
    system = paper["system"]
    mpc = system.make_mpc(2)
    rng = np.random.default_rng(5)
    mpc.set_state(1e-6 * rng.standard_normal(mpc.F.shape[1]))
    U = rng.uniform(0, 150, (system.model.n_inputs, system.settings.n_moves))
    own = mpc.solve(U)
    GU = (mpc.G @ U.ravel()).reshape(U.shape)
    sent = {None: GU, "scaled": GU * (1 + 1e-8), "nan": np.where(GU == GU.max(), np.nan, GU),
            "shape": GU[:-1]}[wrong]
    got = mpc.solve(U, None, sent)
    assert (mpc.products_used, mpc.products_refused) == ((1, 0) if wrong is None else (0, 1))
    for f in ("U", "grad", "ext"):
        assert np.array_equal(getattr(got, f), getattr(own, f)), f
    assert got.cost == own.cost and got.cost_accepted == own.cost_accepted


def _inproc(**kw):
    system = build_system(RunConfig(steps=12, **kw))
    return system, run_inproc_loop(system)


def test_in_a_closed_loop_each_agent_computes_only_its_own_slice():
    """6 agents in process: every slice arrives and passes, no agent computes another's."""
    _, nodes = _inproc()
    agents = nodes["agents"]
    assert all(a.slices is not None for a in agents.values())
    assert all(a.slices_computed == 0 and a.slices_refused == 0 for a in agents.values())
    # and every proposal used the coordinator's G U (one product for all, not one per agent)
    assert all(a.mpc.products_used == a.proposals_sent and a.mpc.products_refused == 0
               for a in agents.values())


def test_a_killed_agents_slice_is_computed_by_the_others_and_the_estimates_agree():
    """--kill 3@5 (its endpoint closed when measurement 5 is out, its slice of step 5 sent):
    for steps 6 to 11 every other agent computes agent 3's rows itself (the coordinator relays
    the others' without waiting for it; measurement 12 ends the run and is not used); their
    filters stay equal to 1e-9."""
    _, nodes = _inproc(kill=("3@5",))
    agents = nodes["agents"]
    assert 3 not in agents
    assert all(a.slices_computed == 6 and a.slices_refused == 0 for a in agents.values())
    snaps = [a.observer.estimator.snapshot() for a in agents.values()]
    assert all(_rel(s, snaps[0]) < RTOL for s in snaps)


def test_a_lying_agents_slices_are_refused_and_never_reach_the_estimates():
    """--lie 2@5: its rows, each moved by 1e-6 and relayed by the coordinator, are refused by
    every other agent at every step from 5 to 11 (measurement 12 ends a 12-step run) and
    computed by them;
    every filter, the liar's included (its own rows are honest), equals the others' to 1e-9,
    where the forged rows would have moved them by ~1e-6."""
    _, nodes = _inproc(lie=("2@5",))
    agents = nodes["agents"]
    others = [a for i, a in agents.items() if i != 2]
    assert all(a.slices_refused == a.slices_computed == 7 for a in others)
    assert all(a.rejects.counts == {"slice-check": 7} for a in others)
    snaps = [a.observer.estimator.snapshot() for a in agents.values()]
    assert all(_rel(s, snaps[0]) < RTOL for s in snaps)
