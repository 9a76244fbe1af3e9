"""Held-out metrics (psirl.heldout) against values computed by hand on a 2-state MDP.

The MDP: states {0, 1}, action 0 stays, action 1 switches (deterministic), gamma 0.5. Two reward draws,
``[log 3, 0]`` and ``[0, 0]``. Demos (padded horizon H = 2):

- A: states (0, 1), actions (switch, stay), length 2;
- B: states (1, 0), actions (switch, stay), length 2;
- C: state 0, action stay, length 1 (scored with the horizon-1 values: a uniform soft policy).

Soft policy (finite horizon 2, undiscounted): ``V_1 = r + log 2``, ``pi_0(switch | 0) = e^{r1} / (e^{r0} + e^{r1})``
(1/4 under draw 1, 1/2 under draw 2), ``pi_0(switch | 1) = e^{r0} / (e^{r0} + e^{r1})`` (3/4, 1/2), ``pi_1`` uniform.
So p(A) = 1/8, 1/4; p(B) = 3/8, 1/4; p(C) = 1/2, 1/2.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_likelihood

from psirl import heldout
from psirl.demos import sample_demos
from psirl.likelihood import (
    boltzmann_log_likelihoods,
    causal_log_likelihood,
    demo_log_likelihoods,
    maxent_log_likelihood,
)
from psirl.mdp import from_dense, make_demos
from psirl.models import birl as birl_model
from psirl.planning import planning_iterations

LOG3 = math.log(3.0)


@pytest.fixture(scope="module")
def two_state():
    t = np.zeros((2, 2, 2))
    t[0, 0, 0] = t[1, 0, 1] = 1.0  # stay
    t[0, 1, 1] = t[1, 1, 0] = 1.0  # switch
    mdp = from_dense(t, 0.5)
    demos = make_demos(
        np.array([[0, 1], [1, 0], [0, 0]]),
        np.array([[1, 0], [1, 0], [0, 0]]),
        np.array([[1, 1], [1, 1], [1, 0]], dtype=bool),
    )
    rewards = np.array([[LOG3, 0.0], [0.0, 0.0]])
    return mdp, demos, rewards


def test_soft_action_likelihood_by_hand(two_state):
    mdp, demos, rewards = two_state
    ll = heldout.action_log_likelihoods(mdp, rewards, demos)
    expected = np.log([[1 / 8, 3 / 8, 1 / 2], [1 / 4, 1 / 4, 1 / 2]])
    np.testing.assert_allclose(ll, expected, rtol=1e-5)
    # summed over demos: the causal form of psirl.likelihood
    for d in range(2):
        assert ll[d].sum() == pytest.approx(
            float(causal_log_likelihood(mdp, rewards[d].astype(np.float32), demos)), rel=1e-5
        )


def test_maxent_per_demo_by_hand(two_state):
    mdp, demos, rewards = two_state
    ll = heldout.maxent_log_likelihoods(mdp, rewards, demos)
    # deterministic dynamics: the maxent form equals the action likelihood, demo by demo
    np.testing.assert_allclose(ll, np.log([[1 / 8, 3 / 8, 1 / 2], [1 / 4, 1 / 4, 1 / 2]]), rtol=1e-5)
    for d in range(2):
        total = float(maxent_log_likelihood(mdp, rewards[d].astype(np.float32), demos))
        assert ll[d].sum() == pytest.approx(total, rel=1e-5)


def test_boltzmann_likelihood_by_hand(two_state):
    mdp, demos, rewards = two_state
    ll = heldout.action_log_likelihoods(mdp, rewards, demos, likelihood="boltzmann", beta=1.0, n_iter=200)
    # draw 1, gamma 0.5: V*(0) = 2 log 3 (stay), V*(1) = log 3 (switch, then stay);
    # Q(0, stay) = 2 log 3, Q(0, switch) = 1.5 log 3, Q(1, stay) = 0.5 log 3, Q(1, switch) = log 3
    s3, s15 = math.sqrt(3.0), 3.0**1.5
    p_switch0, p_stay0 = s15 / (9 + s15), 9 / (9 + s15)
    p_stay1, p_switch1 = s3 / (3 + s3), 3 / (3 + s3)
    expected = np.log([[p_switch0 * p_stay1, p_switch1 * p_stay0, p_stay0], [1 / 4, 1 / 4, 1 / 2]])
    np.testing.assert_allclose(ll, expected, rtol=1e-5)


def test_log_predictive_density_by_hand(two_state):
    mdp, demos, rewards = two_state
    out = heldout.heldout_metrics(mdp, rewards, demos, point_reward=np.array([0.0, 1.0]))
    lpd = np.log([(1 / 8 + 1 / 4) / 2, (3 / 8 + 1 / 4) / 2, 1 / 2])  # log of the mean likelihood over draws
    lengths = np.array([2, 2, 1])
    m = lpd.sum() / 5
    se = math.sqrt(3 / 2 * np.sum((lpd - m * lengths) ** 2)) / 5
    assert out["lpd_per_step"] == pytest.approx(m, rel=1e-6)
    assert out["lpd_per_step_se"] == pytest.approx(se, rel=1e-5)
    assert (out["n_demos"], out["n_steps"], out["n_draws"]) == (3, 5, 2)


def test_weighted_log_predictive_density_by_hand(two_state):
    mdp, demos, rewards = two_state
    out = heldout.heldout_metrics(mdp, rewards, demos, draw_weights=[0.25, 0.75])
    lpd = np.log([1 / 8 / 4 + 1 / 4 * 3 / 4, 3 / 8 / 4 + 1 / 4 * 3 / 4, 1 / 2])
    assert out["lpd_per_step"] == pytest.approx(lpd.sum() / 5, rel=1e-6)
    # a weightless draw contributes nothing
    only = heldout.heldout_metrics(mdp, rewards, demos, draw_weights=[1.0, 0.0])
    assert only["lpd_per_step"] == pytest.approx(math.log(1 / 8 * 3 / 8 * 1 / 2) / 5, rel=1e-6)
    for bad, match in (([0.5], "shape"), ([0.7, 0.7], "sum to 1"), ([1.5, -0.5], "non-negative")):
        with pytest.raises(ValueError, match=match):
            heldout.heldout_metrics(mdp, rewards, demos, draw_weights=bad)


def test_action_agreement_and_visitation_by_hand(two_state):
    mdp, demos, rewards = two_state
    # reward [0, 1]: the optimal policy switches in 0 and stays in 1
    out = heldout.heldout_metrics(mdp, rewards, demos, point_reward=np.array([0.0, 1.0]))
    # agreement: A agrees twice, B never, C never -> 2 / 5; per demo [2, 0, 0] over lengths [2, 2, 1]
    resid = np.array([2, 0, 0]) - 0.4 * np.array([2, 2, 1])
    assert out["action_agreement"] == pytest.approx(0.4)
    assert out["action_agreement_se"] == pytest.approx(math.sqrt(3 / 2 * np.sum(resid**2)) / 5)
    # visits: demos [1, 1] + [1, 1] + [1, 0] = [3, 2]; policy from the same starts [1, 1] + [0, 2] + [1, 0] = [2, 3]
    assert out["visitation_tv"] == pytest.approx(0.5 * (1 + 1) / 5)
    # jackknife: without A 1/3, without B 0, without C 1/4
    loo = np.array([1 / 3, 0.0, 1 / 4])
    assert out["visitation_tv_se"] == pytest.approx(math.sqrt(2 / 3 * np.sum((loo - loo.mean()) ** 2)))


def test_ties_split_evenly(two_state):
    mdp, demos, rewards = two_state
    pi = heldout.optimal_action_policy(mdp, np.zeros(2))
    np.testing.assert_array_equal(pi, np.full((2, 2), 0.5))
    assert heldout.action_agreement(pi, demos)["value"] == pytest.approx(0.5)


def test_point_fit_has_one_draw_and_single_demo_se_is_nan(two_state):
    mdp, demos, rewards = two_state
    one = make_demos(np.array([[0, 1]]), np.array([[1, 0]]))
    out = heldout.heldout_metrics(mdp, rewards[:1], one)
    assert out["n_draws"] == 1 and out["lpd_per_step"] == pytest.approx(math.log(1 / 8) / 2, rel=1e-6)
    assert math.isnan(out["lpd_per_step_se"]) and math.isnan(out["visitation_tv_se"])


def test_bad_inputs(two_state):
    mdp, demos, rewards = two_state
    with pytest.raises(ValueError, match="shape"):
        heldout.action_log_likelihoods(mdp, np.zeros((2, 3)), demos)
    with pytest.raises(ValueError, match="NaN"):
        heldout.action_log_likelihoods(mdp, np.array([[np.nan, 0.0]]), demos)
    with pytest.raises(ValueError, match="unknown likelihood"):
        heldout.action_log_likelihoods(mdp, rewards, demos, likelihood="bogus")
    bad = make_demos(np.array([[0, 2]]), np.array([[0, 0]]))
    with pytest.raises(ValueError, match="state"):
        heldout.heldout_metrics(mdp, rewards, bad)


# ------------------------------------------------------------------ the likelihoods are the methods' own


@pytest.fixture(scope="module")
def stochastic(random_dense):
    """A random 7-state, 3-action stochastic MDP (maxent and causal forms differ), ragged demos, 3 reward draws."""
    mdp = from_dense(random_dense(3), 0.8)
    policy = jnp.full((mdp.n_states, mdp.n_actions), 1.0 / mdp.n_actions)
    full = sample_demos(jax.random.key(0), mdp, policy, n=5, length=4)
    mask = np.arange(4)[None, :] < np.array([4, 2, 3, 1, 4])[:, None]
    demos = make_demos(full.states, full.actions, mask, n_states=mdp.n_states, n_actions=mdp.n_actions)
    rewards = np.asarray(jax.random.normal(jax.random.key(1), (3, mdp.n_states)))
    return mdp, demos, rewards


def test_maxent_family_scores_are_the_likelihood_modules(stochastic):
    """MaxEnt, Deep MaxEnt, SIRL, DSIRL: the per-demo maxent form (the ``log_likelihood`` group) and the causal
    form (the held-out action predictive) are :func:`psirl.likelihood.demo_log_likelihoods`, draw by draw."""
    mdp, demos, rewards = stochastic
    r = jnp.asarray(rewards.T, jnp.float32)  # [S, D]
    maxent = np.asarray(demo_log_likelihoods(mdp, r, demos, form="maxent")).T
    causal = np.asarray(demo_log_likelihoods(mdp, r, demos, form="causal")).T
    assert not np.allclose(maxent, causal, atol=1e-3)  # stochastic dynamics: the two forms differ
    np.testing.assert_allclose(heldout.maxent_log_likelihoods(mdp, rewards, demos), maxent, rtol=1e-5, atol=1e-5)
    got = heldout.action_log_likelihoods(mdp, rewards, demos, likelihood="maxent")
    np.testing.assert_allclose(got, causal, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("beta", [1.0, 2.5])
def test_boltzmann_scores_are_the_birl_models(stochastic, beta):
    """BIRL: the held-out and ``log_likelihood`` scores are :func:`psirl.likelihood.boltzmann_log_likelihoods`
    vmapped over draws, which is NumPyro's log-likelihood of the BIRL model's (:func:`psirl.models.birl.model`)
    ``actions`` site (``r = I W``), summed over the valid steps."""
    mdp, demos, rewards = stochastic
    n_iter = planning_iterations(mdp.discount)
    got = heldout.action_log_likelihoods(mdp, rewards, demos, likelihood="boltzmann", beta=beta, n_iter=n_iter)
    r = jnp.asarray(rewards, jnp.float32)
    own = jax.vmap(lambda x: boltzmann_log_likelihoods(mdp, x, demos, beta=beta, n_iter=n_iter))(r)
    np.testing.assert_allclose(got, own, rtol=1e-5, atol=1e-5)
    identity = jnp.eye(mdp.n_states, dtype=jnp.float32)  # features = I: the weights are the rewards
    sites = log_likelihood(birl_model.model, {"W": r}, mdp, identity, demos, beta=beta, n_iter=n_iter)
    per_step = np.asarray(sites["actions"])  # [D, n, T], padding not masked by log_likelihood
    assert per_step.shape == (len(rewards), demos.n_demos, demos.horizon)
    numpyro_ll = np.where(np.asarray(demos.mask)[None], per_step, 0.0).sum(axis=-1)
    np.testing.assert_allclose(got, numpyro_ll, rtol=1e-5, atol=1e-5)
    # n_iter defaults to planning_iterations of the world's discount
    default = heldout.action_log_likelihoods(mdp, rewards, demos, likelihood="boltzmann", beta=beta)
    np.testing.assert_array_equal(default, got)
    assert heldout.LIKELIHOODS == ("maxent", "boltzmann")
