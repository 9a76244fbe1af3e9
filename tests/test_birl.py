"""Tests for Bayesian IRL: the posterior (psirl.models.birl), the PolicyWalk kernel and fit_birl (psirl.irl.birl),
the result DataTree and the ``psirl fit birl`` command.

Statistical tests and their tolerances
--------------------------------------
- PolicyWalk's acceptance rule, on toy potentials with a known target:
  (a) one step from a fixed point: the frequencies of the three outcomes (up, down, stay) over independent
      chains against their exact probabilities ``0.5 * min(1, exp(-dU))`` (chi-squared, 2 dof);
  (b) stationarity: chains started *from* the grid-restricted target must still follow it after many steps
      (independent chains, so a chi-squared test is exact up to the asymptotic approximation);
  (c) ergodicity: chains started from one corner must reach the target.
  Each test passes at p > 1e-3 (a declared false-failure rate of 0.1% per test; the seeds are fixed, so the
  outcome is deterministic). The negative control replaces the rule by the ratio of the log posteriors,
  ``min(1, log p' / log p)``, and must be rejected at p < 1e-6.
- NUTS vs PolicyWalk on a 3x3 gridworld with 2 coordinate features: posterior means and standard deviations
  agree within 4 combined Monte Carlo standard errors (ArviZ ``mcse``, ESS-based). PolicyWalk samples the
  posterior restricted to its grid; with delta = 0.8 against posterior standard deviations of about 0.75 the
  lattice error of a smooth unimodal density is of order exp(-2 pi^2 sd^2 / delta^2) ~ 1e-7, negligible.
- Simulation-based calibration (slow): ranks of prior-drawn true weights among 99 thinned NUTS draws are
  uniform (chi-squared over 10 bins per weight, Bonferroni over the 2 weights at a family-wise 1%); a
  mis-specified beta must be detected at the same level.
"""

from __future__ import annotations

import functools
import json

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import MCMC
from numpyro.infer.util import initialize_model, log_density
from scipy import special, stats

from psirl import cli
from psirl.cli import main
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import gridworld
from psirl.irl import birl, birl_io
from psirl.mdp import Demos, from_dense, make_demos
from psirl.metrics import evaluate_reward, evd
from psirl.models import birl as model_birl
from psirl.planning import planning_iterations
from psirl.results import load_result, save_result


def _fit_birl(key, mdp, features, demos, *, progress=None, **options):
    """``fit_birl`` with the Ramachandran & Amir model and a :class:`BIRLConfig` of ``options``."""
    return birl.fit_birl(
        key, mdp, features, demos, model=model_birl.model, config=birl.BIRLConfig(**options), progress=progress
    )


# ---------------------------------------------------------------------------------- the log density


def _dense_q(transitions, reward, gamma, tol=1e-14):
    """Independent oracle: hard value iteration on the dense ``T[s, a, s']`` in float64 NumPy."""
    v = np.zeros(len(reward))
    while True:
        q = reward[:, None] + gamma * transitions @ v
        v_new = q.max(axis=1)
        if np.max(np.abs(v_new - v)) < tol:
            return reward[:, None] + gamma * transitions @ v_new
        v = v_new


def _hand_log_density(problem, w, *, beta, prior, scale):
    """prior + sum over valid steps of [beta Q(s, a) - logsumexp_a' beta Q(s, a')], from the dense T."""
    p = problem
    logits = beta * _dense_q(p["T"], p["F"] @ w, p["gamma"])
    log_pi = logits - special.logsumexp(logits, axis=1, keepdims=True)
    valid = p["mask"]
    log_lik = log_pi[p["states"][valid], p["actions"][valid]].sum()
    family = stats.norm if prior == "normal" else stats.laplace
    return family(0.0, scale).logpdf(w).sum() + log_lik


@pytest.fixture(scope="module")
def random_problem():
    """A random 6-state, 3-action MDP (dense Dirichlet rows), 3 features, ragged padded demos."""
    rng = np.random.default_rng(0)
    n_states, n_actions, n_features = 6, 3, 3
    transitions = rng.dirichlet(np.full(n_states, 0.5), size=(n_states, n_actions))
    features = rng.normal(size=(n_states, n_features))
    lengths = np.array([4, 2, 3])
    mask = np.arange(4)[None, :] < lengths[:, None]
    states = np.where(mask, rng.integers(0, n_states, (3, 4)), 0)
    actions = np.where(mask, rng.integers(0, n_actions, (3, 4)), 0)
    return dict(T=transitions, gamma=0.8, F=features, states=states, actions=actions, mask=mask, rng=rng)


@pytest.mark.parametrize("prior", ["normal", "laplace"])
def test_log_density_equals_hand_computation(random_problem, prior):
    p = random_problem
    beta, scale = 1.7, 0.6
    with jax.enable_x64(True):
        mdp = from_dense(p["T"], p["gamma"], dtype=jnp.float64)
        demos = make_demos(p["states"], p["actions"], p["mask"])
        features = jnp.asarray(p["F"], jnp.float64)
        for w in np.random.default_rng(1).normal(size=(3, 3)):
            expected = _hand_log_density(p, w, beta=beta, prior=prior, scale=scale)
            kwargs = dict(beta=beta, prior=prior, prior_scale=scale)
            # 600 backups: 0.8^600 ~ 1e-58, the fixed point to machine precision
            exact, _ = log_density(model_birl.model, (mdp, features, demos), {**kwargs, "n_iter": 600}, {"W": w})
            np.testing.assert_allclose(float(exact), expected, rtol=1e-12, atol=1e-10)
            # the default K = ceil(log(1e-6) / log(gamma)): each logit is off by at most
            # beta gamma^(K+1) ||r||_inf / (1 - gamma), each log-softmax term by twice that
            k = planning_iterations(p["gamma"])
            default, _ = log_density(model_birl.model, (mdp, features, demos), kwargs, {"W": w})
            bound = p["mask"].sum() * 2 * beta * p["gamma"] ** (k + 1) * np.abs(p["F"] @ w).max() / (1 - p["gamma"])
            assert abs(float(default) - expected) <= bound + 1e-12


def test_log_density_ignores_padded_steps(random_problem):
    """Padding is masked out: garbage (valid) indices in padded slots leave the density unchanged."""
    p = random_problem
    mdp = from_dense(p["T"], p["gamma"])
    features = jnp.asarray(p["F"], jnp.float32)
    clean = make_demos(p["states"], p["actions"], p["mask"])
    dirty = Demos(
        jnp.asarray(np.where(p["mask"], p["states"], 5), jnp.int32),
        jnp.asarray(np.where(p["mask"], p["actions"], 2), jnp.int32),
        jnp.asarray(p["mask"]),
    )
    w = {"W": jnp.array([0.3, -1.2, 0.8])}
    a, _ = log_density(model_birl.model, (mdp, features, clean), {}, w)
    b, _ = log_density(model_birl.model, (mdp, features, dirty), {}, w)
    assert float(a) == float(b)


def test_potential_gradient_matches_finite_differences(random_problem):
    """NUTS differentiates through value iteration (fori_loop with a static K): check reverse mode."""
    p = random_problem
    with jax.enable_x64(True):
        mdp = from_dense(p["T"], p["gamma"], dtype=jnp.float64)
        demos = make_demos(p["states"], p["actions"], p["mask"])
        args = (mdp, jnp.asarray(p["F"]), demos)
        _, potential, _, _ = initialize_model(jax.random.key(0), model_birl.model, model_args=args)
        w = jnp.array([0.4, -0.7, 1.1])
        grad = jax.grad(lambda x: potential({"W": x}))(w)
        eps = 1e-6
        numeric = [(potential({"W": w + eps * e}) - potential({"W": w - eps * e})) / (2 * eps) for e in jnp.eye(3)]
        np.testing.assert_allclose(np.asarray(grad), np.asarray(numeric), rtol=1e-6, atol=1e-8)


def test_weight_prior_validation():
    with pytest.raises(ValueError, match="unknown prior"):
        model_birl.weight_prior(2, prior="cauchy")
    with pytest.raises(ValueError, match="scale"):
        model_birl.weight_prior(2, scale=0.0)


# ------------------------------------------------------------------------------- PolicyWalk on toys

DELTA, BOUND, SD = 0.25, 2.0, 1.0
GRID_1D = np.arange(-8, 9) * DELTA  # the 17 grid points in [-R, R]


def _toy_potential(z):
    """A Gaussian ``-log p + const``; the constant 1 keeps ``log p < 0``, as real log posteriors are (the
    ratio rule of the negative control is then defined everywhere)."""
    return 0.5 * jnp.sum((z / SD) ** 2) + 1.0


class RatioPolicyWalk(birl.PolicyWalk):
    """Negative control: the published mistake, acceptance on the ratio of the log posteriors."""

    def acceptance_probability(self, potential, proposal_potential):
        return jnp.minimum(1.0, (-proposal_potential) / (-potential))


def _walk(kernel_cls, potential, init, *, steps, key, sd=None, bound=BOUND):
    """State of independent chains after ``steps`` PolicyWalk transitions, run through numpyro's MCMC."""
    kernel = kernel_cls(potential_fn=potential, step_size=DELTA, bound=bound)
    mcmc = MCMC(
        kernel,
        num_warmup=steps - 1,
        num_samples=1,
        num_chains=init.shape[0],
        chain_method="vectorized",
        progress_bar=False,
    )
    mcmc.run(key, init_params=jnp.asarray(init, jnp.float32))
    return np.asarray(mcmc.get_samples())


def _grid_target_1d():
    p = np.exp(-0.5 * (GRID_1D / SD) ** 2)
    return p / p.sum()


def _chi2_pvalue(counts, probs, min_expected=5.0):
    """Chi-squared goodness of fit; cells of probability 0 must be empty (and are dropped), cells with an
    expected count below 5 are pooled into one."""
    impossible = probs == 0
    assert counts[impossible].sum() == 0
    counts, probs = counts[~impossible], probs[~impossible]
    expected = counts.sum() * probs
    small = expected < min_expected
    if small.any():
        counts = np.append(counts[~small], counts[small].sum())
        expected = np.append(expected[~small], expected[small].sum())
    return stats.chisquare(counts, expected).pvalue


def test_metropolis_acceptance_values():
    pe = jnp.array([1.0, 1.0, 1.0, 3.0])
    new = jnp.array([0.5, 2.0, jnp.inf, 3.0])
    np.testing.assert_allclose(birl.metropolis_acceptance(pe, new), [1.0, np.exp(-1.0), 0.0, 1.0], rtol=1e-6)


@pytest.mark.parametrize(
    ("kernel_cls", "start", "detect"),
    [(birl.PolicyWalk, 0.5, False), (birl.PolicyWalk, BOUND, False), (RatioPolicyWalk, 0.5, True)],
)
def test_policywalk_one_step_probabilities(kernel_cls, start, detect):
    """From ``z``: up with ``0.5 min(1, exp(U(z) - U(z + delta)))`` (0 beyond the bound), down likewise."""
    n = 20_000
    z = _walk(kernel_cls, _toy_potential, np.full(n, start), steps=1, key=jax.random.key(3))
    moves = np.round((z - start) / DELTA).astype(int)
    counts = np.array([(moves == 1).sum(), (moves == -1).sum(), (moves == 0).sum()])
    assert counts.sum() == n

    def up(target):
        if abs(target) > BOUND + 1e-9:
            return 0.0
        return 0.5 * min(1.0, float(np.exp(_toy_potential(start) - _toy_potential(target))))

    p_up, p_down = up(start + DELTA), up(start - DELTA)
    p = _chi2_pvalue(counts, np.array([p_up, p_down, 1.0 - p_up - p_down]))
    if detect:
        assert p < 1e-6
    else:
        assert p > 1e-3
        if start == BOUND:
            assert counts[0] == 0  # never leaves the box


@pytest.mark.parametrize(("kernel_cls", "detect"), [(birl.PolicyWalk, False), (RatioPolicyWalk, True)])
def test_policywalk_preserves_the_grid_target(kernel_cls, detect):
    """4000 chains drawn from the target, 200 steps each: still the target iff the rule is right."""
    target = _grid_target_1d()
    n = 4000
    init = GRID_1D[np.asarray(jax.random.choice(jax.random.key(1), len(GRID_1D), (n,), p=jnp.asarray(target)))]
    z = _walk(kernel_cls, _toy_potential, init, steps=200, key=jax.random.key(2))
    index = z / DELTA
    np.testing.assert_array_equal(index, np.round(index))  # exactly on the grid
    assert np.abs(z).max() <= BOUND
    counts = np.bincount(np.round(index).astype(int) + 8, minlength=len(GRID_1D))
    p = _chi2_pvalue(counts, target)
    assert (p < 1e-6) if detect else (p > 1e-3)


def test_policywalk_reaches_the_target_from_a_corner():
    target = _grid_target_1d()
    z = _walk(birl.PolicyWalk, _toy_potential, np.full(4000, BOUND), steps=2000, key=jax.random.key(4))
    counts = np.bincount(np.round(z / DELTA).astype(int) + 8, minlength=len(GRID_1D))
    assert _chi2_pvalue(counts, target) > 1e-3


@pytest.mark.parametrize(("kernel_cls", "detect"), [(birl.PolicyWalk, False), (RatioPolicyWalk, True)])
def test_policywalk_two_dimensional_target(kernel_cls, detect):
    """Coordinate choice and per-coordinate bounds: an anisotropic 2-D Gaussian on a 13 x 13 grid."""
    sds, bound = jnp.array([1.0, 0.6]), 1.5

    def potential(z):
        return 0.5 * jnp.sum((z / sds) ** 2) + 1.0

    axis = np.arange(-6, 7) * DELTA
    grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    target = np.exp(-0.5 * ((grid / np.asarray(sds)) ** 2).sum(1))
    target /= target.sum()
    n = 6000
    init = grid[np.asarray(jax.random.choice(jax.random.key(5), len(grid), (n,), p=jnp.asarray(target)))]
    z = _walk(kernel_cls, potential, init, steps=300, key=jax.random.key(6), bound=bound)
    assert np.abs(z).max() <= bound
    cell = (np.round(z[:, 0] / DELTA).astype(int) + 6) * 13 + np.round(z[:, 1] / DELTA).astype(int) + 6
    p = _chi2_pvalue(np.bincount(cell, minlength=len(grid)), target)
    assert (p < 1e-6) if detect else (p > 1e-3)


def test_policywalk_arguments():
    with pytest.raises(ValueError, match="exactly one"):
        birl.PolicyWalk()
    with pytest.raises(ValueError, match="exactly one"):
        birl.PolicyWalk(model_birl.model, potential_fn=_toy_potential)
    with pytest.raises(ValueError, match="step_size"):
        birl.PolicyWalk(potential_fn=_toy_potential, step_size=0.0)
    with pytest.raises(ValueError, match="bound"):
        birl.PolicyWalk(potential_fn=_toy_potential, step_size=0.5, bound=0.1)
    mcmc = MCMC(birl.PolicyWalk(potential_fn=_toy_potential), num_warmup=1, num_samples=1, progress_bar=False)
    with pytest.raises(ValueError, match="init_params"):
        mcmc.run(jax.random.key(0))


# ---------------------------------------------------------------------- fits on a tiny gridworld

TINY_NUTS = dict(num_warmup=300, num_samples=1000)
TINY_POLICYWALK = dict(inference="policywalk", step_size=0.8, num_warmup=1000, num_samples=4000, thinning=5)


@pytest.fixture(scope="module")
def tiny():
    """3x3 gridworld, coordinate features (2 weights), gamma 0.5 (K = 20), 10 optimal demos of 5 steps."""
    world = gridworld(3, goal=(2, 2), features="coords", discount=0.5)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(1), world.mdp, policy, n=10, length=5)
    return world, demos


@pytest.fixture(scope="module")
def tiny_nuts(tiny):
    world, demos = tiny
    return _fit_birl(jax.random.key(0), world.mdp, world.features, demos, progress=False, **TINY_NUTS)


@pytest.fixture(scope="module")
def tiny_policywalk(tiny):
    world, demos = tiny
    return _fit_birl(jax.random.key(0), world.mdp, world.features, demos, progress=False, **TINY_POLICYWALK)


def test_nuts_and_policywalk_agree(tiny, tiny_nuts, tiny_policywalk):
    world, demos = tiny
    trees = [birl_io.birl_datatree(r, demos, world.features) for r in (tiny_nuts, tiny_policywalk)]
    for tree in trees:
        diag = birl_io.mcmc_diagnostics(tree)
        assert diag["rhat_max"] < 1.02 and diag["ess_bulk_min"] > 400 and diag["divergences"] == 0
    for method in ("mean", "sd"):
        draws = [tree["posterior"]["W"].values.reshape(-1, 2) for tree in trees]
        estimate = [d.mean(axis=0) if method == "mean" else d.std(axis=0) for d in draws]
        mcse = [az.mcse(tree, var_names=["W"], method=method)["W"].values for tree in trees]
        diff = np.abs(estimate[0] - estimate[1])
        assert np.all(diff < 4 * np.sqrt(mcse[0] ** 2 + mcse[1] ** 2)), (method, diff, mcse)
    assert 0.2 < float(trees[1]["sample_stats"]["acceptance_rate"].mean()) < 0.8


def test_birl_datatree_layout_and_round_trip(tiny, tiny_nuts, tmp_path):
    world, demos = tiny
    tree = birl_io.birl_datatree(tiny_nuts, demos, world.features, seed=0, log_likelihood=True)
    post = tree["posterior"]
    assert post["W"].dims == ("chain", "draw", "weight") and post["W"].shape == (4, 1000, 2)
    reward = tree["rewards"]["reward"]
    assert reward.dims == ("chain", "draw", "state") and reward.shape == (4, 1000, 9)
    np.testing.assert_allclose(
        reward.values, np.einsum("cdw,sw->cds", post["W"].values, np.asarray(world.features)), rtol=1e-6
    )
    stats_ = tree["sample_stats"]
    assert {"lp", "diverging", "acceptance_rate", "n_steps", "tree_depth"} <= set(stats_.data_vars)
    ll = tree["log_likelihood"]["demos"]
    assert ll.dims == ("chain", "draw", "demo")
    assert tree.attrs["kind"] == "psirl.result" and tree.attrs["method"] == "birl"
    assert tree.attrs["sampler"] == "nuts" and tree.attrs["seed"] == 0 and tree.attrs["n_iter"] == 20
    assert tree.attrs["converged"] == 1 and tree.attrs["rhat_max"] < 1.01 and tree.attrs["n_divergent"] == 0

    path = save_result(tree, tmp_path / "birl.nc")
    loaded = load_result(path)
    for group in ("posterior", "sample_stats", "observed_data", "log_likelihood"):
        for name, var in tree[group].data_vars.items():
            np.testing.assert_array_equal(loaded[group][name].values, var.values)
    np.testing.assert_array_equal(loaded["observed_data"]["states"].values, np.asarray(demos.states))
    assert birl_io.config_from_tree(loaded) == birl.BIRLConfig(**tiny_nuts.config)
    assert json.loads(loaded.attrs["config"])["num_samples"] == 1000
    # ArviZ reads the loaded file directly
    assert az.rhat(loaded, var_names=["W"])["W"].shape == (2,)


def test_log_likelihood_group_masks_padding_and_adds_up_to_lp(random_problem):
    """On ragged demos: prior + the per-demo log likelihood summed over demos is the sampler's log density
    ``lp`` of every draw (so padded steps add nothing), and it equals psirl.heldout's Boltzmann likelihood,
    computed independently by the batched planning core."""
    p = random_problem
    mdp = from_dense(p["T"], p["gamma"])
    demos = make_demos(p["states"], p["actions"], p["mask"])
    result = _fit_birl(
        jax.random.key(0),
        mdp,
        p["F"],
        demos,
        inference="policywalk",
        num_chains=2,
        num_warmup=5,
        num_samples=20,
        prior_scale=0.6,
        progress=False,
    )
    tree = birl_io.birl_datatree(result, demos, p["F"], log_likelihood=True)
    ll = tree["log_likelihood"]["demos"].values  # [chain, draw, demo]
    assert ll.shape == (2, 20, demos.n_demos) and np.all(ll < 0)
    prior = stats.norm(0.0, 0.6).logpdf(tree["posterior"]["W"].values).sum(-1)
    lp = tree["sample_stats"]["lp"].values
    np.testing.assert_allclose(prior + ll.sum(-1), lp, rtol=1e-5)
    from psirl.heldout import action_log_likelihoods

    rewards = tree["rewards"]["reward"].values.reshape(-1, mdp.n_states)
    mine = action_log_likelihoods(mdp, rewards, demos, likelihood="boltzmann", beta=1.0, n_iter=result.n_iter)
    np.testing.assert_allclose(mine.reshape(ll.shape), ll, rtol=1e-4, atol=1e-4)


def test_same_seed_same_draws(tiny, tiny_nuts, tiny_policywalk):
    world, demos = tiny
    again = _fit_birl(jax.random.key(0), world.mdp, world.features, demos, progress=False, **TINY_NUTS)
    np.testing.assert_array_equal(again.W, tiny_nuts.W)
    small = {**TINY_POLICYWALK, "num_samples": 200}
    a = _fit_birl(jax.random.key(5), world.mdp, world.features, demos, progress=False, **small)
    b = _fit_birl(jax.random.key(5), world.mdp, world.features, demos, progress=False, **small)
    c = _fit_birl(jax.random.key(6), world.mdp, world.features, demos, progress=False, **small)
    np.testing.assert_array_equal(a.W, b.W)
    assert not np.array_equal(a.W, c.W)
    # the walk stays on the grid delta * Z
    np.testing.assert_allclose(a.W / 0.8, np.round(a.W / 0.8), atol=1e-5)


def test_fit_birl_validation(tiny):
    world, demos = tiny
    for bad in (
        dict(inference="gibbs"),
        dict(num_chains=0),
        dict(beta=0.0),
        dict(prior="cauchy"),
        dict(step_size=-1.0),
        dict(chain_method="threads"),
        dict(step_size=0.5, bound=0.1),
    ):
        with pytest.raises(ValueError, match="BIRLConfig"):
            birl.BIRLConfig(**bad)
    with pytest.raises(ValueError, match="features"):
        _fit_birl(jax.random.key(0), world.mdp, world.features[:4], demos)
    bad_demos = make_demos(np.array([[0, 99]]), np.array([[0, 1]]))
    with pytest.raises(ValueError, match="state indices"):
        _fit_birl(jax.random.key(0), world.mdp, world.features, bad_demos)


def test_laplace_prior_fit_runs(tiny):
    world, demos = tiny
    r = _fit_birl(
        jax.random.key(0),
        world.mdp,
        world.features,
        demos,
        prior="laplace",
        num_chains=2,
        num_warmup=50,
        num_samples=50,
        progress=False,
    )
    assert r.W.shape == (2, 50, 2) and np.all(np.isfinite(r.W)) and r.config["prior"] == "laplace"


# ----------------------------------------------------------------------------------------------- CLI


def test_cli_options_are_the_config_fields():
    """``psirl fit birl``'s options come from BIRLConfig's fields: its defaults, and the flags map to fields."""
    defaults = birl.BIRLConfig()
    parser = cli.build_parser()
    args = parser.parse_args(["fit", "birl", "w.nc", "d.nc", "--out", "o.nc"])
    assert (args.inference, args.num_chains, args.draws, args.num_warmup, args.thinning) == (
        defaults.inference,
        defaults.num_chains,
        defaults.num_samples,
        defaults.num_warmup,
        defaults.thinning,
    )
    assert (args.chain_method, args.beta, args.prior, args.prior_scale, args.step_size, args.bound) == (
        defaults.chain_method,
        defaults.beta,
        defaults.prior,
        defaults.prior_scale,
        defaults.step_size,
        defaults.bound,
    )
    assert args.target_accept_prob == defaults.target_accept_prob
    flags = ["--inference", "policywalk", "--chains", "2", "--warmup", "7", "--thin", "3", "--prior", "laplace"]
    flags += ["--target-accept", "0.9", "--bound", "2.5", "--draws", "11"]
    args = parser.parse_args(["fit", "birl", "w.nc", "d.nc", "--out", "o.nc", *flags])
    assert (args.inference, args.num_chains, args.num_warmup, args.thinning, args.prior) == (
        "policywalk",
        2,
        7,
        3,
        "laplace",
    )
    assert (args.target_accept_prob, args.bound, args.draws) == (0.9, 2.5, 11)
    with pytest.raises(SystemExit):
        parser.parse_args(["fit", "birl", "w.nc", "d.nc", "--out", "o.nc", "--prior", "cauchy"])


@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("birl_cli")
    paths = {"world": d / "world.nc", "demos": d / "demos.nc", "dir": d}
    assert main(["world", "--grid-size", "4", "--n-objects", "4", "--seed", "0", "--out", str(paths["world"])]) == 0
    assert (
        main(["demos", str(paths["world"]), "--n", "10", "--length", "4", "--seed", "1", "--out", str(paths["demos"])])
        == 0
    )
    return paths


@pytest.mark.parametrize("sampler", ["nuts", "policywalk"])
def test_cli_fit_birl_then_evaluate(cli_files, capsys, sampler):
    out = cli_files["dir"] / f"birl_{sampler}.nc"
    argv = ["fit", "birl", cli_files["world"], cli_files["demos"], "--inference", sampler, "--chains", "2"]
    argv += ["--draws", "100", "--warmup", "100", "--seed", "3", "--out", out]
    assert main([str(a) for a in argv]) == 0
    tree = load_result(out)
    assert tree.attrs["method"] == "birl" and tree.attrs["sampler"] == sampler and tree.attrs["seed"] == 3
    assert tree["posterior"]["W"].shape[:2] == (2, 100)
    capsys.readouterr()
    assert main(["evaluate", str(cli_files["world"]), str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out, parse_constant=lambda t: pytest.fail(f"invalid JSON token {t}"))
    assert set(cli.FOUNDATION_METRICS) <= set(metrics)
    assert set(metrics["evd_draws"]) == {"mean", "q05", "q50", "q95"}
    assert metrics["evd_draws"]["q05"] <= metrics["evd_draws"]["q50"] <= metrics["evd_draws"]["q95"]
    assert set(metrics["mcmc"]) == {"rhat_max", "ess_bulk_min", "ess_tail_min", "divergences", "acceptance_rate"}
    # independent recomputation: foundation keys at the posterior mean, evd_draws over every draw
    from psirl.io import load_world

    world = load_world(cli_files["world"])
    rewards = tree["rewards"]["reward"].values.reshape(-1, world.mdp.n_states)
    expected = evaluate_reward(world.mdp, world.true_reward, jnp.asarray(rewards.mean(0)))
    assert metrics["evd_mean"] == pytest.approx(expected["evd_mean"], abs=1e-6)
    per_draw = np.asarray(evd(world.mdp, world.true_reward, jnp.asarray(rewards.T)).mean)
    assert metrics["evd_draws"]["mean"] == pytest.approx(float(per_draw.mean()), abs=1e-5)
    assert metrics["evd_draws"]["q95"] == pytest.approx(float(np.quantile(per_draw, 0.95)), abs=1e-5)


def test_cli_same_seed_same_result(cli_files):
    paths = [cli_files["dir"] / f"same_{i}.nc" for i in range(2)]
    for path in paths:
        argv = ["fit", "birl", cli_files["world"], cli_files["demos"], "--inference", "policywalk", "--chains", "2"]
        assert main([str(a) for a in argv + ["--draws", "50", "--warmup", "10", "--seed", "9", "--out", path]]) == 0
    a, b = (load_result(p)["posterior"]["W"].values for p in paths)
    np.testing.assert_array_equal(a, b)


def test_cli_rejects_bad_birl_settings(cli_files, capsys):
    argv = ["fit", "birl", cli_files["world"], cli_files["demos"], "--beta", "-1", "--out", cli_files["dir"] / "x.nc"]
    assert main([str(a) for a in argv]) == 1
    assert "beta must be > 0" in capsys.readouterr().err
    argv = ["fit", "birl", cli_files["world"], cli_files["demos"], "--inference", "gibbs", "--out", "x.nc"]
    assert main([str(a) for a in argv]) == 2


# ------------------------------------------------------------------------------ calibration (slow)


def _sbc_ranks(key, *, n_replications, beta_true, beta_fit, n_draws=99, warmup=200, thin=2):
    """Ranks of prior-drawn true weights among NUTS draws of the BIRL posterior, on the tiny gridworld.

    Each replication draws ``W* ~ N(0, I)``, samples 10 demos of 5 steps from the Boltzmann policy
    ``softmax(beta_true * Q_{W*})`` through the dynamics (the model's own generative story: the transitions
    do not depend on W), and runs one NUTS chain on the model with ``beta_fit``. The replications run in one
    compiled program (NumPyro's functional ``hmc(algo="NUTS")`` under ``lax.map``): the same NUTS kernel and
    the same potential as ``fit_birl``, without one compilation per replication.
    """
    from numpyro.infer.hmc import hmc

    from psirl.demos import _sample
    from psirl.planning import value_iteration

    world = gridworld(3, goal=(2, 2), features="coords", discount=0.5)
    mdp, features = world.mdp, world.features
    k = planning_iterations(mdp.discount)
    n_demos, length = 10, 5
    model = functools.partial(model_birl.model, beta=beta_fit, n_iter=k)
    shape = (n_demos, length)
    prototype = Demos(jnp.zeros(shape, jnp.int32), jnp.zeros(shape, jnp.int32), jnp.ones(shape, bool))
    _, potential_gen, _, _ = initialize_model(
        jax.random.key(0), model, model_args=(mdp, features, prototype), dynamic_args=True
    )
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_gen, algo="NUTS")

    def replication(key):
        k_w, k_demos, k_init, k_nuts = jax.random.split(key, 4)
        w_true = jax.random.normal(k_w, (features.shape[1],))
        _, q = value_iteration(mdp, features @ w_true, n_iter=k)
        policy = jax.nn.softmax(beta_true * q, axis=1)
        states, actions = _sample(k_demos, mdp, policy, mdp.init_dist, n_demos, length)
        args = (mdp, features, Demos(states, actions, jnp.ones(shape, bool)))
        z0 = {"W": jax.random.uniform(k_init, w_true.shape, minval=-2.0, maxval=2.0)}  # init_to_uniform
        state = init_kernel(z0, warmup, model_args=args, rng_key=k_nuts)

        def step(s, _):
            s = sample_kernel(s, model_args=args)
            return s, s.z["W"]

        _, trace = jax.lax.scan(step, state, None, length=warmup + n_draws * thin)
        draws = trace[warmup + thin - 1 :: thin]
        return jnp.sum(draws < w_true, axis=0)

    keys = jax.random.split(key, n_replications)
    return np.asarray(jax.jit(lambda ks: jax.lax.map(replication, ks))(keys))


@pytest.mark.slow
def test_simulation_based_calibration_of_nuts_birl():
    """Uniform ranks when the model is right; a mis-specified beta (the fit assumes a twice as rational
    expert) is detected. 500 replications each; 10 rank bins of 10 ranks; per-weight threshold 0.005
    (Bonferroni over 2 weights at a family-wise 1%). Measured: about 15 s per run of 500 replications (2 cores)."""
    alpha = 0.01 / 2
    right = _sbc_ranks(jax.random.key(123), n_replications=500, beta_true=1.0, beta_fit=1.0)
    wrong = _sbc_ranks(jax.random.key(123), n_replications=500, beta_true=1.0, beta_fit=2.0)
    assert right.min() >= 0 and right.max() <= 99
    p_right = [stats.chisquare(np.bincount(right[:, d] // 10, minlength=10)).pvalue for d in range(2)]
    p_wrong = [stats.chisquare(np.bincount(wrong[:, d] // 10, minlength=10)).pvalue for d in range(2)]
    assert min(p_right) > alpha, p_right
    assert min(p_wrong) < alpha, p_wrong
