"""The gradient scale (design.md section 6): ``"mean"`` ascends ``(1/|O|) log g(O | W)``, ``"sum"``
ascends ``log g(O | W)``, in SIRL's first stage, MaxEnt and Deep MaxEnt.

Hand-computed case. Two states, two deterministic actions (0: stay, 1: switch), identity features so that
``r = W``, undiscounted, two demos of length 2: A = (0 -> 1), B = (1 -> 0). With ``V_2 = 0``:
``V_1(s) = r(s) + log 2`` and ``V_0(s) = r(s) + log 2 + log(e^{r_0} + e^{r_1})``, so a demo ``(s_0, s_1)`` has
``log g = r(s_1) - log 2 - LSE(r)`` and ``d log g / d r = e_{s_1} - softmax(r)``. At ``r = (0, log 3)``:
``softmax = (1/4, 3/4)``, ``LSE = log 4``, so

- A: ``log g = log(3/8)``, gradient ``(-1/4, 1/4)``;
- B: ``log g = log(1/8)``, gradient ``(3/4, -3/4)``;
- both (sum): ``log g = log(3/64)``, gradient ``(1/2, -1/2)``; mean: half of each.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psirl import rewards
from psirl.demos import optimal_policy, sample_demos
from psirl.envs.objectworld import objectworld
from psirl.irl import sirl
from psirl.irl.ascent import Ascent
from psirl.irl.first_stage import maxent_first_stage
from psirl.irl.maxent import PointFitConfig, fit_deep_maxent, fit_maxent, fit_point
from psirl.likelihood import demo_counts, demo_scale, maxent_reward_gradient, weighted_counts
from psirl.mdp import make_demos, make_mdp
from psirl.models import sirl as model_sirl

R0 = np.array([0.0, math.log(3.0)])
GRAD_A, GRAD_B = np.array([-0.25, 0.25]), np.array([0.75, -0.75])
LOG_G_A, LOG_G_B = math.log(3 / 8), math.log(1 / 8)


def _init_at_r0(key):
    return jnp.asarray(R0, jnp.float32)


def _apply(w, features):
    return features @ w


#: ``r = features @ W`` started at ``W = R0`` whatever the key.
FIXED_START = rewards.RewardModel(_init_at_r0, _apply, "linear")


@pytest.fixture(scope="module")
def two_states():
    successors = np.array([[[0], [1]], [[1], [0]]])  # action 0 stays, action 1 switches
    mdp = make_mdp(successors, np.ones((2, 2, 1)), 0.9)
    demos = make_demos(np.array([[0, 1], [1, 0]]), np.array([[1, 0], [1, 0]]), n_states=2, n_actions=2)
    return mdp, jnp.eye(2, dtype=jnp.float32), demos


def test_hand_computed_log_g_and_gradient_of_each_demo(two_states):
    """The likelihood's summed gradient and log g (per demo and for both) against the hand values."""
    mdp, _, demos = two_states
    counts = demo_counts(demos, 2)
    weights = jnp.asarray([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])  # columns: {A}, {B}, {A, B}
    empirical, starts = weighted_counts(counts, weights)
    r = jnp.broadcast_to(jnp.asarray(R0, jnp.float32)[:, None], (2, 3))
    grad, log_g = maxent_reward_gradient(mdp, r, empirical, starts)
    np.testing.assert_allclose(np.asarray(grad).T, [GRAD_A, GRAD_B, GRAD_A + GRAD_B], atol=1e-6)
    np.testing.assert_allclose(log_g, [LOG_G_A, LOG_G_B, LOG_G_A + LOG_G_B], rtol=1e-6)


@pytest.mark.parametrize("scale", ["sum", "mean"])
def test_hand_computed_maxent_step_on_both_scales(two_states, scale):
    """One MaxEnt epoch from ``W = R0``: ``W_1 = R0 + lr * c * (grad_A + grad_B)`` and the recorded log g is
    ``c * (log g_A + log g_B)`` with ``c = 1`` (sum) or ``1/2`` (mean)."""
    mdp, features, demos = two_states
    lr, c = 0.1, (1.0 if scale == "sum" else 0.5)
    config = PointFitConfig.paper(epochs=1, learning_rate=lr, gradient_scale=scale)
    result = fit_point(jax.random.key(0), mdp, features, demos, FIXED_START, config=config)
    np.testing.assert_allclose(result.params, R0 + lr * c * (GRAD_A + GRAD_B), atol=1e-6)
    np.testing.assert_allclose(result.log_likelihood[0], c * (LOG_G_A + LOG_G_B), rtol=1e-6)
    assert result.config["gradient_scale"] == scale
    # the gradient norm per demo step is scale-free: |grad_A + grad_B| / 4 steps either way
    np.testing.assert_allclose(result.grad_norm[0], np.linalg.norm(GRAD_A + GRAD_B) / 4, rtol=1e-5)


@pytest.mark.parametrize("scale", ["sum", "mean"])
def test_hand_computed_first_stage_step_on_both_scales(two_states, scale):
    """One SIRL first-stage step from ``W = R0`` for the subsets {A}, {B}, {A, B}: on the mean scale the
    two-demo subset moves (and scores) half as much as on the sum scale; the one-demo subsets are the same."""
    mdp, features, demos = two_states
    stage = maxent_first_stage(mdp, features, demos, FIXED_START)
    weights = jnp.asarray([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]])
    w0 = jnp.broadcast_to(jnp.asarray(R0, jnp.float32), (3, 2))
    lr, c_both = 0.1, (1.0 if scale == "sum" else 0.5)
    out = Ascent(stage, m_steps=1, learning_rate=lr, gradient_scale=scale)(w0, weights)
    expected = R0 + lr * np.array([GRAD_A, GRAD_B, c_both * (GRAD_A + GRAD_B)])
    np.testing.assert_allclose(out.params, expected, atol=1e-6)
    np.testing.assert_allclose(out.log_g, [LOG_G_A, LOG_G_B, c_both * (LOG_G_A + LOG_G_B)], rtol=1e-6)
    np.testing.assert_allclose(out.log_g_start, out.log_g)  # m = 1: the last step is the first
    assert int(out.n_nonfinite) == 0


def test_demo_scale():
    weights = jnp.asarray([[1.0, 0.0, 1.0, 0.0], [1.0, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    np.testing.assert_allclose(demo_scale(weights, "mean"), [1 / 3, 1.0, 0.5, 0.0])  # empty subset: 0
    np.testing.assert_allclose(demo_scale(weights, "sum"), [1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="gradient_scale must be one of 'mean', 'sum'"):
        demo_scale(weights, "median")


# ------------------------------------------------------------------- mean == sum / |O| on the paper's world


@pytest.fixture(scope="module")
def paper():
    k_world, k_demos = jax.random.split(jax.random.key(0))
    world = objectworld(k_world, grid_size=10, n_objects=25, n_colours=2)
    demos = sample_demos(k_demos, world.mdp, optimal_policy(world.mdp, world.true_reward), n=20, length=5)
    return world, demos


def test_first_stage_mean_is_sum_over_subset_size(paper):
    """For subsets of sizes 1, 3, 7, 19 and 20, one ascent step on the mean scale moves W by the sum scale's
    step divided by the subset size, and log g is divided by it too."""
    world, demos = paper
    stage = model_sirl.first_stage(world.mdp, world.features, demos)
    sizes = [1, 3, 7, 19, 20]
    subsets = jnp.stack(
        [sirl.draw_subsets(jax.random.key(10 + i), 20, 1, k)[:, 0] for i, k in enumerate(sizes)], axis=1
    )
    np.testing.assert_array_equal(np.asarray(subsets).sum(axis=0), sizes)
    w0 = jax.random.normal(jax.random.key(1), (len(sizes), stage.n_params))
    lr = 0.01
    sum_ = Ascent(stage, m_steps=1, learning_rate=lr, gradient_scale="sum")(w0, subsets)
    mean = Ascent(stage, m_steps=1, learning_rate=lr, gradient_scale="mean")(w0, subsets)
    k = np.asarray(sizes, np.float64)[:, None]
    step_sum = np.asarray(sum_.params, np.float64) - np.asarray(w0, np.float64)
    step_mean = np.asarray(mean.params, np.float64) - np.asarray(w0, np.float64)
    assert np.all(np.abs(step_sum) > 1e-4)  # a real step, not a zero gradient
    np.testing.assert_allclose(step_mean * k, step_sum, rtol=2e-3, atol=1e-6)
    np.testing.assert_allclose(np.asarray(mean.log_g) * k[:, 0], sum_.log_g, rtol=1e-5)
    # negative control: the sizes differ, so the mean steps are not all one multiple of the sum steps
    ratios = np.linalg.norm(step_sum, axis=1) / np.linalg.norm(step_mean, axis=1)
    np.testing.assert_allclose(ratios, sizes, rtol=2e-3)


@pytest.mark.parametrize("fit", [fit_maxent, fit_deep_maxent], ids=["maxent", "deepmaxent"])
def test_point_fit_mean_is_sum_over_demo_count(paper, fit):
    """One epoch of plain gradient ascent: the mean scale's step and log g are the sum scale's over n = 20."""
    world, demos = paper
    out = {}
    for scale in ("sum", "mean"):
        config = PointFitConfig.paper(epochs=1, learning_rate=0.01, gradient_scale=scale)
        out[scale] = fit(jax.random.key(3), world.mdp, world.features, demos, config=config)
    start, _ = rewards.flat(
        rewards.linear(world.features.shape[1])
        if fit is fit_maxent
        else rewards.mlp(world.features.shape[1], hidden=rewards.DEFAULT_HIDDEN),
        jax.random.key(3),
    )
    step_sum = np.asarray(out["sum"].params, np.float64) - np.asarray(start, np.float64)
    step_mean = np.asarray(out["mean"].params, np.float64) - np.asarray(start, np.float64)
    assert np.max(np.abs(step_sum)) > 1e-4
    np.testing.assert_allclose(step_mean * 20, step_sum, rtol=2e-3, atol=1e-6)
    np.testing.assert_allclose(out["mean"].log_likelihood * 20, out["sum"].log_likelihood, rtol=1e-5)
    np.testing.assert_allclose(out["mean"].grad_norm, out["sum"].grad_norm, rtol=1e-5)  # scale-free


def test_configs_validate_and_default_to_mean():
    assert sirl.SIRLConfig().gradient_scale == "mean" and PointFitConfig().gradient_scale == "mean"
    with pytest.raises(ValueError, match="gradient_scale must be one of mean, sum"):
        sirl.SIRLConfig(gradient_scale="avg")
    with pytest.raises(ValueError, match="gradient_scale must be one of 'mean', 'sum'"):
        PointFitConfig(gradient_scale="avg")


@pytest.mark.parametrize("scale", ["sum", "mean"])
def test_results_record_the_scale(two_states, scale):
    """The config attribute carries gradient_scale and the reported likelihoods say which scale they are on."""
    import json

    from psirl.irl.point_io import point_fit_datatree
    from psirl.irl.sirl_io import sirl_datatree

    mdp, features, demos = two_states
    config = PointFitConfig.paper(epochs=2, gradient_scale=scale)
    point = fit_point(jax.random.key(0), mdp, features, demos, FIXED_START, config=config)
    tree = point_fit_datatree(point, demos)
    assert json.loads(tree.attrs["config"])["gradient_scale"] == scale
    assert tree["optimization"]["log_likelihood"].attrs["scale"].startswith(f"{scale}:")
    stage = maxent_first_stage(mdp, features, demos, FIXED_START)
    config = sirl.SIRLConfig(
        n_components=1, n0=16, growth=1, n_max=16, max_iterations=1, n_draws=8, gradient_scale=scale
    )
    result = sirl.fit(jax.random.key(0), stage, config=config)
    tree = sirl_datatree(result, stage, demos)
    assert json.loads(tree.attrs["config"])["gradient_scale"] == scale
    assert tree["mcem"]["mean_log_likelihood"].attrs["scale"].startswith(f"{scale}:")


def test_numpyro_first_stage_gets_both_scales():
    """A user likelihood written as a NumPyro model, ``log g = -0.5 sum_i w_i ||W - c_i||^2``: its sum-scale
    step is ``lr sum_i w_i (c_i - W)``; the mean scale divides it (and log g) by ``sum_i w_i``."""
    import numpyro

    from psirl.irl.first_stage import numpyro_first_stage

    centres = jnp.asarray([[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]])

    def model(params, weights):
        numpyro.factor("log_g", -0.5 * jnp.sum(weights * jnp.sum((params - centres) ** 2, axis=1)))

    stage = numpyro_first_stage(model, 2, 3)
    weights = jnp.asarray([[1.0, 1.0], [0.0, 1.0], [0.0, 1.0]])  # subsets {0} and {0, 1, 2}
    w0 = jnp.asarray([[0.5, 0.5], [0.0, 0.0]])
    c = np.asarray(centres, np.float64)
    expected_sum = np.stack([np.asarray(w0[0]) + 0.1 * (c[0] - w0[0]), 0.1 * c.sum(axis=0)])
    for scale, size in (("sum", np.array([1.0, 1.0])), ("mean", np.array([1.0, 3.0]))):
        out = Ascent(stage, m_steps=1, learning_rate=0.1, gradient_scale=scale)(w0, weights)
        step = (expected_sum - np.asarray(w0)) / size[:, None]
        np.testing.assert_allclose(out.params, np.asarray(w0) + step, rtol=1e-6, atol=1e-7)
        log_g_sum = np.array([-0.5 * np.sum((np.asarray(w0[0]) - c[0]) ** 2), -0.5 * np.sum(c**2)])
        np.testing.assert_allclose(out.log_g, log_g_sum / size, rtol=1e-6)
