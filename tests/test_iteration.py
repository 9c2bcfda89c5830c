"""Algorithm 1's bookkeeping (coordinator/iteration.py): convex combination, ρ, stopping,
warm start, failure policies."""
import numpy as np
import pytest

from coordinator.iteration import CooperativeIteration, shift_moves_for
from controllers.mpc import MPCSettings


def make(**kw):
    inputs = {1: [0, 1], 2: [2], 3: [3, 4]}
    return CooperativeIteration(inputs, 5, kw.pop("n_moves", 2), **kw)


def test_convex_combination_and_rho():
    it = make(omega=0.25, eps=1e-12, pmax=10)
    U0 = it.start_step(0, {1: True, 2: True, 3: True})
    assert np.all(U0 == 0)
    props = {1: np.full((2, 2), 100.0), 2: np.full((1, 2), 40.0), 3: np.full((2, 2), 8.0)}
    U, rho, done = it.combine(props)
    np.testing.assert_allclose(U[0:2], 25.0)
    np.testing.assert_allclose(U[2], 10.0)
    np.testing.assert_allclose(U[3:5], 2.0)
    assert rho[1] == pytest.approx(np.linalg.norm(np.full((2, 2), 25.0)))
    assert not done and it.p == 1


def test_stops_at_eps_or_pmax():
    it = make(omega=1.0, eps=1e-9, pmax=3)
    it.start_step(0, {1: True, 2: True, 3: True})
    same = {1: np.zeros((2, 2)), 2: np.zeros((1, 2)), 3: np.zeros((2, 2))}
    _, rho, done = it.combine(same)
    assert done and max(rho.values()) == 0.0
    it.start_step(1, {1: True, 2: True, 3: True})
    for p in range(3):
        moving = {1: np.full((2, 2), 10.0 * (p + 1)), 2: np.zeros((1, 2)), 3: np.zeros((2, 2))}
        _, _, done = it.combine(moving)
    assert done and it.p == 3


def test_proposals_outside_box_are_clipped_and_iterates_stay_feasible():
    it = make(omega=0.5, pmax=50)
    it.start_step(0, {1: True, 2: True, 3: True})
    rng = np.random.default_rng(1)
    for _ in range(20):
        props = {i: rng.uniform(-500, 500, (len(r), 2)) for i, r in it.agent_inputs.items()}
        U, _, _ = it.combine(props)
        assert U.min() >= 0.0 and U.max() <= 150.0


@pytest.mark.parametrize("policy, expected", [("zero", 0.0), ("hold", 77.0)])
def test_failure_policy(policy, expected):
    it = make(omega=1.0, policy=policy)
    it.start_step(0, {1: True, 2: True, 3: True})
    it.combine({1: np.full((2, 2), 77.0), 2: np.full((1, 2), 77.0), 3: np.full((2, 2), 77.0)})
    it.command()
    U0 = it.start_step(1, {1: True, 2: False, 3: True})
    assert np.all(U0[2] == expected)
    U, rho, _ = it.combine({1: np.full((2, 2), 10.0), 3: np.full((2, 2), 10.0),
                            2: np.full((1, 2), 150.0)})   # a dead agent's proposal is ignored
    assert np.all(U[2] == expected) and 2 not in rho
    it.drop_agent(3)                                      # dies mid-step
    assert np.all(it.U[3:5] == expected)
    assert it.live_agents() == [1]


def test_warm_start_shift():
    it = make(n_moves=3, omega=1.0, shift_moves=1)
    it.start_step(0, {1: True, 2: True, 3: True})
    it.combine({1: np.array([[1.0, 2, 3], [4, 5, 6]]), 2: np.array([[7.0, 8, 9]]),
                3: np.zeros((2, 3))})
    U0 = it.start_step(1, {1: True, 2: True, 3: True})
    np.testing.assert_array_equal(U0[0], [2, 3, 3])
    np.testing.assert_array_equal(U0[2], [8, 9, 9])


def test_shift_moves_for_settings():
    assert shift_moves_for(MPCSettings()) == 0                   # uneven blocks: the shift map
    assert shift_moves_for(MPCSettings(horizon=0.16, points=8, blocks=2, block_periods=())) == 0
    assert shift_moves_for(MPCSettings(horizon=0.16, points=8, blocks=8, block_periods=())) == 1
    free = MPCSettings(horizon=0.02, points=10, moves="free")
    assert shift_moves_for(free) == free.n_moves


def test_bad_arguments():
    with pytest.raises(ValueError, match="policy"):
        make(policy="explode")
    with pytest.raises(ValueError, match="omega"):
        make(omega=1.5)
    with pytest.raises(ValueError, match="pmax"):
        make(pmax=0)


def test_uneven_blocks_shift_by_one_period_on_average():
    """Uneven blocks (1, 1, 2, 4 periods): block b of the warm start is the mean of the
    previous plan over block b's periods one period later, the last period repeated; even
    one-period blocks keep the exact shift by one move."""
    from coordinator.iteration import shift_map_for

    s = MPCSettings(horizon=0.16, points=8, blocks=4, block_periods=(1, 1, 2, 4))
    S = shift_map_for(s)
    assert shift_moves_for(s) == 0 and S.shape == (4, 4)
    U = np.array([[10.0, 20.0, 30.0, 40.0]])            # per period: 10 20 30 30 40 40 40 40
    np.testing.assert_allclose(U @ S.T, [[20.0, 30.0, 35.0, 40.0]], rtol=0, atol=1e-12)
    np.testing.assert_allclose(S.sum(axis=1), 1.0)        # a mean: constant plans stay put
    assert shift_map_for(MPCSettings(horizon=0.16, points=8, blocks=8, block_periods=())) is None
    assert shift_map_for(MPCSettings(horizon=0.16, points=8, blocks=4,
                                     block_periods=(2, 2, 2, 2))) is None
