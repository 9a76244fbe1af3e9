"""Per-demonstration log-likelihoods and held-out evaluation without a true reward (design.md section 14).

A practitioner's world often has no known reward, so a fit is judged by how well it predicts demonstrations it
was not fitted on. Everything here depends only on the fitted rewards (``reward[draw, state]``), the world's
dynamics and the demos.

Likelihoods (the one each method fitted)
----------------------------------------
- ``"maxent"`` (MaxEnt, Deep MaxEnt, SIRL, DSIRL: :mod:`psirl.likelihood`): finite-horizon soft value
  iteration, ``H`` = the demos' padded length, undiscounted, ``V_H = 0``; demo ``i`` of length ``L_i`` scores
  ``log g_i = sum_t r(s_t^i) - V_{H - L_i}(s_0^i)``.
- ``"boltzmann"`` (BIRL, :mod:`psirl.models.birl`): ``sum_t log softmax_a(beta Q_W(s_t^i, .))[a_t^i]``, the
  model's own ``actions`` site (:func:`psirl.likelihood.boltzmann_log_likelihoods`: ``Q_W`` from the
  tolerance-stopped :func:`psirl.planning.optimal_q`, at most ``n_iter`` backups).

Both are computed by the functions that define them (:func:`psirl.likelihood.demo_log_likelihoods` and
:func:`psirl.likelihood.boltzmann_log_likelihoods`, whose logits the BIRL model samples from); this module only
batches them over draws.

The ``log_likelihood`` group of a result (:func:`log_likelihood_dataset`) holds the method's own likelihood per
demo and draw, ``demos[chain, draw, demo]``, so :func:`arviz.loo` runs on any result with draws.

Held-out predictive density
---------------------------
The maxent form is not a normalised distribution of the actions when the dynamics are stochastic (it differs
from the action likelihood by a zero-mean term, design.md section 6), so held-out scores use each method's
**action** predictive, a proper distribution of the demonstrated actions given the states, comparable
across methods: the soft policy ``pi_t(a | s) = exp(Q_t - V_t)`` of the same finite-horizon recursion (the
``causal`` form) for the maxent family, the Boltzmann policy for BIRL. The log predictive density of demo
``i`` is ``lpd_i = log (1/D) sum_d p(a^i | s^i, r_d)`` over the ``D`` draws (one for point fits), and
:func:`heldout_metrics` reports ``sum_i lpd_i / sum_i L_i`` (nats per step) with a ratio-estimator standard
error over demos.

Policy metrics
--------------
Both use one representative reward: the mixture mean's reward for SIRL/DSIRL (the paper's headline), else
the mean reward over draws; its optimal policy ``pi*`` is uniform over the actions whose ``Q*`` (discounted
value iteration with the world's discount) is within ``1e-5 (1 + |max Q*|)`` of the best.

- ``action_agreement``: ``sum_{i,t} pi*(a_t^i | s_t^i) / sum_i L_i``, the probability that the learned
  optimal policy takes the demonstrated action (1/A for a constant reward, where every action ties).
- ``visitation_tv``: total variation distance ``(1/2) sum_s |e(s) - m(s)|`` between the held-out demos' state
  visitation ``e`` (visits over all valid steps, normalised) and the learned policy's: ``m = sum_i D_i /
  sum_i L_i``, ``D_i`` the expected visits of ``pi*`` in ``L_i`` steps from demo ``i``'s own start state
  under the world's dynamics. Its standard error is the jackknife over demos.
"""

from __future__ import annotations

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from psirl.likelihood import boltzmann_log_likelihoods, demo_log_likelihoods
from psirl.mdp import Demos, TabularMDP, check_demos
from psirl.planning import planning_iterations, propagate, value_iteration
from psirl.results import reward_draws

__all__ = [
    "LIKELIHOODS",
    "maxent_log_likelihoods",
    "action_log_likelihoods",
    "likelihood_of",
    "log_likelihood_dataset",
    "attach_log_likelihood",
    "log_predictive_density",
    "optimal_action_policy",
    "action_agreement",
    "visitation_distance",
    "representative_reward",
    "draw_weights",
    "heldout_metrics",
    "evaluate_heldout",
]

#: The likelihoods psirl's methods fit (see the module docstring).
LIKELIHOODS = ("maxent", "boltzmann")

#: Draws per compiled block (bounds the ``[H, S, A, block]`` soft policy in memory).
BLOCK = 64


# ------------------------------------------------------------------------------- per-demo likelihoods


@partial(jax.jit, static_argnames=("form",))
def _maxent_family_block(mdp, rewards, demos, *, form):
    return demo_log_likelihoods(mdp, rewards.T, demos, form=form).T  # [B, n]


@partial(jax.jit, static_argnames=("n_iter",))
def _boltzmann_block(mdp, rewards, demos, beta, *, n_iter):
    return jax.vmap(lambda r: boltzmann_log_likelihoods(mdp, r, demos, beta=beta, n_iter=n_iter))(rewards)


def _blocked(fn, rewards, block: int) -> np.ndarray:
    """``fn(rewards[block, S]) -> [block, n]`` over all draws in fixed-size blocks (one compilation)."""
    rewards = np.asarray(rewards)
    if rewards.ndim != 2 or rewards.shape[0] == 0:
        raise ValueError(f"rewards must have shape [n_draws >= 1, n_states], got {rewards.shape}")
    n = rewards.shape[0]
    size = max(1, min(int(block), n))
    padded = np.concatenate([rewards, np.repeat(rewards[-1:], (-n) % size, axis=0)])
    parts = [np.asarray(fn(jnp.asarray(padded[i : i + size]))) for i in range(0, len(padded), size)]
    return np.concatenate(parts)[:n].astype(np.float64)


def _prepare(mdp: TabularMDP, rewards, demos: Demos):
    demos = check_demos(demos, mdp)
    rewards = np.asarray(rewards, dtype=np.asarray(mdp.probs).dtype)
    if rewards.ndim == 1:
        rewards = rewards[None]
    if rewards.ndim != 2 or rewards.shape[1] != mdp.n_states:
        raise ValueError(f"rewards must have shape [n_draws, {mdp.n_states}], got {rewards.shape}")
    if not np.all(np.isfinite(rewards)):
        raise ValueError("rewards contain NaN or inf")
    return rewards, demos


def maxent_log_likelihoods(mdp: TabularMDP, rewards, demos: Demos, *, block: int = BLOCK) -> np.ndarray:
    """Maxent-form ``log g_i`` of each demo ``i`` under each reward ``rewards[d, S]``: ``[n_draws, n_demos]``
    (:func:`psirl.likelihood.demo_log_likelihoods`, in blocks of draws)."""
    rewards, demos = _prepare(mdp, rewards, demos)
    return _blocked(lambda r: _maxent_family_block(mdp, r, demos, form="maxent"), rewards, block)


def action_log_likelihoods(
    mdp: TabularMDP,
    rewards,
    demos: Demos,
    *,
    likelihood: str = "maxent",
    beta: float = 1.0,
    n_iter: int | None = None,
    block: int = BLOCK,
) -> np.ndarray:
    """``log p(a^i | s^i, r_d) = sum_t log pi(a_t^i | s_t^i)`` of each demo and reward: ``[n_draws, n_demos]``.

    ``likelihood="maxent"``: the finite-horizon soft policy of the maxent family (the ``causal`` form of
    :func:`psirl.likelihood.demo_log_likelihoods`); ``"boltzmann"``: BIRL's model,
    :func:`psirl.likelihood.boltzmann_log_likelihoods` (``softmax(beta Q_W)`` with ``Q_W`` from
    :func:`psirl.planning.optimal_q`, at most ``n_iter`` backups, default
    :func:`psirl.planning.planning_iterations`).
    """
    rewards, demos = _prepare(mdp, rewards, demos)
    if likelihood == "maxent":
        return _blocked(lambda r: _maxent_family_block(mdp, r, demos, form="causal"), rewards, block)
    if likelihood == "boltzmann":
        n_iter = planning_iterations(mdp.discount) if n_iter is None else int(n_iter)
        beta = jnp.asarray(beta, rewards.dtype)
        return _blocked(lambda r: _boltzmann_block(mdp, r, demos, beta, n_iter=n_iter), rewards, block)
    raise ValueError(f"unknown likelihood {likelihood!r}; expected one of {', '.join(LIKELIHOODS)}")


# ------------------------------------------------------------------------------------------- results


def likelihood_of(tree: xr.DataTree) -> dict:
    """The likelihood a result's method fitted: ``{"likelihood": "maxent"}`` or, for BIRL,
    ``{"likelihood": "boltzmann", "beta": ..., "n_iter": ...}`` (from the result's config and attrs)."""
    if tree.attrs.get("method") == "birl":
        config = json.loads(tree.attrs.get("config", "{}"))
        if "n_iter" not in tree.attrs or "beta" not in config:
            raise ValueError("BIRL result lacks its beta (config) or n_iter (attrs)")
        return {"likelihood": "boltzmann", "beta": float(config["beta"]), "n_iter": int(tree.attrs["n_iter"])}
    return {"likelihood": "maxent"}


def _tree_demos(tree: xr.DataTree) -> Demos:
    from psirl.mdp import make_demos

    obs = tree["observed_data"]
    return make_demos(obs["states"].values, obs["actions"].values, obs["mask"].values.astype(bool))


def log_likelihood_dataset(
    mdp: TabularMDP, rewards, demos: Demos, *, likelihood: str = "maxent", beta: float = 1.0, n_iter=None
) -> xr.Dataset:
    """The ``log_likelihood`` group: ``demos[chain, draw, demo]``, the fitted likelihood of each demo under
    each draw ``rewards[chain, draw, state]`` (attrs name the likelihood)."""
    rewards = np.asarray(rewards)
    if rewards.ndim != 3:
        raise ValueError(f"rewards must have shape [chain, draw, state], got {rewards.shape}")
    n_chain, n_draw, n_states = rewards.shape
    flat = rewards.reshape(-1, n_states)
    if likelihood == "maxent":
        ll = maxent_log_likelihoods(mdp, flat, demos)
        attrs = {"likelihood": "maxent", "description": "maxent-form log g per demo (psirl.likelihood)"}
    else:
        n_iter = planning_iterations(mdp.discount) if n_iter is None else n_iter
        ll = action_log_likelihoods(mdp, flat, demos, likelihood=likelihood, beta=beta, n_iter=n_iter)
        attrs = {"likelihood": likelihood, "beta": float(beta), "n_iter": int(n_iter)}
    ll = ll.reshape(n_chain, n_draw, -1)
    coords = {"chain": np.arange(n_chain), "draw": np.arange(n_draw), "demo": np.arange(ll.shape[-1])}
    return xr.Dataset({"demos": (("chain", "draw", "demo"), ll)}, coords=coords, attrs=attrs)


def attach_log_likelihood(tree: xr.DataTree, mdp: TabularMDP) -> xr.DataTree:
    """Add (or replace) the ``log_likelihood`` group of a result, computed from its reward draws and its
    ``observed_data`` with the likelihood its method fitted (:func:`likelihood_of`). Returns the tree.

    A result whose rewards are not all finite (a diverged fit, refused by ``psirl fit`` unless
    ``--keep-nonfinite``) gets no group: there is no likelihood to report."""
    spec = likelihood_of(tree)
    rewards = reward_draws(tree).values
    if not np.all(np.isfinite(rewards)):
        return tree
    if rewards.shape[-1] != mdp.n_states:
        raise ValueError(f"result rewards have {rewards.shape[-1]} states but the world has {mdp.n_states}")
    ds = log_likelihood_dataset(mdp, rewards, _tree_demos(tree), **spec)
    tree["log_likelihood"] = xr.DataTree(ds)
    return tree


# ------------------------------------------------------------------------------------ held-out metrics


def _ratio(numerators: np.ndarray, denominators: np.ndarray) -> tuple[float, float]:
    """``sum x_i / sum y_i`` and its delta-method standard error over units ``i`` (NaN for one unit)."""
    x = np.asarray(numerators, dtype=np.float64)
    y = np.asarray(denominators, dtype=np.float64)
    n = len(x)
    ratio = x.sum() / y.sum()
    if n < 2:
        return float(ratio), float("nan")
    resid = x - ratio * y
    se = np.sqrt(n / (n - 1) * np.sum(resid**2)) / y.sum()
    return float(ratio), float(se)


def log_predictive_density(log_lik: np.ndarray, lengths, *, weights=None) -> dict:
    """Held-out log predictive density from ``log_lik[draw, demo]``.

    ``lpd_i = log sum_d w_d exp(log_lik[d, i])`` with ``w_d = 1 / D`` (draws from the posterior) or the given
    ``weights[draw]`` (non-negative, summing to 1: an EM-MLIRL result's draws are its components, weighted by
    alpha); returns ``per_step`` (``sum lpd_i / sum L_i``), its standard error ``per_step_se`` over demos,
    ``per_demo`` (the ``lpd_i``) and ``total``.
    """
    ll = np.asarray(log_lik, dtype=np.float64)
    if ll.ndim != 2:
        raise ValueError(f"log_lik must have shape [n_draws, n_demos], got {ll.shape}")
    if weights is None:
        w = np.full(ll.shape[0], 1.0 / ll.shape[0])
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (ll.shape[0],):
            raise ValueError(f"weights must have shape [{ll.shape[0]}] (one per draw), got {w.shape}")
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and abs(w.sum() - 1.0) < 1e-6):
            raise ValueError(f"weights must be non-negative and sum to 1, got {w.tolist()}")
    top = ll.max(axis=0)
    lpd = top + np.log(np.sum(w[:, None] * np.exp(ll - top), axis=0))
    per_step, se = _ratio(lpd, np.asarray(lengths))
    return {"per_step": per_step, "per_step_se": se, "per_demo": lpd, "total": float(lpd.sum())}


_value_iteration = jax.jit(value_iteration)


def optimal_action_policy(mdp: TabularMDP, reward, *, rtol: float = 1e-5) -> np.ndarray:
    """``pi*[s, a]``: uniform over the actions whose discounted ``Q*`` is within ``rtol (1 + |max Q*|)`` of the
    best (ties are split evenly rather than broken by index)."""
    reward = np.asarray(reward)
    if reward.shape != (mdp.n_states,):
        raise ValueError(f"reward must have shape [{mdp.n_states}], got {reward.shape}")
    if not np.all(np.isfinite(reward)):
        raise ValueError("reward contains NaN or inf")
    _, q = _value_iteration(mdp, jnp.asarray(reward, dtype=mdp.probs.dtype))
    q = np.asarray(q, dtype=np.float64)
    best = q.max(axis=1, keepdims=True)
    optimal = q >= best - rtol * (1.0 + np.abs(best))
    return optimal / optimal.sum(axis=1, keepdims=True)


def action_agreement(policy, demos: Demos) -> dict:
    """``sum_{i,t} pi(a_t^i | s_t^i) / sum_i L_i`` and its standard error over demos."""
    pi = np.asarray(policy)
    states, actions, mask = (np.asarray(x) for x in demos[:3])
    per_demo = np.where(mask, pi[states, actions], 0.0).sum(axis=1)
    value, se = _ratio(per_demo, mask.sum(axis=1))
    return {"value": value, "se": se}


@jax.jit
def _demo_occupancies(mdp, policy, starts, mask):
    """Expected visits ``[S, n]`` of a stationary ``policy[s, a]`` over each demo's own length, from its start.

    One ``lax.scan`` over time (compile time independent of the demo length) of the planning core's
    :func:`psirl.planning.propagate`, masked per demo and step.
    """

    def step(d, mask_t):
        d = propagate(mdp, d[:, None, :] * policy[:, :, None])
        return d, d * mask_t[None, :]

    _, visits = jax.lax.scan(step, starts, mask.T[1:])
    return starts * mask[:, 0][None, :] + visits.sum(axis=0)


def visitation_distance(mdp: TabularMDP, policy, demos: Demos) -> dict:
    """Total variation distance between the demos' state visitation and ``policy``'s expected visitation
    over the same lengths from the same start states; jackknife standard error over demos."""
    demos = check_demos(demos, mdp)
    states, _, mask = (np.asarray(x) for x in demos[:3])
    n, n_states = states.shape[0], mdp.n_states
    counts = np.zeros((n, n_states))
    np.add.at(counts, (np.nonzero(mask)[0], states[mask]), 1.0)
    starts = np.zeros((n_states, n))
    starts[states[:, 0], np.arange(n)] = 1.0
    occ = _demo_occupancies(
        mdp,
        jnp.asarray(policy, dtype=mdp.probs.dtype),
        jnp.asarray(starts, dtype=mdp.probs.dtype),
        jnp.asarray(mask, dtype=mdp.probs.dtype),
    )
    occ = np.asarray(occ, dtype=np.float64).T  # [n, S]
    lengths = mask.sum(axis=1).astype(np.float64)

    def tv(c, o, total):
        return 0.5 * np.abs(c - o).sum(axis=-1) / total

    value = float(tv(counts.sum(0), occ.sum(0), lengths.sum()))
    if n < 2:
        return {"value": value, "se": float("nan")}
    loo = tv(counts.sum(0) - counts, occ.sum(0) - occ, lengths.sum() - lengths)
    se = float(np.sqrt((n - 1) / n * np.sum((loo - loo.mean()) ** 2)))
    return {"value": value, "se": se}


def representative_reward(tree: xr.DataTree) -> np.ndarray:
    """The reward a result stands for (:func:`psirl.results.headline_reward`)."""
    from psirl.results import headline_reward

    return headline_reward(tree)[0]


def heldout_metrics(
    mdp: TabularMDP,
    rewards,
    demos: Demos,
    *,
    point_reward=None,
    likelihood: str = "maxent",
    beta: float = 1.0,
    n_iter: int | None = None,
    draw_weights=None,
) -> dict:
    """Held-out metrics of reward draws ``rewards[n_draws, S]`` on ``demos`` (no true reward needed).

    ``point_reward`` (default: the mean of the draws) gives the policy of ``action_agreement`` and
    ``visitation_tv``; ``draw_weights[n_draws]`` (default: equal) weight the draws in the predictive
    (:func:`log_predictive_density`). Returns plain floats: ``lpd_per_step``, ``lpd_per_step_se``, ``action_agreement``,
    ``action_agreement_se``, ``visitation_tv``, ``visitation_tv_se``, ``n_demos``, ``n_steps``, ``n_draws``.
    """
    rewards, demos = _prepare(mdp, rewards, demos)
    ll = action_log_likelihoods(mdp, rewards, demos, likelihood=likelihood, beta=beta, n_iter=n_iter)
    lengths = demos.lengths
    lpd = log_predictive_density(ll, lengths, weights=draw_weights)
    point = rewards.mean(axis=0) if point_reward is None else np.asarray(point_reward)
    policy = optimal_action_policy(mdp, point)
    agree = action_agreement(policy, demos)
    tv = visitation_distance(mdp, policy, demos)
    return {
        "lpd_per_step": lpd["per_step"],
        "lpd_per_step_se": lpd["per_step_se"],
        "action_agreement": agree["value"],
        "action_agreement_se": agree["se"],
        "visitation_tv": tv["value"],
        "visitation_tv_se": tv["se"],
        "n_demos": int(demos.n_demos),
        "n_steps": int(lengths.sum()),
        "n_draws": int(rewards.shape[0]),
        "predictive": likelihood,
    }


def draw_weights(tree: xr.DataTree) -> np.ndarray | None:
    """The weights of a result's draws in its predictive: an EM-MLIRL result's draws are its K components, so
    its predictive is ``sum_k alpha_k p(. | r_k)`` (``components/weights``); ``None`` (equal weights) for a
    result whose draws are samples."""
    if tree.attrs.get("method") != "emirl":
        return None
    weights = np.asarray(tree["components"]["weights"].values, dtype=np.float64)
    n_draws = reward_draws(tree).sizes["chain"] * reward_draws(tree).sizes["draw"]
    if weights.shape != (n_draws,):
        raise ValueError(f"EM-MLIRL result has {weights.size} component weights but {n_draws} reward draws")
    return weights


def evaluate_heldout(mdp: TabularMDP, tree: xr.DataTree, demos: Demos) -> dict:
    """:func:`heldout_metrics` of a result file's draws, with its method's predictive (:func:`likelihood_of`),
    its draws' weights (:func:`draw_weights`) and its representative reward (:func:`representative_reward`)."""
    rewards = reward_draws(tree).values
    if rewards.shape[-1] != mdp.n_states:
        raise ValueError(f"result rewards have {rewards.shape[-1]} states but the world has {mdp.n_states}")
    return heldout_metrics(
        mdp,
        rewards.reshape(-1, rewards.shape[-1]),
        demos,
        point_reward=representative_reward(tree),
        draw_weights=draw_weights(tree),
        **likelihood_of(tree),
    )
