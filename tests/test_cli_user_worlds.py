"""The commands on the user's own worlds (psirl.cli.user_worlds): world --gym, demos --from-episodes, a world
without a true reward. The FrozenLake world and its episodes: the ``lake`` fixture (conftest.py)."""

import json

import pytest

pytest.importorskip("gymnasium")

from test_cli import run  # noqa: E402

from psirl.io import load_world  # noqa: E402


def test_world_from_gym(lake):
    world = load_world(lake / "lake.nc")
    assert world.mdp.n_states == 16 and world.settings["env_id"] == "FrozenLake-v1"
    assert world.settings["reward_mapping"] == "arrival" and world.grid_size == 4


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("[]", "no episodes"),
        ("[[[0, 1], [0, 7]]]", "episode 0 step 1: action 7 is out of range"),
        ("[[[0], []]]", "episode 0 is empty"),
        ("[[[0, 15], [0, 0]]]", "cannot lead to state"),
    ],
)
def test_bad_episodes_are_one_line_errors_and_write_nothing(lake, tmp_path, capsys, content, message):
    path = tmp_path / "episodes.json"
    path.write_text(content)
    out = tmp_path / "demos.nc"
    code, _, err = run(capsys, "demos", lake / "lake.nc", "--from-episodes", path, "--out", out)
    assert code == 1 and message in err and err.count("\n") == 1
    assert not out.exists()


def test_env_without_tabular_model_is_refused(tmp_path, capsys):
    code, _, err = run(capsys, "world", "--gym", "CartPole-v1", "--out", tmp_path / "w.nc")
    assert code == 1 and "does not expose a tabular model" in err and err.count("\n") == 1
    assert not (tmp_path / "w.nc").exists()


def test_world_without_a_true_reward(lake, lake_world_args, tmp_path, capsys):
    bare = tmp_path / "bare.nc"
    assert run(capsys, "world", *lake_world_args, "--gym-reward", "none", "--out", bare)[0] == 0
    code, _, err = run(capsys, "evaluate", bare, lake / "maxent.nc")
    assert code == 1 and "no true reward" in err
    code, out, _ = run(capsys, "evaluate", bare, lake / "maxent.nc", "--demos", lake / "test.nc", "--json")
    metrics = json.loads(out)
    assert code == 0 and "evd_mean" not in metrics and "heldout_lpd_per_step" in metrics
    code, _, err = run(capsys, "demos", bare, "--out", tmp_path / "d.nc")
    assert code == 1 and "no true reward" in err
