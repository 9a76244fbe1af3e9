"""The joint NumPyro models of models/sirl.py and models/dsirl.py (the model-definition API): their log density
is the mixture prior plus the maxent trajectory likelihood, computed here independently."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density

import psirl.models.dsirl as model_dsirl
import psirl.models.sirl as model_sirl
from psirl import mixture as gmm
from psirl import rewards
from psirl.demos import optimal_policy, sample_demos
from psirl.envs import gridworld
from psirl.likelihood import maxent_log_likelihood


@pytest.fixture(scope="module")
def world_and_demos():
    world = gridworld(3, goal=(2, 2), features="coords", discount=0.5)
    policy = optimal_policy(world.mdp, world.true_reward)
    demos = sample_demos(jax.random.key(0), world.mdp, policy, n=4, length=3)
    return world, demos


def _mixture(key, n_params: int) -> gmm.GaussianMixture:
    return gmm.init_mixture(key, n_components=2, n_features=n_params, init_scale=0.5)


def test_sirl_model_log_density(world_and_demos):
    world, demos = world_and_demos
    features = jnp.asarray(world.features)
    theta2 = _mixture(jax.random.key(1), features.shape[1])
    w = jnp.asarray([0.3, -0.7], features.dtype)
    got, _ = log_density(model_sirl.model, (world.mdp, features, demos, theta2), {}, {"W": w[None]})
    expected = gmm.log_prob(theta2, w[None])[0] + maxent_log_likelihood(world.mdp, features @ w, demos)
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_dsirl_model_log_density(world_and_demos):
    world, demos = world_and_demos
    features = jnp.asarray(world.features)
    hidden = (3,)
    net = model_dsirl.reward_model(features.shape[1], hidden=hidden)
    theta, unravel = rewards.flat(net, jax.random.key(2))
    theta2 = _mixture(jax.random.key(3), theta.shape[0])
    got, _ = log_density(
        model_dsirl.model, (world.mdp, features, demos, theta2), {"hidden": hidden}, {"W": theta[None]}
    )
    reward = net.apply(unravel(theta), features)
    expected = gmm.log_prob(theta2, theta[None])[0] + maxent_log_likelihood(world.mdp, reward, demos)
    np.testing.assert_allclose(got, expected, rtol=1e-5)
