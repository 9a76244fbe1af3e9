"""EM-MLIRL (psirl.irl.emirl): K = 1 is MaxEnt, two separated experts are recovered, the result reads in ArviZ.

References: MaxEnt's own fit (psirl.irl.maxent) from the same key and budget; MaxEnt fitted on each expert's demos
alone (what a method that knew the intents would get); the true intents for the clustering scores.
"""

from __future__ import annotations

import warnings

import jax
import numpy as np
import pytest

from psirl.cli import main
from psirl.demos import intent_policies, sample_intent_demos
from psirl.envs import objectworld
from psirl.intents import with_intents
from psirl.irl.emirl import EMIRLConfig, fit_emirl
from psirl.irl.emirl_io import emirl_datatree
from psirl.irl.maxent import PointFitConfig, fit_maxent
from psirl.mdp import make_demos
from psirl.metrics import clustering_agreement, evd, matched_evd
from psirl.results import load_result, save_result


@pytest.fixture(scope="module")
def two_experts():
    """Two well-separated experts: a linear reward and its opposite on a 6x6 objectworld (wind 0.3), 20 + 20
    optimal demos of 8 steps (intents drawn with weights 0.5, 0.5)."""
    world = with_intents(
        jax.random.key(102), objectworld(jax.random.key(2), grid_size=6, n_objects=8), 1, kind="linear"
    )
    r = np.asarray(world.true_reward)
    truth = np.stack([r, -r])
    world = world._replace(true_rewards=truth)
    demos, intent = sample_intent_demos(
        jax.random.key(7), world.mdp, intent_policies(world.mdp, truth), [0.5, 0.5], n=40, length=8
    )
    return world, truth, demos, intent


def test_emirl_one_component_equals_maxent(two_experts):
    world, _, demos, _ = two_experts
    config = EMIRLConfig(n_components=1, max_iterations=5, m_steps=20, stop_at_tol=False)
    em = fit_emirl(jax.random.key(3), world.mdp, world.features, demos, config=config)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        maxent = fit_maxent(
            jax.random.key(3),
            world.mdp,
            world.features,
            demos,
            config=PointFitConfig(epochs=100, stop_at_grad_tol=False),
        )
    np.testing.assert_allclose(em.params[0], np.asarray(maxent.params), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(em.responsibilities, 1.0)
    assert em.weights.tolist() == [1.0]


@pytest.mark.filterwarnings("ignore::psirl.irl.maxent.ConvergenceWarning")
def test_emirl_recovers_two_separated_experts(two_experts):
    world, truth, demos, intent = two_experts
    em = fit_emirl(jax.random.key(3), world.mdp, world.features, demos, config=EMIRLConfig(n_components=2))
    np.testing.assert_allclose(em.responsibilities.sum(axis=1), 1.0)
    np.testing.assert_allclose(em.weights, em.responsibilities.mean(axis=0))
    matched = matched_evd(world.mdp, truth, em.rewards)
    alone = []
    for k in range(2):
        idx = np.flatnonzero(intent == k)
        expert = make_demos(np.asarray(demos.states)[idx], np.asarray(demos.actions)[idx])
        alone.append(
            float(
                evd(world.mdp, truth[k], fit_maxent(jax.random.key(3), world.mdp, world.features, expert).reward).mean
            )
        )
    # each intent is recovered as well as by MaxEnt on that expert's demos alone, to 0.1 EVD (0.5 % of the value
    # scale span(r) / (1 - gamma) = 20)
    assert np.all(matched.evd <= np.asarray(alone) + 0.1), (matched.evd, alone)
    assert clustering_agreement(intent, em.responsibilities)["ari"] > 0.8
    # negative control: one MaxEnt reward on the pooled demos cannot serve both intents
    pooled = fit_maxent(jax.random.key(3), world.mdp, world.features, demos).reward
    assert matched_evd(world.mdp, truth, np.asarray(pooled)[None]).evd.max() > 1.0


def test_emirl_result_opens_in_arviz(two_experts, tmp_path):
    import arviz as az

    world, _, demos, _ = two_experts
    config = EMIRLConfig(n_components=2, max_iterations=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        em = fit_emirl(jax.random.key(0), world.mdp, world.features, demos, config=config)
    tree = load_result(save_result(emirl_datatree(em, demos, seed=0, mdp=world.mdp), tmp_path / "em.nc"))
    assert tree["posterior"]["W"].shape == (1, 2, world.features.shape[1])
    np.testing.assert_allclose(tree["responsibilities"]["responsibilities"].values.sum(axis=1), 1.0)
    np.testing.assert_allclose(tree["components"]["mean_reward"].values, em.weights @ em.rewards, rtol=1e-6)
    assert tree["log_likelihood"]["demos"].shape == (1, 2, demos.n_demos)
    assert len(az.summary(tree)) == world.features.shape[1]
    az.plot_trace(tree, var_names=["W"])


def test_emirl_heldout_predictive_weights_components_by_alpha(two_experts):
    from scipy.special import logsumexp

    from psirl.heldout import action_log_likelihoods, evaluate_heldout

    world, _, demos, _ = two_experts
    config = EMIRLConfig(n_components=2, max_iterations=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        em = fit_emirl(jax.random.key(0), world.mdp, world.features, demos, config=config)
    tree = emirl_datatree(em, demos, seed=0, mdp=world.mdp)
    ll = action_log_likelihoods(world.mdp, np.asarray(em.rewards), demos)  # [K, demo]
    steps = float(np.asarray(demos.lengths).sum())
    for alpha in ([0.9, 0.1], [0.0, 1.0]):
        tree["components"]["weights"].values[:] = alpha
        got = evaluate_heldout(world.mdp, tree, demos)["lpd_per_step"]
        with np.errstate(divide="ignore"):
            expected = logsumexp(np.log(alpha)[:, None] + ll, axis=0).sum() / steps
        assert got == pytest.approx(expected, rel=1e-6)
    # negative control: equal weights give another value (the components differ)
    uniform = logsumexp(np.log([0.5, 0.5])[:, None] + ll, axis=0).sum() / steps
    assert abs(uniform - expected) > 1e-3


def test_emirl_bad_input_errors(two_experts):
    world, _, demos, _ = two_experts
    with pytest.raises(ValueError, match="K must be an integer >= 1"):
        EMIRLConfig(n_components=0)
    few = make_demos(np.asarray(demos.states)[:2], np.asarray(demos.actions)[:2])
    with pytest.raises(ValueError, match="K = 3 components needs at least 3 demos, got 2"):
        fit_emirl(jax.random.key(0), world.mdp, world.features, few, config=EMIRLConfig(n_components=3))


def test_cli_fit_emirl_options_and_evaluate(tmp_path, capsys):
    w, d, out = tmp_path / "w.nc", tmp_path / "d.nc", tmp_path / "em.nc"
    assert main(["world", "--grid-size", "5", "--n-objects", "6", "--intents", "2", "--out", str(w)]) == 0
    assert main(["demos", str(w), "--n", "12", "--length", "4", "--intent-weights", "0.5,0.5", "--out", str(d)]) == 0
    assert main(["fit", "emirl", str(w), str(d), "--components", "2", "--max-iterations", "3", "--out", str(out)]) == 0
    tree = load_result(out)
    assert tree.attrs["method"] == "emirl" and '"n_components": 2' in tree.attrs["config"]
    capsys.readouterr()
    assert main(["evaluate", str(w), str(out), "--demos", str(d)]) == 0
    text = capsys.readouterr().out
    assert "matched_evd_mean" in text and "held-out responsibilities" in text and "heldout_ari" in text
    assert main(["fit", "emirl", str(w), str(d), "--components", "13", "--out", str(tmp_path / "x.nc")]) == 1
    assert "needs at least 13 demos" in capsys.readouterr().err
