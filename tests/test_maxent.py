"""Tests for psirl.irl.maxent (MaxEnt and Deep MaxEnt IRL) and the point-fit DataTree I/O (psirl.irl.point_io).

References: EVD against the true reward (recovery), a NumPy soft value iteration and forward recursion on the
dense ``T[s, a, s']`` for the exact MaxEnt update (feature-count difference), and a save/load round trip.

World: 5x5 gridworld, goal (reward 1) at the corner (4, 4), wind 0.1, gamma 0.9, 50 optimal demos of
length 8. Every fit compiles once (~1 s), so the module shares fits through fixtures.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from scipy.special import logsumexp

from psirl import rewards
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import gridworld
from psirl.io import save_demos
from psirl.irl.maxent import PointFitConfig, fit_deep_maxent, fit_maxent, fit_point
from psirl.irl.point_io import point_fit_datatree
from psirl.mdp import dense_transitions
from psirl.metrics import evd
from psirl.results import load_result, save_result

N_DEMOS, LENGTH = 50, 8
# MaxEnt: plain gradient ascent with a small rate (the paper's optimiser), long enough to converge here.
SGD = PointFitConfig(epochs=100, learning_rate=0.01, optimizer="sgd")
# Deep MaxEnt: adam at 0.01. (At 0.05 the MLP drives the maxent-form likelihood far up — it is unbounded
# above on stochastic dynamics with finite demos — and over-fits: EVD 0.18 instead of ~0.)
ADAM = PointFitConfig(epochs=100, learning_rate=0.01, optimizer="adam")
# Recovery threshold: 10% of the EVD of the zero reward (whose greedy policy is "always right"; EVD 4.6
# here). Measured: MaxEnt reaches ~4e-5 and Deep MaxEnt ~0 with these settings, while only 1.6% of 1000
# standard-normal random rewards get under this bar (their mean EVD is 5.9), so passing it means recovery.
RECOVERY_FRACTION = 0.1


@pytest.fixture(scope="module")
def problem():
    gw = gridworld(5, goal=(4, 4), wind=0.1, discount=0.9, features="onehot")
    demos = sample_demos(jax.random.key(1), gw.mdp, optimal_policy(gw.mdp, gw.true_reward), n=N_DEMOS, length=LENGTH)
    coords = gridworld(5, goal=(4, 4), wind=0.1, discount=0.9, features="coords").features
    return gw, demos, coords


@pytest.fixture(scope="module")
def maxent_fit(problem):
    gw, demos, _ = problem
    return fit_maxent(jax.random.key(10), gw.mdp, gw.features, demos, config=SGD)


@pytest.fixture(scope="module")
def zero_evd(problem):
    gw, _, _ = problem
    return float(evd(gw.mdp, gw.true_reward, jnp.zeros(gw.mdp.n_states)).mean)


# ------------------------------------------------------------------------------- NumPy references


def np_soft_policy(t, r, horizon):
    """Finite-horizon undiscounted soft VI on dense T: ``V[t, s]`` (V[H] = 0) and ``pi[t, s, a]``."""
    v = np.zeros((horizon + 1, t.shape[0]))
    pi = np.zeros((horizon,) + t.shape[:2])
    for k in range(horizon - 1, -1, -1):
        q = r[:, None] + t @ v[k + 1]
        v[k] = logsumexp(q, axis=1)
        pi[k] = np.exp(q - v[k][:, None])
    return v, pi


def np_maxent_step(t, features, demos, w):
    """``(log g, grad_w)`` of the maxent form for ``r = F w``: ``grad_w = F^T (empirical - expected)``."""
    s = np.asarray(demos.states)
    n, horizon = s.shape  # all demos have full length here
    r = features @ w
    v, pi = np_soft_policy(t, r, horizon)
    empirical = np.bincount(s.ravel(), minlength=t.shape[0]).astype(float)
    expected = np.zeros(t.shape[0])
    for i in range(n):
        d = np.zeros(t.shape[0])
        d[s[i, 0]] = 1.0
        for k in range(horizon):
            expected += d
            d = np.einsum("s,sa,sap->p", d, pi[k], t)
    log_g = r[s].sum() - v[0, s[:, 0]].sum()
    return log_g, features.T @ (empirical - expected)


# ------------------------------------------------------------------------------------------ recovery


def test_maxent_recovers_a_good_policy(problem, maxent_fit, zero_evd):
    gw, _, _ = problem
    assert zero_evd > 1.0
    e = evd(gw.mdp, gw.true_reward, maxent_fit.reward)
    assert float(e.mean) < RECOVERY_FRACTION * zero_evd
    assert maxent_fit.method == "maxent" and maxent_fit.reward_model == "linear"
    assert maxent_fit.reward.shape == (gw.mdp.n_states,) and maxent_fit.params.shape == (gw.mdp.n_states,)
    assert maxent_fit.log_likelihood.shape == maxent_fit.grad_norm.shape == (SGD.epochs,)
    assert int(jnp.argmax(maxent_fit.reward)) == 4 + 5 * 4  # the goal gets the highest reward


def test_deep_maxent_recovers_a_good_policy(problem, zero_evd):
    gw, demos, _ = problem
    fit = fit_deep_maxent(jax.random.key(11), gw.mdp, gw.features, demos, config=ADAM, hidden=(16, 16))
    assert fit.method == "deepmaxent" and fit.reward_model == "mlp(16, 16)"
    assert float(evd(gw.mdp, gw.true_reward, fit.reward).mean) < RECOVERY_FRACTION * zero_evd
    assert float(fit.log_likelihood[-1]) > float(fit.log_likelihood[0])


def test_sgd_log_likelihood_increases(maxent_fit):
    ll = np.asarray(maxent_fit.log_likelihood)
    assert np.isfinite(ll).all()
    assert np.mean(np.diff(ll) >= 0) >= 0.9  # (mostly) monotone for small-step gradient ascent
    # and it moves a lot: per demo (the default mean scale) from about -12.9 to -8.1 here (the sum scale's
    # -640 to -240 over the 50 demos, at 50 times the step)
    assert ll[-1] > ll[0] + 2.0
    gn = np.asarray(maxent_fit.grad_norm)
    assert gn[-1] < gn[0]


# ----------------------------------------------------------------------------- the exact update


@pytest.mark.parametrize("scale", ["sum", "mean"])
def test_linear_sgd_steps_are_feature_count_differences(problem, scale):
    """fit_point with sgd takes ``w <- w + lr c F^T (empirical - expected)``, ``c = 1`` on the sum scale and
    ``1/n`` on the mean scale (as the NumPy MaxEnt that divides by the number of trajectories), and records
    ``c log g``: checked step by step in NumPy."""
    gw, demos, coords = problem
    config = PointFitConfig(epochs=3, learning_rate=0.01, optimizer="sgd", gradient_scale=scale)
    c = 1.0 if scale == "sum" else 1.0 / N_DEMOS
    model = rewards.linear(coords.shape[1], init_scale=config.init_scale)
    fit = fit_point(jax.random.key(12), gw.mdp, coords, demos, model, config=config)
    w = np.asarray(rewards.flat(model, jax.random.key(12))[0], np.float64)
    np.testing.assert_allclose(w, np.asarray(jax.random.normal(jax.random.key(12), (2,))), rtol=1e-6)
    t, f = dense_transitions(gw.mdp), np.asarray(coords, np.float64)
    n_steps = N_DEMOS * LENGTH
    for epoch in range(config.epochs):
        log_g, grad = np_maxent_step(t, f, demos, w)
        # float32 fit vs float64 NumPy: relative agreement ~1e-6; 1e-4 leaves room for the sums over 400 steps
        assert float(fit.log_likelihood[epoch]) == pytest.approx(c * log_g, rel=1e-4)
        assert float(fit.grad_norm[epoch]) == pytest.approx(np.linalg.norm(grad) / n_steps, rel=1e-4)
        w = w + config.learning_rate * c * grad
    np.testing.assert_allclose(np.asarray(fit.params), w, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(fit.reward), f @ w, rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------------------------- determinism


def test_same_key_same_result_different_key_different_init(problem, maxent_fit):
    gw, demos, _ = problem
    again = fit_maxent(jax.random.key(10), gw.mdp, gw.features, demos, config=SGD)
    np.testing.assert_array_equal(np.asarray(again.params), np.asarray(maxent_fit.params))
    np.testing.assert_array_equal(np.asarray(again.log_likelihood), np.asarray(maxent_fit.log_likelihood))
    np.testing.assert_array_equal(np.asarray(again.grad_norm), np.asarray(maxent_fit.grad_norm))
    other = fit_maxent(jax.random.key(13), gw.mdp, gw.features, demos, config=SGD)
    assert float(other.log_likelihood[0]) != float(maxent_fit.log_likelihood[0])  # a different start
    assert not np.allclose(np.asarray(other.params), np.asarray(maxent_fit.params))


def test_point_fit_config_validation():
    for bad in (
        dict(epochs=0),
        dict(epochs=-3),
        dict(learning_rate=0.0),
        dict(learning_rate=-0.1),
        dict(optimizer="rmsprop"),
        dict(init_scale=0.0),
    ):
        with pytest.raises(ValueError):
            PointFitConfig(**bad)
    default, paper = PointFitConfig(), PointFitConfig.paper()
    assert (default.optimizer, default.learning_rate, default.stop_at_grad_tol) == ("adam", 0.05, True)
    assert (paper.epochs, paper.learning_rate, paper.optimizer, paper.stop_at_grad_tol) == (20, 0.01, "sgd", False)


# ---------------------------------------------------------------------------------------------- I/O


def test_point_fit_datatree_round_trip(problem, maxent_fit, tmp_path):
    _, demos, _ = problem
    tree = point_fit_datatree(maxent_fit, demos, seed=10)
    path = save_result(tree, tmp_path / "maxent.nc")
    loaded = load_result(path)
    xr.testing.assert_identical(loaded, tree)
    np.testing.assert_array_equal(loaded["posterior"]["W"].values[0, 0], np.asarray(maxent_fit.params))
    np.testing.assert_array_equal(loaded["rewards"]["reward"].values[0, 0], np.asarray(maxent_fit.reward))
    opt = loaded["optimization"]
    np.testing.assert_array_equal(opt["log_likelihood"].values, np.asarray(maxent_fit.log_likelihood))
    np.testing.assert_array_equal(opt["grad_norm"].values, np.asarray(maxent_fit.grad_norm))
    obs = loaded["observed_data"]
    np.testing.assert_array_equal(obs["states"].values, np.asarray(demos.states))
    np.testing.assert_array_equal(obs["actions"].values, np.asarray(demos.actions))
    np.testing.assert_array_equal(obs["mask"].values.astype(bool), np.asarray(demos.mask))
    attrs = loaded.attrs
    assert attrs["kind"] == "psirl.result" and attrs["method"] == "maxent"
    assert (
        json.loads(attrs["config"])
        == maxent_fit.config
        == {
            "epochs": 100,
            "learning_rate": 0.01,
            "optimizer": "sgd",
            "init_scale": 1.0,
            "grad_tol": 1e-3,
            "stop_at_grad_tol": True,
            "gradient_scale": "mean",
        }
    )
    assert int(attrs["seed"]) == 10 and attrs["reward_model"] == "linear"
    assert int(opt.attrs["converged"]) == int(maxent_fit.converged)


def test_load_result_errors(problem, maxent_fit, tmp_path):
    _, demos, _ = problem
    with pytest.raises(FileNotFoundError):
        load_result(tmp_path / "missing.nc")
    corrupt = tmp_path / "corrupt.nc"
    corrupt.write_bytes(b"\x89HDF\r\n\x1a\n this is not really a netCDF file" * 10)
    with pytest.raises(ValueError, match="not a valid netCDF"):
        load_result(corrupt)
    # a truncated real result file is corrupt too
    good = save_result(point_fit_datatree(maxent_fit, demos, seed=1), tmp_path / "good.nc")
    truncated = tmp_path / "truncated.nc"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ValueError):
        load_result(truncated)
    # a valid netCDF file that is not a result (a demos file)
    with pytest.raises(ValueError, match="not a psirl result"):
        load_result(save_demos(demos, tmp_path / "demos.nc"))
