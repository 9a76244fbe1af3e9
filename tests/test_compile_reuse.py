"""One compilation per run: MCEM's fixed-capacity iterations, the Ascent-owned compiled first stage and its
reuse across worlds (:meth:`psirl.irl.first_stage.Ascent.bind`, ``sirl.fit(..., ascent=)``).

Compilations are counted by JAX's own trace events (``/jax/core/compile/jaxpr_trace_duration`` fires on every
in-memory cache miss of a jitted function, whether or not a persistent cache then serves the executable).
"""

from __future__ import annotations

import contextlib
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import monitoring

import psirl.models.dsirl as deep_sirl
import psirl.models.sirl as linear_sirl
from psirl import mixture as gmm
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.irl import mcem, sirl
from psirl.irl.first_stage import DEFAULT_CHUNK, Ascent

_TRACES = [0]


def _listener(event, duration, **kwargs):
    if event == "/jax/core/compile/jaxpr_trace_duration":
        _TRACES[0] += 1


monitoring.register_event_duration_secs_listener(_listener)


@contextlib.contextmanager
def traces():
    """Counts the jit traces inside the block: ``with traces() as n: ...; n[0]``."""
    start = _TRACES[0]
    box = [0]
    yield box
    box[0] = _TRACES[0] - start


def _world(seed: int, size: int = 5):
    world = objectworld(jax.random.key(seed), grid_size=size, n_objects=6)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(seed + 1), world.mdp, policy, n=8, length=4)
    return world, demos


CONFIG = sirl.SIRLConfig(n0=100, n_max=640, max_iterations=5, m_steps=3, eps_mcem=1e-12)


def test_mcem_iterations_after_the_first_trace_nothing():
    """N_t grows 100 -> 640 over the run (256 to 768 rows in whole blocks), but every iteration's arrays have
    the run's capacity: after the first iteration nothing is traced (draws, ascent, bookkeeping and EM reuse
    their compilations)."""
    world, demos = _world(0)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    counts = []
    sirl.fit(jax.random.key(0), stage, config=CONFIG, progress=False, callback=lambda s, i: counts.append(_TRACES[0]))
    assert len(counts) == 5
    assert counts[1:] == [counts[0]] * 4, f"traces after each iteration: {counts}"


def test_draws_are_made_block_by_block_independent_of_the_size():
    mix = gmm.init_mixture(jax.random.key(0), n_components=3, n_features=4)
    w_small, s_small = mcem.draw(jax.random.key(1), mix, DEFAULT_CHUNK, 8, 6)
    w_big, s_big = mcem.draw(jax.random.key(1), mix, 3 * DEFAULT_CHUNK, 8, 6)
    np.testing.assert_array_equal(w_small, w_big[:DEFAULT_CHUNK])
    np.testing.assert_array_equal(s_small, s_big[:, :DEFAULT_CHUNK])
    assert np.all(np.asarray(s_big).sum(axis=0) == 6)  # every column is a subset of 6 of the 8 demos
    assert not np.array_equal(w_big[:DEFAULT_CHUNK], w_big[DEFAULT_CHUNK : 2 * DEFAULT_CHUNK])
    part_w, part_s = mcem.draw(jax.random.key(1), mix, 3 * DEFAULT_CHUNK, 8, 6, n_valid=DEFAULT_CHUNK + 1)
    np.testing.assert_array_equal(part_w[: 2 * DEFAULT_CHUNK], w_big[: 2 * DEFAULT_CHUNK])  # blocks 0 and 1 drawn
    assert not np.any(np.asarray(part_w[2 * DEFAULT_CHUNK :]))  # not drawn: zeros, empty subsets
    assert not np.any(np.asarray(part_s[:, 2 * DEFAULT_CHUNK :]))
    with pytest.raises(ValueError, match="multiple of"):
        mcem.draw(jax.random.key(1), mix, 300, 8, 6)


def _inputs(stage, n, seed=0):
    mix = gmm.init_mixture(jax.random.key(seed), n_components=2, n_features=stage.n_params)
    subsets = mcem.draw_subsets(jax.random.key(seed + 2), stage.n_demos, n, 6)
    return gmm.sample(jax.random.key(seed + 1), mix, n), subsets


def test_n_valid_runs_only_the_blocks_covering_the_wanted_rows():
    world, demos = _world(0)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    w, subsets = _inputs(stage, 128)
    w = w.at[10, 0].set(jnp.nan).at[50, 0].set(jnp.nan)
    with Ascent(stage, m_steps=3, learning_rate=0.01, chunk=32) as ascent:
        full = ascent(w, subsets)
        part = ascent(w, subsets, n_valid=40)  # blocks 0 and 1 (rows 0..63) run
    assert part.params.shape == full.params.shape == (128, stage.n_params)
    np.testing.assert_array_equal(part.params[:64], full.params[:64])
    np.testing.assert_array_equal(part.log_g[:64], full.log_g[:64])
    np.testing.assert_array_equal(part.params[64:], w[64:])  # not run: W^0 kept
    assert np.all(np.isnan(np.asarray(part.log_g[64:]))) and np.all(np.isnan(np.asarray(part.log_g_start[64:])))
    assert int(full.n_nonfinite) == 2 and int(part.n_nonfinite) == 1  # row 50 is past n_valid


def test_ascent_bind_shares_the_compiled_function_across_worlds():
    (world_a, demos_a), (world_b, demos_b) = _world(0), _world(7)
    stage_a = linear_sirl.first_stage(world_a.mdp, world_a.features, demos_a)
    stage_b = linear_sirl.first_stage(world_b.mdp, world_b.features, demos_b)
    w, subsets = _inputs(stage_a, 64)
    with Ascent(stage_a, m_steps=3, learning_rate=0.01) as ascent:
        ascent(w, subsets)
        with ascent.bind(stage_b) as bound, traces() as n:
            shared = bound(w, subsets)
        assert n[0] == 0, f"{n[0]} traces in the bound Ascent's call"
        with Ascent(stage_b, m_steps=3, learning_rate=0.01) as fresh:
            own = fresh(w, subsets)
        np.testing.assert_array_equal(shared.params, own.params)
        assert not np.array_equal(shared.params, ascent(w, subsets).params)  # really the other world's data
        deep = deep_sirl.first_stage(world_b.mdp, world_b.features, demos_b, hidden=(3,))
        with pytest.raises(ValueError, match="other functions"):
            ascent.bind(deep)
    with pytest.raises(RuntimeError, match="closed"):
        ascent(w, subsets)


def test_fit_with_a_shared_ascent_matches_a_fresh_fit():
    (world_a, demos_a), (world_b, demos_b) = _world(0), _world(7)
    stage_a = linear_sirl.first_stage(world_a.mdp, world_a.features, demos_a)
    stage_b = linear_sirl.first_stage(world_b.mdp, world_b.features, demos_b)
    config = dataclasses.replace(CONFIG, max_iterations=2)
    fresh = sirl.fit(jax.random.key(3), stage_b, config=config, progress=False)
    with Ascent(stage_a, m_steps=config.m_steps, learning_rate=config.learning_rate) as ascent:
        shared = sirl.fit(jax.random.key(3), stage_b, config=config, progress=False, ascent=ascent)
        ascent(*_inputs(stage_a, 32))  # the caller's Ascent stays open after the fit
        wrong = dataclasses.replace(config, m_steps=4)
        with pytest.raises(ValueError, match="m_steps"):
            sirl.fit(jax.random.key(3), stage_b, config=wrong, progress=False, ascent=ascent)
    for a, b in zip(fresh.mixture, shared.mixture, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fresh.draws, shared.draws)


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
    from psirl.irl import first_stage

    world = objectworld(jax.random.key(0), grid_size=4, n_objects=4)
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=4)
    stage = linear_sirl.first_stage(world.mdp, world.features, demos)
    params = jax.random.normal(jax.random.key(2), (32, stage.n_params))
    weights = jnp.ones((demos.n_demos, 32))
    with Ascent(stage, m_steps=3, learning_rate=0.05) as plain:
        expected = plain(params, weights)
    monkeypatch.setattr(first_stage, "CPU_COMPILER_OPTIONS", options)
    with Ascent(stage, m_steps=3, learning_rate=0.05) as ascent:
        with pytest.warns(RuntimeWarning, match="without its XLA speed options"):
            got = ascent(params, weights)
    # the options change float rounding only (vector widths, fusion boundaries)
    np.testing.assert_allclose(got.params, expected.params, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.log_g, expected.log_g, rtol=1e-5)
