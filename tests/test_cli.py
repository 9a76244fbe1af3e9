"""Tests for the ``psirl`` command (psirl.cli), run in-process through ``main`` (one subprocess test)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

from psirl import cli
from psirl.cli import main
from psirl.io import load_demos, load_world, save_demos
from psirl.irl.point_io import point_fit_datatree
from psirl.mdp import make_demos
from psirl.results import load_result, save_result

# A small world keeps every fit fast; the CLI passes sizes through unchanged.
WORLD_ARGS = ["--grid-size", "5", "--n-objects", "6", "--seed", "0"]


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def ok(*argv) -> None:
    assert main([str(a) for a in argv]) == 0


def open_attrs(path) -> dict:
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return dict(ds.attrs)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 5x5 world and 20 optimal demos, made by the CLI once for the module."""
    d = tmp_path_factory.mktemp("cli")
    paths = {"dir": d, "world": d / "world.nc", "demos": d / "demos.nc"}
    ok("world", *WORLD_ARGS, "--out", paths["world"])
    ok("demos", paths["world"], "--n", 20, "--length", 5, "--seed", 1, "--out", paths["demos"])
    return paths


def evaluate_json(capsys, world, result) -> dict:
    code, out, err = run(capsys, "evaluate", world, result, "--json")
    assert code == 0, err
    assert out.count("\n") == 1  # exactly one JSON object
    # strict parse: the invalid tokens NaN / Infinity must never appear
    return json.loads(out, parse_constant=lambda token: pytest.fail(f"invalid JSON token {token}"))


# ---------------------------------------------------------------------------------------- round trips


def test_world_and_demos_files(files):
    world = load_world(files["world"])
    assert world.grid_size == 5 and world.mdp.n_states == 25
    assert len(world.objects) == 6
    assert world.settings["seed"] == 0 and world.settings["preset"] == "sirl"
    demos = load_demos(files["demos"], world=world)
    assert np.asarray(demos.states).shape == (20, 5)
    attrs = open_attrs(files["demos"])
    assert attrs["seed"] == 1 and attrs["expert"] == "optimal"


def test_same_seed_same_demos(files, tmp_path):
    def demos(seed, name):
        path = tmp_path / name
        ok("demos", files["world"], "--expert", "noisy", "--seed", seed, "--out", path)
        with xr.open_dataset(path, engine="h5netcdf") as ds:
            return ds.load()

    a, b, c = demos(7, "a.nc"), demos(7, "b.nc"), demos(8, "c.nc")
    for name in ("states", "actions", "mask"):
        np.testing.assert_array_equal(a[name].values, b[name].values)
    assert a.attrs["seed"] == 7 and json.loads(a.attrs["expert_options"]) == {}
    assert not np.array_equal(a["states"].values, c["states"].values)  # the seed matters


def test_maxent_trains_to_convergence_by_default(files, capsys):
    out = files["dir"] / "maxent_converged.nc"
    code, _, stderr = run(capsys, "fit", "maxent", files["world"], files["demos"], "--seed", 2, "--out", out)
    assert code == 0, stderr
    tree = load_result(out)
    config, opt = json.loads(tree.attrs["config"]), tree["optimization"]
    assert (config["epochs"], config["optimizer"], config["stop_at_grad_tol"]) == (2000, "adam", True)
    steps = opt.sizes["epoch"]
    if opt.attrs["converged"]:  # stopped at the first step under the tolerance
        assert steps < 2000 and float(opt["grad_norm"][-1]) < config["grad_tol"] <= float(opt["grad_norm"][-2])
        assert stderr == ""
    else:
        assert steps == 2000 and "not converged after 2000 steps" in stderr


def test_round_trip_maxent(files, capsys):
    out = files["dir"] / "maxent.nc"
    args = ("fit", "maxent", files["world"], files["demos"], "--seed", 2, "--budget", "paper", "--out", out)
    code, stdout, stderr = run(capsys, *args)
    assert code == 0, stderr
    # stderr is not a terminal: no progress messages, only the one line saying the paper's budget stopped short
    assert stdout == "" and stderr.startswith("psirl: warning: maxent: not converged after 20 steps")
    assert stderr.count("\n") == 1
    tree = load_result(out)
    assert tree.attrs["method"] == "maxent" and tree.attrs["seed"] == 2
    config = json.loads(tree.attrs["config"])
    assert (config["epochs"], config["optimizer"], config["stop_at_grad_tol"]) == (20, "sgd", False)
    assert tree["optimization"].attrs["converged"] == 0
    assert tree["rewards"]["reward"].shape == (1, 1, 25)

    metrics = evaluate_json(capsys, files["world"], out)
    assert set(metrics) == set(cli.FOUNDATION_METRICS)
    for key in ("evd_mean", "evd_sum", "evd_l2"):
        assert np.isfinite(metrics[key]) and metrics[key] >= -1e-5
    assert metrics["evd_sum"] == pytest.approx(25 * metrics["evd_mean"], rel=1e-5)
    assert 0.0 <= metrics["misprediction"] <= 1.0

    # the table: one aligned line per metric, same numbers
    code, table, _ = run(capsys, "evaluate", files["world"], out)
    assert code == 0
    rows = [line.split() for line in table.splitlines()]
    assert [r[0] for r in rows] == list(cli.FOUNDATION_METRICS)
    assert float(rows[0][1]) == pytest.approx(metrics["evd_mean"], rel=1e-5)
    assert len({line.index(row[1]) for line, row in zip(table.splitlines(), rows, strict=True)}) == 1


def test_round_trip_deepmaxent(files, capsys):
    out = files["dir"] / "deep.nc"
    argv = ["fit", "deepmaxent", files["world"], files["demos"], "--epochs", 3, "--hidden", 8, "--out", out]
    code, _, stderr = run(capsys, *argv)
    assert code == 0, stderr
    tree = load_result(out)
    assert tree.attrs["method"] == "deepmaxent" and tree.attrs["seed"] == 0  # the documented default
    assert tree.attrs["reward_model"] == "mlp(8,)"
    assert tree["optimization"]["log_likelihood"].shape == (3,)
    n_features = 4  # continuous features, 2 colours
    assert tree["posterior"]["W"].shape[-1] == n_features * 8 + 8 + 8 + 1
    metrics = evaluate_json(capsys, files["world"], out)
    assert np.isfinite(metrics["evd_mean"]) and metrics["evd_mean"] >= -1e-5


def test_world_from_layout(tmp_path, capsys):
    layout = [
        {"x": 0, "y": 0, "inner": 1, "outer": 0},
        {"x": 2, "y": 3, "inner": 0, "outer": 1},
        {"x": 4, "y": 1, "inner": 1, "outer": 1},
    ]
    (tmp_path / "layout.json").write_text(json.dumps(layout))
    out = tmp_path / "w.nc"
    code, _, err = run(capsys, "world", "--objects", tmp_path / "layout.json", "--grid-size", 5, "--out", out)
    assert code == 0, err
    world = load_world(out)
    expected = [[o["x"], o["y"], o["inner"], o["outer"]] for o in layout]
    np.testing.assert_array_equal(world.objects, expected)
    assert world.settings["objects"] == expected and world.settings["n_objects"] == 3
    # the layout's true reward: +1 within Manhattan 3 of outer colour 0 and within 2 of outer colour 1, -1
    # if only the first holds: (1, 2) is 3 from (0, 0) and 2 from (2, 3); (0, 0) is 5 from both outer-1
    # objects; (4, 4) is 8 from (0, 0)
    reward = np.asarray(world.true_reward)
    assert (reward[1 + 5 * 2], reward[0], reward[4 + 5 * 4]) == (1.0, -1.0, 0.0)


# ------------------------------------------------------------------------------------------- evaluate


def _reward_result(world, demos, reward, path):
    """A saved point-fit result whose single posterior draw is ``reward``."""
    from psirl.irl.maxent import PointFitResult

    fake = PointFitResult(
        method="maxent",
        params=np.zeros(world.features.shape[1]),
        reward=np.asarray(reward),
        log_likelihood=np.zeros(1),
        grad_norm=np.zeros(1),
        converged=True,
        config={},
        reward_model="linear",
        wall_time=0.0,
    )
    save_result(point_fit_datatree(fake, demos, seed=0), path)
    return path


def test_evaluate_true_reward_has_zero_evd(files, capsys):
    world = load_world(files["world"])
    demos = load_demos(files["demos"])
    path = _reward_result(world, demos, world.true_reward, files["dir"] / "true.nc")
    metrics = evaluate_json(capsys, files["world"], path)
    assert metrics["evd_mean"] == 0.0 and metrics["evd_l2"] == 0.0
    assert metrics["reward_correlation"] == pytest.approx(1.0)
    assert metrics["misprediction"] == 0.0


def test_evaluate_averages_draws_and_serialises_nan_as_null(files, capsys):
    world = load_world(files["world"])
    true = np.asarray(world.true_reward)
    # two draws, +true and -true: their mean is the constant 0, whose correlation is NaN
    tree = xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs={"kind": "psirl.result", "method": "test"}),
            "posterior": xr.Dataset({"reward": (("chain", "draw", "state"), np.stack([true, -true])[None])}),
        }
    )
    metrics = cli.evaluate_result(world, tree)
    assert np.isnan(metrics["reward_correlation"])
    path = files["dir"] / "constant.nc"
    save_result(tree, path)
    assert evaluate_json(capsys, files["world"], path)["reward_correlation"] is None


def test_fit_method_evaluate_hook(files, monkeypatch):
    world = load_world(files["world"])
    extra = cli.FitMethod("test method", lambda parser: None, None, evaluate=lambda w, t: {"extra": 1.5})
    monkeypatch.setitem(cli.FIT_METHODS, "test", extra)
    tree = xr.DataTree.from_dict(
        {
            "/": xr.Dataset(attrs={"kind": "psirl.result", "method": "test"}),
            "posterior": xr.Dataset({"reward": (("chain", "draw", "state"), np.zeros((1, 1, 25)))}),
        }
    )
    metrics = cli.evaluate_result(world, tree)
    assert metrics["extra"] == 1.5 and set(cli.FOUNDATION_METRICS) <= set(metrics)


def test_registered_fit_method_gets_its_subcommand(monkeypatch):
    def add_arguments(parser):
        parser.add_argument("--rounds", type=int, default=3)

    monkeypatch.setitem(cli.FIT_METHODS, "toy", cli.FitMethod("toy method", add_arguments, lambda *a: None))
    args = cli.build_parser().parse_args(["fit", "toy", "w.nc", "d.nc", "--out", "r.nc", "--rounds", "5"])
    assert args.fit_method is cli.FIT_METHODS["toy"] and args.rounds == 5 and args.seed == 0


# ----------------------------------------------------------------------------------------- bad inputs


@pytest.fixture(scope="module")
def bad_files(files):
    """Files for the error cases: corrupt bytes, bad layouts, demos with states of a 10x10 world."""
    d = files["dir"]
    (d / "corrupt.nc").write_bytes(np.random.default_rng(0).bytes(2000))
    (d / "outside.json").write_text(json.dumps([{"x": 5, "y": 0, "inner": 0, "outer": 1}]))
    (d / "broken.json").write_text('[{"x": 0, "y": 0,')
    # demos as a 10x10 world (100 states) could have them; building that world and sampling would compile
    # a second set of shapes for the same check
    states = np.arange(100, dtype=np.int32).reshape(20, 5)
    save_demos(make_demos(states, np.zeros_like(states)), d / "big_demos.nc")
    return files


# (argv with {placeholders}, expected exit status, phrase expected in the message)
BAD_INPUTS = {
    "missing world": (["demos", "{dir}/nope.nc", "--out", "{dir}/x.nc"], 1, "world file not found"),
    "corrupt world": (["demos", "{dir}/corrupt.nc", "--out", "{dir}/x.nc"], 1, "not a valid netCDF file"),
    "demos as world": (["demos", "{demos}", "--out", "{dir}/x.nc"], 1, "not a psirl world file"),
    "result as world": (["evaluate", "{demos}", "{dir}/x.nc"], 1, "not a psirl world file"),
    "world as result": (["evaluate", "{world}", "{world}"], 1, "not a psirl result file"),
    "unknown preset": (["world", "--preset", "gpirl", "--out", "{dir}/x.nc"], 2, "invalid choice: 'gpirl'"),
    "grid size 1": (
        ["world", "--grid-size", "1", "--out", "{dir}/x.nc"],
        2,
        "--grid-size: must be an integer >= 2",
    ),
    "too many objects": (
        ["world", "--grid-size", "2", "--n-objects", "5", "--out", "{dir}/x.nc"],
        1,
        "exceeds",
    ),
    "discount 1": (["world", "--discount", "1.0", "--out", "{dir}/x.nc"], 1, "discount must be in [0, 1)"),
    "wind 2": (["world", "--wind", "2", "--out", "{dir}/x.nc"], 1, "wind must be in [0, 1]"),
    "objects and n-objects": (
        ["world", "--objects", "{dir}/outside.json", "--n-objects", "3", "--out", "{dir}/x.nc"],
        2,
        "not both",
    ),
    "object outside grid": (
        ["world", "--objects", "{dir}/outside.json", "--grid-size", "5", "--out", "{dir}/x.nc"],
        1,
        "outside the 5x5 grid",
    ),
    "layout not JSON": (
        ["world", "--objects", "{dir}/broken.json", "--out", "{dir}/x.nc"],
        1,
        "not valid JSON",
    ),
    "layout missing": (
        ["world", "--objects", "{dir}/none.json", "--out", "{dir}/x.nc"],
        1,
        "layout file not found",
    ),
    "negative n": (
        ["demos", "{world}", "--n", "-3", "--out", "{dir}/x.nc"],
        2,
        "--n: must be an integer >= 1",
    ),
    "length 0": (
        ["demos", "{world}", "--length", "0", "--out", "{dir}/x.nc"],
        2,
        "--length: must be an integer",
    ),
    "unknown expert": (["demos", "{world}", "--expert", "human", "--out", "{dir}/x.nc"], 2, "invalid choice"),
    "temperature without boltzmann": (
        ["demos", "{world}", "--temperature", "2", "--out", "{dir}/x.nc"],
        2,
        "--expert boltzmann only",
    ),
    "bad temperature": (
        ["demos", "{world}", "--expert", "boltzmann", "--temperature", "0", "--out", "{dir}/x.nc"],
        1,
        "temperature must be > 0",
    ),
    "unknown fit method": (
        ["fit", "airl", "{world}", "{demos}", "--out", "{dir}/x.nc"],
        2,
        "invalid choice",
    ),
    "bad hidden": (
        ["fit", "deepmaxent", "{world}", "{demos}", "--hidden", "8,x", "--out", "{dir}/x.nc"],
        2,
        "comma-separated integers",
    ),
    "epochs 0": (
        ["fit", "maxent", "{world}", "{demos}", "--epochs", "0", "--out", "{dir}/x.nc"],
        2,
        "--epochs",
    ),
    "bad learning rate": (
        ["fit", "maxent", "{world}", "{demos}", "--lr", "-1", "--out", "{dir}/x.nc"],
        1,
        "> 0",
    ),
    "out-of-range demos": (
        ["fit", "maxent", "{world}", "{dir}/big_demos.nc", "--out", "{dir}/x.nc"],
        1,
        "do not fit world",
    ),
    "no command": ([], 2, "required: COMMAND"),
}


@pytest.mark.parametrize("case", BAD_INPUTS, ids=list(BAD_INPUTS))
def test_bad_input_is_one_line_error(case, bad_files, capsys):
    argv, status, phrase = BAD_INPUTS[case]
    paths = {k: str(v) for k, v in bad_files.items()}
    code, out, err = run(capsys, *(a.format(**paths) for a in argv))
    assert code == status
    assert out == ""
    assert err.startswith("psirl: error: ") and err.count("\n") == 1, err
    assert phrase in err
    assert not (bad_files["dir"] / "x.nc").exists()


# -------------------------------------------------------------------------------------------- parser


def test_quiet_before_or_after_command():
    parser = cli.build_parser()
    assert parser.parse_args(["world", "--out", "w.nc"]).quiet is False
    assert parser.parse_args(["--quiet", "world", "--out", "w.nc"]).quiet is True
    assert parser.parse_args(["world", "-q", "--out", "w.nc"]).quiet is True
    assert parser.parse_args(["fit", "maxent", "w", "d", "--quiet", "--out", "r"]).quiet is True


def test_help_exits_zero(capsys):
    assert main(["--help"]) == 0
    assert "evaluate" in capsys.readouterr().out


def test_python_m_psirl_missing_file_no_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "psirl", "demos", str(tmp_path / "nope.nc"), "--out", str(tmp_path / "d.nc")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    assert proc.stdout == ""
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith("psirl: error: ") and "world file not found" in proc.stderr
