"""Tests for psirl.irl.ascent: the m-step ascent (:class:`Ascent`: blocks, padding, ``n_valid``), its update
(one optax SGD step), its sharing across stages (:func:`share_ascent`) and the block schedule
(:func:`block_map`).

The ascent is checked against the analytic Gaussian stage of ``_stages.py`` (``W_m = c_O + rho (W - c_O)``
exactly) and, on a real world's maxent stage, against one hand-made optax SGD step on the scaled gradient.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from _stages import (
    C_BAR,
    C_NP,
    CURVATURE,
    K_SUB,
    LAM,
    M_STEPS,
    N_DEMOS,
    STAGE,
    D,
    ascent_inputs,
    closed_form,
    gaussian_model,
    small_world,
    traces,
)

import psirl.models.dsirl as deep_sirl
import psirl.models.sirl as linear_sirl
from psirl import memory
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.irl import mcem
from psirl.irl.ascent import Ascent, block_map, make_optimizer, share_ascent
from psirl.irl.first_stage import numpyro_first_stage
from psirl.likelihood import demo_scale

# ------------------------------------------------------------------------------------ the analytic stage


def test_ascent_matches_closed_form():
    """``W_m = c_O + rho (W - c_O)`` for given W and subsets: random ones of size k, the whole demo set and
    singletons (``c_O = c_i``); 37 samples are padded to one block or split into blocks of 16 (last one padded)."""
    n = 37
    k_w, k_s = jax.random.split(jax.random.key(0))
    w = 3.0 * jax.random.normal(k_w, (n, D))
    subsets = mcem.draw_subsets(k_s, N_DEMOS, n, K_SUB)
    subsets = subsets.at[:, 0].set(1.0)  # sample 0: all demos
    singles = [4, 0, 19]
    subsets = subsets.at[:, 1:4].set(0.0).at[jnp.asarray(singles), jnp.arange(1, 4)].set(1.0)
    expected, c_o = closed_form(w, subsets)
    np.testing.assert_allclose(c_o[0], C_BAR, atol=1e-12)
    np.testing.assert_allclose(c_o[1:4], C_NP[singles], atol=1e-12)
    # log_g is the log-likelihood at the start of the last step, i.e. at W_{m-1}
    w_prev, _ = closed_form(w, subsets, m_steps=M_STEPS - 1)
    expected_log_g = -0.5 * CURVATURE * np.sum((w_prev - c_o) ** 2, axis=1)
    for ascent in (
        Ascent(STAGE, m_steps=M_STEPS, learning_rate=LAM, gradient_scale="sum"),  # the default block, as fit uses
        Ascent(STAGE, m_steps=M_STEPS, learning_rate=LAM, block=16, gradient_scale="sum"),
    ):
        w_m, log_g, n_bad, _ = ascent(w, subsets)
        assert w_m.shape == (n, D) and log_g.shape == (n,)
        np.testing.assert_allclose(w_m, expected, rtol=0, atol=2e-5)
        np.testing.assert_allclose(log_g, expected_log_g, rtol=1e-4, atol=1e-6)
        assert int(n_bad) == 0


def test_ascent_other_rate_and_steps():
    w = jnp.asarray([[10.0, -10.0], [0.0, 0.0], [1.0, 2.0], [-3.0, 0.5]])
    subsets = mcem.draw_subsets(jax.random.key(1), N_DEMOS, 4, 19)
    w_m, *_ = Ascent(STAGE, m_steps=7, learning_rate=0.1, gradient_scale="sum")(w, subsets)
    expected, _ = closed_form(w, subsets, m_steps=7, lam=0.1)
    np.testing.assert_allclose(w_m, expected, atol=2e-5)


def test_ascent_block_settings():
    """``block`` is per device and :attr:`Ascent.block` the per-call total; a block below 1 is refused."""
    ascent = Ascent(STAGE, m_steps=1, learning_rate=LAM, block=16)
    assert ascent.block_per_device == 16 and ascent.block == 16 * jax.device_count()
    default = Ascent(STAGE, m_steps=1, learning_rate=LAM, memory_budget="1GiB")
    assert default.block_per_device == memory.MAX_BLOCK  # no footprint, no cap: the largest block
    with pytest.raises(ValueError, match="block must be >= 1"):
        Ascent(STAGE, m_steps=1, learning_rate=LAM, block=0)


# ------------------------------------------------------------------------------------ the maxent stage


@pytest.fixture(scope="module")
def world_stage():
    world, demos = small_world(0)
    return world, demos, linear_sirl.first_stage(world.mdp, world.features, demos)


@pytest.mark.parametrize("scale", ["mean", "sum"])
def test_first_stage_update_is_one_optax_sgd_step_on_the_scaled_gradient(world_stage, scale):
    """``W_1 = W_0 + lr / |O_i| * grad`` (mean) or ``W_0 + lr * grad`` (sum), ``grad`` the stage's own gradient
    of the summed ``log g``: one step of ``make_optimizer("sgd", lr)`` up the scaled gradient, MaxEnt's update."""
    _, _, stage = world_stage
    lr = 0.05
    w0, subsets = ascent_inputs(stage, 32)
    out = Ascent(stage, m_steps=1, learning_rate=lr, gradient_scale=scale)(w0, subsets)
    grad, log_g = stage.gradient(stage.data, w0, stage.prepare(stage.data, subsets))
    factor = np.asarray(demo_scale(subsets, scale), np.float64)[:, None]
    np.testing.assert_allclose(factor[:, 0], 1 / 6 if scale == "mean" else 1.0, rtol=1e-6)  # subsets of 6 demos
    hand = np.asarray(w0, np.float64) + lr * factor * np.asarray(grad, np.float64)
    optimizer = make_optimizer("sgd", lr)
    updates, _ = optimizer.update(-jnp.asarray(factor, w0.dtype) * grad, optimizer.init(w0), w0)
    sgd = optax.apply_updates(w0, updates)
    assert np.abs(hand - np.asarray(w0)).max() > 1e-4  # a real step, not a zero gradient
    np.testing.assert_allclose(out.params, hand, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sgd, hand, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.log_g, np.asarray(log_g) * factor[:, 0], rtol=1e-5)
    np.testing.assert_allclose(out.log_g_start, out.log_g)  # m = 1: the last step is the first


def test_n_valid_runs_only_the_blocks_covering_the_wanted_rows(world_stage):
    _, _, stage = world_stage
    w, subsets = ascent_inputs(stage, 128)
    w = w.at[10, 0].set(jnp.nan).at[50, 0].set(jnp.nan)
    ascent = Ascent(stage, m_steps=3, learning_rate=0.01, block=32)
    full = ascent(w, subsets)
    part = ascent(w, subsets, n_valid=40)  # blocks 0 and 1 (rows 0..63) run
    assert part.params.shape == full.params.shape == (128, stage.n_params)
    np.testing.assert_array_equal(part.params[:64], full.params[:64])
    np.testing.assert_array_equal(part.log_g[:64], full.log_g[:64])
    np.testing.assert_array_equal(part.params[64:], w[64:])  # not run: W^0 kept
    assert np.all(np.isnan(np.asarray(part.log_g[64:]))) and np.all(np.isnan(np.asarray(part.log_g_start[64:])))
    assert int(full.n_nonfinite) == 2 and int(part.n_nonfinite) == 1  # row 50 is past n_valid


# ------------------------------------------------------------------------------------ sharing, schedule


def test_share_ascent_shares_the_compiled_program_across_worlds(world_stage):
    _, _, stage_a = world_stage
    world_b, demos_b = small_world(7)
    stage_b = linear_sirl.first_stage(world_b.mdp, world_b.features, demos_b)
    w, subsets = ascent_inputs(stage_a, 64)
    ascent = Ascent(stage_a, m_steps=3, learning_rate=0.01)
    ascent(w, subsets)
    shared = share_ascent(ascent, stage_b)
    assert shared.program is ascent.program and shared.stage is stage_b
    with traces() as n:
        got = shared(w, subsets)
    assert n[0] == 0, f"{n[0]} traces in the shared Ascent's call"
    own = Ascent(stage_b, m_steps=3, learning_rate=0.01)(w, subsets)
    np.testing.assert_array_equal(got.params, own.params)
    assert not np.array_equal(got.params, ascent(w, subsets).params)  # really the other world's data
    # the settings and the block plan are the ascent's
    for name in ("m_steps", "learning_rate", "gradient_scale", "block_per_device", "workers", "memory_budget"):
        assert getattr(shared, name) == getattr(ascent, name), name


def test_share_ascent_refuses_another_signature_or_parameter_count(world_stage):
    world, demos, stage = world_stage
    ascent = Ascent(stage, m_steps=3, learning_rate=0.01)
    deep = deep_sirl.first_stage(world.mdp, world.features, demos, hidden=(3,))
    with pytest.raises(ValueError, match="^share_ascent: the stage computes other functions"):
        share_ascent(ascent, deep)
    with pytest.raises(ValueError, match="^share_ascent: the stage computes other functions"):
        share_ascent(ascent, STAGE)  # a NumPyro stage (no signature)
    wider = stage._replace(n_params=stage.n_params + 1)  # the same functions, another parameter count
    with pytest.raises(ValueError, match=rf"^share_ascent: the stage has {stage.n_params + 1} parameters"):
        share_ascent(ascent, wider)
    # a stage without a signature shares only with the very same functions: a copy of it, not a new stage of the
    # same NumPyro model (new closures)
    numpyro_ascent = Ascent(STAGE, m_steps=1, learning_rate=LAM)
    copy = STAGE._replace(data={"other": jnp.zeros(3)})
    assert share_ascent(numpyro_ascent, copy).program is numpyro_ascent.program
    with pytest.raises(ValueError, match="^share_ascent: the stage computes other functions"):
        share_ascent(numpyro_ascent, numpyro_first_stage(gaussian_model, D, N_DEMOS))


def test_block_map_yields_the_builtin_map_for_one_worker_and_a_pool_otherwise(world_stage):
    """An Ascent holds no threads: :func:`block_map` gives the built-in ``map`` when there are fewer than 2
    workers (or off the CPU), a thread pool's map otherwise; the blocks' schedule does not change the result."""
    _, _, stage = world_stage
    one = Ascent(stage, m_steps=3, learning_rate=0.01, block=32, workers=1)
    with block_map(one) as run_blocks:
        assert run_blocks is map
    two = share_ascent(one, stage)
    two.workers = 2
    w, subsets = ascent_inputs(stage, 128)
    expected = one(w, subsets)
    with block_map(two) as run_blocks:
        if jax.default_backend() == "cpu":
            assert run_blocks is not map and run_blocks.__self__.__class__ is ThreadPoolExecutor
        else:
            assert run_blocks is map
        got = two(w, subsets, map_blocks=run_blocks)
    with ThreadPoolExecutor(3) as pool:  # any map will do, blocks are joined in order
        other = one(w, subsets, map_blocks=pool.map)
    for out in (got, other):
        for a, b in zip(expected, out, strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "options",
    [
        {"xla_cpu_no_such_option_psirl": True},  # an option this jaxlib does not know
        {"xla_cpu_prefer_vector_width": "wide"},  # a value it rejects
    ],
)
def test_ascent_falls_back_when_jaxlib_rejects_a_speed_option(monkeypatch, options):
    """An XLA option this jaxlib does not know makes the ascent compile without the options (a warning) and give
    the same results up to float rounding."""
    from psirl.irl import ascent

    world = objectworld(jax.random.key(0), grid_size=4, n_objects=4)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    params = jax.random.normal(jax.random.key(2), (32, stage.n_params))
    weights = jnp.ones((demos.n_demos, 32))
    expected = Ascent(stage, m_steps=3, learning_rate=0.05)(params, weights)
    monkeypatch.setattr(ascent, "CPU_COMPILER_OPTIONS", options)
    ascent = Ascent(stage, m_steps=3, learning_rate=0.05)
    with pytest.warns(RuntimeWarning, match="without its XLA speed options"):
        got = ascent(params, weights)
    # the options change float rounding only (vector widths, fusion boundaries)
    np.testing.assert_allclose(got.params, expected.params, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.log_g, expected.log_g, rtol=1e-5)
