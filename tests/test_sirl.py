"""Tests for psirl.irl.sirl (MCEM, design.md section 7), its first stage, psirl.models.sirl / psirl.models.dsirl and the
SIRL result DataTree (psirl.io.sirl_datatree).

The MCEM machinery is checked against an analytic case plugged in through the model-definition API
(:func:`psirl.irl.first_stage.numpyro_first_stage`); the learning itself on the paper's objectworld.

Analytic case
-------------
A stand-in Gaussian likelihood of the reward weights ``W`` in ``D`` dimensions::

    log g(O | W) = -0.5 * a * ||W - c_O||^2,     c_O = mean of c_i over the demos i in the subset O.

Its gradient is ``-a (W - c_O)``, so one ascent step of rate ``lam`` maps ``W - c_O`` to
``(1 - lam a)(W - c_O)`` and ``m`` steps give exactly

    W_m = c_O + rho (W - c_O),      rho = (1 - lam a)^m.

MCEM moments. W is drawn from the mixture and O independently of W, so with ``E[W] = mu``, ``Cov W = Sigma``:

    E[W_m]   = rho mu + (1 - rho) E[c_O]
    Cov[W_m] = rho^2 Sigma + (1 - rho)^2 Cov(c_O)                 (the cross term vanishes by independence).

The second stage fits the mixture by EM. Every M step preserves the first two moments of the data whatever
the responsibilities are (``sum_k n_k mu_k = sum_i x_i`` and ``sum_k n_k (Sigma_k + mu_k mu_k^T) =
sum_i x_i x_i^T + N reg I`` because ``sum_k r_ik = 1``), so the moment-matched overall mean and covariance
of the fitted mixture are the sample mean and the sample covariance ``+ reg I`` of ``{W_m}`` for any K.
The overall moments thus follow (in expectation) ``mu <- rho mu + (1 - rho) c_bar`` and ``Sigma <- rho^2
Sigma + (1 - rho)^2 Cov(c_O) + reg I``, contractions with factors ``rho`` and ``rho^2``, whose fixed point is

    mu*    = E[c_O] = c_bar                    (a uniform subset: every demo has inclusion probability k/n)
    Sigma* = ((1 - rho)^2 Cov(c_O) + reg I) / (1 - rho^2).

Cov(c_O) for a uniform subset of size ``k = ceil(eps n)`` drawn WITHOUT replacement is the finite-population
variance of a sample mean: ``Cov(c_O) = S_pop / k * (n - k) / (n - 1)``, ``S_pop = (1/n) sum_i (c_i -
c_bar)(c_i - c_bar)^T``. (Indicators z_i of membership have Var z_i = p(1 - p), Cov(z_i, z_j) =
-p(1 - p)/(n - 1) with p = k/n; c_O = (1/k) sum_i z_i c_i; summing gives the formula.)

Monte Carlo tolerance. With ``N`` samples per iteration, the sample mean has covariance ``Cov[W_m] / N`` and
a sample covariance entry has variance ``(S_ii S_jj + S_ij^2) / N`` (Gaussian fourth moments: W is Gaussian
and c_O, a mean of 10 of 20 values, nearly so). The errors propagate through the contractions, so their
stationary variances are those per-iteration values divided by ``1 - rho^2`` (mean) and ``1 - rho^4``
(covariance). The start's own error decays as ``rho^t`` / ``rho^2t``: after 12 iterations ``rho^12 ~ 5e-6``,
negligible. We check every entry within 4 of those standard errors (a two-sided 4-sigma band; over 60
seeds, measured z-scores had standard deviation 0.8-0.95 and mean within 0.2 of 0).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import pytest

from psirl import mixture as gmm
from psirl.demos import optimal_policy, sample_demos
from psirl.envs.objectworld import objectworld
from psirl.io import load_result, save_result, sirl_datatree
from psirl.irl import sirl
from psirl.irl.first_stage import Ascent, ascend, numpyro_first_stage
from psirl.metrics import evd_function
from psirl.models import dsirl as model_dsirl
from psirl.models import sirl as model_sirl

# ------------------------------------------------------------------------------------ analytic case

N_DEMOS, D = 20, 2
CURVATURE = 1.0  # a
LAM, M_STEPS, EPS = 0.05, 20, 0.5
RHO = (1.0 - LAM * CURVATURE) ** M_STEPS  # ~0.358
K_SUB = math.ceil(EPS * N_DEMOS)  # 10
REG = 1e-6
N_MC = 2048  # samples per MCEM iteration in the fixed-point tests (whole ascent blocks: no padding)

# c_i: correlated, off-centre (so neither the means nor the off-diagonal covariance are near 0)
_rng = np.random.default_rng(0)
C_NP = _rng.standard_normal((N_DEMOS, D)) @ (2.0 * np.array([[1.0, 0.0], [0.8, 0.6]])).T + [3.0, -2.0]
C = jnp.asarray(C_NP, dtype=jnp.float32)

C_BAR = C_NP.mean(axis=0)
S_POP = np.cov(C_NP.T, bias=True)
COV_C_O = S_POP / K_SUB * (N_DEMOS - K_SUB) / (N_DEMOS - 1)
MU_STAR = C_BAR
SIGMA_STAR = ((1.0 - RHO) ** 2 * COV_C_O + REG * np.eye(D)) / (1.0 - RHO**2)


def gaussian_model(params, demo_weights):
    """``log g(O | W) = -0.5 a ||W - c_O||^2`` as a NumPyro model of the reward parameters."""
    c_o = demo_weights @ C / demo_weights.sum()
    numpyro.factor("log_g", -0.5 * CURVATURE * jnp.sum((params - c_o) ** 2))


STAGE = numpyro_first_stage(gaussian_model, D, N_DEMOS)


def analytic_config(**kwargs) -> sirl.SIRLConfig:
    base = dict(
        n_components=1,
        n0=N_MC,
        growth=1,
        n_max=N_MC,
        m_steps=M_STEPS,
        learning_rate=LAM,
        eps=EPS,
        reg_covar=REG,
        max_iterations=12,
        eps_mcem=1e-12,  # never stops early
        n_draws=64,
        gradient_scale="sum",  # the stand-in log g is not a sum over demos: ascend it as it is
    )
    base.update(kwargs)
    return sirl.SIRLConfig(**base)


def overall_moments(mixture: gmm.GaussianMixture) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched mean and covariance of a Gaussian mixture."""
    w = np.asarray(mixture.weights, dtype=np.float64)
    mu = np.asarray(mixture.means, dtype=np.float64)
    cov = np.asarray(mixture.covariances, dtype=np.float64)
    mean = w @ mu
    second = np.einsum("k,kij->ij", w, cov + np.einsum("ki,kj->kij", mu, mu))
    return mean, second - np.outer(mean, mean)


def fixed_point_se(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Stationary Monte Carlo standard errors of the mean and covariance estimates (module docstring)."""
    var = np.diag(SIGMA_STAR)
    se_mu = np.sqrt(var / n / (1.0 - RHO**2))
    se_sigma = np.sqrt((np.outer(var, var) + SIGMA_STAR**2) / n / (1.0 - RHO**4))
    return se_mu, se_sigma


def fixed_point_state(key, n: int = N_MC) -> sirl.MCEMState:
    """An MCEM state whose (one-component) mixture is the analytic fixed point."""
    mix = gmm.GaussianMixture(
        jnp.ones(1, jnp.float32),
        jnp.asarray(MU_STAR[None], jnp.float32),
        jnp.asarray(SIGMA_STAR[None], jnp.float32),
    )
    return sirl.MCEMState(key, mix, n, 0, 0, False)


#: The doubling schedule 10, 20, 40, 40, ... (N_0 = 10 as in the paper, capped early to stay fast).
SMALL_N = dict(n0=10, growth=2, n_max=40)


def history_without_time(history: dict) -> dict:
    return {k: v for k, v in history.items() if k not in ("wall_time", "first_stage_time")}


# ------------------------------------------------------------------------------------ first stage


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
    subsets = np.asarray(sirl.draw_subsets(jax.random.key(2), N_DEMOS, n_samples, K_SUB), np.float64)
    c_o = subsets.T @ C_NP / K_SUB
    # the sample covariance of 20000 near-Gaussian draws: relative SE ~ sqrt(2 / 20000) = 1% on the diagonal
    np.testing.assert_allclose(np.cov(c_o.T), COV_C_O, rtol=0.05, atol=0.05 * np.abs(COV_C_O).max())
    np.testing.assert_allclose(c_o.mean(axis=0), C_BAR, atol=4 * np.sqrt(np.diag(COV_C_O) / n_samples).max())


def test_numpyro_first_stage_one_step_is_the_analytic_gradient():
    """One ascent step is ``W + lam * grad`` with ``grad = -a (W - c_O)``; log_g is evaluated at W."""
    w = jax.random.normal(jax.random.key(0), (7, D)) * 3.0
    subsets = sirl.draw_subsets(jax.random.key(1), N_DEMOS, 7, K_SUB)
    w_1, log_g, n_bad, _ = ascend(STAGE, w, subsets, m_steps=1, learning_rate=0.5, gradient_scale="sum")
    c_o = np.asarray(subsets, np.float64).T @ C_NP / K_SUB
    diff = np.asarray(w, np.float64) - c_o
    np.testing.assert_allclose((np.asarray(w_1) - np.asarray(w)) / 0.5, -CURVATURE * diff, atol=1e-5)
    np.testing.assert_allclose(log_g, -0.5 * CURVATURE * np.sum(diff**2, axis=1), rtol=1e-5)
    assert int(n_bad) == 0
    assert STAGE.n_params == D and STAGE.n_demos == N_DEMOS


def closed_form(w, subsets, m_steps=M_STEPS, lam=LAM):
    """``W_m = c_O + (1 - lam a)^m (W - c_O)`` in float64."""
    subsets = np.asarray(subsets, np.float64)
    c_o = subsets.T @ C_NP / subsets.sum(axis=0)[:, None]
    return c_o + (1.0 - lam * CURVATURE) ** m_steps * (np.asarray(w, np.float64) - c_o), c_o


def test_ascent_matches_closed_form():
    """``W_m = c_O + rho (W - c_O)`` for given W and subsets: random ones of size k, the whole demo set and
    singletons (``c_O = c_i``); 37 samples are padded to 64 or split into chunks of 16 (last one padded)."""
    n = 37
    k_w, k_s = jax.random.split(jax.random.key(0))
    w = 3.0 * jax.random.normal(k_w, (n, D))
    subsets = sirl.draw_subsets(k_s, N_DEMOS, n, K_SUB)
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
        Ascent(STAGE, m_steps=M_STEPS, learning_rate=LAM, gradient_scale="sum"),  # the default chunk, as fit uses
        Ascent(STAGE, m_steps=M_STEPS, learning_rate=LAM, chunk=16, gradient_scale="sum"),
    ):
        w_m, log_g, n_bad, _ = ascent(w, subsets)
        assert w_m.shape == (n, D) and log_g.shape == (n,)
        np.testing.assert_allclose(w_m, expected, rtol=0, atol=2e-5)
        np.testing.assert_allclose(log_g, expected_log_g, rtol=1e-4, atol=1e-6)
        assert int(n_bad) == 0


def test_ascend_other_rate_and_steps():
    w = jnp.asarray([[10.0, -10.0], [0.0, 0.0], [1.0, 2.0], [-3.0, 0.5]])
    subsets = sirl.draw_subsets(jax.random.key(1), N_DEMOS, 4, 19)
    w_m, *_ = ascend(STAGE, w, subsets, m_steps=7, learning_rate=0.1, gradient_scale="sum")
    expected, _ = closed_form(w, subsets, m_steps=7, lam=0.1)
    np.testing.assert_allclose(w_m, expected, atol=2e-5)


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


def test_warm_start_at_fixed_point_stays_and_converges_fast():
    state = fixed_point_state(jax.random.key(3))
    config = analytic_config(eps_mcem=0.5)
    new, info = sirl.step(state, STAGE, config=config)
    mean, cov = overall_moments(new.mixture)
    se_mu, se_sigma = fixed_point_se(N_MC)
    # one step from the fixed point: errors are one iteration's MC noise (smaller than the stationary SE)
    assert np.all(np.abs(mean - MU_STAR) < 4 * se_mu)
    assert np.all(np.abs(cov - SIGMA_STAR) < 4 * se_sigma)
    assert info.relative_change < 0.5
    assert new.iteration == 1 and new.stable_count == 1
    # MCEM started there meets the rule at the first opportunity; from the random start it takes longer
    warm = sirl.fit(jax.random.key(4), STAGE, config=config, state=fixed_point_state(jax.random.key(5)))
    cold = sirl.fit(jax.random.key(4), STAGE, config=config)
    assert warm.converged and warm.state.iteration == config.n_consecutive
    assert cold.converged and cold.state.iteration > warm.state.iteration
    np.testing.assert_array_equal(warm.history["stable_count"], [1, 2, 3])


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
    config = analytic_config(n_components=3, m_steps=m_steps)
    state = sirl.MCEMState(jax.random.key(6), mix, N_MC, 0, 0, False)
    predicted = means
    for _ in range(4):
        state, info = sirl.step(state, STAGE, config=config)
        predicted = rho * predicted + (1.0 - rho) * C_BAR
        got = np.asarray(state.mixture.means)
        dist = np.linalg.norm(got[:, None, :] - predicted[None, :, :], axis=-1)
        np.testing.assert_array_equal(dist.argmin(axis=1), [0, 1, 2])
        assert np.all(np.diag(dist) < 0.15), dist  # SE of a component mean here is ~0.01-0.02
        # weights: binomial noise sqrt(0.25 / 2048) ~ 0.011
        np.testing.assert_allclose(state.mixture.weights, weights, atol=0.05)
        assert info.n_empty == 0


# ------------------------------------------------------------------------------------ stopping rule


def test_relative_change_formula():
    new = jnp.asarray([1.0, 2.0, 0.0, -4.0])
    old = jnp.asarray([1.5, 2.0, 0.001, -3.0])
    delta = 1e-3
    # 0.5 / 1.001, 0, 0.001 / 0.001 = 1, 1 / 4.001
    assert sirl.mcem_relative_change(new, old, delta) == pytest.approx(1.0, rel=1e-5)
    assert sirl.mcem_relative_change(new[:2], old[:2], delta) == pytest.approx(0.5 / 1.001, rel=1e-6)
    assert sirl.mcem_relative_change(new[3:], old[3:], 0.5) == pytest.approx(1.0 / 4.5, rel=1e-6)
    assert sirl.mcem_relative_change(new, new, delta) == 0.0


def test_step_counts_stable_iterations():
    """stable_count increments only when change < eps_mcem (strictly) and resets otherwise."""
    state = fixed_point_state(jax.random.key(8))._replace(stable_count=1)
    _, info = sirl.step(state, STAGE, config=analytic_config())
    change = info.relative_change
    assert change > 0

    def run(eps_mcem, stable_count):
        s = state._replace(stable_count=stable_count)
        new, new_info = sirl.step(s, STAGE, config=analytic_config(eps_mcem=eps_mcem))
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
    new_all, info_all = sirl.step(state, STAGE, config=analytic_config(stop_on="all"))
    new_am, info_am = sirl.step(state, STAGE, config=analytic_config(stop_on="alpha_mu"))
    for a, b in zip(new_all.mixture, new_am.mixture, strict=True):
        np.testing.assert_array_equal(a, b)
    assert info_am.relative_change <= info_all.relative_change
    expected = float(  # a JAX scalar: step and the statistic do not sync to the host
        sirl.mcem_relative_change(
            gmm.flatten_params(new_am.mixture, "alpha_mu"), gmm.flatten_params(state.mixture, "alpha_mu"), 1e-3
        )
    )
    assert info_am.relative_change == pytest.approx(expected, rel=1e-6)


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


# ------------------------------------------------------------------------------------ schedule, subsets


def sample_schedule(config: sirl.SIRLConfig, n_iterations: int) -> list[int]:
    """``N_t`` for ``t = 0..n_iterations-1`` by iterating :func:`sirl.next_sample_size` from ``N_0``."""
    sizes = [config.n0]
    while len(sizes) < n_iterations:
        sizes.append(sirl.next_sample_size(sizes[-1], config))
    return sizes[:n_iterations]


def test_sample_schedule_doubles_and_caps():
    assert sample_schedule(sirl.SIRLConfig(n0=10, n_max=40), 6) == [10, 20, 40, 40, 40, 40]
    assert sample_schedule(sirl.SIRLConfig(n0=10, growth=3, n_max=100), 4) == [10, 30, 90, 100]
    assert sample_schedule(sirl.SIRLConfig(n0=7, growth=1, n_max=7), 3) == [7, 7, 7]
    default = sample_schedule(sirl.SIRLConfig(), 15)
    assert default[:10] == [10 * 2**t for t in range(10)] and default[9:] == [5120] * 6


def test_fit_history_follows_schedule():
    config = analytic_config(max_iterations=5, **SMALL_N)
    result = sirl.fit(jax.random.key(14), STAGE, config=config)
    np.testing.assert_array_equal(result.history["n_samples"], [10, 20, 40, 40, 40])
    assert result.history["n_samples"].tolist() == sample_schedule(config, 5)
    assert result.state.n_samples == 40


@pytest.mark.parametrize(
    "n, eps, size", [(20, 0.95, 19), (20, 1.0, 20), (20, 0.01, 1), (3, 0.5, 2), (10, 0.3, 3), (20, 0.65, 13)]
)
def test_subset_size(n, eps, size):
    assert sirl.subset_size(n, eps) == size


def test_draw_subsets_uniform():
    n, n_samples, size = 20, 4000, 5
    w = np.asarray(sirl.draw_subsets(jax.random.key(15), n, n_samples, size))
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
    np.testing.assert_array_equal(w, sirl.draw_subsets(jax.random.key(15), n, n_samples, size))
    assert not np.array_equal(w, sirl.draw_subsets(jax.random.key(16), n, n_samples, size))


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
        sirl.SIRLConfig(**kwargs)


def test_config_accepts_valid_edges():
    sirl.SIRLConfig(eps=1.0, n0=5, n_max=5, stop_on="alpha_mu", covariance_type="diag", m_steps=1)
