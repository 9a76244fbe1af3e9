"""Tests for BIRL by SVI (psirl.irl.birl_svi): agreement with NUTS, the MAP of the delta guide, restarts,
the ELBO convergence check, the result DataTree and ``psirl fit birl --inference svi``.

Thresholds
----------
- SVI against NUTS on 5x5 and 10x10 objectworlds (20 optimal demos of length 5): reward correlation of the
  two posterior-mean rewards above :data:`MIN_CORRELATION` and energy distance of the weight draws below
  :data:`MAX_ENERGY_DISTANCE`. Measured over 10 such worlds (seeds 0-4 of each size, defaults): correlation
  >= 0.999, energy distance 0.13-0.49; the mean-field guide's standard deviations are 0.38-1.09 of
  NUTS's, which is most of the energy distance. The bounds leave room above the worst world measured.
- The delta guide against direct maximisation of the log density (SciPy L-BFGS-B on the model's own
  ``log_density`` and its gradient, float64, from several prior draws): the same log density within 0.05 nats.
"""

from __future__ import annotations

import functools
import json

import arviz as az
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density
from scipy import optimize

from psirl import checks, diagnostics, results
from psirl.cli import main
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import objectworld
from psirl.irl import birl, birl_io, birl_svi
from psirl.mdp import make_mdp
from psirl.models import birl as model_birl
from psirl.planning import planning_iterations
from psirl.results import load_result, save_result

MIN_CORRELATION = 0.98
MAX_ENERGY_DISTANCE = 0.75


def _world(n: int, seed: int):
    world = objectworld(jax.random.key(seed), grid_size=n, n_objects=2 if n == 5 else 15)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(100 + seed), world.mdp, policy, n=20, length=5)
    return world, demos


def _fit(world, demos, key=0, **options):
    config = birl.BIRLConfig(inference="svi", **options)
    return birl.fit_birl(jax.random.key(key), world.mdp, world.features, demos, model=model_birl.model, config=config)


@pytest.fixture(scope="module")
def small():
    return _world(5, 0)


@pytest.fixture(scope="module")
def small_svi(small):
    return _fit(*small)


@pytest.mark.parametrize("n, seed", [(5, 2), (10, 0)])
def test_svi_posterior_agrees_with_nuts(n, seed):
    world, demos = _world(n, seed)
    features = np.asarray(world.features)
    nuts = birl.fit_birl(
        jax.random.key(1),
        world.mdp,
        features,
        demos,
        model=model_birl.model,
        config=birl.BIRLConfig(num_chains=2, num_warmup=300, num_samples=600),
    )
    tree = birl_io.birl_datatree(nuts, demos, features, log_likelihood=False)
    assert tree.attrs["rhat_max"] < 1.05  # the reference itself mixed (one mode)
    svi = _fit(world, demos, key=2)
    w_nuts, w_svi = nuts.W.reshape(-1, features.shape[1]), svi.W.reshape(-1, features.shape[1])
    corr = np.corrcoef(features @ w_nuts.mean(0), features @ w_svi.mean(0))[0, 1]
    assert corr > MIN_CORRELATION
    assert diagnostics.energy_distance(w_nuts[::2], w_svi) < MAX_ENERGY_DISTANCE
    # a control: the prior is far from both (the distance can tell distributions apart)
    prior = np.asarray(jax.random.normal(jax.random.key(3), w_svi.shape))
    assert diagnostics.energy_distance(w_nuts[::2], prior) > 2 * MAX_ENERGY_DISTANCE


def test_delta_guide_reaches_the_map(small):
    world, demos = small
    with jax.enable_x64(True):
        m = world.mdp
        mdp = make_mdp(m.successors, m.probs, float(m.discount), m.init_dist, dtype=jnp.float64)
        features = jnp.asarray(world.features, jnp.float64)
        bound = functools.partial(model_birl.model, n_iter=planning_iterations(float(mdp.discount)))
        neg = jax.jit(jax.value_and_grad(lambda w: -log_density(bound, (mdp, features, demos), {}, {"W": w})[0]))

        def fun(w):
            value, grad = neg(jnp.asarray(w))
            return float(value), np.asarray(grad, dtype=float)

        starts = np.asarray(jax.random.normal(jax.random.key(0), (6, features.shape[1])))
        found = [optimize.minimize(fun, x0, jac=True, method="L-BFGS-B") for x0 in starts]
        best = min(found, key=lambda r: r.fun)
    svi = _fit(world, demos, guide="delta", svi_steps=2000)
    assert svi.W.shape == (1, 1, features.shape[1])
    map_lp = -best.fun
    assert float(svi.lp[0, 0]) == pytest.approx(map_lp, abs=0.05)
    np.testing.assert_allclose(svi.W[0, 0], best.x, atol=0.05)


def test_same_key_same_result(small, small_svi):
    again = _fit(*small)
    np.testing.assert_array_equal(again.W, small_svi.W)
    np.testing.assert_array_equal(again.elbo, small_svi.elbo)
    other = _fit(*small, key=1)
    assert not np.array_equal(other.W, small_svi.W)


def test_restarts_start_apart_and_the_best_is_kept(small_svi):
    config = birl.BIRLConfig()
    screen = small_svi.elbo_screen
    assert screen.shape == (config.svi_restarts, config.svi_screen_steps)
    # each restart starts from its own prior draw: their first ELBOs differ
    assert len(np.unique(np.round(screen[:, 0], 3))) == config.svi_restarts
    window = screen[:, -birl_svi.ELBO_WINDOW :].mean(axis=1)
    np.testing.assert_allclose(small_svi.restart_elbo, window, rtol=1e-6)
    assert small_svi.kept == int(np.argmax(window))
    # the kept restart's trace starts with its screening steps and runs svi_steps in all
    assert small_svi.elbo.shape == (config.svi_steps,)
    np.testing.assert_array_equal(small_svi.elbo[: config.svi_screen_steps], screen[small_svi.kept])


def test_elbo_change_and_convergence_by_hand():
    w = birl_svi.ELBO_WINDOW
    rng = np.random.default_rng(0)
    flat = -100.0 + rng.normal(0, 1.0, 2 * w)
    change, noise = birl_svi.elbo_change(flat)
    prev, last = flat[:w], flat[w:]
    assert change == pytest.approx(abs(last.mean() - prev.mean()) / abs(last.mean()))
    se = np.sqrt((last.var(ddof=1) + prev.var(ddof=1)) / w)
    assert noise == pytest.approx(birl_svi.ELBO_NOISE_Z * se / abs(last.mean()))
    assert birl_svi.elbo_converged(flat)
    rising = np.concatenate([np.full(w, -100.0), np.full(w, -90.0)]) + rng.normal(0, 0.1, 2 * w)
    assert not birl_svi.elbo_converged(rising)  # 10% in a window: a trend, far above its noise
    assert birl_svi.elbo_change(flat[: 2 * w - 1]) == (None, None)
    assert not birl_svi.elbo_converged(flat[: 2 * w - 1])


def test_datatree_layout_arviz_and_round_trip(small, small_svi, tmp_path):
    world, demos = small
    tree = birl_io.birl_datatree(small_svi, demos, world.features, seed=0)
    assert tree.attrs["method"] == "birl" and tree.attrs["inference"] == "svi" and tree.attrs["guide"] == "normal"
    assert "approximation" in tree.attrs and "variational" in tree.attrs["approximation"]
    n_draws = birl.BIRLConfig().svi_draws
    assert tree["posterior"]["W"].shape == (1, n_draws, world.features.shape[1])
    assert tree["log_likelihood"]["demos"].shape == (1, n_draws, demos.n_demos)
    assert tree["elbo"]["elbo"].shape == (birl.BIRLConfig().svi_steps,)
    # the log-likelihood group and lp are the model's own: log density = prior + sum of demo log-likelihoods
    prior = model_birl.weight_prior(world.features.shape[1]).log_prob(jnp.asarray(small_svi.W[0]))
    np.testing.assert_allclose(
        tree["sample_stats"]["lp"].values[0],
        np.asarray(prior) + tree["log_likelihood"]["demos"].values[0].sum(-1),
        rtol=1e-4,
        atol=1e-3,
    )
    table = az.summary(tree, var_names=["W"])
    assert len(table) == world.features.shape[1]
    assert not results.is_mcmc(tree)  # no R-hat / ESS checks on guide draws
    codes = {f.code for f in checks.check(tree)}
    assert not codes & {"rhat", "few_chains", "ess_bulk", "ess_tail"}
    assert diagnostics.diagnose(tree)["approximation"] == tree.attrs["approximation"]
    path = tmp_path / "svi.nc"
    save_result(tree, path)
    back = load_result(path)
    np.testing.assert_array_equal(back["posterior"]["W"].values, tree["posterior"]["W"].values)
    assert birl_io.config_from_tree(back) == birl.BIRLConfig(inference="svi")
    info = birl_io.evaluate_tree(world.mdp, world.true_reward, back)["svi"]
    assert info["restarts"] == birl.BIRLConfig().svi_restarts and 1 <= info["restarts_agreeing"] <= info["restarts"]


def test_unconverged_elbo_is_flagged(small):
    world, demos = small
    result = _fit(*small, svi_steps=200, svi_restarts=1, svi_learning_rate=0.01)  # still climbing
    tree = birl_io.birl_datatree(result, demos, world.features)
    assert tree.attrs["converged"] == 0
    found = {f.code: f for f in checks.check(tree)}
    assert "elbo_not_converged" in found and found["elbo_not_converged"].threshold == birl_svi.ELBO_REL_TOL


def test_bad_svi_settings_are_refused(small):
    with pytest.raises(ValueError, match="guide"):
        birl.BIRLConfig(inference="svi", guide="flow")
    with pytest.raises(ValueError, match="svi_restarts"):
        birl.BIRLConfig(inference="svi", svi_restarts=0)
    with pytest.raises(ValueError, match="inference"):
        birl.BIRLConfig(inference="vi")
    with pytest.raises(ValueError, match="MCMC"):
        birl.BIRLSampler(model_birl.model, birl.BIRLConfig(inference="svi"))
    with pytest.raises(ValueError, match="svi"):
        birl_svi.fit_birl_svi(
            jax.random.key(0),
            small[0].mdp,
            small[0].features,
            small[1],
            model=model_birl.model,
            config=birl.BIRLConfig(),
        )


def test_config_written_before_inference_reads_back():
    tree = type("T", (), {})()
    tree.attrs = {"config": json.dumps({"sampler": "policywalk", "num_chains": 2})}
    assert birl_io.config_from_tree(tree) == birl.BIRLConfig(inference="policywalk", num_chains=2)


def test_cli_fit_birl_svi_then_evaluate(tmp_path, capsys):
    world, demos = tmp_path / "w.nc", tmp_path / "d.nc"
    assert main(["world", "--grid-size", "4", "--n-objects", "4", "--seed", "0", "--out", str(world)]) == 0
    assert main(["demos", str(world), "--n", "10", "--length", "4", "--seed", "1", "--out", str(demos)]) == 0
    out = tmp_path / "svi.nc"
    argv = ["fit", "birl", world, demos, "--inference", "svi", "--svi-restarts", "2", "--svi-steps", "300"]
    argv += ["--svi-draws", "50", "--guide", "lowrank", "--seed", "4", "--out", out]
    assert main([str(a) for a in argv]) == 0
    tree = load_result(out)
    assert tree.attrs["inference"] == "svi" and tree.attrs["guide"] == "lowrank" and tree.attrs["seed"] == 4
    assert tree["posterior"]["W"].shape[:2] == (1, 50) and tree["elbo"]["elbo"].shape == (300,)
    capsys.readouterr()
    assert main(["evaluate", str(world), str(out), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert set(metrics["svi"]) >= {"elbo_final", "elbo_converged", "restarts", "restarts_agreeing"}
    assert "mcmc" not in metrics
    assert main(["diagnose", str(out)]) == 0
    assert "approximation: variational" in capsys.readouterr().out
