"""ArviZ conventions of result files: every posterior has chain and draw
dimensions with coordinates, per-state rewards live outside ``posterior``, and every result carries a
``log_likelihood`` group, so ArviZ's own calls work on the files as written by ``psirl fit``."""

import matplotlib

matplotlib.use("Agg")

import arviz as az  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib import pyplot as plt  # noqa: E402

from psirl.cli import main  # noqa: E402
from psirl.heldout import maxent_log_likelihoods  # noqa: E402
from psirl.io import load_demos, load_world  # noqa: E402
from psirl.results import load_result  # noqa: E402

FITS = {
    "maxent": [],
    "deepmaxent": ["--hidden", "3"],
    "sirl": ["--components", "2", "--max-iterations", "2", "--draws", "40"],
    "dsirl": ["--components", "2", "--max-iterations", "2", "--draws", "40", "--hidden", "3"],
    "birl": ["--chains", "2", "--warmup", "50", "--draws", "60"],
}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("arviz")
    assert main(["-q", "world", "--grid-size", "4", "--n-objects", "4", "--seed", "0", "--out", str(d / "w.nc")]) == 0
    assert main(["-q", "demos", str(d / "w.nc"), "--n", "8", "--length", "4", "--out", str(d / "d.nc")]) == 0
    out = {}
    for method, options in FITS.items():
        path = d / f"{method}.nc"
        argv = ["-q", "fit", method, str(d / "w.nc"), str(d / "d.nc"), "--out", str(path), *options]
        assert main(argv) == 0, method
        out[method] = path
    return d, out


@pytest.mark.parametrize("method", list(FITS))
def test_arviz_calls_work_untouched(files, method):
    _, paths = files
    tree = load_result(paths[method])
    post = tree["posterior"]
    assert post["W"].dims == ("chain", "draw", "weight")
    assert set(post.data_vars) == {"W"}  # per-state rewards are not in the default plots
    for dim in ("chain", "draw", "weight"):
        np.testing.assert_array_equal(post[dim].values, np.arange(post.sizes[dim]))
    n_chain, n_draw = {"birl": (2, 60), "sirl": (1, 40), "dsirl": (1, 40)}.get(method, (1, 1))
    assert (post.sizes["chain"], post.sizes["draw"]) == (n_chain, n_draw)
    assert tree["rewards"]["reward"].dims == ("chain", "draw", "state")

    summary = az.summary(tree)
    assert len(summary) == post.sizes["weight"]
    np.testing.assert_allclose(summary["mean"].values, post["W"].mean(("chain", "draw")).values, atol=1e-3)
    az.plot_trace(tree, var_names=["W"])
    az.plot_forest(tree)
    plt.close("all")


@pytest.mark.parametrize("method", ["birl", "sirl", "dsirl"])
def test_loo_runs_on_results_with_draws(files, method):
    _, paths = files
    tree = load_result(paths[method])
    ll = tree["log_likelihood"]["demos"]
    assert ll.dims == ("chain", "draw", "demo") and ll.sizes["demo"] == 8
    loo = az.loo(tree)
    assert np.isfinite(loo.elpd) and loo.n_data_points == 8


def test_log_likelihood_group_is_the_fitted_likelihood(files):
    d, paths = files
    world, demos = load_world(d / "w.nc"), load_demos(d / "d.nc")
    for method in ("maxent", "sirl"):
        tree = load_result(paths[method])
        assert tree["log_likelihood"].attrs["likelihood"] == "maxent"
        rewards = tree["rewards"]["reward"].values.reshape(-1, world.mdp.n_states)
        expected = maxent_log_likelihoods(world.mdp, rewards, demos)
        np.testing.assert_allclose(tree["log_likelihood"]["demos"].values.reshape(expected.shape), expected, rtol=1e-6)
    assert load_result(paths["birl"])["log_likelihood"].attrs["likelihood"] == "boltzmann"
