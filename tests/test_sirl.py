"""Tests for the SIRL driver psirl.irl.sirl.fit (MCEM to its stopping rule, design.md section 7), psirl.models.sirl /
psirl.models.dsirl and the SIRL result DataTree (psirl.irl.sirl_io.sirl_datatree).

The MCEM machinery is checked against the analytic Gaussian stage of ``_stages.py`` (its module docstring derives
the fixed point and the Monte Carlo tolerances used here); the learning itself on the paper's objectworld. The
kernels the driver loops are tested in test_mcem.py (draws, subsets, the step, the stopping statistic) and
test_first_stage.py (the ascent).
"""

from __future__ import annotations

import dataclasses
import json

import arviz as az
import jax
import numpy as np
import pytest
from _stages import (
    MU_STAR,
    N_MC,
    SIGMA_STAR,
    SMALL_N,
    STAGE,
    D,
    analytic_config,
    fixed_point_se,
    fixed_point_state,
    overall_moments,
    sample_schedule,
)

from psirl import mixture as gmm
from psirl.demos import optimal_policy, sample_demos
from psirl.envs.objectworld import objectworld
from psirl.irl import sirl
from psirl.irl.sirl_io import sirl_datatree
from psirl.metrics import evd_function
from psirl.models import dsirl as model_dsirl
from psirl.models import sirl as model_sirl
from psirl.results import load_result, save_result


def history_without_time(history: dict) -> dict:
    return {k: v for k, v in history.items() if k not in ("wall_time", "first_stage_time")}


# ------------------------------------------------------------------------------------ MCEM fixed point


@pytest.mark.parametrize("n_components", [1, 3])
def test_mcem_reaches_analytic_fixed_point(n_components):
    result = sirl.fit(jax.random.key(11), STAGE, config=analytic_config(n_components=n_components))
    assert result.state.iteration == 12 and not result.converged
    assert np.all(result.history["n_samples"] == N_MC)
    assert np.all(result.history["n_nonfinite"] == 0)
    mean, cov = overall_moments(result.mixture)
    se_mu, se_sigma = fixed_point_se(N_MC)
    z_mu = (mean - MU_STAR) / se_mu
    z_sigma = (cov - SIGMA_STAR) / se_sigma
    assert np.all(np.abs(z_mu) < 4), (mean, MU_STAR, z_mu)
    assert np.all(np.abs(z_sigma) < 4), (cov, SIGMA_STAR, z_sigma)
    if n_components == 1:
        np.testing.assert_allclose(result.mixture.weights, [1.0], rtol=1e-6)
    # the sanity of the tolerance itself: it is far tighter than the start's distance from the fixed point
    assert np.all(se_sigma < 0.1 * np.abs(SIGMA_STAR)) and np.all(se_mu < 0.01 * np.abs(MU_STAR))


def test_warm_start_at_fixed_point_converges_fast():
    """MCEM started at the fixed point meets the rule at the first opportunity; from the random start it takes
    longer (one step from the fixed point staying there: test_mcem.py)."""
    config = analytic_config(eps_mcem=0.5)
    warm = sirl.fit(jax.random.key(4), STAGE, config=config, state=fixed_point_state(jax.random.key(5)))
    cold = sirl.fit(jax.random.key(4), STAGE, config=config)
    assert warm.converged and warm.state.iteration == config.n_consecutive
    assert cold.converged and cold.state.iteration > warm.state.iteration
    np.testing.assert_array_equal(warm.history["stable_count"], [1, 2, 3])


# ------------------------------------------------------------------------------------ stopping rule


@pytest.mark.parametrize("n_consecutive", [3, 5])
def test_fit_stops_after_n_consecutive_stable_iterations(n_consecutive):
    config = analytic_config(eps_mcem=1e9, n_consecutive=n_consecutive, max_iterations=10, **SMALL_N)
    result = sirl.fit(jax.random.key(12), STAGE, config=config)
    assert result.converged and result.state.converged
    assert result.state.iteration == n_consecutive
    assert len(result.history["relative_change"]) == n_consecutive
    np.testing.assert_array_equal(result.history["stable_count"], np.arange(1, n_consecutive + 1))


def test_fit_runs_to_max_iterations_when_not_converged():
    config = analytic_config(eps_mcem=1e-12, max_iterations=4, **SMALL_N)
    result = sirl.fit(jax.random.key(13), STAGE, config=config)
    assert not result.converged and not result.state.converged
    assert result.state.iteration == 4
    np.testing.assert_array_equal(result.history["stable_count"], [0, 0, 0, 0])
    assert np.all(result.history["relative_change"] > 1e-12)
    assert result.config == json.loads(json.dumps(result.config))  # a plain, JSON-able dict
    assert result.draws.shape == (config.n_draws, D)


# ------------------------------------------------------------------------------------ schedule, timings


def test_fit_history_follows_schedule():
    config = analytic_config(max_iterations=5, **SMALL_N)
    result = sirl.fit(jax.random.key(14), STAGE, config=config)
    np.testing.assert_array_equal(result.history["n_samples"], [10, 20, 40, 40, 40])
    assert result.history["n_samples"].tolist() == sample_schedule(config, 5)
    assert result.state.n_samples == 40


@pytest.mark.parametrize(
    "sizes",
    [
        {},  # N_t = 2048: 8 blocks of the first stage
        SMALL_N,  # N_t <= 40: one block (it too runs through the driver's timed map)
    ],
    ids=["several-blocks", "one-block"],
)
def test_fit_records_the_driver_timings(sizes):
    """The kernels read no clock (test_mcem.py); the driver times each iteration and its first stage."""
    result = sirl.fit(jax.random.key(14), STAGE, config=analytic_config(max_iterations=2, **sizes))
    wall, first = result.history["wall_time"], result.history["first_stage_time"]
    assert wall.shape == first.shape == (2,) and wall.dtype == first.dtype == np.float64
    assert np.all(first > 0) and np.all(wall >= first)


# ------------------------------------------------------------------------------------ determinism


def assert_same_result(a: sirl.SIRLResult, b: sirl.SIRLResult):
    for x, y in zip(a.mixture, b.mixture, strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.draws, b.draws)
    ha, hb = history_without_time(a.history), history_without_time(b.history)
    assert ha.keys() == hb.keys()
    for k in ha:
        np.testing.assert_array_equal(ha[k], hb[k], err_msg=k)
    assert a.converged == b.converged


def test_same_seed_same_result_analytic():
    config = analytic_config(n_components=3, max_iterations=3)
    a = sirl.fit(jax.random.key(21), STAGE, config=config)
    b = sirl.fit(jax.random.key(21), STAGE, config=config)
    assert_same_result(a, b)
    c = sirl.fit(jax.random.key(22), STAGE, config=config)
    assert not np.array_equal(a.mixture.means, c.mixture.means)


# ------------------------------------------------------------------------------------ the paper's world

#: Fast-test budget on the paper's world (the slow tests use the full defaults). One sample size for all
#: iterations: every new N_t costs a round of compilations, and on this world 256 samples from the start
#: give the same mixture-mean EVDs as the paper's 10, 20, ..., 320 (measured on worlds 0-2). 10 iterations:
#: on the default (mean) gradient scale each iteration moves W by 1/19 of the sum scale's step, and on world
#: 0 the mixture mean needs 8 iterations to settle (EVD 11.5, 11.5, 10.8, 7.3, 2.6, 0.98, 0.90, 0.60, 0.60,
#: 0.56; sum scale: 0.39 after 6).
FAST_CONFIG = sirl.SIRLConfig(n0=256, growth=1, n_max=256, max_iterations=10)


def paper_world(seed: int):
    """10x10 objectworld, 25 objects, 2 colours, gamma 0.9; 20 optimal demos of length 5."""
    k_world, k_demos = jax.random.split(jax.random.key(seed))
    world = objectworld(k_world, grid_size=10, n_objects=25, n_colours=2)
    demos = sample_demos(k_demos, world.mdp, optimal_policy(world.mdp, world.true_reward), n=20, length=5)
    return world, demos


def random_weight_evd(world, stage, n_draws: int = 200) -> np.ndarray:
    """EVDs of weights drawn from the MCEM start ``Theta2^0`` (what SIRL must beat)."""
    evd = evd_function(world.mdp, world.true_reward)
    start = sirl.init(jax.random.key(123), n_params=stage.n_params)
    draws = gmm.sample(jax.random.key(124), start.mixture, n_draws)
    return np.asarray(evd(stage.reward(draws)).mean)


def mean_evd(evd, stage, mixture) -> float:
    return float(evd(stage.reward(sirl.mixture_mean(mixture)[None])).mean[0])


@pytest.fixture(scope="module")
def paper():
    world, demos = paper_world(0)
    stage = model_sirl.first_stage(world.mdp, world.features, demos)
    return dict(world=world, demos=demos, stage=stage, evd=evd_function(world.mdp, world.true_reward))


@pytest.fixture(scope="module")
def paper_fit(paper):
    world, demos, stage, evd = paper["world"], paper["demos"], paper["stage"], paper["evd"]

    def evd_of_w(w):
        return evd(stage.reward(w[None])).mean[0]

    result = model_sirl.fit(jax.random.key(100), world.mdp, world.features, demos, config=FAST_CONFIG, evd_fn=evd_of_w)
    return dict(paper, result=result)


def test_same_seed_same_result_models_sirl(paper):
    world, demos = paper["world"], paper["demos"]
    config = dataclasses.replace(FAST_CONFIG, max_iterations=2)
    a = model_sirl.fit(jax.random.key(1), world.mdp, world.features, demos, config=config)
    b = model_sirl.fit(jax.random.key(1), world.mdp, world.features, demos, config=config)
    assert_same_result(a, b)
    c = model_sirl.fit(jax.random.key(2), world.mdp, world.features, demos, config=config)
    assert not np.array_equal(a.mixture.means, c.mixture.means)
    assert not np.array_equal(a.draws, c.draws)


# Measured (key 100 + world seed), default (mean) gradient scale: SIRL mixture-mean EVD after FAST_CONFIG's 10
# iterations, worlds 0 / 1 / 2: 0.563 / 0.096 / 0.216; with the full defaults (15 iterations, N_t up to 5120, not
# converged on any of the three, as design.md section 7 predicts): 0.528 / 0.106 / 0.216. On the sum scale
# (6 iterations of 256 / full defaults): 0.394 / 0.108 / 0.191 and 0.381 / 0.108 / 0.240. The mean EVD of 200
# draws from Theta2^0: 4.64 / 4.34 / 4.71 (25% quantiles 1.02 / 0.54 / 0.89). The ratio asked for, 0.2, leaves
# a factor 1.6 of room on world 0 (ratio 0.12) and more elsewhere.
EVD_RATIO = 0.2


def test_sirl_beats_random_weights_on_paper_world(paper_fit):
    result, stage, evd = paper_fit["result"], paper_fit["stage"], paper_fit["evd"]
    sirl_evd = mean_evd(evd, stage, result.mixture)
    random_evd = random_weight_evd(paper_fit["world"], stage)
    assert sirl_evd < EVD_RATIO * random_evd.mean(), (sirl_evd, random_evd.mean())
    assert sirl_evd < np.quantile(random_evd, 0.25)
    # the history records the mixture-mean EVD of every iteration; the last one is the final mixture's
    hist = result.history["evd_mixture_mean"]
    assert hist.shape == (FAST_CONFIG.max_iterations,) and np.all(np.isfinite(hist))
    assert hist[-1] == pytest.approx(sirl_evd, abs=1e-6)
    assert np.all(result.history["n_nonfinite"] == 0)
    # the fitted distribution is a proper mixture with full, positive-definite covariances
    assert np.all(np.linalg.eigvalsh(np.asarray(result.mixture.covariances)) > 0)
    np.testing.assert_allclose(np.sum(result.mixture.weights), 1.0, rtol=1e-5)


def test_dsirl_runs_small(paper):
    world, demos = paper["world"], paper["demos"]
    hidden = (8,)
    config = sirl.SIRLConfig(covariance_type="diag", n0=64, growth=1, n_max=64, max_iterations=3, n_draws=100)
    result = model_dsirl.fit(jax.random.key(7), world.mdp, world.features, demos, config=config, hidden=hidden)
    n_features = world.features.shape[1]
    n_params = n_features * 8 + 8 + 8 + 1
    mix = result.mixture
    assert mix.means.shape == (3, n_params)
    for leaf in mix:
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.isfinite(np.asarray(result.draws))) and result.draws.shape == (100, n_params)
    np.testing.assert_array_equal(result.history["n_nonfinite"], [0, 0, 0])
    cov = np.asarray(mix.covariances)
    off_diagonal = cov * (1 - np.eye(n_params))
    assert np.all(off_diagonal == 0)  # diag covariance type
    stage = model_dsirl.first_stage(world.mdp, world.features, demos, hidden=hidden)
    assert stage.n_params == n_params
    assert np.all(np.isfinite(np.asarray(stage.reward(result.draws))))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sirl_full_defaults_paper_world(seed):
    world, demos = paper_world(seed)
    stage = model_sirl.first_stage(world.mdp, world.features, demos)
    evd = evd_function(world.mdp, world.true_reward)
    result = model_sirl.fit(jax.random.key(100 + seed), world.mdp, world.features, demos)
    sirl_evd = mean_evd(evd, stage, result.mixture)
    random_evd = random_weight_evd(world, stage)
    assert sirl_evd < EVD_RATIO * random_evd.mean(), (sirl_evd, random_evd.mean())
    assert np.all(result.history["n_nonfinite"] == 0)
    # not converging within max_iterations is allowed (design.md section 7), but it must be flagged
    assert result.converged == bool(result.state.converged)
    assert len(result.history["n_samples"]) == result.state.iteration <= sirl.SIRLConfig().max_iterations


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_dsirl_full_defaults_paper_world(seed):
    world, demos = paper_world(seed)
    result = model_dsirl.fit(jax.random.key(200 + seed), world.mdp, world.features, demos)
    for leaf in result.mixture:
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.isfinite(np.asarray(result.draws)))
    assert np.all(result.history["n_nonfinite"] == 0)


# ------------------------------------------------------------------------------------ result DataTree


def test_sirl_datatree_layout_and_round_trip(paper_fit, tmp_path):
    result, stage, demos = paper_fit["result"], paper_fit["stage"], paper_fit["demos"]
    world = paper_fit["world"]
    tree = sirl_datatree(result, stage, demos, seed=100)
    n_draws, n_params, n_states = result.draws.shape[0], stage.n_params, world.mdp.n_states
    k = result.mixture.n_components
    for group in ("posterior", "sample_stats", "mixture", "mcem", "observed_data"):
        assert group in tree.children, group

    post = tree["posterior"]
    assert post["W"].dims == ("chain", "draw", "weight")
    assert post["W"].shape == (1, n_draws, n_params)
    reward = tree["rewards"]["reward"]
    assert reward.dims == ("chain", "draw", "state") and "reward" not in post.data_vars
    assert reward.shape == (1, n_draws, n_states)
    np.testing.assert_array_equal(post["W"].values[0], np.asarray(result.draws))
    expected_rewards = np.asarray(result.draws) @ np.asarray(world.features).T  # r = phi . W
    np.testing.assert_allclose(reward.values[0], expected_rewards, rtol=1e-4, atol=1e-4)

    mix = tree["mixture"]
    assert mix["weights"].shape == (k,)
    assert mix["means"].shape == (k, n_params)
    assert mix["covariances"].shape == (k, n_params, n_params)
    assert mix["mean_reward"].shape == (n_states,)
    assert mix["component_reward"].shape == (k, n_states)
    np.testing.assert_array_equal(mix["weights"].values, np.asarray(result.mixture.weights))
    np.testing.assert_array_equal(mix["covariances"].values, np.asarray(result.mixture.covariances))
    mean_w = np.asarray(sirl.mixture_mean(result.mixture))
    np.testing.assert_allclose(mix["mean_reward"].values, np.asarray(world.features) @ mean_w, atol=1e-4)

    mcem = tree["mcem"]
    for name in ("n_samples", "relative_change", "mean_log_likelihood", "evd_mixture_mean", "wall_time"):
        assert mcem[name].dims == ("iteration",), name
        assert mcem[name].shape == (FAST_CONFIG.max_iterations,), name
        np.testing.assert_array_equal(mcem[name].values, result.history[name])

    obs = tree["observed_data"]
    np.testing.assert_array_equal(obs["states"].values, np.asarray(demos.states))
    np.testing.assert_array_equal(obs["actions"].values, np.asarray(demos.actions))

    attrs = tree.attrs
    assert attrs["method"] == "sirl"
    assert json.loads(attrs["config"]) == result.config
    assert attrs["seed"] == 100
    assert isinstance(attrs["psirl_version"], str) and attrs["psirl_version"]
    assert attrs["converged"] == int(result.converged)

    path = save_result(tree, tmp_path / "sirl.nc")
    loaded = load_result(path)
    assert set(loaded.children) == set(tree.children)
    for group in tree.children:
        original, back = tree[group].to_dataset(), loaded[group].to_dataset()
        assert set(original.data_vars) == set(back.data_vars), group
        for name in original.data_vars:
            np.testing.assert_array_equal(back[name].values, original[name].values, err_msg=f"{group}/{name}")
            assert back[name].dims == original[name].dims
    for key_ in ("method", "config", "seed", "psirl_version", "converged"):
        assert loaded.attrs[key_] == tree.attrs[key_], key_

    summary = az.summary(loaded, var_names=["W"])
    assert len(summary) == n_params
    # 1000 draws: the summary's means are the mixture mean up to MC error (|W| ~ 1, spread < 1)
    np.testing.assert_allclose(np.asarray(summary["mean"], dtype=float), mean_w, atol=0.2)
