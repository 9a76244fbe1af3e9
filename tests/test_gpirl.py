"""GPIRL (psirl.irl.gpirl, psirl.irl.gpirl_io): the GP algebra against a dense solve, the objective against
NumPy/SciPy, its gradient against finite differences, the fit's determinism and bookkeeping, the result file
(ArviZ, transfer to new features), the diagnostics, the command line, and (slow) GPIRL against linear MaxEnt
on discrete-feature levine objectworlds."""

from __future__ import annotations

import dataclasses
import json

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from psirl.checks import check
from psirl.cli import main
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import gridworld, objectworld
from psirl.irl.first_stage import maxent_log_g, reward_gradient
from psirl.irl.gpirl import (
    GPIRLConfig,
    GPParams,
    ard_kernel,
    fit_gpirl,
    flatten_params,
    gp_reward,
    gp_reward_model,
    gpirl_data,
    gpirl_objective,
    inducing_states,
    objective_terms,
    restarts_agreeing,
    unflatten_params,
)
from psirl.irl.gpirl_io import gpirl_datatree, result_on_features, reward_on_features
from psirl.likelihood import demo_counts, weighted_counts
from psirl.mdp import dense_transitions, make_demos
from psirl.results import load_result, save_result

#: A fit small enough for the default suite: few inducing points, two restarts, a short L-BFGS budget.
SMALL = GPIRLConfig(n_inducing=8, n_restarts=2, max_iterations=15)


def _random_params(rng, n_features, m, dtype=np.float64) -> GPParams:
    return GPParams(
        jnp.asarray(np.log(rng.uniform(0.2, 2.0, n_features)), dtype),
        jnp.asarray(np.log(1.7), dtype),
        jnp.asarray(rng.normal(size=m), dtype),
    )


def _np_kernel(x, y, lam, beta, noise, same):
    """The paper's kernel, entry by entry."""
    k = np.zeros((len(x), len(y)))
    for i in range(len(x)):
        for j in range(len(y)):
            distinct = not (same and i == j)
            k[i, j] = beta * np.exp(-0.5 * np.sum(lam * ((x[i] - y[j]) ** 2 + (noise if distinct else 0.0))))
    return k


@pytest.fixture(scope="module")
def tiny():
    """A 3x3 gridworld with coordinate features and 4 ragged demos (float64 arrays)."""
    world = gridworld(3, goal=(2, 2), wind=0.2, features="coords")
    states = np.array([[0, 1, 2, 5], [3, 4, 5, 8], [6, 7, 8, 8], [0, 3, 0, 0]])
    actions = np.array([[0, 0, 1, 1], [0, 0, 1, 4], [0, 0, 4, 4], [1, 3, 0, 0]])
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 0, 0]], bool)
    return world, make_demos(states, actions, mask)


@pytest.fixture(scope="module")
def small_fit():
    """A levine objectworld (6x6, discrete features), 6 demos, and a SMALL fit of them."""
    world = objectworld(jax.random.key(0), preset="levine", grid_size=6, features="discrete")
    demos = sample_demos(jax.random.key(1), world.mdp, optimal_policy(world.mdp, world.true_reward), n=6, length=5)
    return world, demos, fit_gpirl(jax.random.key(2), world.mdp, world.features, demos, config=SMALL)


# ------------------------------------------------------------------------------------------ GP algebra


def test_ard_kernel_is_the_papers_formula(x64):
    rng = np.random.default_rng(0)
    x, y, lam = rng.normal(size=(5, 3)), rng.normal(size=(4, 3)), rng.uniform(0.1, 2, 3)
    np.testing.assert_allclose(ard_kernel(x, y, lam, 1.3, noise=0.1), _np_kernel(x, y, lam, 1.3, 0.1, False), 1e-12)
    k_uu = np.asarray(ard_kernel(x, x, lam, 1.3, noise=0.1, same=True))
    np.testing.assert_allclose(k_uu, _np_kernel(x, x, lam, 1.3, 0.1, True), rtol=1e-12)
    assert np.allclose(np.diag(k_uu), 1.3) and np.all(k_uu[~np.eye(5, dtype=bool)] < 1.3)


def test_gp_reward_matches_dense_solve(x64):
    """r = K_ru K_uu^-1 u, the GP posterior mean of the inducing values, by a direct dense solve."""
    rng = np.random.default_rng(1)
    features, x_u = rng.normal(size=(20, 3)), rng.normal(size=(6, 3))
    params = _random_params(rng, 3, 6)
    lam, beta = np.exp(np.asarray(params.log_lambda)), float(np.exp(params.log_beta))
    k_uu = _np_kernel(x_u, x_u, lam, beta, 0.05, True) + 1e-8 * beta * np.eye(6)
    expected = _np_kernel(features, x_u, lam, beta, 0.05, False) @ np.linalg.solve(k_uu, np.asarray(params.u))
    got = gp_reward(params, features, x_u, noise=0.05, jitter=1e-8)
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
    # the reward model over flat parameters is the same function (transfer goes through it)
    model = gp_reward_model(x_u, noise=0.05, jitter=1e-8)
    flat = flatten_params(params)
    np.testing.assert_allclose(model.apply(unflatten_params(flat, 3), jnp.asarray(features)), expected, rtol=1e-9)


# -------------------------------------------------------------------------------------------- objective


def _np_soft_backups(t, r, horizon):
    """Finite-horizon undiscounted soft VI on dense T: V[t, s] (V[H] = 0) and log pi[t, s, a]."""
    v = np.zeros((horizon + 1, t.shape[0]))
    log_pi = np.zeros((horizon,) + t.shape[:2])
    for k in range(horizon - 1, -1, -1):
        q = r[:, None] + t @ v[k + 1]
        v[k] = logsumexp(q, axis=1)
        log_pi[k] = q - v[k][:, None]
    return v, log_pi


def _np_objective(world, demos, params, x_u, config, scale):
    """The GPIRL objective in NumPy/SciPy, ragged demos scored from time H - L."""
    lam, beta, u = np.exp(np.asarray(params.log_lambda)), float(np.exp(params.log_beta)), np.asarray(params.u)
    features = np.asarray(world.features, float)
    k_uu = _np_kernel(x_u, x_u, lam, beta, config.noise, True) + config.jitter * beta * np.eye(len(u))
    r = _np_kernel(features, x_u, lam, beta, config.noise, False) @ np.linalg.solve(k_uu, u)
    s, a, mask = np.asarray(demos.states), np.asarray(demos.actions), np.asarray(demos.mask)
    horizon = s.shape[1]
    v, log_pi = _np_soft_backups(dense_transitions(world.mdp).astype(float), r, horizon)
    log_g = 0.0
    for i in range(len(s)):
        length = int(mask[i].sum())
        offset = horizon - length
        if config.likelihood == "causal":
            log_g += sum(log_pi[offset + k, s[i, k], a[i, k]] for k in range(length))
        else:
            log_g += r[s[i, :length]].sum() - v[offset, s[i, 0]]
    gp_prior = multivariate_normal(np.zeros(len(u)), k_uu).logpdf(u)
    penalty = -0.5 * config.correlation_penalty * np.sum(np.linalg.inv(k_uu) ** 2)
    return scale * log_g + gp_prior - np.sum(np.log(lam + 1.0)) + penalty


@pytest.mark.parametrize("likelihood", ["causal", "maxent"])
@pytest.mark.parametrize("scale", ["sum", "mean"])
def test_objective_matches_numpy(tiny, likelihood, scale, x64):
    world, demos = tiny
    rng = np.random.default_rng(2)
    features = jnp.asarray(world.features, jnp.float64)
    x_u = np.asarray(features)[[0, 4, 8, 2]]
    params = _random_params(rng, features.shape[1], 4)
    config = GPIRLConfig(likelihood=likelihood, gradient_scale=scale, jitter=1e-6, correlation_penalty=0.3)
    data = gpirl_data(world.mdp, features, x_u, demos, gradient_scale=scale)
    expected = _np_objective(world, demos, params, x_u, config, 1.0 if scale == "sum" else 1.0 / demos.n_demos)
    # float64 throughout; K_uu with jitter 1e-6 has a condition number near 1e6, so solves agree to ~1e-10
    assert float(gpirl_objective(params, data, config)) == pytest.approx(expected, rel=1e-8)
    assert float(sum(objective_terms(params, data, config))) == pytest.approx(expected, rel=1e-8)


@pytest.mark.parametrize("likelihood", ["causal", "maxent"])
def test_gradient_matches_finite_differences(tiny, likelihood, x64):
    world, demos = tiny
    rng = np.random.default_rng(3)
    features = jnp.asarray(world.features, jnp.float64)
    x_u = np.asarray(features)[[0, 4, 8, 2, 6]]
    config = GPIRLConfig(likelihood=likelihood, jitter=1e-6)
    data = gpirl_data(world.mdp, features, x_u, demos, gradient_scale="sum")
    flat = flatten_params(_random_params(rng, features.shape[1], 5))

    def f(v):
        return gpirl_objective(unflatten_params(v, features.shape[1]), data, config)

    grad = np.asarray(jax.grad(f)(flat))
    h = 1e-6
    numeric = np.array([(f(flat.at[i].add(h)) - f(flat.at[i].add(-h))) / (2 * h) for i in range(flat.size)])
    np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-6)


def test_maxent_log_g_gradient_is_the_reward_gradient(tiny, x64):
    """jax.grad through maxent_log_g is reward_gradient's pullback of the analytic d log g / d r."""
    world, demos = tiny
    features = jnp.asarray(world.features, jnp.float64)
    counts = demo_counts(demos, world.mdp.n_states, dtype=features.dtype)
    empirical, starts = weighted_counts(counts, jnp.ones((demos.n_demos, 1), features.dtype))
    w = jnp.array([0.3, -0.7], jnp.float64)[: features.shape[1]]

    def reward_of(p):
        return jnp.tanh(features @ p)[:, None]  # a nonlinear model, so the pullback matters

    value, grad = jax.value_and_grad(lambda p: maxent_log_g(world.mdp, reward_of(p), empirical, starts)[0])(w)
    expected_grad, expected_log_g = reward_gradient(reward_of, world.mdp, w, empirical, starts)
    np.testing.assert_allclose(value, expected_log_g[0], rtol=1e-12)
    np.testing.assert_allclose(grad, expected_grad, rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------------------------- the fit


def test_inducing_states_are_the_visited_ones_topped_up():
    features = np.repeat(np.eye(4), 3, axis=0)  # 12 states, 4 distinct feature vectors
    demos = make_demos(np.array([[0, 1, 2]]), np.zeros((1, 3), int))  # visits one feature vector 3 times
    chosen = inducing_states(jax.random.key(0), features, demos, n_inducing=3)
    assert len(chosen) == 3 and 0 in chosen  # the visited vector (its first state), then new vectors only
    assert len({features[s].tobytes() for s in chosen}) == 3
    assert len(inducing_states(jax.random.key(0), features, demos, n_inducing=64)) == 4  # every distinct vector
    many = make_demos(np.array([[0, 3, 6, 9]]), np.zeros((1, 4), int))
    assert list(inducing_states(jax.random.key(0), features, many, n_inducing=1)) == [0, 3, 6, 9]  # all visited


def test_same_key_same_result(small_fit):
    world, demos, first = small_fit
    again = fit_gpirl(jax.random.key(2), world.mdp, world.features, demos, config=SMALL)
    np.testing.assert_array_equal(again.reward, first.reward)
    np.testing.assert_array_equal(again.objective, first.objective)
    np.testing.assert_array_equal(again.inducing, first.inducing)


def test_fit_bookkeeping(small_fit):
    world, _, result = small_fit
    assert result.objective.shape == (SMALL.n_restarts, SMALL.max_iterations + 1)
    for r in range(SMALL.n_restarts):
        trace = result.objective[r, : result.n_iterations[r]]
        assert np.all(np.isfinite(trace)) and np.all(np.isnan(result.objective[r, result.n_iterations[r] :]))
        assert np.all(np.diff(trace) >= -1e-4 * np.abs(trace[:-1]))  # the line search never lets J fall
        assert result.final_objective[r] == trace[-1]
    assert result.best == int(np.argmax(result.final_objective))
    assert result.final_objective[result.best] == pytest.approx(sum(result.terms), rel=1e-5)
    assert np.asarray(result.reward).shape == (world.mdp.n_states,)
    assert result.inducing_features.shape == (len(result.inducing), world.features.shape[1])


def test_bad_input_is_refused(small_fit):
    world, demos, _ = small_fit
    with pytest.raises(ValueError, match="n_inducing must be >= 1"):
        GPIRLConfig(n_inducing=0)
    with pytest.raises(ValueError, match="likelihood"):
        GPIRLConfig(likelihood="boltzmann")
    with pytest.raises(ValueError, match="jitter"):
        GPIRLConfig(jitter=float("nan"))
    bad = np.array(world.features, dtype=float)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fit_gpirl(jax.random.key(0), world.mdp, bad, demos, config=SMALL)
    with pytest.raises(ValueError, match="features must have shape"):
        fit_gpirl(jax.random.key(0), world.mdp, np.asarray(world.features)[:-1], demos, config=SMALL)


def test_restarts_agreeing_counts_within_tolerance():
    assert restarts_agreeing([-100.0, -100.05, -130.0, np.nan]) == 2
    assert restarts_agreeing([np.nan]) == 0


# -------------------------------------------------------------------------------------- the result file


def test_datatree_round_trip_arviz_and_transfer(small_fit, tmp_path):
    world, demos, result = small_fit
    tree = gpirl_datatree(result, demos, seed=2, mdp=world.mdp)
    path = save_result(tree, tmp_path / "gpirl.nc")
    loaded = load_result(path)
    assert json.loads(loaded.attrs["config"])["n_inducing"] == SMALL.n_inducing
    table = az.summary(loaded, var_names=["W", "lambda", "beta", "u"], round_to="none")
    assert len(table) == np.asarray(loaded["posterior"]["W"]).size + 1 + loaded["posterior"].sizes["feature"] + len(
        result.inducing
    )
    np.testing.assert_allclose(loaded["rewards"]["reward"].values[0, 0], result.reward)
    # the reward on the training features is the stored one; on a new layout it is the GP mean there
    np.testing.assert_allclose(reward_on_features(loaded, world.features), result.reward, rtol=1e-5, atol=1e-5)
    other = objectworld(jax.random.key(9), preset="levine", grid_size=7, features="discrete")
    assert other.features.shape[1] != world.features.shape[1]  # discrete features grow with N
    with pytest.raises(ValueError, match="features"):
        reward_on_features(loaded, other.features)
    same_kind = objectworld(jax.random.key(9), preset="levine", grid_size=6, features="discrete")
    moved = result_on_features(loaded, same_kind.features)
    expected = gp_reward(
        result.params, same_kind.features, result.inducing_features, noise=SMALL.noise, jitter=SMALL.jitter
    )
    np.testing.assert_allclose(moved["rewards"]["reward"].values[0, 0], expected, rtol=1e-5, atol=1e-5)
    assert "log_likelihood" not in moved.children and "log_likelihood" in loaded.children


def test_diagnostics_report_lbfgs_and_restarts(small_fit):
    world, demos, result = small_fit
    tree = gpirl_datatree(result, demos)
    codes = {w.code for w in check(tree)}
    assert "nonfinite_values" not in codes  # traces are NaN past their ends, by design
    converged = tree.copy(deep=True)
    converged["optimization"].attrs.update(converged=1, restarts_agreeing=2)
    assert not {"lbfgs_not_converged", "restarts_disagree"} & {w.code for w in check(converged)}
    planted = tree.copy(deep=True)
    planted["optimization"].attrs.update(converged=0, restarts_agreeing=1)
    assert {"lbfgs_not_converged", "restarts_disagree"} <= {w.code for w in check(planted)}


# ------------------------------------------------------------------------------------------ command line


def test_cli_fit_evaluate_diagnose(tmp_path, capsys):
    def run(*argv):
        code = main([str(a) for a in argv])
        out, err = capsys.readouterr()
        assert code == 0, err
        return out, err

    world, other, demos, fit = (tmp_path / n for n in ("world.nc", "other.nc", "demos.nc", "gpirl.nc"))
    layout = ["--preset", "levine", "--grid-size", 5, "--features", "discrete"]
    run("world", *layout, "--seed", 0, "--out", world)
    run("world", *layout, "--seed", 3, "--out", other)
    run("demos", world, "--n", 6, "--length", 4, "--seed", 1, "--out", demos)
    options = ["--n-inducing", 6, "--n-restarts", 2, "--max-iterations", 10]
    run("fit", "gpirl", world, demos, *options, "--seed", 4, "--out", fit)
    tree = load_result(fit)
    assert tree.attrs["method"] == "gpirl" and json.loads(tree.attrs["config"])["max_iterations"] == 10
    own = json.loads(run("evaluate", world, fit, "--json")[0])
    moved = json.loads(run("evaluate", other, fit, "--json")[0])  # another layout: the reward moves there
    assert {"evd_mean", "reward_correlation"} <= set(own) and {"evd_mean", "reward_correlation"} <= set(moved)
    assert own["evd_mean"] != moved["evd_mean"]
    report = json.loads(run("diagnose", fit, "--json")[0])
    assert report["method"] == "gpirl" and "W[0]" in report["summary"]
    run("diagnose", fit, "--plots", tmp_path / "plots", "--world", world)
    assert (tmp_path / "plots" / "optimization.png").is_file() and (tmp_path / "plots" / "reward.png").is_file()
    help_text = " ".join(run("fit", "gpirl", "--help")[0].split())  # options generated from GPIRLConfig's fields
    assert "--n-inducing N_INDUCING" in help_text and "--likelihood {causal,maxent}" in help_text
    assert main(["fit", "gpirl", str(world), str(demos), "--n-inducing", "0", "--out", str(tmp_path / "x.nc")]) != 0


# ----------------------------------------------------------------------------------------------- slow


@pytest.mark.slow
def test_gpirl_beats_linear_maxent_on_discrete_levine_worlds():
    """On discrete-feature levine objectworlds (16x16, 32 demos of length 8) the true reward is a nonlinear
    function of the indicators (an AND of two distance thresholds): GPIRL's reward correlates better with it
    than converged linear MaxEnt's on most of 5 worlds (the full EVD-vs-demos figure is the experiment's)."""
    import warnings

    from psirl.irl.maxent import fit_maxent
    from psirl.metrics import evaluate_reward

    config = dataclasses.replace(GPIRLConfig(), n_restarts=2)
    wins = []
    for seed in range(5):
        world = objectworld(jax.random.key(seed), preset="levine", grid_size=16, features="discrete")
        policy = optimal_policy(world.mdp, world.true_reward)
        demos = sample_demos(jax.random.key(100 + seed), world.mdp, policy, n=32, length=8)
        gp = fit_gpirl(jax.random.key(seed), world.mdp, world.features, demos, config=config)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            linear = fit_maxent(jax.random.key(seed), world.mdp, world.features, demos)
        corr_gp = evaluate_reward(world.mdp, world.true_reward, gp.reward)["reward_correlation"]
        corr_linear = evaluate_reward(world.mdp, world.true_reward, linear.reward)["reward_correlation"]
        wins.append(corr_gp > corr_linear)
    assert sum(wins) >= 4, wins
