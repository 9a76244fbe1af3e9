"""Divergence reported as data, never a numpyro traceback.

- ``psirl fit sirl world.nc demos.nc --init-scale 10`` (the CLI's default world and demos) used to run on a
  NaN mixture from its first iteration (EM returned NaN from finite draws) and fail after the last one with
  numpyro's "CategoricalProbs distribution got invalid probs parameter"; it must now finish with a finite
  mixture.
- A first stage that diverges (a huge learning rate on the sum scale) stops MCEM at that iteration with a
  :class:`psirl.irl.sirl.DivergenceError` naming the iteration, the likely cause and the remedy; no checkpoint
  of the bad state is written.
- A falling log g during the ascent is counted (``mcem/n_falling``) and flagged by the diagnostics, with the
  negative control that the paper's defaults on the mean scale raise nothing.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
import xarray as xr

from psirl import checks
from psirl.cli import main
from psirl.demos import optimal_policy, sample_demos
from psirl.envs.objectworld import objectworld
from psirl.irl import sirl
from psirl.irl.maxent import PointFitConfig, fit_maxent
from psirl.irl.mcem import count_falling
from psirl.irl.point_io import point_fit_datatree
from psirl.irl.sirl_io import sirl_datatree
from psirl.models import sirl as model_sirl


@pytest.fixture(scope="module")
def paper():
    k_world, k_demos = jax.random.split(jax.random.key(0))
    world = objectworld(k_world, grid_size=10, n_objects=25, n_colours=2)
    demos = sample_demos(k_demos, world.mdp, optimal_policy(world.mdp, world.true_reward), n=20, length=5)
    return world, demos, model_sirl.first_stage(world.mdp, world.features, demos)


def test_cli_init_scale_10_gives_a_finite_mixture(tmp_path, capsys):
    """The issue's command, capped at 3 iterations (EM went NaN at iteration 1 before the fix)."""
    world, demos, out = tmp_path / "world.nc", tmp_path / "demos.nc", tmp_path / "s.nc"
    assert main(["world", "--out", str(world)]) == 0
    assert main(["demos", str(world), "--out", str(demos)]) == 0
    code = main(
        ["fit", "sirl", str(world), str(demos), "--init-scale", "10", "--max-iterations", "3", "--out", str(out)]
    )
    _, err = capsys.readouterr()
    assert code == 0, err
    tree = xr.open_datatree(out)
    for name in ("weights", "means", "covariances"):
        assert np.all(np.isfinite(tree["mixture"][name].values)), name
    assert np.all(tree["mcem"]["n_nonfinite"].values == 0)
    assert not [w for w in checks.check(tree) if w.code == "nonfinite_values"]


def test_diverging_first_stage_stops_with_a_clear_error(paper, tmp_path):
    world, demos, stage = paper
    config = sirl.SIRLConfig(n0=64, growth=1, n_max=64, max_iterations=3, learning_rate=1e30, gradient_scale="sum")
    checkpoint = tmp_path / "ck.nc"
    with pytest.raises(sirl.DivergenceError) as caught:
        sirl.fit(jax.random.key(1), stage, config=config, checkpoint=checkpoint)
    err = caught.value
    message = str(err)
    assert "MCEM iteration 1" in message and err.iteration == 1
    assert "--gradient-scale mean" in message and "--lr" in message
    assert "log g fell during the ascent for 64 of 64 samples" in message
    assert err.info.n_falling == 64 and err.state.iteration == 0 and err.history == []
    assert not checkpoint.exists()  # the bad state is never checkpointed
    assert isinstance(err, ValueError)  # the CLI reports it as one line


def test_falling_log_g_is_counted_and_flagged(paper):
    world, demos, stage = paper
    base = dict(n0=64, growth=1, n_max=64, max_iterations=2, n_draws=50)
    # sum scale at rate 0.2: 20 steps of 0.2 x a 20-demo gradient overshoot (measured: 64 and 22 of 64 fall)
    fast = sirl.fit(jax.random.key(1), stage, config=sirl.SIRLConfig(learning_rate=0.2, gradient_scale="sum", **base))
    assert fast.history["n_falling"].sum() > 0
    codes = {w.code: w for w in checks.check(sirl_datatree(fast, stage, demos))}
    assert "first_stage_diverging" in codes
    assert "--gradient-scale mean" in codes["first_stage_diverging"].message
    # negative control: the paper's rate on the default (mean) scale: log g rises for every sample
    ok = sirl.fit(jax.random.key(1), stage, config=sirl.SIRLConfig(**base))
    assert ok.history["n_falling"].sum() == 0
    assert "first_stage_diverging" not in {w.code for w in checks.check(sirl_datatree(ok, stage, demos))}


def test_falling_count_tolerates_round_off():
    log_g_start = np.array([-100.0, -100.0, -100.0, -1e-6, np.nan])
    log_g = np.array([-100.005, -100.5, -90.0, -1e-4, -1.0])  # round-off, a real fall, a rise, tiny, unknown
    valid = np.array([True, True, True, True, True])
    assert int(count_falling(log_g, log_g_start, valid)) == 1


def test_maxent_falling_log_likelihood_is_flagged(paper):
    world, demos, _ = paper
    bad = fit_maxent(
        jax.random.key(0),
        world.mdp,
        world.features,
        demos,
        config=PointFitConfig.paper(learning_rate=1.0, gradient_scale="sum"),
    )
    ll = np.asarray(bad.log_likelihood)
    assert ll[-1] < ll[0]  # the planted failure: 20 steps of rate 1 on the summed gradient
    codes = {w.code: w for w in checks.check(point_fit_datatree(bad, demos))}
    assert "optimizer_diverging" in codes and "--gradient-scale mean" in codes["optimizer_diverging"].message
    good = fit_maxent(jax.random.key(0), world.mdp, world.features, demos)
    assert "optimizer_diverging" not in {w.code for w in checks.check(point_fit_datatree(good, demos))}


@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("divergence_cli")
    world, demos = d / "world.nc", d / "demos.nc"
    assert main(["world", "--out", str(world)]) == 0
    assert main(["demos", str(world), "--out", str(demos)]) == 0
    return d, world, demos


def test_cli_diverging_sirl_is_one_clear_line_and_writes_nothing(cli_files, capsys):
    d, world, demos = cli_files
    out = d / "bad.nc"
    argv = ["fit", "sirl", world, demos, "--lr", "1e30", "--gradient-scale", "sum", "--out", out]
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 1 and not out.exists()
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("psirl: error: SIRL stopped at MCEM iteration 1"), err
    assert "--gradient-scale mean" in err and "Traceback" not in err and "CategoricalProbs" not in err


def test_cli_records_the_scale_and_warns_on_a_falling_likelihood(cli_files, capsys):
    import json

    d, world, demos = cli_files
    for scale, lr in (("sum", "1"), ("mean", "0.01")):
        out = d / f"maxent_{scale}.nc"
        argv = ["fit", "maxent", world, demos, "--budget", "paper", "--lr", lr, "--gradient-scale", scale, "--out", out]
        assert main([str(a) for a in argv]) == 0
        err = capsys.readouterr().err
        tree = xr.open_datatree(out)
        assert json.loads(tree.attrs["config"])["gradient_scale"] == scale
        assert tree["optimization"]["log_likelihood"].attrs["scale"].startswith(scale)
        # rate 1 on the summed gradient: the planted divergence is reported; the default run is silent
        assert ("[optimizer_diverging]" in err) == (scale == "sum"), err


def test_cli_gradient_scale_options_are_the_library_choices():
    """``--gradient-scale`` is generated from the settings field: exactly the library's scales, its default."""
    from psirl.cli import build_parser
    from psirl.irl.maxent import PointFitConfig
    from psirl.irl.sirl import SIRLConfig
    from psirl.likelihood import GRADIENT_SCALES

    base = ["w.nc", "d.nc", "--out", "r.nc"]
    for method, default in (("maxent", PointFitConfig().gradient_scale), ("sirl", SIRLConfig().gradient_scale)):
        assert build_parser().parse_args(["fit", method, *base]).gradient_scale == default == "mean"
        for scale in GRADIENT_SCALES:
            assert build_parser().parse_args(["fit", method, *base, "--gradient-scale", scale]).gradient_scale == scale
        with pytest.raises(SystemExit):
            build_parser().parse_args(["fit", method, *base, "--gradient-scale", "median"])


@pytest.mark.slow
def test_sum_scale_diverges_at_size_and_mean_does_not():
    """The gradient-scale issue's failure, at a size the slow set can afford: a 32x32 objectworld (256 objects)
    with 20 optimal demos of length 16. On the sum scale 20 steps of rate 0.01 overshoot for some samples (log g
    falls; measured 9 of 64, and at 64x64 with length 32: 140 of 256), on the mean scale for none."""
    from psirl import mixture as gmm
    from psirl.irl.ascent import Ascent

    k_world, k_demos = jax.random.split(jax.random.key(0))
    world = objectworld(k_world, grid_size=32, n_objects=256, n_colours=2)
    demos = sample_demos(k_demos, world.mdp, optimal_policy(world.mdp, world.true_reward), n=20, length=16)
    stage = model_sirl.first_stage(world.mdp, world.features, demos)
    w = gmm.sample(jax.random.key(2), gmm.init_mixture(jax.random.key(1), n_components=3, n_features=4), 64)
    subsets = sirl.draw_subsets(jax.random.key(3), 20, 64, 19)
    falling = {}
    for scale in ("sum", "mean"):
        out = Ascent(stage, m_steps=20, learning_rate=0.01, gradient_scale=scale, block=64)(w, subsets)
        assert int(out.n_nonfinite) == 0
        falling[scale] = int(count_falling(out.log_g, out.log_g_start, np.ones(64, bool)))
    assert falling["sum"] > 0 and falling["mean"] == 0, falling
