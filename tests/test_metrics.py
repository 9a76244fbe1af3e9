"""Tests for psirl.metrics: EVD (design.md section 9), reward correlation, policy misprediction.

References: NumPy policy iteration and value iteration with exact linear solves on the dense ``T[s, a, s']``
in float64, ``scipy.stats.pearsonr``, and properties that hold by definition (EVD(true reward) = 0, EVD >= 0,
invariance of the greedy policy to adding a constant to the reward or scaling it by a positive factor).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from psirl.envs import grid_transitions, gridworld, objectworld, objectworld_from_objects
from psirl.mdp import dense_transitions, make_mdp
from psirl.metrics import evaluate_reward, evd, misprediction, optimal_values, reward_correlation
from psirl.planning import greedy_policy, value_iteration

LEVINE_LAYOUT = [(1, 1, 0, 0), (3, 2, 1, 1), (5, 5, 0, 1), (6, 1, 1, 0), (2, 5, 0, 1)]
# float32 EVD: V* and V^pi both come from float32 linear solves with |V| <~ 100; round-off stays ~1e-5
NEG_TOL = 1e-5


@pytest.fixture(scope="module")
def worlds():
    out = {
        "sirl": objectworld(jax.random.key(0), grid_size=6, n_objects=8),
        "levine": objectworld_from_objects(LEVINE_LAYOUT, preset="levine", grid_size=7),
        "gridworld": gridworld(5, goal=(4, 4), wind=0.2),
    }
    for w in out.values():
        assert np.unique(np.asarray(w.true_reward)).size > 1  # a non-trivial true reward
    return out


WORLDS = ["sirl", "levine", "gridworld"]
N_RANDOM = 32  # random rewards per world (one batch size: the batched EVD compiles once per world)


@pytest.fixture(scope="module")
def random_rewards(worlds):
    """Standard-normal rewards ``r[S, N_RANDOM]`` per world and the world's exact ``V*``."""
    out = {}
    for i, (name, w) in enumerate(worlds.items()):
        out[name] = (
            jax.random.normal(jax.random.key(20 + i), (w.mdp.n_states, N_RANDOM)),
            optimal_values(w.mdp, w.true_reward)[0],
        )
    return out


@jax.jit
def _greedy(mdp, reward):
    return greedy_policy(value_iteration(mdp, reward)[1])


# ------------------------------------------------------------------------------- NumPy references


def np_policy_iteration(t: np.ndarray, r: np.ndarray, gamma: float):
    """Exact ``V*`` and ``Q*`` (float64) by policy iteration with dense linear solves."""
    n_states = len(r)
    idx = np.arange(n_states)
    pi = np.zeros(n_states, dtype=int)
    for _ in range(1000):
        v = np.linalg.solve(np.eye(n_states) - gamma * t[idx, pi], r)
        q = r[:, None] + gamma * t @ v
        best = q.argmax(axis=1)
        new = np.where(q[idx, best] > q[idx, pi] + 1e-12 * (1 + np.abs(q[idx, best])), best, pi)
        if (new == pi).all():
            return v, q
        pi = new
    raise AssertionError("policy iteration did not converge")


def np_greedy(t: np.ndarray, r: np.ndarray, gamma: float, n_iter: int = 2000) -> np.ndarray:
    """Greedy actions of value iteration on ``r`` (float64, error ~ gamma**n_iter)."""
    v = np.zeros(len(r))
    for _ in range(n_iter):
        q = r[:, None] + gamma * t @ v
        v = q.max(axis=1)
    return q.argmax(axis=1)


def np_policy_value(t: np.ndarray, r: np.ndarray, gamma: float, actions: np.ndarray) -> np.ndarray:
    n_states = len(r)
    return np.linalg.solve(np.eye(n_states) - gamma * t[np.arange(n_states), actions], r)


@pytest.fixture(scope="module")
def world64():
    """A float64 copy of the sirl world's MDP (for comparisons at ~1e-9)."""
    with jax.enable_x64(True):
        ow = objectworld(jax.random.key(0), grid_size=6, n_objects=8)
        succ, probs = grid_transitions(6, wind=ow.settings["wind"], wind_mode=ow.settings["wind_mode"])
        mdp = make_mdp(succ, probs, ow.mdp.discount, dtype=jnp.float64)
        true = jnp.asarray(ow.true_reward, jnp.float64)
        rewards = jax.random.normal(jax.random.key(1), (mdp.n_states, 6), jnp.float64)
    return mdp, true, rewards


# ------------------------------------------------------------------------------------------- EVD


@pytest.mark.parametrize("name", WORLDS)
def test_evd_is_zero_for_the_true_reward(worlds, name):
    w = worlds[name]
    e = evd(w.mdp, w.true_reward, w.true_reward)
    assert float(e.mean) == 0.0 and float(e.sum) == 0.0 and float(e.l2) == 0.0
    assert misprediction(w.mdp, w.true_reward, w.true_reward) == 0.0


@pytest.mark.parametrize("name", WORLDS)
def test_evd_is_never_negative(worlds, random_rewards, name):
    w = worlds[name]
    n_states = w.mdp.n_states
    rewards, v_star = random_rewards[name]
    e = evd(w.mdp, w.true_reward, rewards, v_star=v_star)
    assert e.mean.shape == e.sum.shape == e.l2.shape == (N_RANDOM,)
    assert float(e.mean.min()) >= -NEG_TOL and float(e.sum.min()) >= -NEG_TOL * n_states
    assert float(e.l2.min()) >= 0.0
    assert float(e.mean.max()) > 0.01  # random rewards are worse than the true one
    for b in range(3):  # single (unbatched) rewards
        single = evd(w.mdp, w.true_reward, rewards[:, b], v_star=v_star)
        assert single.mean.shape == ()
        assert float(single.mean) >= -NEG_TOL


def test_evd_matches_numpy_policy_iteration(world64):
    mdp, true, rewards = world64
    with jax.enable_x64(True):
        v_star, _ = optimal_values(mdp, true)
        e = evd(mdp, true, rewards)
    t, gamma, r_true = dense_transitions(mdp), mdp.discount, np.asarray(true)
    np_v_star, _ = np_policy_iteration(t, r_true, gamma)
    np.testing.assert_allclose(np.asarray(v_star), np_v_star, rtol=0, atol=1e-9)
    n_states = mdp.n_states
    for b in range(rewards.shape[1]):
        v_pi = np_policy_value(t, r_true, gamma, np_greedy(t, np.asarray(rewards[:, b]), gamma))
        diff = np_v_star - v_pi
        assert diff.min() >= -1e-9  # V* dominates every policy's value, state by state
        assert float(e.mean[b]) == pytest.approx(diff.mean(), abs=1e-9)
        assert float(e.sum[b]) == pytest.approx(diff.sum(), abs=1e-8)
        assert float(e.l2[b]) == pytest.approx(np.linalg.norm(diff), abs=1e-9)
    # the three aggregates agree by definition
    np.testing.assert_allclose(np.asarray(e.mean), np.asarray(e.sum) / n_states, rtol=1e-12)
    assert (np.asarray(e.l2) >= np.asarray(e.sum) / np.sqrt(n_states) - 1e-9).all()  # Cauchy-Schwarz


@pytest.mark.parametrize("name", WORLDS)
def test_evd_of_a_batch_equals_per_column_evd(worlds, random_rewards, name):
    w = worlds[name]
    rewards, v_star = random_rewards[name]
    batch = evd(w.mdp, w.true_reward, rewards)  # computes its own V*
    np.testing.assert_array_equal(batch.mean, evd(w.mdp, w.true_reward, rewards, v_star=v_star).mean)
    for b in range(6):
        col = evd(w.mdp, w.true_reward, rewards[:, b])
        for agg in ("mean", "sum", "l2"):
            assert float(getattr(batch, agg)[b]) == pytest.approx(float(getattr(col, agg)), rel=1e-5, abs=1e-5)


@pytest.mark.parametrize("name", WORLDS)
def test_evd_invariant_to_shift_and_positive_scale(worlds, random_rewards, name):
    w = worlds[name]
    rewards, v_star = random_rewards[name]
    base = evd(w.mdp, w.true_reward, rewards, v_star=v_star)
    greedy = _greedy(w.mdp, rewards)
    for transformed in (rewards + 3.0, 2.5 * rewards, 0.5 * rewards - 1.0):
        np.testing.assert_array_equal(_greedy(w.mdp, transformed), greedy)  # same greedy policy
        e = evd(w.mdp, w.true_reward, transformed, v_star=v_star)
        for agg in ("mean", "sum", "l2"):
            np.testing.assert_allclose(getattr(e, agg), getattr(base, agg), rtol=1e-6, atol=1e-6)
    # and so the true reward shifted and scaled still has EVD 0, while its negation does not
    assert float(evd(w.mdp, w.true_reward, 2.0 * w.true_reward + 1.0).mean) == pytest.approx(0.0, abs=1e-6)
    assert float(evd(w.mdp, w.true_reward, -w.true_reward).mean) > 0.1


# --------------------------------------------------------------------------------- other metrics


def test_reward_correlation_matches_scipy(worlds):
    rng = np.random.default_rng(5)
    for w in worlds.values():
        true = np.asarray(w.true_reward)
        for noise in (0.1, 1.0, 10.0):
            other = true + noise * rng.standard_normal(true.shape)
            assert reward_correlation(true, other) == pytest.approx(stats.pearsonr(true, other)[0], abs=1e-12)
        assert reward_correlation(true, true) == pytest.approx(1.0, abs=1e-12)
        assert reward_correlation(true, -2.0 * true + 3.0) == pytest.approx(-1.0, abs=1e-12)
        assert np.isnan(reward_correlation(true, np.full(true.shape, 0.7)))
        assert np.isnan(reward_correlation(np.zeros(true.shape), true))


def test_misprediction_matches_numpy_count(world64):
    mdp, true, rewards = world64
    t, gamma, r_true = dense_transitions(mdp), mdp.discount, np.asarray(true)
    _, q_star = np_policy_iteration(t, r_true, gamma)
    best = q_star.max(axis=1)
    rates = []
    for b in range(rewards.shape[1]):
        chosen = q_star[np.arange(mdp.n_states), np_greedy(t, np.asarray(rewards[:, b]), gamma)]
        expected = np.mean(chosen < best - 1e-6 * (1 + np.abs(best)))
        with jax.enable_x64(True):
            rate = misprediction(mdp, true, rewards[:, b])
        assert 0.0 <= rate <= 1.0
        assert rate == pytest.approx(expected, abs=1e-6)  # a float32 mean; one state is 1/36
        rates.append(rate)
    assert max(rates) > 0  # the random rewards do mispredict somewhere


@pytest.mark.parametrize("name", WORLDS)
def test_misprediction_range_and_evaluate_reward(worlds, name):
    w = worlds[name]
    reward = jax.random.normal(jax.random.key(6), (w.mdp.n_states,))
    rate = misprediction(w.mdp, w.true_reward, reward)
    assert 0.0 <= rate <= 1.0
    assert misprediction(w.mdp, w.true_reward, -w.true_reward) > 0.0
    out = evaluate_reward(w.mdp, w.true_reward, reward)
    e = evd(w.mdp, w.true_reward, reward)
    assert out["evd_mean"] == pytest.approx(float(e.mean)) and out["evd_sum"] == pytest.approx(float(e.sum))
    assert out["evd_l2"] == pytest.approx(float(e.l2))
    assert out["misprediction"] == rate
    assert out["reward_correlation"] == pytest.approx(reward_correlation(w.true_reward, reward))


def test_evd_of_rewards_matches_one_at_a_time():
    from psirl.metrics import evd_function, evd_of_rewards

    world = objectworld(jax.random.key(3), grid_size=5, n_objects=6)
    rewards = np.asarray(jax.random.normal(jax.random.key(4), (7, 25)))
    out = evd_of_rewards(evd_function(world.mdp, world.true_reward), rewards, block_size=3)  # 3 + 3 + 1 (padded)
    for i, r in enumerate(rewards):
        one = evd(world.mdp, world.true_reward, r)
        assert out.mean[i] == pytest.approx(float(one.mean), abs=1e-5)
        assert out.l2[i] == pytest.approx(float(one.l2), abs=1e-4)
    assert out.mean.shape == (7,)
    with pytest.raises(ValueError, match="no rewards"):
        evd_of_rewards(evd_function(world.mdp, world.true_reward), np.zeros((0, 25)))
