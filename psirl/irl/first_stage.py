"""SIRL's first stage: batched m-step gradient ascent on ``log g(O_i | W_i)`` (paper eq. for W^m).

A :class:`FirstStage` is the model-definition API of the likelihood side: a batched gradient
``gradient(params[B, P], demo_weights[n, B]) -> (grad[B, P], log_g[B])`` over flat parameter vectors.
Builders:

- :func:`maxent_first_stage`: the paper's likelihood (maxent form, analytic gradient) for any
  :class:`~psirl.rewards.RewardModel` — linear for SIRL, an MLP for DSIRL, or the user's own;
- :func:`numpyro_first_stage`: any user likelihood written as a NumPyro model of the reward parameters,
  differentiated by ``jax.grad`` of its log density.

:class:`psirl.irl.ascent.Ascent` runs the stage's ``m`` ascent steps for all samples at once, in blocks sized
from a memory budget and the stage's per-sample footprint (:mod:`psirl.memory`, :func:`maxent_footprint`):
for the maxent stage about ``H x S x A`` floats per sample for short demos (the policies the backward pass
hands to the forward pass, or on large worlds the temporaries of recomputing them) and ``2 H x S`` for long
ones (values and start masses; the policies are recomputed).

``grad`` is that of ``(1/|O_i|) log g(O_i | W)`` (``gradient_scale="mean"``, the default: the average
per-demonstration log-likelihood) or of ``log g(O_i | W)`` (``"sum"``). A stage computes the sum and the
ascent applies the scale per sample, so any stage (also a user's NumPyro likelihood) gets both.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer.util import log_density

from psirl import memory, rewards
from psirl.likelihood import (
    KEEP_POLICIES_MAX_STATES,
    DemoCounts,
    demo_counts,
    maxent_reward_gradient,
    weighted_counts,
)
from psirl.mdp import Demos, TabularMDP, check_demos, check_features
from psirl.planning import UNROLL_MAX_HORIZON

__all__ = [
    "FirstStage",
    "maxent_first_stage",
    "numpyro_first_stage",
    "maxent_footprint",
    "maxent_functions",
    "reward_gradient",
    "maxent_log_g",
    "StageData",
]

#: Added for stages whose gradient is unrolled over time (maxent, ``H <=`` UNROLL_MAX_HORIZON) and keeps its
#: policies (worlds of at most :data:`psirl.likelihood.KEEP_POLICIES_MAX_STATES` states, the program the
#: option suits): XLA's YNNPACK fusions take single dots only, not the reductions and elementwise tails around
#: them. It speeds up that program and slows down the others (docs/design.md section 12), so only it uses it.
#: The option is experimental in XLA: where a jaxlib does not know an option, the ascent compiles without
#: the options (with a warning) instead of failing.
UNROLLED_CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


class StageData(NamedTuple):
    """The arrays the maxent first stage reads (:func:`maxent_first_stage`).

    Attributes
    ----------
    mdp : TabularMDP
        The world's dynamics, ``T[s, a, s']`` as a successor table.
    features : float[S, D]
        ``features[s, d]``, the reward model's input.
    counts : DemoCounts
        The demos' sufficient statistics (:func:`psirl.likelihood.demo_counts`): ``visits[s, n]``, start
        masses and their flat indices.
    """

    mdp: TabularMDP
    features: jax.Array
    counts: DemoCounts


class FirstStage(NamedTuple):
    """A batched likelihood gradient over flat parameters (build it by keyword).

    Attributes
    ----------
    gradient : callable
        ``(data, params[B, P], context) -> (grad[B, P], log_g[B])``; jit-compatible. ``context`` is
        ``prepare(data, demo_weights)``, or the 0/1 subset indicators ``demo_weights[n, B]`` themselves
        when there is no ``prepare``.
    n_params : int
        ``P``.
    n_demos : int
        ``n``: the number of demonstrations subsets are drawn from.
    data : pytree, optional
        The arrays the functions read (:class:`StageData` for the maxent stage). They are passed to compiled code as
        arguments, not baked in as constants, so one compilation serves every world of the same shapes.
    prepare : callable, optional
        ``(data, demo_weights) -> context``, computed once per ascent (hoisted out of the m steps).
    reward_fn : callable, optional
        ``(data, params[B, P]) -> r[S, B]``: rewards of a batch (EVD, saved reward maps).
    footprint : int, optional
        Bytes of working memory per sample of one gradient evaluation (sizes the blocks under a memory
        budget); ``None``: unknown, blocks of :data:`psirl.memory.MAX_BLOCK`.
    max_block : int, optional
        The largest useful block (e.g. :func:`psirl.memory.cache_block` of the world's states); ``None``:
        :data:`psirl.memory.MAX_BLOCK`. Blocks of 32 or more samples give bit-identical ascents, so this sets
        speed only.
    compiler_options : dict, optional
        XLA CPU compile options that suit this stage's program, added to :data:`CPU_COMPILER_OPTIONS` on a CPU
        backend (speed only; e.g. :data:`UNROLLED_CPU_COMPILER_OPTIONS` for short maxent demos).
    signature : hashable, optional
        What the functions compute, ``data`` aside: stages with equal signatures may share one compiled
        ascent (:func:`psirl.irl.ascent.share_ascent`). :func:`maxent_first_stage` uses ``("maxent", model, discount)``;
        ``None``: only a stage with the very same ``gradient`` and ``prepare`` functions may share.
    """

    gradient: Callable
    n_params: int
    n_demos: int
    data: Any = None
    prepare: Callable | None = None
    reward_fn: Callable | None = None
    footprint: int | None = None
    signature: Any = None
    max_block: int | None = None
    compiler_options: dict | None = None

    def reward(self, params) -> jax.Array:
        """Rewards ``r[S, B]`` of parameter vectors ``params[B, P]`` (run op by op: a few calls per fit, and
        no compiled function outlives the stage)."""
        if self.reward_fn is None:
            raise ValueError("this first stage has no reward function (reward_fn)")
        return self.reward_fn(self.data, jnp.asarray(params))

    def shares_functions_with(self, other: FirstStage) -> bool:
        """Whether ``other`` computes the same functions of its data (so a compiled ascent serves both)."""
        if self.signature is not None or other.signature is not None:
            return self.signature == other.signature
        return self.gradient is other.gradient and self.prepare is other.prepare


def _flat_spec(model: rewards.RewardModel):
    """``(P, unravel)`` of a reward model's flattened parameters."""
    shapes = jax.eval_shape(model.init, jax.random.key(0))
    n_params = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
    return n_params, rewards.unraveler(model)


@functools.cache
def maxent_functions(model: rewards.RewardModel, discount: float = 1.0) -> tuple[Callable, Callable, Callable]:
    """``(gradient, prepare, reward_fn)`` of the maxent first stage for one reward model: pure functions of a
    :class:`StageData` (see :class:`FirstStage`); the gradient is :func:`reward_gradient` of the batched
    rewards. Cached per (model, discount), so every stage of one model shares them and a compiled program
    keyed on them compiles once."""
    unravel = rewards.unraveler(model)

    def reward_fn(data: StageData, params):
        return jax.vmap(lambda p: model.apply(unravel(p), data.features), out_axes=1)(params)

    def prepare(data: StageData, demo_weights):
        return weighted_counts(data.counts, demo_weights)

    def gradient(data: StageData, params, context):
        empirical, starts = context
        return reward_gradient(lambda p: reward_fn(data, p), data.mdp, params, empirical, starts, discount=discount)

    return gradient, prepare, reward_fn


def reward_gradient(reward_of: Callable, mdp: TabularMDP, params, empirical, starts, *, discount: float = 1.0):
    """``(d log g / d params, log g)`` of the maxent form, for any reward model: the rewards
    ``reward_of(params) -> r[S, B]``, the analytic ``d log g / d r`` and log g
    (:func:`psirl.likelihood.maxent_reward_gradient`, from the weighted counts ``empirical[S, B]`` and
    ``starts[H, S, B]``), and its pullback through the model by a vector-Jacobian product. The one
    reward-gradient pipeline: SIRL's first stage (:func:`maxent_functions`) and MaxEnt / Deep MaxEnt
    (:mod:`psirl.irl.maxent`) call it."""
    r, pullback = jax.vjp(reward_of, params)
    g_r, log_g = maxent_reward_gradient(mdp, r, empirical, starts, discount=discount)
    (g,) = pullback(g_r)
    return g, log_g


def maxent_log_g(mdp: TabularMDP, reward, empirical, starts, *, discount: float = 1.0) -> jax.Array:
    """Maxent-form ``log g[B]`` of rewards ``reward[S, B]`` as a function JAX can differentiate in ``reward``.

    The value is :func:`psirl.likelihood.maxent_reward_gradient`'s ``log g`` (from the weighted counts
    ``empirical[S, B]`` and ``starts[H, S, B]``) and its vector-Jacobian product is that function's analytic
    ``d log g / d r`` (empirical minus expected visits), not a derivative through the backups: ``jax.grad`` of
    ``maxent_log_g(mdp, reward_of(params), ...)`` is :func:`reward_gradient`'s pullback of the same gradient,
    for optimisers that differentiate an objective themselves (GPIRL's L-BFGS line search,
    :mod:`psirl.irl.gpirl`). Differentiable in ``reward`` only: the counts and the MDP get zero cotangents.
    """
    return _maxent_log_g(float(discount), mdp, reward, empirical, starts)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _maxent_log_g(discount, mdp, reward, empirical, starts):
    return maxent_reward_gradient(mdp, reward, empirical, starts, discount=discount)[1]


def _maxent_log_g_forward(discount, mdp, reward, empirical, starts):
    grad, log_g = maxent_reward_gradient(mdp, reward, empirical, starts, discount=discount)
    return log_g, grad


def _maxent_log_g_backward(discount, grad, cotangent):
    return None, grad * cotangent[None, :], None, None


_maxent_log_g.defvjp(_maxent_log_g_forward, _maxent_log_g_backward)


def maxent_first_stage(
    mdp: TabularMDP, features, demos: Demos, model: rewards.RewardModel, *, discount: float = 1.0
) -> FirstStage:
    """The paper's first stage: maxent-form likelihood, analytic reward gradient pulled back by a VJP."""
    features = jnp.asarray(check_features(features, mdp.n_states))
    demos = check_demos(demos, mdp)
    counts = demo_counts(demos, mdp.n_states, dtype=features.dtype)
    n_params, _ = _flat_spec(model)
    gradient, prepare, reward_fn = maxent_functions(model, float(discount))
    unrolled_small = demos.horizon <= UNROLL_MAX_HORIZON and mdp.n_states <= KEEP_POLICIES_MAX_STATES
    return FirstStage(
        gradient=gradient,
        n_params=n_params,
        n_demos=demos.n_demos,
        data=StageData(mdp=mdp, features=features, counts=counts),
        prepare=prepare,
        reward_fn=reward_fn,
        footprint=maxent_footprint(mdp.n_states, mdp.n_actions, demos.horizon, n_params, features.dtype.itemsize),
        signature=("maxent", model, float(discount)),
        max_block=memory.cache_block(mdp.n_states),
        compiler_options=UNROLLED_CPU_COMPILER_OPTIONS if unrolled_small else None,
    )


def maxent_footprint(n_states: int, n_actions: int, horizon: int, n_params: int, itemsize: int = 4) -> int:
    """Working bytes per sample of the maxent gradient (:func:`psirl.likelihood.maxent_reward_gradient`).

    Both paths keep the values and start masses ``[H, S]``. The unrolled one (``H <=``
    :data:`psirl.planning.UNROLL_MAX_HORIZON`) also keeps the policies ``pi_t[S, A]`` for t < H - 1 from the
    backward to the forward pass, plus a few ``[S, A]`` temporaries of one backup: ``(H + 2) S x A`` floats. On
    worlds of more than :data:`psirl.likelihood.KEEP_POLICIES_MAX_STATES` states it recomputes the policies
    instead, but XLA's schedule of the unrolled steps still keeps 4.3-6.7 ``S x A`` floats beyond the ``2 H S``
    (lengths 5-8, 65x65 and 128x128), so the same count stands, 1.5x high at most (blocks a little smaller
    than they could be, never too large). The scanned one recomputes each policy in the forward pass and needs
    at most about three ``[S, A]`` temporaries (XLA's own count of the compiled ascent's temporary memory:
    1.7-3.1 ``S x A`` floats beyond the ``2 H S``, at 16x16 to 128x128). A test holds the footprint against
    XLA's count on both paths, so block plans made from it hold."""
    h, s, a = int(horizon), int(n_states), int(n_actions)
    policies = max(h - 1, 0) * s * a + 3 * s * a if h <= UNROLL_MAX_HORIZON else 4 * s * a
    return itemsize * (policies + 2 * h * s + 6 * s + 4 * int(n_params))


def numpyro_first_stage(
    model: Callable, n_params: int, n_demos: int, *, reward: Callable | None = None, data: Any = None
) -> FirstStage:
    """A first stage from a NumPyro model ``model(params[P], demo_weights[n])`` of ``log g``.

    The model scores the weighted demos with ``numpyro.factor`` / observed sites; its log density is
    differentiated by ``jax.grad`` and vmapped over the sample batch. ``reward(data, params[B, P])``
    ``-> r[S, B]`` is optional (needed for EVD and reward maps).
    """

    def log_g(params, weights):
        return log_density(model, (params, weights), {}, {})[0]

    def gradient(data, params, demo_weights):
        values, grads = jax.vmap(jax.value_and_grad(log_g), in_axes=(0, 1))(params, demo_weights)
        return grads, values

    return FirstStage(gradient=gradient, n_params=int(n_params), n_demos=int(n_demos), data=data, reward_fn=reward)
