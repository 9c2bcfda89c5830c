"""The coarse correction of the cooperative iteration (numerics/free_set.py, the subspace rule
with the shared Hessian, docs/design.md section 6): Newton on the free moves never raises the
cost and keeps every iterate in the box; with the coordinator forming the G-products from the
shared G the agents send no products and the iteration still reaches the centralized solution,
in fewer iterations on a strongly coupled problem."""
from types import SimpleNamespace

import numpy as np
import pytest

from coordinator.iteration import SubspaceCombiner
from controllers.boxqp import BoxQP
from numerics.free_set import free_set_newton, path_minimum
from tests.test_combine import HI, LO, Agents, centralized, random_problem


def _cost(G, f, u):
    return 0.5 * u @ G @ u + f @ u


@pytest.mark.parametrize("seed", range(8))
def test_free_set_newton_descends_in_the_box(seed):
    rng = np.random.default_rng(seed)
    n = 40
    A = rng.normal(size=(n, n))
    G = A @ A.T / n + np.diag(rng.uniform(0.01, 1.0, n))
    f = -G @ rng.uniform(-80, 230, n)
    u = np.clip(rng.uniform(-50, 200, n), LO, HI)
    movable = rng.random(n) < 0.8
    g = G @ u + f
    step = free_set_newton(G, g, u, LO, HI, movable)
    new = u + step.s
    assert new.min() >= LO and new.max() <= HI
    assert np.all(step.s[~movable] == 0.0)
    exact = _cost(G, f, u) - _cost(G, f, new)
    assert step.decrease >= 0.0
    assert step.decrease == pytest.approx(exact, rel=1e-8, abs=1e-9 * abs(_cost(G, f, u)))


def test_free_set_newton_is_exact_when_nothing_blocks():
    """With every move free and the Newton point inside the box, one round is the
    unconstrained optimum on the free set."""
    rng = np.random.default_rng(11)
    n = 12
    A = rng.normal(size=(n, n))
    G = A @ A.T + np.eye(n)
    target = rng.uniform(40, 110, n)
    f = -G @ target
    u = np.full(n, 75.0)
    step = free_set_newton(G, G @ u + f, u, LO, HI, np.ones(n, dtype=bool))
    np.testing.assert_allclose(u + step.s, target, rtol=1e-10)
    assert step.rounds <= 2 and step.n_free == n          # (the second finds nothing left)


def _spd(rng, n, cond=1.0):
    A = rng.normal(size=(n, n))
    return A @ A.T / n + np.diag(rng.uniform(0.01, cond, n))


@pytest.mark.parametrize("seed", range(6))
def test_path_minimum_is_the_first_minimum_along_the_projected_path(seed):
    """Φ falls along P(u + α d) up to the point returned and rises just after it."""
    rng = np.random.default_rng(seed)
    n = 30
    G = _spd(rng, n)
    u = np.clip(rng.uniform(-50, 200, n), LO, HI)
    g = G @ u - G @ rng.uniform(-100, 250, n)
    d = -np.linalg.solve(G, g)
    x = path_minimum(G, g, u, d, LO, HI)
    assert x.min() >= LO and x.max() <= HI

    def q(y):
        return g @ (y - u) + 0.5 * (y - u) @ G @ (y - u)

    # α* from x: any coordinate that did not stop gives it
    moving = np.flatnonzero((x > LO) & (x < HI) & (np.abs(d) > 1e-9))
    a_star = float(np.median((x[moving] - u[moving]) / d[moving])) if moving.size else 0.0
    path = [np.clip(u + a * d, LO, HI) for a in np.linspace(0.0, a_star, 50)]
    costs = [q(y) for y in path]
    assert np.all(np.diff(costs) <= 1e-9 * (1 + abs(costs[0])))          # downhill up to x
    assert q(x) <= costs[-1] + 1e-9 * (1 + abs(costs[0]))
    after = np.clip(u + (a_star * 1.001 + 1e-6) * d, LO, HI)
    assert q(after) >= q(x) - 1e-9 * (1 + abs(q(x)))                      # and not after it


@pytest.mark.parametrize("seed", range(4))
def test_free_set_newton_from_anywhere_reaches_the_box_qp_optimum(seed):
    """Enough rounds from a point far from the optimum (many bounds wrong, some moves fixed)
    end at the exact optimum of the box QP over the movable moves."""
    rng = np.random.default_rng(100 + seed)
    n = 120
    G = _spd(rng, n, cond=0.2)
    f = -G @ rng.uniform(-150, 300, n)
    u = np.clip(rng.uniform(-50, 200, n), LO, HI)
    movable = rng.random(n) < 0.9
    step = free_set_newton(G, G @ u + f, u, LO, HI, movable, rounds=500)
    new = u + step.s
    assert np.all(step.s[~movable] == 0.0)
    # the optimum over the movable moves, the fixed ones at u
    F = np.flatnonzero(movable)
    fixed = np.flatnonzero(~movable)
    q = f[F] + G[np.ix_(F, fixed)] @ u[fixed]
    best = BoxQP(G[np.ix_(F, F)], LO, HI).solve(q).u
    np.testing.assert_allclose(new[F], best, atol=1e-6 * HI)


def test_box_qp_crash_gives_the_same_verified_solution():
    """A large warm-started box QP with the projected-Newton crash ends SOLVED at the solution
    the active-set method reaches without it, from a warm set with many bounds wrong."""
    rng = np.random.default_rng(7)
    n = 300
    G = _spd(rng, n, cond=0.5)
    plain, crashed = BoxQP(G, LO, HI, crash=False), BoxQP(G, LO, HI, crash=True)
    first = plain.solve(-G @ rng.uniform(-100, 250, n))
    for _ in range(3):
        q = -G @ rng.uniform(-100, 250, n)
        a, b = plain.solve(q, warm_start=first), crashed.solve(q, warm_start=first)
        assert a.status.name == b.status.name == "SOLVED"
        assert np.sum(first.active != a.active) > 30       # the warm set was far off
        np.testing.assert_allclose(b.u, a.u, atol=1e-9 * HI)
        assert b.iterations < a.iterations


class AgentsWithoutProducts(Agents):
    """The agents of test_combine without G-products: only U_i*, grad and Φ (the coordinator
    holds the shared G)."""

    def proposals(self, U, live=None):
        return {i: SimpleNamespace(U=p.U, grad=p.grad, gd=None, cost_accepted=p.cost_accepted,
                                   gshift=None, ext=None, gext=None)
                for i, p in super().proposals(U, live).items()}


@pytest.mark.parametrize("sizes,nm,coupling,seed", [
    ((5, 5, 5, 5, 5, 5), 1, 4.0, 0), ((5, 5, 5, 5, 5, 5), 3, 2.0, 1), ((2, 3, 1), 2, 8.0, 2),
    ((4, 4, 4, 4), 4, 1.0, 3), ((1,) * 12, 1, 3.0, 4)])
def test_coarse_corrected_iteration_descends_in_the_box_to_the_centralized_solution(
        sizes, nm, coupling, seed):
    rng = np.random.default_rng(seed)
    G, f, inputs = random_problem(rng, sizes, nm, coupling)
    agents = AgentsWithoutProducts(G, f, inputs, nm)
    it = SubspaceCombiner(inputs, sum(sizes), nm, tol=0.0, pmax=10_000, hessian=G)
    U = it.start_step(0, {i: True for i in inputs})
    costs = [agents.cost(U)]
    for _ in range(400):
        before = agents.cost(U)
        U, rho, done = it.combine(agents.proposals(U))
        assert U.min() >= LO and U.max() <= HI
        costs.append(agents.cost(U))
        assert it.predicted_decrease == pytest.approx(before - costs[-1], rel=1e-6,
                                                      abs=1e-9 * abs(before))
        if max(rho.values()) < 1e-9:
            break
    assert np.all(np.diff(costs) <= 1e-12 * np.abs(costs).max()), "the cost rose"
    np.testing.assert_allclose(U.ravel(), centralized(G, f), atol=1e-6)
    assert it.fallbacks == 0


def test_coarse_correction_needs_fewer_iterations_on_a_coupled_problem():
    rng = np.random.default_rng(5)
    G, f, inputs = random_problem(rng, (4,) * 8, 2, 12.0)
    phi_star = _cost(G, f, centralized(G, f))
    count = {}
    for label, kw, agents in (("none", {}, Agents(G, f, inputs, 2)),
                              ("free-set", {"hessian": G}, AgentsWithoutProducts(G, f, inputs, 2))):
        it = SubspaceCombiner(inputs, 32, 2, tol=0.0, pmax=1000, **kw)
        U = it.start_step(0, {i: True for i in inputs})
        for p in range(1, 200):
            U, _, _ = it.combine(agents.proposals(U))
            if _cost(G, f, U.ravel()) - phi_star <= 1e-6 * abs(phi_star):
                break
        count[label] = p
    assert count["free-set"] < count["none"]


def test_dead_agents_rows_stay_fixed_under_the_coarse_correction():
    rng = np.random.default_rng(9)
    G, f, inputs = random_problem(rng, (3, 3, 3), 2, 4.0)
    agents = AgentsWithoutProducts(G, f, inputs, 2)
    it = SubspaceCombiner(inputs, 9, 2, tol=0.0, pmax=100, hessian=G)
    U = it.start_step(0, {1: True, 2: False, 3: True})
    dead = U[inputs[2]].copy()
    for _ in range(20):
        U, _, _ = it.combine(agents.proposals(U, live={1, 3}))
        np.testing.assert_array_equal(U[inputs[2]], dead)


def test_the_hessian_must_match_the_moves():
    inputs = {1: np.arange(2), 2: np.arange(2, 4)}
    with pytest.raises(ValueError, match="hessian"):
        SubspaceCombiner(inputs, 4, 2, hessian=np.eye(7))
