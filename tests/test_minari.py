"""Minari datasets and imitation-shaped trajectories as demos (psirl.episodes, psirl.demos.to_minari).

Every dataset here is made by the test with minari's own ``DataCollector`` on FrozenLake, in a temporary
``MINARI_DATASETS_PATH``: nothing is downloaded.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
minari = pytest.importorskip("minari")

from psirl.cli import main  # noqa: E402
from psirl.demos import (  # noqa: E402
    final_observations,
    from_minari,
    from_trajectories,
    rollout,
    to_minari,
    to_trajectories,
)
from psirl.envs.gymnasium import make_world  # noqa: E402
from psirl.episodes import Trajectory, recorded_lengths  # noqa: E402
from psirl.io import save_world  # noqa: E402


@pytest.fixture
def datasets(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path


@pytest.fixture(scope="module")
def lake():
    return make_world("FrozenLake-v1")


def _uniform(world):
    return np.full((world.mdp.n_states, world.mdp.n_actions), 1.0 / world.mdp.n_actions)


def _record(dataset_id, world, n=12, max_steps=20, key=0):
    env = gymnasium.make("FrozenLake-v1")
    return to_minari(
        jax.random.key(key),
        env,
        _uniform(world),
        n,
        max_steps,
        dataset_id=dataset_id,
        ref_min_score=0.0,
        ref_max_score=1.0,
    )


def test_dataset_made_by_the_data_collector_reads_back_exactly(datasets, lake):
    dataset = _record("psirl/lake/test-v0", lake)
    episodes = list(dataset.iterate_episodes())
    demos = from_minari("psirl/lake/test-v0", world=lake)
    assert demos.n_demos == len(episodes) == 12
    for i, episode in enumerate(episodes):
        length = len(episode.actions)
        assert len(episode.observations) == length + 1
        assert bool(episode.terminations[-1] or episode.truncations[-1])
        np.testing.assert_array_equal(np.asarray(demos.states)[i, :length], episode.observations[:-1])
        np.testing.assert_array_equal(np.asarray(demos.actions)[i, :length], episode.actions)
        # a terminated episode keeps its terminal state, padded to the horizon; a truncated one adds nothing
        assert bool(demos.terminated[i]) == bool(episode.terminations[-1])
        assert recorded_lengths(demos)[i] == length
        steps = int(np.asarray(demos.mask)[i].sum())
        if episode.terminations[-1]:
            assert steps == demos.horizon > length
            assert np.all(np.asarray(demos.states)[i, length:] == episode.observations[-1])
        else:
            assert steps == length
    # the same episodes rollout records with the same key (the collector is a transparent wrapper)
    env = gymnasium.wrappers.TimeLimit(gymnasium.make("FrozenLake-v1"), max_episode_steps=20)
    same = rollout(jax.random.key(0), env, _uniform(lake), 12, 20)
    for a, b in zip(same, demos, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a MinariDataset object works as well as its id
    np.testing.assert_array_equal(np.asarray(from_minari(dataset).states), np.asarray(demos.states))


def test_a_dataset_that_is_not_local_is_an_error_that_says_so(datasets):
    with pytest.raises(FileNotFoundError, match="not a local dataset .*never downloads"):
        from_minari("nobody/nothing-v0")


def test_spaces_that_are_not_discrete_or_do_not_match_are_refused(datasets, lake):
    env = minari.DataCollector(gymnasium.make("CartPole-v1"))
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            break
    env.create_dataset("psirl/cartpole/test-v0", ref_min_score=0.0, ref_max_score=1.0)
    env.close()
    with pytest.raises(ValueError, match="observation space Box.* is not Discrete"):
        from_minari("psirl/cartpole/test-v0")
    _record("psirl/lake/small-v0", lake, n=2)
    big = make_world("FrozenLake-v1", env_kwargs={"map_name": "8x8"})
    with pytest.raises(ValueError, match="16 observations x 4 actions, but the world has 64 states"):
        from_minari("psirl/lake/small-v0", world=big)


def test_minari_demos_through_the_command_line(datasets, lake, capsys):
    _record("psirl/lake/cli-v0", lake, n=16)
    world, demos, test = datasets / "lake.nc", datasets / "demos.nc", datasets / "test.nc"
    save_world(lake, world)
    assert main(["demos", str(world), "--from-minari", "psirl/lake/cli-v0", "--out", str(demos)]) == 0
    _record("psirl/lake/heldout-v0", lake, n=4, key=1)
    assert main(["demos", str(world), "--from-minari", "psirl/lake/heldout-v0", "--out", str(test)]) == 0
    fit = datasets / "maxent.nc"
    assert main(["fit", "maxent", str(world), str(demos), "--out", str(fit)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(world), str(fit), "--demos", str(test), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["heldout_n_demos"] == 4 and np.isfinite(metrics["heldout_lpd_per_step"])
    assert main(["demos", str(world), "--from-minari", "nobody/nothing-v0", "--out", str(test)]) == 1
    assert "not a local dataset" in capsys.readouterr().err


class _ImitationTrajectory:
    """Shaped as imitation's TrajectoryWithRew (obs, acts, infos, terminal, rews), without importing it."""

    def __init__(self, obs, acts, terminal=False):
        self.obs, self.acts = np.asarray(obs), np.asarray(acts)
        self.infos, self.terminal, self.rews = None, terminal, np.zeros(len(acts))


def test_imitation_shaped_trajectories_round_trip(lake):
    trajs = [
        _ImitationTrajectory([0, 4, 8], [1, 1]),
        _ImitationTrajectory([0, 1], [2]),
        _ImitationTrajectory([0, 1, 2, 6, 10, 14, 15], [2, 2, 1, 1, 1, 2], terminal=True),  # into the goal
    ]
    demos = from_trajectories(trajs, world=lake)
    # horizon 7: the terminated demo's 6 steps and its terminal state (15), visited once
    np.testing.assert_array_equal(
        np.asarray(demos.states), [[0, 4, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0], [0, 1, 2, 6, 10, 14, 15]]
    )
    np.testing.assert_array_equal(np.asarray(demos.mask).sum(axis=1), [2, 1, 7])
    np.testing.assert_array_equal(demos.terminated, [False, False, True])
    back = to_trajectories(demos, final_observations(trajs))
    assert all(isinstance(t, Trajectory) for t in back)
    for a, b in zip(back, trajs, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.acts, b.acts)
        assert a.terminal == b.terminal  # the round trip keeps the flag
    again = from_trajectories(back, world=lake)
    for x, y in zip(again, demos, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize(
    "trajectory, message",
    [
        (_ImitationTrajectory([0, 4], [1, 1]), "2 obs and 2 acts"),
        (_ImitationTrajectory([0, 15], [1]), "cannot lead to the final observation 15"),
        (_ImitationTrajectory([0, 99], [1]), "final observation 99 is out of range"),
        (_ImitationTrajectory([0, 4, 8], [1, 1], terminal=True), "flagged terminated at state 8, which the world"),
        ((0, 1), "has no 'obs' and 'acts'"),
    ],
)
def test_bad_trajectories_are_refused(lake, trajectory, message):
    with pytest.raises(ValueError, match=message):
        from_trajectories([trajectory], world=lake)


def test_psirl_does_not_import_imitation():
    import sys

    assert "imitation" not in sys.modules
