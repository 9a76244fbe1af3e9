"""Deep SIRL (DSIRL): the SIRL mixture over the flattened parameters of an MLP reward.

``theta ~ h(theta | Theta2)`` over the network's flattened parameters, ``r = MLP_theta(phi(s))`` (two sigmoid
hidden layers by default: the paper's "3-layer fully connected with sigmoid"), ``O ~ g(O | r)``. The mixture
uses diagonal covariances by default (design.md section 7): a full covariance over network parameters is not
estimable from the sample sizes MCEM uses.
"""

from __future__ import annotations

import jax.numpy as jnp

from psirl import rewards
from psirl.irl import sirl
from psirl.irl.first_stage import maxent_first_stage
from psirl.likelihood import trajectory_likelihood
from psirl.mixture import GaussianMixture
from psirl.models.mixture import reward_mixture

#: Hidden layer widths of the DSIRL network (the same network as Deep MaxEnt's default).
HIDDEN = rewards.DEFAULT_HIDDEN

#: DSIRL's defaults: the SIRL defaults with diagonal covariances.
CONFIG = sirl.SIRLConfig(covariance_type="diag")


def reward_model(n_features: int, *, hidden=HIDDEN) -> rewards.RewardModel:
    return rewards.mlp(n_features, hidden=tuple(hidden))


def model(mdp, features, demos, theta2: GaussianMixture, *, hidden=HIDDEN, form: str = "maxent"):
    """Joint model: flattened MLP parameters from the mixture, the demos from the likelihood."""
    net = reward_model(jnp.shape(features)[1], hidden=hidden)
    unravel = rewards.unraveler(net)
    theta = reward_mixture(theta2.weights, theta2.means, theta2.covariances, n=1)[0]
    trajectory_likelihood(mdp, net.apply(unravel(theta), jnp.asarray(features)), demos, form=form)
    return theta


def first_stage(mdp, features, demos, *, hidden=HIDDEN):
    return maxent_first_stage(mdp, features, demos, reward_model(jnp.shape(features)[1], hidden=hidden))


def fit(key, mdp, features, demos, *, config: sirl.SIRLConfig = CONFIG, hidden=HIDDEN, **kwargs):
    """Run DSIRL by MCEM (diagonal covariances by default)."""
    identity = {"world": (mdp, features), "demos": demos, "model": f"mlp{list(hidden)}"}
    kwargs.setdefault("identity", identity)
    return sirl.fit(key, first_stage(mdp, features, demos, hidden=hidden), config=config, **kwargs)
