"""Combination rules of the cooperative iteration (coordinator/iteration.py): the subspace rule
on random SPD box QPs (cost never rises, every iterate in the box, the centralized solution to
1e-6), the fallback, and jacobi == the paper's eq. 34 bit for bit."""
from types import SimpleNamespace

import numpy as np
import pytest

from controllers.boxqp import BoxQP
from coordinator.iteration import COMBINERS, JacobiCombiner, SubspaceCombiner, make_combiner

LO, HI = 0.0, 150.0


def random_problem(rng, sizes, nm, coupling):
    """A shared cost Φ(u) = ½ uᵀGu + fᵀu over (m, nm) moves, agents owning ``sizes`` rows."""
    m = sum(sizes)
    n = m * nm
    A = rng.normal(size=(n, n))
    G = coupling * (A @ A.T) / n + np.diag(rng.uniform(0.5, 2.0, n))
    f = -G @ rng.uniform(-60, 210, n)           # unconstrained optimum partly outside the box
    bounds = np.cumsum([0, *sizes])
    inputs = {i + 1: np.arange(bounds[i], bounds[i + 1]) for i in range(len(sizes))}
    return G, f, inputs


class Agents:
    """Each agent's best response to U with the others fixed, and the data it sends."""

    def __init__(self, G, f, inputs, nm):
        self.G, self.f, self.inputs, self.nm = G, f, inputs, nm
        self.cols = {i: (r[:, None] * nm + np.arange(nm)).ravel() for i, r in inputs.items()}
        self.qp = {i: BoxQP(G[np.ix_(c, c)], LO, HI) for i, c in self.cols.items()}

    def cost(self, U):
        u = U.ravel()
        return 0.5 * u @ self.G @ u + self.f @ u

    def proposals(self, U, live=None):
        u = U.ravel()
        grad = self.G @ u + self.f
        out = {}
        for i, c in self.cols.items():
            if live is not None and i not in live:
                continue
            q = grad[c] - self.G[np.ix_(c, c)] @ u[c]
            ui = self.qp[i].solve(q).u
            d = (ui - u[c]).reshape(-1, self.nm)
            gd = np.array([(self.G[:, c[j * self.nm:(j + 1) * self.nm]] @ d[j]).reshape(U.shape)
                           for j in range(d.shape[0])])
            out[i] = SimpleNamespace(U=ui.reshape(-1, self.nm), grad=grad[c].reshape(-1, self.nm),
                                     gd=gd, cost_accepted=self.cost(U), gshift=None)
        return out


def centralized(G, f):
    return BoxQP(G, LO, HI).solve(f).u


@pytest.mark.parametrize("sizes,nm,coupling,seed", [
    ((5, 5, 5, 5, 5, 5), 1, 4.0, 0), ((5, 5, 5, 5, 5, 5), 3, 2.0, 1), ((2, 3, 1), 2, 8.0, 2),
    ((4, 4, 4, 4), 4, 1.0, 3), ((1,) * 12, 1, 3.0, 4)])
def test_subspace_descends_in_the_box_to_the_centralized_solution(sizes, nm, coupling, seed):
    rng = np.random.default_rng(seed)
    G, f, inputs = random_problem(rng, sizes, nm, coupling)
    agents = Agents(G, f, inputs, nm)
    it = SubspaceCombiner(inputs, sum(sizes), nm, tol=0.0, pmax=10_000)
    U = it.start_step(0, {i: True for i in inputs})
    costs = [agents.cost(U)]
    for _ in range(400):
        U, rho, done = it.combine(agents.proposals(U))
        assert U.min() >= LO and U.max() <= HI
        costs.append(agents.cost(U))
        if max(rho.values()) < 1e-9:
            break
    assert np.all(np.diff(costs) <= 1e-12 * np.abs(costs).max()), "the cost rose"
    np.testing.assert_allclose(U.ravel(), centralized(G, f), atol=1e-6)
    assert it.fallbacks == 0


def test_subspace_beats_jacobi_on_a_coupled_problem():
    rng = np.random.default_rng(7)
    G, f, inputs = random_problem(rng, (5,) * 6, 2, 6.0)
    agents = Agents(G, f, inputs, 2)
    phi_star = agents.cost(centralized(G, f).reshape(-1, 2))
    gaps = {}
    for rule, kw in (("subspace", {"tol": 0.0}), ("jacobi", {"eps": 0.0})):
        it = make_combiner(rule, inputs, 30, 2, pmax=1000, **kw)
        U = it.start_step(0, {i: True for i in inputs})
        for _ in range(10):
            U, _, _ = it.combine(agents.proposals(U))
        gaps[rule] = (agents.cost(U) - phi_star) / abs(phi_star)
    assert gaps["subspace"] < 0.1 * gaps["jacobi"]


def test_subspace_stop_is_the_relative_predicted_decrease():
    rng = np.random.default_rng(3)
    G, f, inputs = random_problem(rng, (3, 3), 1, 1.0)
    agents = Agents(G, f, inputs, 1)
    it = SubspaceCombiner(inputs, 6, 1, tol=1e-3, stop="decrease", pmax=100)
    U = it.start_step(0, {1: True, 2: True})
    done = False
    while not done:
        before = agents.cost(U)
        U, _, done = it.combine(agents.proposals(U))
        assert it.predicted_decrease == pytest.approx(before - agents.cost(U), rel=1e-6, abs=1e-9)
    assert it.converged and it.p < 100
    assert it.predicted_decrease <= 1e-3 * abs(before)


@pytest.mark.parametrize("sizes,nm,coupling,seed", [
    ((5, 5, 5, 5, 5, 5), 1, 4.0, 0), ((5, 5, 5, 5, 5, 5), 3, 2.0, 1), ((2, 3, 1), 2, 8.0, 2),
    ((4, 4, 4, 4), 4, 1.0, 3), ((1,) * 12, 1, 3.0, 4)])
def test_subspace_gap_stop_ends_near_the_centralized_optimum(sizes, nm, coupling, seed):
    """The default stop (``gap``): Φ(U^p) − Φ* extrapolated from the last two predicted
    decreases ≤ tol · Φ. On random SPD box QPs from rest it stops by the tolerance at p ≥ 2,
    its estimate is what it tested, and the true distance to the optimum is of the order of
    tol · Φ."""
    rng = np.random.default_rng(seed)
    G, f, inputs = random_problem(rng, sizes, nm, coupling)
    agents = Agents(G, f, inputs, nm)
    phi_star = agents.cost(centralized(G, f).reshape(-1, nm))
    tol = 1e-4
    it = SubspaceCombiner(inputs, sum(sizes), nm, tol=tol, pmax=500)
    U = it.start_step(0, {i: True for i in inputs})
    done = False
    while not done:
        before = agents.cost(U)
        U, _, done = it.combine(agents.proposals(U))
    assert it.converged and 2 <= it.p < 500
    assert it.gap_estimate <= tol * abs(before)
    assert it.stats()["gap_estimate"] == it.gap_estimate
    assert U.min() >= LO and U.max() <= HI
    assert -1e-9 * abs(phi_star) <= agents.cost(U) - phi_star <= 10 * tol * abs(phi_star)


def test_subspace_stop_options():
    inputs = {1: np.arange(2), 2: np.arange(2, 4)}
    assert SubspaceCombiner(inputs, 4, 1).stop == "gap"
    assert SubspaceCombiner(inputs, 4, 1).tol == 1e-4
    assert SubspaceCombiner(inputs, 4, 1, stop="decrease").tol == 1.2e-3
    assert SubspaceCombiner(inputs, 4, 1, tol=1e-8).tol == 1e-8
    with pytest.raises(ValueError, match="stop must be one of"):
        SubspaceCombiner(inputs, 4, 1, stop="volts")
    with pytest.raises(ValueError, match="tol must be"):
        SubspaceCombiner(inputs, 4, 1, tol=-1.0)


def test_subspace_falls_back_to_jacobi_when_costs_differ_or_data_is_missing():
    rng = np.random.default_rng(4)
    G, f, inputs = random_problem(rng, (2, 2), 1, 1.0)
    agents = Agents(G, f, inputs, 1)
    it = SubspaceCombiner(inputs, 4, 1, pmax=10)
    U0 = it.start_step(0, {1: True, 2: True})
    props = agents.proposals(U0)
    props[2].cost_accepted += 1.0                      # agent 2 minimises another function
    U, _, _ = it.combine(props)
    expected = U0 + 0.5 * (np.vstack([props[1].U, props[2].U]) - U0)
    np.testing.assert_allclose(U, expected, rtol=1e-12)
    assert it.fallbacks == 1
    U, _, _ = it.combine({i: p.U for i, p in agents.proposals(U).items()})   # no data
    assert it.fallbacks == 2 and U.min() >= LO and U.max() <= HI


def test_subspace_dead_agent_follows_the_policy_and_others_go_on():
    rng = np.random.default_rng(5)
    G, f, inputs = random_problem(rng, (2, 2, 2), 1, 2.0)
    agents = Agents(G, f, inputs, 1)
    it = SubspaceCombiner(inputs, 6, 1, tol=0.0, pmax=50, policy="zero")
    U = it.start_step(0, {1: True, 2: False, 3: True})
    assert np.all(U[2:4] == 0)
    for _ in range(3):
        U, rho, _ = it.combine(agents.proposals(U, live={1, 3}))
        assert np.all(U[2:4] == 0) and set(rho) == {1, 3}
    it.drop_agent(3)
    assert np.all(it.U[4:6] == 0) and it.live_agents() == [1]


def test_jacobi_reproduces_eq_34_bit_for_bit():
    """The paper's rule as it was written before the combiner seam (the reference below)."""
    inputs = {1: [0, 1], 2: [2], 3: [3, 4]}
    rng = np.random.default_rng(9)
    it = JacobiCombiner(inputs, 5, 3, omega=0.3, eps=0.0, pmax=100)
    U_ref = it.start_step(0, {1: True, 2: True, 3: True})
    for _ in range(20):
        props = {i: rng.uniform(-20, 170, (len(r), 3)) for i, r in inputs.items()}
        U, rho, _ = it.combine(props)
        for i, rows in inputs.items():
            Ui = np.clip(props[i].reshape(len(rows), 3), 0.0, 150.0)
            new = 0.3 * Ui + (1.0 - 0.3) * U_ref[rows]
            assert rho[i] == float(np.linalg.norm(new - U_ref[rows]))
            U_ref[rows] = new
        assert np.array_equal(U, U_ref)


def test_registry_names_every_rule():
    assert list(COMBINERS) == ["subspace", "jacobi"]
    with pytest.raises(ValueError, match="combination rule"):
        make_combiner("gauss-seidel", {1: [0]}, 1, 1)


def test_first_iteration_can_undo_the_warm_start_shift():
    """With G δ_i from the agents (gshift), U^1 is at least as good as the unshifted U(t_{k−1}):
    in steady state the shift is the wrong warm start, and one iteration takes it back."""
    rng = np.random.default_rng(10)
    G, f, inputs = random_problem(rng, (3, 3, 3), 4, 3.0)
    agents = Agents(G, f, inputs, 4)
    it = SubspaceCombiner(inputs, 9, 4, tol=0.0, pmax=500, shift_moves=1)
    U = it.start_step(0, {i: True for i in inputs})
    for _ in range(300):
        U, rho, _ = it.combine(agents.proposals(U))
    u_star = U.copy()                                  # converged: the optimum
    U0 = it.start_step(1, {i: True for i in inputs})   # shifted by one block
    assert not np.allclose(U0, u_star)
    props = agents.proposals(U0)
    for i, rows in inputs.items():                     # what the agents add at p = 1
        c = agents.cols[i]
        delta = (u_star[rows] - U0[rows]).ravel()
        props[i].gshift = (G[:, c] @ delta).reshape(U0.shape)
    U1, _, _ = it.combine(props)
    assert agents.cost(U1) <= agents.cost(u_star) + 1e-9 * abs(agents.cost(u_star))


def test_subspace_needs_a_shared_cost():
    from launcher.config import RunConfig

    assert RunConfig().combine_rule == "subspace" and RunConfig().combine_note is None
    for kw in ({"level": "1"}, {"cost": "local"}, {"interaction": "neighbors"}):
        cfg = RunConfig(**kw)
        assert cfg.combine_rule == "jacobi" and "combining by jacobi" in cfg.combine_note
    assert RunConfig(controller="cmpc", cost="local").combine_rule == "subspace"
    assert RunConfig(combine="jacobi", level="1").combine_note is None


def test_dependent_directions_fall_back_to_the_separable_box_qp(monkeypatch):
    """A singular KKT system (dependent active constraints) must not stop the coordinator: the
    iteration then uses the per-actuator directions alone, still in the box, still descending."""
    import coordinator.iteration as ci

    def singular(*a, **k):
        raise np.linalg.LinAlgError("singular")

    rng = np.random.default_rng(11)
    G, f, inputs = random_problem(rng, (2, 2), 2, 2.0)
    agents = Agents(G, f, inputs, 2)
    it = SubspaceCombiner(inputs, 4, 2, tol=0.0, pmax=50)
    U = it.start_step(0, {1: True, 2: True})
    U, _, _ = it.combine(agents.proposals(U))          # p = 1: no extra direction yet
    monkeypatch.setattr(ci, "coefficient_qp", singular)
    before = agents.cost(U)
    U, _, _ = it.combine(agents.proposals(U))          # p = 2: the previous step is extra
    assert U.min() >= LO and U.max() <= HI and agents.cost(U) <= before


def test_a_stalled_coefficient_qp_still_takes_the_jacobi_step(monkeypatch):
    """Where the coefficient QP returns less than the Jacobi step (it stalled on degenerate
    bounds: seen with 24 agents and 16 blocks, where it returned x = 0 while the agents
    proposed moves of 150 V, and the gap stop took the zero decrease for convergence), the
    iteration takes the Jacobi step instead: the cost falls by at least as much, the iterate
    stays in the box, the stop does not fire, and the stall is counted."""
    import coordinator.iteration as iteration

    rng = np.random.default_rng(7)
    sizes, nm = (3, 3, 3), 2
    G, f, inputs = random_problem(rng, sizes, nm, 4.0)
    agents = Agents(G, f, inputs, nm)
    monkeypatch.setattr(iteration, "coefficient_qp", lambda H, b, A, U, lo, hi, x0: x0)
    monkeypatch.setattr(iteration, "box_qp", lambda H, b, lo, hi: np.zeros(b.size))
    it = SubspaceCombiner(inputs, sum(sizes), nm)
    U = it.start_step(0, {i: True for i in inputs})
    props = agents.proposals(U)
    w = 1.0 / len(inputs)
    jacobi = U.copy()
    for i, r in inputs.items():
        jacobi[r] += w * (props[i].U - U[r])
    U1, _, done = it.combine(props)
    assert agents.cost(U1) <= agents.cost(jacobi) + 1e-9 * abs(agents.cost(jacobi))
    assert agents.cost(U1) < agents.cost(U) and LO <= U1.min() and U1.max() <= HI
    assert not done and it.stalls == 1 and it.predicted_decrease > 0
