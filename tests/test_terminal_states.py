"""Episodes that end (docs/design.md section 14): a terminated episode keeps its terminal state, a truncated one
adds nothing; flags must agree with the world; demos files record the flags and old files still load."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

from psirl.episodes import from_episodes, load_episodes, recorded_lengths, termination_note, to_trajectories
from psirl.likelihood import demo_counts, maxent_reward_gradient, weighted_counts
from psirl.mdp import World, absorbing_states, check_demo_dynamics, from_dense, make_demos


def chain_world(dtype=jnp.float32) -> World:
    """States 0 - 1 - 2 with 2 terminal (absorbing); action 0 stays, action 1 moves right (deterministic)."""
    t = np.zeros((3, 2, 3))
    for s in range(3):
        t[s, 0, s] = 1.0
        t[s, 1, min(s + 1, 2)] = 1.0
    t[2, :, :] = 0.0
    t[2, :, 2] = 1.0
    mdp = from_dense(t, 0.9, dtype=dtype)
    return World(mdp, jnp.eye(3), jnp.array([0.0, 0.0, 1.0]), 3, np.zeros((0, 4), np.int32), {"env": "chain"})


def _gradient(mdp, demos, reward):
    counts = demo_counts(demos, mdp.n_states, dtype=jnp.float64)
    emp, starts = weighted_counts(counts, jnp.ones((demos.n_demos, 1), jnp.float64))
    grad, log_g = maxent_reward_gradient(mdp, jnp.asarray(reward)[:, None], emp, starts)
    return np.asarray(grad[:, 0]), float(log_g[0])


def _brute_force(t: np.ndarray, reward: np.ndarray, start: int, horizon: int, visits: np.ndarray):
    """Empirical minus expected visits of one demo and its maxent log-likelihood, by enumerating every action
    sequence of a deterministic MDP: P(a_0..a_{H-1}) = exp(sum_{t<H} r(s_t)) / Z over the A^H sequences (the
    last action is taken too: it leads past the horizon, so its successor is not a visit)."""
    n_actions = t.shape[1]
    weights, counts = [], []
    for seq in itertools.product(range(n_actions), repeat=horizon):
        s, path = start, [start]
        for a in seq[:-1]:
            s = int(np.argmax(t[s, a]))
            path.append(s)
        weights.append(np.exp(sum(reward[p] for p in path)))
        counts.append(np.bincount(path, minlength=t.shape[0]))
    z = np.sum(weights)
    expected = (np.array(weights) / z) @ np.array(counts, dtype=float)
    return visits - expected, float(visits @ reward - np.log(z))


def test_chain_terminal_visit_gradient_equals_hand_computation(x64):
    world = chain_world(jnp.float64)
    # one episode 0 -> 1 -> 2 that terminated at 2, one truncated after two steps (0 -> 0 -> 1)
    demos = from_episodes([([0, 1, 2], [1, 1]), ([0, 0, 1], [0, 1])], world=world)
    np.testing.assert_array_equal(demos.terminated, [True, False])
    # horizon 3: the terminated demo's two steps and its terminal state; the truncated demo its two steps
    np.testing.assert_array_equal(np.asarray(demos.states), [[0, 1, 2], [0, 0, 0]])
    np.testing.assert_array_equal(np.asarray(demos.mask), [[1, 1, 1], [1, 1, 0]])
    reward = np.array([0.3, -0.2, 0.7])
    grad, log_g = _gradient(world.mdp, demos, reward)
    # by hand: the terminated demo is scored over 3 steps from 0, the truncated one over 2 steps from 0
    t = np.asarray(np.eye(3)[[[0, 1], [1, 2], [2, 2]]])  # t[s, a, s'] of chain_world
    g1, l1 = _brute_force(t, reward, 0, 3, np.array([1.0, 1.0, 1.0]))
    g2, l2 = _brute_force(t, reward, 0, 2, np.array([2.0, 0.0, 0.0]))
    np.testing.assert_allclose(grad, g1 + g2, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(log_g, l1 + l2, rtol=1e-10)
    # and the closed form of the first: sequences (stay,stay) (stay,right) (right,stay) (right,right) visit
    # {0,0,0}, {0,0,1}, {0,1,1}, {0,1,2}
    w = np.exp([3 * 0.3, 2 * 0.3 - 0.2, 0.3 - 0.4, 0.3 - 0.2 + 0.7])
    paths = np.array([[3, 0, 0], [2, 1, 0], [1, 2, 0], [1, 1, 1]], float)
    np.testing.assert_allclose(g1, np.array([1, 1, 1]) - (w / w.sum()) @ paths, rtol=1e-12)
    # the terminal state's visit pulls its reward up: without it (the old rule) its gradient is negative
    assert grad[2] > 0


def test_a_truncated_episode_leaves_the_counts_unchanged():
    world = chain_world()
    with_final = from_episodes([([0, 0, 1], [0, 1])], world=world)  # final observation 1: not terminal
    without = from_episodes([([0, 0], [0, 1])], world=world)
    assert not with_final.terminated[0] and without.terminated is not None and not without.terminated[0]
    for a, b in zip(with_final[:3], without[:3], strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # an explicit truncation at the terminal state (a time limit hit on arrival) adds nothing either
    cut = from_episodes([([0, 1, 2], [1, 1])], world=world, terminated=[False])
    assert int(np.asarray(cut.mask).sum()) == 2 and not cut.terminated[0]
    c1 = demo_counts(with_final, 3)
    c2 = demo_counts(without, 3)
    np.testing.assert_array_equal(np.asarray(c1.visits), np.asarray(c2.visits))


def test_a_flagged_termination_at_a_non_terminal_state_is_refused():
    world = chain_world()
    with pytest.raises(ValueError, match="episode 0 is flagged terminated at state 1, which the world does not"):
        from_episodes([([0, 0, 1], [0, 1])], world=world, terminated=[True])
    with pytest.raises(ValueError, match="episode 1 is flagged terminated but has no final observation"):
        from_episodes([([0, 1, 2], [1, 1]), {"states": [0, 0], "actions": [0, 1], "terminated": True}])
    with pytest.raises(ValueError, match="terminated must be true/false"):
        from_episodes([{"states": [0, 1, 2], "actions": [1, 1], "terminated": "yes"}])
    # demos flagged without a world are checked when they meet one
    flagged = from_episodes([([0, 0, 1], [0, 1])], n_states=3, n_actions=2, terminated=[True])
    with pytest.raises(ValueError, match="demo 0 is flagged terminated at state 1"):
        check_demo_dynamics(flagged, world.mdp)


def test_absorbing_states_and_recorded_lengths():
    world = chain_world()
    np.testing.assert_array_equal(absorbing_states(world.mdp), [False, False, True])
    demos = from_episodes([([0, 1, 2], [1, 1]), ([0, 0, 0, 0, 1], [0, 0, 0, 1])], world=world)
    assert demos.horizon == 4
    np.testing.assert_array_equal(np.asarray(demos.states)[0], [0, 1, 2, 2])  # padded to the horizon
    np.testing.assert_array_equal(recorded_lengths(demos), [2, 4])
    back = to_trajectories(demos, [2, 1])
    assert [t.terminal for t in back] == [True, False]
    np.testing.assert_array_equal(back[0].obs, [0, 1, 2])
    np.testing.assert_array_equal(back[1].obs, [0, 0, 0, 0, 1])
    with pytest.raises(ValueError, match="demo 0 terminated at state 2, but its final_obs is 1"):
        to_trajectories(demos, [1, 1])


def test_episode_files_carry_the_flag(tmp_path):
    world = chain_world()
    path = tmp_path / "e.json"
    path.write_text('[{"states": [0, 1, 2], "actions": [1, 1], "terminated": true}, [[0, 0, 1], [0, 1]]]')
    demos = load_episodes(path, world=world)
    np.testing.assert_array_equal(demos.terminated, [True, False])
    npz = tmp_path / "e.npz"
    np.savez(
        npz,
        states=np.array([[0, 1], [0, 0]]),
        actions=np.array([[1, 1], [0, 1]]),
        final=np.array([2, 1]),
        terminated=np.array([True, False]),
    )
    again = load_episodes(npz, world=world)
    for a, b in zip(again, demos, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_demos_files_record_the_flags_and_old_files_load_as_unknown(tmp_path):
    from psirl.io import load_demos, save_demos

    world = chain_world()
    demos = from_episodes([([0, 1, 2], [1, 1]), ([0, 0, 1], [0, 1])], world=world)
    save_demos(demos, tmp_path / "d.nc")
    back = load_demos(tmp_path / "d.nc", world=world)
    np.testing.assert_array_equal(back.terminated, [True, False])
    assert termination_note(back, world) is None
    # a file written before the flags existed: no 'terminated' variable
    ds = xr.open_dataset(tmp_path / "d.nc", engine="h5netcdf").load()
    ds.close()
    ds.drop_vars("terminated").to_netcdf(tmp_path / "old.nc", engine="h5netcdf")
    old = load_demos(tmp_path / "old.nc", world=world)
    assert old.terminated is None
    np.testing.assert_array_equal(np.asarray(old.states), np.asarray(demos.states))
    note = termination_note(old, world)
    assert note is not None and "do not record which episodes terminated" in note and "\n" not in note
    # a world without terminal states has nothing to note
    no_terminal = make_demos(np.zeros((1, 2), int), np.zeros((1, 2), int))
    from psirl.envs.objectworld import objectworld

    ow = objectworld(jax.random.key(0), grid_size=4, n_objects=3)
    assert termination_note(no_terminal, ow) is None


def test_old_demos_file_meeting_a_world_with_terminal_states_prints_a_note(tmp_path, capsys):
    from psirl.cli import main
    from psirl.io import save_demos, save_world

    world = chain_world()
    save_world(world, tmp_path / "w.nc")
    demos = make_demos(np.array([[0, 1]]), np.array([[1, 1]]))  # terminated not recorded
    save_demos(demos, tmp_path / "d.nc")
    assert (
        main(
            [
                "fit",
                "maxent",
                str(tmp_path / "w.nc"),
                str(tmp_path / "d.nc"),
                "--out",
                str(tmp_path / "r.nc"),
                "--epochs",
                "5",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert err.count("do not record which episodes terminated") == 1


@pytest.fixture(scope="module")
def frozen_lake():
    """Deterministic FrozenLake 4x4 and 50 recorded episodes of an eps-noisy (0.1) optimal policy."""
    gymnasium = pytest.importorskip("gymnasium")
    from psirl.demos import noisy_policy, rollout
    from psirl.envs.gymnasium import from_env

    env = gymnasium.make("FrozenLake-v1", map_name="4x4", is_slippery=False)
    world = from_env(env)
    demos = rollout(jax.random.key(2), env, noisy_policy(world.mdp, world.true_reward, epsilon=0.1), 50, 100)
    env.close()
    return world, demos


def test_frozenlake_sirl_mixture_mean_learns_the_goal(frozen_lake):
    """As MaxEnt below: with the terminal state dropped (the old rule) SIRL's mixture mean gave the goal -0.22,
    below 11 states (correlation -0.05); kept, 1.38, the highest (0.47)."""
    import psirl.models.sirl as linear_sirl
    from psirl.irl.mcem import SIRLConfig
    from psirl.irl.sirl import mixture_mean
    from psirl.metrics import reward_correlation

    world, demos = frozen_lake
    result = linear_sirl.fit(
        jax.random.key(0), world.mdp, world.features, demos, config=SIRLConfig(max_iterations=4, n_max=160)
    )
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    reward = np.asarray(stage.reward(mixture_mean(result.mixture)[None])).reshape(-1)
    assert int(np.argmax(reward)) == 15
    assert reward_correlation(world.true_reward, reward) > 0.3


def test_frozenlake_maxent_learns_the_goal_from_recorded_episodes(frozen_lake):
    """Deterministic FrozenLake 4x4, 50 recorded episodes of an eps-noisy (0.1) optimal policy. With the terminal
    state dropped (the old rule) MaxEnt gives the goal -4.03, below 10 of 16 states (reward correlation -0.27;
    the issue measured -3.99 and -0.25 on its own episodes); kept, 3.71, the highest (0.37)."""
    from psirl.irl.maxent import fit_maxent
    from psirl.metrics import reward_correlation

    world, demos = frozen_lake
    assert set(np.flatnonzero(absorbing_states(world.mdp))) == {5, 7, 11, 12, 15}
    assert demos.terminated.sum() == 50
    fit = fit_maxent(jax.random.key(0), world.mdp, world.features, demos)
    reward = np.asarray(fit.reward)
    assert int(np.argmax(reward)) == 15
    assert reward_correlation(world.true_reward, reward) > 0.3
