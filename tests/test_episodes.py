"""Recorded episodes (psirl.demos.from_episodes / load_episodes) and train / held-out splits (split_demos)."""

import json

import jax
import numpy as np
import pytest

from psirl.demos import from_episodes, load_episodes, split_demos
from psirl.mdp import make_demos

EPISODES = [([0, 1, 2], [1, 1, 0]), ([3], [2]), ([4, 5], [0, 3])]


def _check(demos):
    np.testing.assert_array_equal(np.asarray(demos.states), [[0, 1, 2], [3, 0, 0], [4, 5, 0]])
    np.testing.assert_array_equal(np.asarray(demos.actions), [[1, 1, 0], [2, 0, 0], [0, 3, 0]])
    np.testing.assert_array_equal(np.asarray(demos.mask), [[1, 1, 1], [1, 0, 0], [1, 1, 0]])


def test_from_episodes_pads_with_a_mask():
    _check(from_episodes(EPISODES, n_states=6, n_actions=4))
    _check(from_episodes([{"states": s, "actions": a} for s, a in EPISODES]))
    # the final observation recorded after the last step is dropped
    _check(from_episodes([(s + [9], a) for s, a in EPISODES]))


@pytest.mark.parametrize("form", ["pairs", "objects", "wrapped"])
def test_load_json_forms(tmp_path, form):
    data = {
        "pairs": [[s, a] for s, a in EPISODES],
        "objects": [{"states": s, "actions": a} for s, a in EPISODES],
        "wrapped": {"episodes": [[s, a] for s, a in EPISODES]},
    }[form]
    path = tmp_path / "episodes.json"
    path.write_text(json.dumps(data))
    _check(load_episodes(path))


@pytest.mark.parametrize("form", ["padded", "flat", "numbered"])
def test_load_npz_forms(tmp_path, form):
    path = tmp_path / "episodes.npz"
    if form == "padded":
        demos = from_episodes(EPISODES)
        np.savez(path, states=np.asarray(demos.states), actions=np.asarray(demos.actions), mask=np.asarray(demos.mask))
    elif form == "flat":
        np.savez(
            path,
            states=np.concatenate([s for s, _ in EPISODES]),
            actions=np.concatenate([a for _, a in EPISODES]),
            lengths=[3, 1, 2],
        )
    else:
        arrays = {
            f"{k}_{i}": np.asarray(v) for i, (s, a) in enumerate(EPISODES) for k, v in (("states", s), ("actions", a))
        }
        np.savez(path, **arrays)
    _check(load_episodes(path))


def test_npz_object_arrays_are_not_unpickled(tmp_path):
    path = tmp_path / "episodes.npz"
    np.savez(path, states=np.array([[0, 1], [2]], dtype=object), actions=np.array([[0, 1], [2]], dtype=object))
    with pytest.raises(ValueError, match="cannot read episodes file"):
        load_episodes(path)


@pytest.mark.parametrize(
    ("episodes", "message"),
    [
        ([], "no episodes"),
        ([([0], [0]), ([], [])], "episode 1 is empty"),
        ([([0, 1], [0, 4])], "episode 0 step 1: action 4 is out of range"),
        ([([0, 7], [0, 1])], "episode 0 step 1: state 7 is out of range"),
        ([([0, 1, 2, 3], [0, 1])], "episode 0 has 4 states and 2 actions"),
        ([([0.5], [0])], "must be integers"),
        ([(0, 1)], "flat sequence"),
    ],
)
def test_bad_episodes(episodes, message):
    with pytest.raises(ValueError, match=message):
        from_episodes(episodes, n_states=6, n_actions=4)


def test_bad_files(tmp_path):
    empty = tmp_path / "empty.json"
    empty.write_text("[]")
    with pytest.raises(ValueError, match="no episodes"):
        load_episodes(empty)
    broken = tmp_path / "broken.json"
    broken.write_text("[[1, 2]")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_episodes(broken)
    with pytest.raises(FileNotFoundError, match="episodes file not found"):
        load_episodes(tmp_path / "missing.json")
    npz = tmp_path / "other.npz"
    np.savez(npz, x=np.zeros(3))
    with pytest.raises(ValueError, match="expected arrays 'states' and 'actions'"):
        load_episodes(npz)


def test_split_is_a_partition_and_reproducible():
    demos = make_demos(np.arange(40).reshape(20, 2) % 7, np.zeros((20, 2), dtype=int))
    train, test, i_train, i_test = split_demos(jax.random.key(0), demos, 0.25)
    assert test.n_demos == 5 and train.n_demos == 15
    assert sorted(np.r_[i_train, i_test]) == list(range(20))
    np.testing.assert_array_equal(np.asarray(test.states), np.asarray(demos.states)[i_test])
    again = split_demos(jax.random.key(0), demos, 0.25)
    np.testing.assert_array_equal(again[3], i_test)
    assert not np.array_equal(split_demos(jax.random.key(1), demos, 0.25)[3], i_test)


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1, 1.5])
def test_split_fraction_outside_unit_interval(fraction):
    demos = make_demos(np.zeros((4, 2), dtype=int), np.zeros((4, 2), dtype=int))
    with pytest.raises(ValueError, match=r"test fraction must be in \(0, 1\)"):
        split_demos(jax.random.key(0), demos, fraction)


@pytest.fixture(scope="module")
def frozen_lake():
    pytest.importorskip("gymnasium")
    from psirl.envs.gymnasium import make_world

    return make_world("FrozenLake-v1")


@pytest.mark.parametrize(
    "episode, message",
    [
        ([[0, 99], [1]], "final observation 99 is out of range"),
        ([[0, 15], [1]], "cannot lead to the final observation 15"),
        ([[0, 4, 15], [1, 1]], "cannot lead to the final observation 15"),
        ({"states": [0, 4, -5], "actions": [1, 1]}, "final observation -5 is out of range"),
    ],
)
def test_the_final_observation_is_checked_like_every_other(frozen_lake, tmp_path, episode, message):
    # FrozenLake 4x4 (slippery): from 0, action 1 (down) reaches 0, 1 or 4; from 4 it reaches 0, 4, 5 or 8
    with pytest.raises(ValueError, match=message):
        from_episodes([episode], world=frozen_lake)
    path = tmp_path / "episodes.json"
    path.write_text(json.dumps([episode]))
    with pytest.raises(ValueError, match=message):
        load_episodes(path, world=frozen_lake)
    # a possible final observation passes, and is dropped
    demos = from_episodes([[[0, 4], [1]]], world=frozen_lake)
    np.testing.assert_array_equal(np.asarray(demos.states), [[0]])


def test_truncated_npz_and_a_directory_are_one_line_errors(tmp_path):
    path = tmp_path / "episodes.npz"
    np.savez(path, states=np.zeros((2, 3), int), actions=np.zeros((2, 3), int))
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(ValueError, match=r"cannot read episodes file .*episodes\.npz: not a valid \.npz file"):
        load_episodes(path)
    with pytest.raises(IsADirectoryError, match="is a directory"):
        load_episodes(tmp_path)


def test_npz_mask_that_is_not_a_prefix_is_named(tmp_path):
    path = tmp_path / "episodes.npz"
    mask = np.array([[1, 0, 1], [1, 1, 1]], bool)
    np.savez(path, states=np.zeros((2, 3), int), actions=np.zeros((2, 3), int), mask=mask)
    with pytest.raises(ValueError, match=r"'mask' row 0 is not a prefix .*\[1, 0, 1\]"):
        load_episodes(path)


def test_bad_gym_kwargs_value_and_a_directory_as_result_are_named(tmp_path, capsys):
    pytest.importorskip("gymnasium")
    from psirl.cli import main

    out = tmp_path / "w.nc"
    assert main(["world", "--gym", "FrozenLake-v1", "--gym-kwargs", '{"map_name": "9x9"}', "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "'9x9' is not a value it accepts" in err and "map_name" in err and len(err.strip().splitlines()) == 1
    assert main(["world", "--gym", "FrozenLake-v1", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(out), str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "is a directory" in err and "errno" not in err.lower() and len(err.strip().splitlines()) == 1
