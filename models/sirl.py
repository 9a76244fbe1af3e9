"""Linear SIRL (the paper's model), written with the model-definition API.

Generative story: ``W ~ h(W | Theta2)`` (a K-component Gaussian mixture,
:func:`psirl.models.mixture.reward_mixture`),
``r(s) = phi(s) . W``, and the demonstrations score ``log g(O | W)`` (maxent form,
:func:`psirl.likelihood.trajectory_likelihood`).

``model`` is the joint NumPyro model (for ``Predictive``, ``log_density``, or MCMC over W); ``first_stage``
builds the batched m-step update that MCEM runs (the same likelihood, analytic gradient);
``fit`` runs MCEM with the paper's defaults.
"""

from __future__ import annotations

import jax.numpy as jnp

from psirl import rewards
from psirl.irl import sirl
from psirl.irl.first_stage import maxent_first_stage
from psirl.likelihood import trajectory_likelihood
from psirl.mixture import GaussianMixture
from psirl.models.mixture import reward_mixture


def model(mdp, features, demos, theta2: GaussianMixture, *, form: str = "maxent"):
    """Joint model of one reward-weight vector and the demos: ``W ~ h``, ``O ~ g(O | F W)``."""
    w = reward_mixture(theta2.weights, theta2.means, theta2.covariances, n=1)[0]
    reward = jnp.asarray(features) @ w
    trajectory_likelihood(mdp, reward, demos, form=form)
    return w


def reward_model(n_features: int) -> rewards.RewardModel:
    """``r = features @ W``."""
    return rewards.linear(n_features)


def first_stage(mdp, features, demos):
    """The paper's first stage for linear rewards (maxent likelihood, analytic gradient)."""
    return maxent_first_stage(mdp, features, demos, reward_model(jnp.shape(features)[1]))


#: SIRL's defaults (full covariances), design.md section 7.
CONFIG = sirl.SIRLConfig()


def fit(key, mdp, features, demos, *, config: sirl.SIRLConfig = CONFIG, **kwargs) -> sirl.SIRLResult:
    """Run SIRL by MCEM (full covariances by default)."""
    kwargs.setdefault("identity", {"world": (mdp, features), "demos": demos, "model": "linear"})
    return sirl.fit(key, first_stage(mdp, features, demos), config=config, **kwargs)
