"""The commands for the user's own problem: world --gym, demos --from-episodes, split, evaluate --demos,
compare-fits, fit sirl --components ... --select heldout (psirl.cli.outside)."""

import json

import jax
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from test_cli import run  # noqa: E402

from psirl.cli import main  # noqa: E402
from psirl.demos import noisy_policy, rollout  # noqa: E402
from psirl.io import load_demos, load_result, load_world  # noqa: E402

LAKE = ["--gym", "FrozenLake-v1", "--gym-kwargs", '{"map_name": "4x4", "is_slippery": true}']


@pytest.fixture(scope="module")
def lake(tmp_path_factory):
    """A FrozenLake 4x4 world, recorded episodes from the real environment, a train / test split, and fits."""
    d = tmp_path_factory.mktemp("outside")
    assert main(["-q", "world", *LAKE, "--out", str(d / "lake.nc")]) == 0
    world = load_world(d / "lake.nc")
    env = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    demos = rollout(jax.random.key(0), env, noisy_policy(world.mdp, world.true_reward, epsilon=0.1), 24, 40)
    lengths = np.asarray(demos.mask).sum(1)
    episodes = [
        {"states": np.asarray(demos.states)[i, :n].tolist(), "actions": np.asarray(demos.actions)[i, :n].tolist()}
        for i, n in enumerate(lengths)
    ]
    (d / "episodes.json").write_text(json.dumps(episodes))
    assert (
        main(
            [
                "-q",
                "demos",
                str(d / "lake.nc"),
                "--from-episodes",
                str(d / "episodes.json"),
                "--out",
                str(d / "demos.nc"),
            ]
        )
        == 0
    )
    split = ["-q", "split", str(d / "demos.nc"), "--test-fraction", "0.25", "--seed", "0"]
    assert main([*split, "--out-train", str(d / "train.nc"), "--out-test", str(d / "test.nc")]) == 0
    fits = {
        "maxent": [],
        "birl": ["--chains", "2", "--warmup", "60", "--draws", "60"],
        "birl_beta3": ["--chains", "2", "--warmup", "60", "--draws", "60", "--beta", "3"],
    }
    for name, options in fits.items():
        method = name.split("_")[0]
        argv = ["-q", "fit", method, str(d / "lake.nc"), str(d / "train.nc"), "--out", str(d / f"{name}.nc"), *options]
        assert main(argv) == 0, name
    return d


def test_world_from_gym(lake):
    world = load_world(lake / "lake.nc")
    assert world.mdp.n_states == 16 and world.settings["env_id"] == "FrozenLake-v1"
    assert world.settings["reward_mapping"] == "arrival" and world.grid_size == 4


def test_episodes_split_round_trip(lake):
    episodes = json.loads((lake / "episodes.json").read_text())
    demos = load_demos(lake / "demos.nc")
    assert demos.n_demos == 24 and list(demos.lengths) == [len(e["actions"]) for e in episodes]
    train, test = load_demos(lake / "train.nc"), load_demos(lake / "test.nc")
    assert (train.n_demos, test.n_demos) == (18, 6)
    index = json.loads(__import__("xarray").open_dataset(lake / "test.nc", engine="h5netcdf").attrs["index"])
    np.testing.assert_array_equal(np.asarray(test.actions)[0, : test.lengths[0]], episodes[index[0]]["actions"])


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


@pytest.mark.parametrize("fraction", ["0", "1", "-0.5", "1.5"])
def test_split_fraction_outside_unit_interval(lake, tmp_path, capsys, fraction):
    a, b = tmp_path / "a.nc", tmp_path / "b.nc"
    code, _, err = run(
        capsys, "split", lake / "demos.nc", "--test-fraction", fraction, "--out-train", a, "--out-test", b
    )
    assert code == 2 and "--test-fraction must be in (0, 1)" in err and err.count("\n") == 1
    assert not a.exists() and not b.exists()


def test_env_without_tabular_model_is_refused(tmp_path, capsys):
    code, _, err = run(capsys, "world", "--gym", "CartPole-v1", "--out", tmp_path / "w.nc")
    assert code == 1 and "does not expose a tabular model" in err and err.count("\n") == 1
    assert not (tmp_path / "w.nc").exists()


def test_evaluate_with_heldout_demos(lake, capsys):
    code, out, _ = run(capsys, "evaluate", lake / "lake.nc", lake / "birl.nc", "--demos", lake / "test.nc", "--json")
    assert code == 0
    metrics = json.loads(out)
    assert metrics["evd_mean"] >= 0 and metrics["heldout_n_demos"] == 6 and metrics["heldout_n_draws"] == 120
    assert metrics["heldout_predictive"] == "boltzmann"
    assert -np.log(4) < metrics["heldout_lpd_per_step"] < 0  # better than the uniform policy


def test_world_without_a_true_reward(lake, tmp_path, capsys):
    bare = tmp_path / "bare.nc"
    assert run(capsys, "world", *LAKE, "--gym-reward", "none", "--out", bare)[0] == 0
    code, _, err = run(capsys, "evaluate", bare, lake / "maxent.nc")
    assert code == 1 and "no true reward" in err
    code, out, _ = run(capsys, "evaluate", bare, lake / "maxent.nc", "--demos", lake / "test.nc", "--json")
    metrics = json.loads(out)
    assert code == 0 and "evd_mean" not in metrics and "heldout_lpd_per_step" in metrics
    code, _, err = run(capsys, "demos", bare, "--out", tmp_path / "d.nc")
    assert code == 1 and "no true reward" in err


def test_compare_fits_ranks_and_uses_az_compare_only_where_it_applies(lake, capsys):
    fits = [lake / f"{n}.nc" for n in ("maxent", "birl", "birl_beta3")]
    code, out, _ = run(
        capsys, "compare-fits", *fits, "--world", lake / "lake.nc", "--demos", lake / "test.nc", "--json"
    )
    assert code == 0
    payload = json.loads(out)
    rows = payload["fits"]
    assert [r["rank"] for r in rows] == [1, 2, 3]
    assert [r["lpd_per_step"] for r in rows] == sorted((r["lpd_per_step"] for r in rows), reverse=True)
    for r in rows:  # each row is what evaluate --demos reports for that fit
        code, out, _ = run(capsys, "evaluate", lake / "lake.nc", r["fit"], "--demos", lake / "test.nc", "--json")
        assert json.loads(out)["heldout_lpd_per_step"] == pytest.approx(r["lpd_per_step"])
    assert set(payload["az_compare"]) == {str(lake / "birl.nc"), str(lake / "birl_beta3.nc")}
    assert any("maxent.nc: a point fit" in n for n in payload["not_loo"])
    # the world recorded in the fits is the default
    code, out, _ = run(capsys, "compare-fits", *fits[:2], "--demos", lake / "test.nc")
    assert code == 0 and "not applicable" in out and "rank" in out


def test_fit_sirl_selects_components_by_heldout(lake, tmp_path, capsys):
    out = tmp_path / "sirl.nc"
    options = ["--max-iterations", "2", "--draws", "50", "--n-max", "40"]
    code, _, err = run(
        capsys,
        "fit",
        "sirl",
        lake / "lake.nc",
        lake / "train.nc",
        "--components",
        "1,2",
        "--select",
        "heldout",
        "--heldout",
        lake / "test.nc",
        "--out",
        out,
        *options,
    )
    assert code == 0, err
    tree = load_result(out)
    sel = tree["selection"]
    assert list(sel["components"].values) == [1, 2]
    best = int(np.argmax(sel["lpd_per_step"].values))
    assert sel.attrs["chosen_components"] == [1, 2][best] == tree["mixture"].sizes["component"]
    assert tree.attrs["selected_components"] == sel.attrs["chosen_components"]
    # the recorded score is the kept fit's held-out score
    code, text, _ = run(capsys, "evaluate", lake / "lake.nc", out, "--demos", lake / "test.nc", "--json")
    assert json.loads(text)["heldout_lpd_per_step"] == pytest.approx(float(sel["lpd_per_step"].values[best]))
    code, _, err = run(
        capsys, "fit", "sirl", lake / "lake.nc", lake / "train.nc", "--components", "1,2", "--out", tmp_path / "x.nc"
    )
    assert code == 2 and "--select heldout" in err and not (tmp_path / "x.nc").exists()
