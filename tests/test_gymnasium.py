"""Worlds from gymnasium environments (psirl.envs.gymnasium) and demos from the real environment."""

import json

import jax
import numpy as np
import pytest
from scipy import stats

gym = pytest.importorskip("gymnasium")

from psirl.demos import from_episodes, noisy_policy, rollout  # noqa: E402
from psirl.envs.gymnasium import from_env, make_world  # noqa: E402
from psirl.io import load_world, save_world  # noqa: E402
from psirl.mdp import dense_transitions  # noqa: E402
from psirl.planning import policy_evaluation  # noqa: E402


@pytest.fixture(scope="module")
def lake():
    env = gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True)
    yield env, from_env(env, discount=0.9)
    env.close()


def _dense_p(env):
    u = env.unwrapped
    n_s, n_a = env.observation_space.n, env.action_space.n
    t = np.zeros((n_s, n_a, n_s))
    r = np.zeros((n_s, n_a, n_s))
    for s in range(n_s):
        for a in range(n_a):
            for p, s2, rew, _ in u.P[s][a]:
                t[s, a, s2] += p
                r[s, a, s2] = rew
    return t, r


def test_transitions_equal_p_exactly(lake):
    env, world = lake
    t_gym, _ = _dense_p(env)
    t = dense_transitions(world.mdp)
    terminal = world.settings["terminal_states"]
    open_ = np.setdiff1d(np.arange(64), terminal)
    np.testing.assert_array_equal(t[open_], t_gym[open_].astype(np.float32).astype(np.float64))
    # holes and the goal absorb
    for s in terminal:
        np.testing.assert_array_equal(t[s], np.eye(64)[[s] * 4])
    desc = env.unwrapped.desc.astype(str)
    assert sorted(terminal) == sorted(int(i) for i in np.flatnonzero(np.isin(desc.reshape(-1), ["H", "G"])))
    np.testing.assert_allclose(np.asarray(world.mdp.init_dist), env.unwrapped.initial_state_distrib)
    assert world.grid_size == 8 and world.settings["reward_mapping"] == "arrival" and world.settings["reward_exact"]


def test_env_step_matches_world_probabilities(lake):
    """Chi-squared goodness of fit of next states sampled by env.step against the world's probabilities.

    Fixed seeds; 2000 steps per (state, action) pair; significance 1e-3 per pair (Bonferroni over the pairs
    below would still keep a family-wise rate under 1 %). Negative controls on the same samples: probabilities
    tilted towards one successor are rejected, and the non-slippery world (one successor) is contradicted.
    """
    env, world = lake
    rigid = from_env(gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False))
    t = dense_transitions(world.mdp)
    t_rigid = dense_transitions(rigid.mdp)
    u = env.unwrapped
    env.reset(seed=123)
    for s, a in [(0, 1), (9, 2), (27, 0), (50, 3)]:
        counts = np.zeros(64)
        for _ in range(2000):
            u.s = s
            s2, *_ = u.step(a)
            counts[s2] += 1
        support = t[s, a] > 0
        assert counts[~support].sum() == 0
        p = t[s, a][support] / t[s, a][support].sum()
        assert stats.chisquare(counts[support], p * counts.sum()).pvalue > 1e-3
        tilted = p * np.r_[2.0, np.ones(len(p) - 1)]
        assert stats.chisquare(counts[support], tilted / tilted.sum() * counts.sum()).pvalue < 1e-3
        # the deterministic world puts all mass on one successor: the sampled spread rejects it
        assert counts[t_rigid[s, a] == 0].sum() > 0


def test_arrival_reward_mapping_is_exact(lake):
    """V_psirl(s) = r(s) + gamma V_gym(s) for every non-terminal state, under any policy (here a random one);
    V_gym from gym's own P rewards, terminal states worth 0."""
    env, world = lake
    gamma = 0.9
    t_gym, r_gym = _dense_p(env)
    terminal = np.zeros(64, dtype=bool)
    terminal[world.settings["terminal_states"]] = True
    pi = np.random.default_rng(0).dirichlet(np.ones(4), size=64)
    p_pi = np.einsum("sa,sat->st", pi, t_gym)
    r_pi = np.einsum("sa,sat,sat->s", pi, t_gym, r_gym)
    p_pi[terminal] = 0.0
    r_pi[terminal] = 0.0
    v_gym = np.linalg.solve(np.eye(64) - gamma * p_pi, r_pi)
    r = np.asarray(world.true_reward, dtype=np.float64)
    v = np.asarray(policy_evaluation(world.mdp, world.true_reward, pi.astype(np.float32)), dtype=np.float64)
    np.testing.assert_allclose(v[~terminal], r[~terminal] + gamma * v_gym[~terminal], atol=1e-5)
    assert r[63] == pytest.approx(0.1) and np.count_nonzero(r) == 1  # (1 - gamma) * 1 at the goal


def test_taxi_world_and_round_trip(tmp_path):
    world = make_world("Taxi-v4", discount=0.9)
    assert world.mdp.n_states == 500 and world.mdp.n_actions == 6 and world.grid_size == 0
    assert world.settings["reward_mapping"] == "arrival-mode" and not world.settings["reward_exact"]
    assert len(world.settings["terminal_states"]) == 4
    r = np.asarray(world.true_reward)
    assert np.allclose(r[world.settings["terminal_states"]], 2.0)  # (1 - 0.9) * 20
    path = save_world(world, tmp_path / "taxi.nc")
    back = load_world(path)
    np.testing.assert_array_equal(np.asarray(back.mdp.successors), np.asarray(world.mdp.successors))
    assert back.settings == json.loads(json.dumps(world.settings))


def test_rollout_steps_the_real_env_and_is_reproducible(lake):
    env, world = lake
    pi = noisy_policy(world.mdp, world.true_reward, epsilon=0.1)
    a = rollout(jax.random.key(3), env, pi, 20, 100)
    b = rollout(jax.random.key(3), env, pi, 20, 100)
    c = rollout(jax.random.key(4), env, pi, 20, 100)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.states), np.asarray(c.states))
    assert a.n_demos == 20 and a.lengths.min() >= 1 and a.lengths.max() <= 100
    # every recorded step is possible under the world's dynamics
    t = dense_transitions(world.mdp)
    st, ac, m = (np.asarray(x) for x in a[:3])
    for i in range(a.n_demos):
        for k in range(int(m[i].sum()) - 1):
            assert t[st[i, k], ac[i, k], st[i, k + 1]] > 0
        assert st[i, 0] == 0  # FrozenLake starts at S


def test_features_options(lake):
    env, _ = lake
    w = from_env(env, features=lambda s: [s % 8, s // 8])
    assert np.asarray(w.features).shape == (64, 2) and w.settings["features"] == "function"
    w = from_env(env, features=np.ones((64, 3)))
    assert np.asarray(w.features).shape == (64, 3)
    with pytest.raises(ValueError, match="features must have shape"):
        from_env(env, features=np.ones((63, 3)))
    none = from_env(env, reward="none")
    assert not none.settings["has_true_reward"] and not np.asarray(none.true_reward).any()


def test_env_without_tabular_model_is_refused():
    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="does not expose a tabular model"):
        from_env(env)
    with pytest.raises(ValueError, match="cannot make gymnasium environment"):
        make_world("NoSuchEnv-v0")


def test_from_episodes_against_taxi():
    world = make_world("Taxi-v4")
    demos = from_episodes([([1, 2], [0, 5]), ([7], [2])], world=world)
    assert demos.states.shape == (2, 2) and list(demos.lengths) == [2, 1]
    with pytest.raises(ValueError, match="episode 1 step 0: action 6 is out of range"):
        from_episodes([([1], [0]), ([7], [6])], world=world)
