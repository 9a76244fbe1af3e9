"""CLI round trips for the distributional methods: fit sirl / dsirl -> evaluate -> solutions."""

import json

import numpy as np
import pytest
import xarray as xr
from test_cli import run

from psirl.cli import main

SMALL_MCEM = ["--max-iterations", "2", "--n-max", "20", "--draws", "50"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_sirl")
    paths = {"dir": d, "world": d / "world.nc", "demos": d / "demos.nc"}
    assert main(["world", "--grid-size", "5", "--n-objects", "6", "--seed", "0", "--out", str(paths["world"])]) == 0
    assert (
        main(["demos", str(paths["world"]), "--n", "10", "--length", "4", "--seed", "1", "--out", str(paths["demos"])])
        == 0
    )
    return paths


@pytest.mark.parametrize("method", ["sirl", "dsirl"])
def test_fit_evaluate_round_trip(method, files, capsys):
    out_file = files["dir"] / f"{method}.nc"
    extra = ["--hidden", "4"] if method == "dsirl" else []
    code, _, err = run(
        capsys,
        "fit",
        method,
        files["world"],
        files["demos"],
        "--seed",
        3,
        "--components",
        2,
        *SMALL_MCEM,
        *extra,
        "--out",
        out_file,
    )
    assert code == 0, err
    tree = xr.open_datatree(out_file)
    assert tree.attrs["method"] == method
    assert tree["mcem"].sizes["iteration"] == 2
    assert tree["mixture"].sizes["component"] == 2
    assert json.loads(tree.attrs["config"])["n_max"] == 20
    expected_cov = "diag" if method == "dsirl" else "full"
    assert json.loads(tree.attrs["config"])["covariance_type"] == expected_cov
    code, out, err = run(capsys, "evaluate", files["world"], out_file, "--json")
    assert code == 0, err
    metrics = json.loads(out)
    for key in ("evd_mean", "evd_sum", "evd_l2", "reward_correlation", "misprediction"):
        assert key in metrics
    assert len(metrics["evd_component_means"]) == 2
    draws = metrics["evd_draws"]
    assert set(draws) == {"mean", "q05", "q50", "q95"}
    assert draws["q05"] <= draws["q50"] <= draws["q95"]
    assert all(v >= -1e-5 for v in metrics["evd_component_means"])
    # the foundation keys describe the mixture mean (the paper's headline), not the average of the draws
    from psirl.io import load_world
    from psirl.metrics import evaluate_reward

    world = load_world(files["world"])
    headline = evaluate_reward(world.mdp, world.true_reward, tree["mixture"]["mean_reward"].values)
    assert metrics["evd_mean"] == pytest.approx(headline["evd_mean"], abs=1e-6)


def test_solutions_respect_threshold_and_separation(files, capsys):
    result = files["dir"] / "sirl_for_solutions.nc"
    assert main(["fit", "sirl", str(files["world"]), str(files["demos"]), *SMALL_MCEM, "--out", str(result)]) == 0
    out_file = files["dir"] / "solutions.nc"
    code, out, err = run(
        capsys,
        "solutions",
        files["world"],
        result,
        "--n",
        3,
        "--evd-below",
        5.0,
        "--min-distance",
        0.01,
        "--max-draws",
        512,
        "--out",
        out_file,
    )
    assert code == 0, err
    with xr.open_dataset(out_file, engine="h5netcdf") as ds:
        w = ds["W"].values
        assert np.all(ds["evd"].values < 5.0)
        assert ds.attrs["n_drawn"] <= 512
        assert ds["reward"].shape == (w.shape[0], 25)
    for i in range(len(w)):
        for j in range(i):
            assert np.linalg.norm(w[i] - w[j]) > 0.01


def test_solutions_need_a_mixture(files, capsys):
    maxent = files["dir"] / "maxent.nc"
    assert main(["fit", "maxent", str(files["world"]), str(files["demos"]), "--out", str(maxent)]) == 0
    code, _, err = run(
        capsys,
        "solutions",
        files["world"],
        maxent,
        "--evd-below",
        1,
        "--min-distance",
        0.1,
        "--out",
        files["dir"] / "x.nc",
    )
    assert code == 1 and "no mixture group" in err and err.count("\n") == 1
    assert not (files["dir"] / "x.nc").exists()


def test_bad_mcem_option_is_one_line_error(files, capsys):
    code, _, err = run(
        capsys, "fit", "sirl", files["world"], files["demos"], "--eps", 1.5, "--out", files["dir"] / "y.nc"
    )
    assert code == 1 and "eps" in err and err.count("\n") == 1
    assert not (files["dir"] / "y.nc").exists()
