"""Bayesian IRL (Ramachandran & Amir 2007) as a plain NumPyro model (design.md section 8).

Generative story, for a linear reward ``r = features @ W``::

    W ~ Normal(0, prior_scale^2 I)            (or Laplace(0, prior_scale) per weight: prior="laplace")
    a_t^i | s_t^i, W ~ Categorical(logits = beta * Q_W(s_t^i, .))     for every valid demo step (i, t)

so ``P(a | s) = exp(beta Q_W(s, a)) / sum_a' exp(beta Q_W(s, a'))`` (Boltzmann rationality with inverse
temperature ``beta``). Padded steps (``mask == False``) are masked out of the likelihood. ``Q_W`` is the
optimal (hard-max) action value of ``r_W`` from the planning core, :func:`psirl.planning.optimal_q`: value
iteration stopped on its relative tolerance (``PLANNING_TOL``, span-relative, see :mod:`psirl.planning`) and
capped at ``n_iter = K`` backups, where ``K`` defaults to :func:`psirl.planning.planning_iterations`, the
smallest ``K`` with ``gamma^K <= tol`` (132 at ``gamma = 0.9``; from ``V_0 = 0`` the truncation error is then
``|Q_K - Q*| <= gamma^(K+1) ||r||_inf / (1 - gamma)``). NUTS needs the gradient: it comes from the implicit
function theorem at the fixed point (one discounted-occupancy solve of the greedy policy, ``custom_vjp``),
not from backing up through the ``K`` steps. (The unrolled ``fori_loop`` gradient it replaces disagreed with
finite differences on the paper's world by a factor of about 2: reverse mode through a ``max`` inside a
loop; ``tests/test_scale.py`` checks the new one against finite differences.)

The model's only latent site is ``"W"`` (``[D]``, real-valued: the unconstrained and constrained spaces
coincide, so PolicyWalk's grid is a grid over the weights themselves); the observed site is ``"actions"``
under the plates ``demo`` and ``step``. Inference stays outside (:func:`psirl.irl.birl.fit_birl` runs it by
NUTS or by PolicyWalk; ``numpyro.infer.util.log_density`` evaluates it).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from psirl.irl.birl_config import PRIORS
from psirl.likelihood import boltzmann_logits
from psirl.mdp import Demos, TabularMDP
from psirl.planning import planning_iterations

__all__ = ["weight_prior", "model"]


def weight_prior(n_features: int, *, prior: str = "normal", scale: float = 1.0) -> dist.Distribution:
    """The prior over ``W[D]``: i.i.d. ``Normal(0, scale)`` (default) or ``Laplace(0, scale)`` weights."""
    if prior not in PRIORS:
        raise ValueError(f"unknown prior {prior!r}; expected one of {', '.join(PRIORS)}")
    if not scale > 0:
        raise ValueError(f"prior scale must be > 0, got {scale}")
    family = dist.Normal if prior == "normal" else dist.Laplace
    return family(0.0, scale).expand([int(n_features)]).to_event(1)


def model(
    mdp: TabularMDP,
    features,
    demos: Demos,
    *,
    beta: float = 1.0,
    prior: str = "normal",
    prior_scale: float = 1.0,
    n_iter: int | None = None,
):
    """The BIRL posterior: ``W ~ prior``, demonstrated actions ``~ Categorical(beta * Q_W(s, .))``.

    Parameters
    ----------
    mdp, features, demos
        The world (``features[s, d]``) and the padded demonstrations.
    beta : float
        Boltzmann inverse temperature (the expert's "confidence", Ramachandran & Amir's alpha).
    prior, prior_scale
        ``"normal"``: ``W_d ~ N(0, prior_scale^2)``; ``"laplace"``: ``W_d ~ Laplace(0, prior_scale)``.
    n_iter : int, optional
        Cap on the value-iteration backups (static); default :func:`planning_iterations` of ``mdp.discount``.

    Returns the weights ``W[D]``.
    """
    features = jnp.asarray(features)
    if n_iter is None:
        n_iter = planning_iterations(mdp.discount)
    w = numpyro.sample("W", weight_prior(features.shape[1], prior=prior, scale=prior_scale))
    logits = boltzmann_logits(mdp, features @ w, demos, beta=beta, n_iter=int(n_iter))
    n_demos, horizon = demos.states.shape
    with numpyro.plate("demo", n_demos, dim=-2), numpyro.plate("step", horizon, dim=-1):
        with numpyro.handlers.mask(mask=demos.mask):
            numpyro.sample("actions", dist.Categorical(logits=logits), obs=demos.actions)
    return w
