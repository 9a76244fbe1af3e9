"""Per-demo responsibilities: which reward component explains each demonstration (design.md section 9,
"Several intents").

For a reward distribution with components ``k`` (SIRL's and DSIRL's mixture components, EM-MLIRL's rewards) and
weights ``alpha_k``, the responsibility of component ``k`` for demo ``i`` is

    p(k | zeta_i) = alpha_k g(zeta_i | k) / sum_j alpha_j g(zeta_i | j),

with ``g(zeta_i | W)`` the probability of the demo's actions under the finite-horizon soft policy of ``r_W``: the
``causal`` form of :func:`psirl.likelihood.demo_log_likelihoods` (the one implementation of ``log g``, batched over
rewards by :func:`psirl.heldout.action_log_likelihoods`), the action predictive held-out scores use too. Not the
``maxent`` form the fits ascend: under stochastic dynamics that form is not a normalised distribution of the demo
and is unbounded above (design.md section 6), so a component whose reward exploits it would take every demo
(``form="maxent"`` is available; under deterministic dynamics the two are equal).
Two readings of ``g(zeta_i | k)`` for a Gaussian component ``N(mu_k, Sigma_k)``:

- **at the means**: ``g(zeta_i | W = mu_k)``, the plug-in;
- **over draws** (the headline): ``E_{W ~ N(mu_k, Sigma_k)} g(zeta_i | W)``, estimated by the mean of ``g`` over
  :data:`RESPONSIBILITY_DRAWS` draws of each component (a log-mean-exp). This is ``p(k | zeta_i)`` under the fitted
  model itself (``k ~ alpha``, ``W ~ N(mu_k, Sigma_k)``, ``zeta ~ g(. | W)``); the plug-in ignores each component's
  spread and equals it only as ``Sigma_k -> 0``, and for an MLP reward the reward at the mean parameters is not
  the component's typical reward. For point components (EM-MLIRL) the two agree.

A result stores them in its ``responsibilities`` group (:func:`responsibilities_dataset`):
``responsibilities[demo, component]`` (the headline), ``at_means[demo, component]``,
``over_draws[demo, component]`` and, for Gaussian components, the draws used, ``component_draws[component,
sample, weight]``, so that held-out demos are scored on the same draws (:func:`tree_responsibilities`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from scipy.special import logsumexp

from psirl.heldout import action_log_likelihoods, maxent_log_likelihoods
from psirl.mdp import Demos, TabularMDP

__all__ = [
    "RESPONSIBILITY_DRAWS",
    "RESPONSIBILITY_STREAM",
    "HEADLINE",
    "FORMS",
    "responsibilities",
    "demo_log_g",
    "component_log_likelihoods",
    "Responsibilities",
    "mixture_responsibilities",
    "point_responsibilities",
    "component_draws",
    "responsibilities_dataset",
    "tree_responsibilities",
    "most_responsible",
]

#: Draws per component of the "over draws" responsibilities. The log-mean-exp over M draws is biased low by
#: about ``var(g) / (2 M E[g]^2)``; 256 keeps the Monte Carlo error of the responsibilities on the paper's world
#: below 0.01 (two different keys, largest difference over demos and components).
RESPONSIBILITY_DRAWS = 256

#: ``jax.random.fold_in`` stream of the component draws under a fit's final key.
RESPONSIBILITY_STREAM = 0x2E5B

#: Which of the two readings is ``responsibilities`` (see the module docstring).
HEADLINE = "over_draws"


def responsibilities(log_weights, log_g) -> np.ndarray:
    """``p(k | zeta_i) = softmax_k(log alpha_k + log g[k, i])``: ``[n_demos, K]`` (float64, rows sum to 1).

    ``log_weights[K]`` may hold ``-inf`` (an empty component: responsibility 0); ``log_g[K, n]``.
    """
    log_w = np.asarray(log_weights, dtype=np.float64)
    lg = np.asarray(log_g, dtype=np.float64)
    if lg.ndim != 2 or log_w.shape != (lg.shape[0],):
        raise ValueError(f"need log_weights[K] and log_g[K, n_demos], got shapes {log_w.shape} and {lg.shape}")
    if not np.any(np.isfinite(log_w)):
        raise ValueError("every component has weight 0")
    joint = log_w[:, None] + lg
    return np.exp(joint - logsumexp(joint, axis=0, keepdims=True)).T


#: The per-demo likelihoods responsibilities can use (see the module docstring): ``"causal"`` (default) or
#: ``"maxent"``, the two forms of :func:`psirl.likelihood.demo_log_likelihoods`.
FORMS = ("causal", "maxent")


def demo_log_g(mdp: TabularMDP, rewards, demos: Demos, *, form: str = "causal") -> np.ndarray:
    """``log g(zeta_i | r_d)`` of each reward ``rewards[d, S]`` and demo: ``[n_rewards, n_demos]`` float64, in
    ``form`` (:data:`FORMS`)."""
    if form == "causal":
        return action_log_likelihoods(mdp, rewards, demos, likelihood="maxent")
    if form == "maxent":
        return maxent_log_likelihoods(mdp, rewards, demos)
    raise ValueError(f"unknown likelihood form {form!r}; expected one of {', '.join(FORMS)}")


def component_log_likelihoods(mdp: TabularMDP, rewards, demos: Demos, *, form: str = "causal") -> np.ndarray:
    """``log (1/M) sum_m g(zeta_i | r_km)`` of each component ``k`` and demo ``i``, from draws ``rewards[K, M, S]``
    (``M = 1``: the plug-in): ``[K, n_demos]``."""
    rewards = np.asarray(rewards)
    if rewards.ndim != 3 or rewards.shape[2] != mdp.n_states:
        raise ValueError(f"rewards must have shape [K, M, {mdp.n_states}], got {rewards.shape}")
    k, m, _ = rewards.shape
    ll = demo_log_g(mdp, rewards.reshape(k * m, -1), demos, form=form).reshape(k, m, -1)
    return logsumexp(ll, axis=1) - np.log(m)


class Responsibilities(NamedTuple):
    """Both readings, ``[n_demos, K]`` each, and the draws per component behind ``over_draws``."""

    at_means: np.ndarray
    over_draws: np.ndarray
    n_draws: int


def component_draws(key: jax.Array, mixture, n_draws: int = RESPONSIBILITY_DRAWS) -> np.ndarray:
    """``W[k, m] = mu_k + L_k z_km`` with ``L_k L_k^T = Sigma_k`` and ``z ~ N(0, I)``: ``[K, M, P]`` float32."""
    means = np.asarray(mixture.means, dtype=np.float64)
    cov = np.asarray(mixture.covariances, dtype=np.float64)
    k, p = means.shape
    z = np.asarray(jax.random.normal(key, (k, int(n_draws), p)), dtype=np.float64)
    scale = np.max(np.abs(np.diagonal(cov, axis1=1, axis2=2)), axis=1, initial=0.0)
    chol = np.linalg.cholesky(cov + (1e-10 * scale + 1e-300)[:, None, None] * np.eye(p))
    return (means[:, None, :] + np.einsum("kpq,kmq->kmp", chol, z)).astype(np.float32)


def _rewards_of(reward_of, params: np.ndarray) -> np.ndarray:
    """``reward_of(params[B, P]) -> r[S, B]`` on ``params[..., P]``, as ``r[..., S]``."""
    flat = np.asarray(params).reshape(-1, np.shape(params)[-1])
    r = np.asarray(reward_of(jnp.asarray(flat))).T
    return r.reshape(*np.shape(params)[:-1], -1)


def mixture_responsibilities(mdp: TabularMDP, mixture, reward_of, demos: Demos, draws) -> Responsibilities:
    """Both readings for a Gaussian mixture over reward parameters (SIRL, DSIRL).

    ``reward_of(params[B, P]) -> r[S, B]`` (a first stage's ``reward``); ``draws[K, M, P]`` from
    :func:`component_draws`.
    """
    log_w = np.log(np.asarray(mixture.weights, dtype=np.float64))
    at_means = responsibilities(
        log_w, component_log_likelihoods(mdp, _rewards_of(reward_of, np.asarray(mixture.means))[:, None], demos)
    )
    over = responsibilities(log_w, component_log_likelihoods(mdp, _rewards_of(reward_of, draws), demos))
    return Responsibilities(at_means, over, int(np.shape(draws)[1]))


def point_responsibilities(mdp: TabularMDP, weights, rewards, demos: Demos) -> np.ndarray:
    """``p(k | zeta_i)`` for point components: weights ``alpha[K]`` and rewards ``rewards[K, S]`` (EM-MLIRL)."""
    log_w = np.log(np.asarray(weights, dtype=np.float64))
    return responsibilities(log_w, component_log_likelihoods(mdp, np.asarray(rewards)[:, None], demos))


def responsibilities_dataset(resp, *, draws=None, description: str = "") -> xr.Dataset:
    """The ``responsibilities`` group: ``responsibilities[demo, component]`` (the headline), ``at_means`` and
    ``over_draws`` (a :class:`Responsibilities`) or the one array of point components, and ``component_draws``
    when given. Attrs: ``headline``, ``n_draws``, ``likelihood``, ``description``."""
    if isinstance(resp, Responsibilities):
        data = {
            "responsibilities": (("demo", "component"), resp.over_draws if HEADLINE == "over_draws" else resp.at_means),
            "at_means": (("demo", "component"), resp.at_means),
            "over_draws": (("demo", "component"), resp.over_draws),
        }
        attrs = {"headline": HEADLINE, "n_draws": int(resp.n_draws)}
    else:
        data = {"responsibilities": (("demo", "component"), np.asarray(resp, dtype=np.float64))}
        attrs = {"headline": "points", "n_draws": 1}
    if draws is not None:
        data["component_draws"] = (("component", "sample", "weight"), np.asarray(draws))
    n, k = np.shape(data["responsibilities"][1])
    attrs.update(
        likelihood="causal: the soft policy's probability of the demo's actions (psirl.likelihood)",
        description=description or "p(k | demo) = alpha_k g(demo | k) / sum_j alpha_j g(demo | j)",
    )
    return xr.Dataset(data, coords={"demo": np.arange(n), "component": np.arange(k)}, attrs=attrs)


def tree_responsibilities(mdp: TabularMDP, tree: xr.DataTree, demos: Demos, reward_of=None) -> Responsibilities:
    """Both readings of a result's components on ``demos`` (e.g. held-out ones).

    SIRL / DSIRL (a ``mixture`` group): the mixture weights, the rewards of the component means
    (``mixture/component_reward``) and of the stored ``responsibilities/component_draws`` through ``reward_of``
    (``params[B, P] -> r[S, B]``; without it, or without stored draws, ``over_draws`` is the plug-in too).
    EM-MLIRL (a ``components`` group): its weights and rewards (both readings the same).
    """
    if "mixture" in tree.children:
        weights = tree["mixture"]["weights"].values
        rewards = tree["mixture"]["component_reward"].values
    elif "components" in tree.children:
        weights = tree["components"]["weights"].values
        rewards = tree["components"]["component_reward"].values
    else:
        raise ValueError(f"a {tree.attrs.get('method', 'unknown')!r} result has no components (no mixture group)")
    log_w = np.log(np.asarray(weights, dtype=np.float64))
    at_means = responsibilities(log_w, component_log_likelihoods(mdp, np.asarray(rewards)[:, None], demos))
    group = tree["responsibilities"] if "responsibilities" in tree.children else None
    if reward_of is None or group is None or "component_draws" not in group.data_vars:
        return Responsibilities(at_means, at_means, 1)
    draws = group["component_draws"].values
    over = responsibilities(log_w, component_log_likelihoods(mdp, _rewards_of(reward_of, draws), demos))
    return Responsibilities(at_means, over, int(draws.shape[1]))


def most_responsible(resp) -> np.ndarray:
    """``argmax_k p(k | zeta_i)`` of each demo: ``[n_demos]`` int."""
    return np.asarray(np.argmax(np.asarray(resp), axis=1), dtype=np.int64)
