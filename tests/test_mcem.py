"""Tests for psirl.irl.mcem, SIRL's MCEM kernels (design.md section 7): the config, the subsets and draws, the
stopping statistic, the sample-size schedule, the second stage, :func:`init` and :func:`build_step`'s step.

One step is checked against the analytic Gaussian stage of ``_stages.py`` (its module docstring derives the
fixed point of MCEM and the Monte Carlo tolerances); the driver that loops the step (``sirl.fit``) is tested
in test_sirl.py.
"""

from __future__ import annotations

import functools
import itertools
import math
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _stages import (
    C_BAR,
    C_NP,
    COV_C_O,
    CURVATURE,
    K_SUB,
    LAM,
    M_STEPS,
    MU_STAR,
    N_DEMOS,
    N_MC,
    SIGMA_STAR,
    STAGE,
    D,
    analytic_config,
    fixed_point_se,
    fixed_point_state,
    mcem_state,
    overall_moments,
    sample_schedule,
)

from psirl import memory
from psirl import mixture as gmm
from psirl.irl import mcem
from psirl.irl.ascent import Ascent


@functools.cache
def _ascent(m_steps: int, learning_rate: float, gradient_scale: str) -> Ascent:
    """One compiled analytic ascent per setting, shared by the steps of the tests (a new Ascent compiles anew)."""
    return Ascent(STAGE, m_steps=m_steps, learning_rate=learning_rate, gradient_scale=gradient_scale)


def analytic_step(config: mcem.SIRLConfig):
    """:func:`psirl.irl.mcem.build_step` of the analytic stage under ``config``."""
    ascent = _ascent(config.m_steps, config.learning_rate, config.gradient_scale)
    return mcem.build_step(STAGE, config, ascent=ascent)


def _leaves(tree) -> list[np.ndarray]:
    """The tree's leaves as NumPy arrays (keys as their key data)."""
    out = []
    for leaf in jax.tree.leaves(tree):
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out.append(np.asarray(leaf))
    return out


# ------------------------------------------------------------------------------------ subsets and draws


def test_subset_mean_covariance_formula():
    """``Cov(c_O) = S_pop / k * (n - k) / (n - 1)`` for uniform subsets without replacement: exactly, by
    enumerating every subset of a small population, and for the subsets draw_subsets makes (n = 20, k = 10)."""
    rng = np.random.default_rng(1)
    pop = rng.standard_normal((8, 2))
    k = 3
    means = np.array([pop[list(idx)].mean(axis=0) for idx in itertools.combinations(range(8), k)])
    np.testing.assert_allclose(means.mean(axis=0), pop.mean(axis=0), atol=1e-12)
    np.testing.assert_allclose(
        np.cov(means.T, bias=True), np.cov(pop.T, bias=True) / k * (8 - k) / 7, rtol=1e-12, atol=1e-12
    )
    n_samples = 20000
    subsets = np.asarray(mcem.draw_subsets(jax.random.key(2), N_DEMOS, n_samples, K_SUB), np.float64)
    c_o = subsets.T @ C_NP / K_SUB
    # the sample covariance of 20000 near-Gaussian draws: relative SE ~ sqrt(2 / 20000) = 1% on the diagonal
    np.testing.assert_allclose(np.cov(c_o.T), COV_C_O, rtol=0.05, atol=0.05 * np.abs(COV_C_O).max())
    np.testing.assert_allclose(c_o.mean(axis=0), C_BAR, atol=4 * np.sqrt(np.diag(COV_C_O) / n_samples).max())


@pytest.mark.parametrize(
    "n, eps, size", [(20, 0.95, 19), (20, 1.0, 20), (20, 0.01, 1), (3, 0.5, 2), (10, 0.3, 3), (20, 0.65, 13)]
)
def test_subset_size(n, eps, size):
    assert mcem.subset_size(n, eps) == size


def test_draw_subsets_uniform():
    n, n_samples, size = 20, 4000, 5
    w = np.asarray(mcem.draw_subsets(jax.random.key(15), n, n_samples, size))
    assert w.shape == (n, n_samples)
    assert set(np.unique(w)) <= {0.0, 1.0}
    np.testing.assert_array_equal(w.sum(axis=0), size)
    # inclusion frequency of each demo: p = size / n, SE = sqrt(p (1 - p) / n_samples) ~ 0.0068
    p = size / n
    se = math.sqrt(p * (1 - p) / n_samples)
    assert np.all(np.abs(w.mean(axis=1) - p) < 5 * se)
    # pairs: P(i and j) = size (size - 1) / (n (n - 1)) without replacement
    pair = (w @ w.T / n_samples)[np.triu_indices(n, 1)]
    p2 = size * (size - 1) / (n * (n - 1))
    assert abs(pair.mean() - p2) < 0.005
    assert np.all(np.abs(pair - p2) < 5 * math.sqrt(p2 * (1 - p2) / n_samples))
    # another key gives other subsets; the same key the same ones
    np.testing.assert_array_equal(w, mcem.draw_subsets(jax.random.key(15), n, n_samples, size))
    assert not np.array_equal(w, mcem.draw_subsets(jax.random.key(16), n, n_samples, size))


def test_draws_are_made_block_by_block_independent_of_the_size():
    block = memory.MAX_BLOCK
    mix = gmm.init_mixture(jax.random.key(0), n_components=3, n_features=4)
    w_small, s_small = mcem.draw(jax.random.key(1), mix, block, 8, 6)
    w_big, s_big = mcem.draw(jax.random.key(1), mix, 3 * block, 8, 6)
    np.testing.assert_array_equal(w_small, w_big[:block])
    np.testing.assert_array_equal(s_small, s_big[:, :block])
    assert np.all(np.asarray(s_big).sum(axis=0) == 6)  # every column is a subset of 6 of the 8 demos
    assert not np.array_equal(w_big[:block], w_big[block : 2 * block])
    part_w, part_s = mcem.draw(jax.random.key(1), mix, 3 * block, 8, 6, n_valid=block + 1)
    np.testing.assert_array_equal(part_w[: 2 * block], w_big[: 2 * block])  # blocks 0 and 1 drawn
    assert not np.any(np.asarray(part_w[2 * block :]))  # not drawn: zeros, empty subsets
    assert not np.any(np.asarray(part_s[:, 2 * block :]))
    with pytest.raises(ValueError, match="multiple of"):
        mcem.draw(jax.random.key(1), mix, 300, 8, 6)


def test_capacity_is_n_max_in_whole_blocks_whatever_the_block():
    """Every iteration's arrays have ``n_max`` rows rounded up to whole draw blocks (:data:`MAX_BLOCK` per
    device), also when the ascent's own blocks are smaller."""
    granule = memory.MAX_BLOCK * jax.device_count()
    for block in (None, 16):
        ascent = Ascent(STAGE, m_steps=1, learning_rate=LAM, block=block)
        assert mcem.capacity(mcem.SIRLConfig(n0=10, n_max=300), ascent) == -(-300 // granule) * granule
        assert mcem.capacity(analytic_config(), ascent) == ascent.padded_size(N_MC) == max(N_MC, granule)


# ------------------------------------------------------------------------------------ stopping rule, schedule


def test_relative_change_formula():
    new = jnp.asarray([1.0, 2.0, 0.0, -4.0])
    old = jnp.asarray([1.5, 2.0, 0.001, -3.0])
    delta = 1e-3
    # 0.5 / 1.001, 0, 0.001 / 0.001 = 1, 1 / 4.001
    assert mcem.mcem_relative_change(new, old, delta) == pytest.approx(1.0, rel=1e-5)
    assert mcem.mcem_relative_change(new[:2], old[:2], delta) == pytest.approx(0.5 / 1.001, rel=1e-6)
    assert mcem.mcem_relative_change(new[3:], old[3:], 0.5) == pytest.approx(1.0 / 4.5, rel=1e-6)
    assert mcem.mcem_relative_change(new, new, delta) == 0.0


def test_sample_schedule_doubles_and_caps():
    assert sample_schedule(mcem.SIRLConfig(n0=10, n_max=40), 6) == [10, 20, 40, 40, 40, 40]
    assert sample_schedule(mcem.SIRLConfig(n0=10, growth=3, n_max=100), 4) == [10, 30, 90, 100]
    assert sample_schedule(mcem.SIRLConfig(n0=7, growth=1, n_max=7), 3) == [7, 7, 7]
    default = sample_schedule(mcem.SIRLConfig(), 15)
    assert default[:10] == [10 * 2**t for t in range(10)] and default[9:] == [5120] * 6


# ------------------------------------------------------------------------------------ init, second stage


def test_init_gives_jax_scalars_and_the_initial_mixture():
    config = mcem.SIRLConfig(n0=7, n_components=2, init_scale=0.5)
    state = mcem.init(jax.random.key(0), n_params=3, config=config)
    assert state.n_samples.dtype == state.iteration.dtype == state.stable_count.dtype == jnp.int32
    assert state.converged.dtype == jnp.bool_
    assert all(x.shape == () for x in (state.n_samples, state.iteration, state.stable_count, state.converged))
    counters = (int(state.n_samples), int(state.iteration), int(state.stable_count), bool(state.converged))
    assert counters == (7, 0, 0, False)
    mix = state.mixture
    assert mix.means.shape == (2, 3) and mix.covariances.shape == (2, 3, 3)
    np.testing.assert_allclose(mix.weights, [0.5, 0.5])
    np.testing.assert_allclose(mix.covariances, np.broadcast_to(0.25 * np.eye(3), (2, 3, 3)), rtol=1e-6)
    again = mcem.init(jax.random.key(0), n_params=3, config=config)
    for a, b in zip(_leaves(state), _leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
def test_second_stage_ignores_rows_of_weight_zero(covariance_type):
    """EM on the weighted samples with the config's settings: rows of weight 0 (padding, non-finite samples
    zeroed) change nothing; ``diag`` keeps the covariances diagonal."""
    config = mcem.SIRLConfig(n_components=2, covariance_type=covariance_type)
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(-2.0, 0.5, (60, 2)), rng.normal(2.0, 0.5, (68, 2))]).astype(np.float32)
    start = gmm.init_mixture(jax.random.key(1), n_components=2, n_features=2)
    fit, info = mcem.second_stage(jnp.asarray(x), jnp.ones(128), start, config)
    padded = np.concatenate([x, np.full((128, 2), 1e3, np.float32)])  # far-off rows of weight 0
    fit_padded, info_padded = mcem.second_stage(
        jnp.asarray(padded), jnp.concatenate([jnp.ones(128), jnp.zeros(128)]), start, config
    )
    for a, b in zip(fit, fit_padded, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert int(info.n_iter) == int(info_padded.n_iter) and bool(info.converged)
    np.testing.assert_allclose(np.sort(np.asarray(fit.means[:, 0])), [-2.0, 2.0], atol=0.2)
    if covariance_type == "diag":
        cov = np.asarray(fit.covariances)
        np.testing.assert_array_equal(cov * (1 - np.eye(2)), 0.0)


# ------------------------------------------------------------------------------------ the step


def test_step_is_a_pure_function_of_its_state():
    """The same state gives the same new state and info, bit for bit (the key is in the state), whatever
    schedule runs the first stage's blocks; the step does not consume its input."""
    config = analytic_config()
    state = fixed_point_state(jax.random.key(3))
    before = _leaves(state)
    step = mcem.build_step(STAGE, config)  # its own ascent
    first, second = step(state), step(state)
    with ThreadPoolExecutor(2) as pool:
        threaded = mcem.build_step(STAGE, config, ascent=_ascent(M_STEPS, LAM, "sum"), map_blocks=pool.map)(state)
    for other in (second, threaded):
        for a, b in zip(_leaves(first), _leaves(other), strict=True):
            np.testing.assert_array_equal(a, b)
    for a, b in zip(before, _leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)
    # the key moves on: the next step draws other samples
    assert not np.array_equal(_leaves(first[0].key)[0], before[0])


def test_step_state_and_info_are_jax_arrays():
    """No Python numbers and no clock readings: every leaf of the new state and of the info is a JAX array
    (the driver, sirl.fit, syncs to the host and times the iteration)."""
    assert "wall_time" not in mcem.MCEMInfo._fields and "first_stage_time" not in mcem.MCEMInfo._fields
    state = mcem.init(jax.random.key(0), n_params=D, config=analytic_config())
    new, info = analytic_step(analytic_config())(state)
    for name, leaf in [*zip(mcem.MCEMState._fields, new, strict=True), *info._asdict().items()]:
        for x in jax.tree.leaves(leaf):
            assert isinstance(x, jax.Array), (name, type(x))
    for name, value in info._asdict().items():
        assert value.shape == (), name
    assert new.n_samples.dtype == new.iteration.dtype == new.stable_count.dtype == info.n_samples.dtype == jnp.int32
    assert new.converged.dtype == jnp.bool_
    assert (int(new.iteration), int(new.n_samples), int(info.n_samples)) == (1, N_MC, N_MC)


@pytest.mark.parametrize(
    "change", [dict(m_steps=M_STEPS + 1), dict(learning_rate=2 * LAM), dict(gradient_scale="mean")]
)
def test_build_step_refuses_an_ascent_of_other_settings(change):
    ascent = _ascent(M_STEPS, LAM, "sum")
    mcem.build_step(STAGE, analytic_config(), ascent=ascent)  # the config's own settings: fine
    with pytest.raises(ValueError, match=r"\(m_steps, learning_rate, gradient_scale\)"):
        mcem.build_step(STAGE, analytic_config(**change), ascent=ascent)


def test_one_step_from_the_fixed_point_stays_there():
    state = fixed_point_state(jax.random.key(3))
    config = analytic_config(eps_mcem=0.5)
    new, info = analytic_step(config)(state)
    mean, cov = overall_moments(new.mixture)
    se_mu, se_sigma = fixed_point_se(N_MC)
    # one step from the fixed point: errors are one iteration's MC noise (smaller than the stationary SE)
    assert np.all(np.abs(mean - MU_STAR) < 4 * se_mu)
    assert np.all(np.abs(cov - SIGMA_STAR) < 4 * se_sigma)
    assert info.relative_change < 0.5
    assert new.iteration == 1 and new.stable_count == 1


def test_components_keep_their_order():
    """Well-separated components: each one moves to ``rho mu_k + (1 - rho) c_bar``; no label switching."""
    m_steps = 2
    rho = (1.0 - LAM * CURVATURE) ** m_steps  # ~0.90: the components stay far apart for several steps
    means = np.array([[-10.0, 0.0], [0.0, 10.0], [10.0, 0.0]])
    weights = np.array([0.5, 0.3, 0.2])
    mix = gmm.GaussianMixture(
        jnp.asarray(weights, jnp.float32),
        jnp.asarray(means, jnp.float32),
        jnp.broadcast_to(0.05 * jnp.eye(D), (3, D, D)),
    )
    step = analytic_step(analytic_config(n_components=3, m_steps=m_steps))
    state = mcem_state(jax.random.key(6), mix, N_MC)
    predicted = means
    for _ in range(4):
        state, info = step(state)
        predicted = rho * predicted + (1.0 - rho) * C_BAR
        got = np.asarray(state.mixture.means)
        dist = np.linalg.norm(got[:, None, :] - predicted[None, :, :], axis=-1)
        np.testing.assert_array_equal(dist.argmin(axis=1), [0, 1, 2])
        assert np.all(np.diag(dist) < 0.15), dist  # SE of a component mean here is ~0.01-0.02
        # weights: binomial noise sqrt(0.25 / 2048) ~ 0.011
        np.testing.assert_allclose(state.mixture.weights, weights, atol=0.05)
        assert info.n_empty == 0


def test_step_counts_stable_iterations():
    """stable_count increments only when change < eps_mcem (strictly) and resets otherwise."""
    state = fixed_point_state(jax.random.key(8))._replace(stable_count=jnp.asarray(1, jnp.int32))
    _, info = analytic_step(analytic_config())(state)
    change = info.relative_change
    assert change > 0

    def run(eps_mcem, stable_count):
        s = state._replace(stable_count=jnp.asarray(stable_count, jnp.int32))
        new, new_info = analytic_step(analytic_config(eps_mcem=eps_mcem))(s)
        assert new_info.relative_change == change  # the same key: the same iteration
        return new

    above = change * 1.001
    assert run(above, 0).stable_count == 1 and not run(above, 0).converged
    assert run(above, 1).stable_count == 2 and not run(above, 1).converged
    final = run(above, 2)
    assert final.stable_count == 3 and final.converged  # n_consecutive = 3
    for count in (0, 2):
        reset = run(change * 0.999, count)
        assert reset.stable_count == 0 and not reset.converged
    assert run(change, 2).stable_count == 0  # equality is not below the threshold


def test_stop_on_alpha_mu_reads_a_subset_of_theta():
    state = fixed_point_state(jax.random.key(9))
    new_all, info_all = analytic_step(analytic_config(stop_on="all"))(state)
    new_am, info_am = analytic_step(analytic_config(stop_on="alpha_mu"))(state)
    for a, b in zip(new_all.mixture, new_am.mixture, strict=True):
        np.testing.assert_array_equal(a, b)
    assert info_am.relative_change <= info_all.relative_change
    expected = float(  # a JAX scalar: step and the statistic do not sync to the host
        mcem.mcem_relative_change(
            gmm.flatten_params(new_am.mixture, "alpha_mu"), gmm.flatten_params(state.mixture, "alpha_mu"), 1e-3
        )
    )
    assert info_am.relative_change == pytest.approx(expected, rel=1e-6)


# ------------------------------------------------------------------------------------ config validation


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"eps": 0.0}, "eps"),
        ({"eps": 1.5}, "eps"),
        ({"n0": 10, "n_max": 5}, "n_max"),
        ({"covariance_type": "spherical"}, "covariance_type"),
        ({"stop_on": "sigma"}, "stop_on"),
        ({"m_steps": 0}, "m_steps"),
        ({"n_components": 0}, "n_components"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"n_consecutive": 0}, "n_consecutive"),
        ({"max_iterations": 0}, "max_iterations"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        mcem.SIRLConfig(**kwargs)


def test_config_accepts_valid_edges():
    mcem.SIRLConfig(eps=1.0, n0=5, n_max=5, stop_on="alpha_mu", covariance_type="diag", m_steps=1)
