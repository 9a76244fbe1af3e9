"""SIRL's first stage: batched m-step gradient ascent on ``log g(O_i | W_i)`` (paper eq. for W^m).

A :class:`FirstStage` is the model-definition API of the likelihood side: a batched gradient
``gradient(params[B, P], demo_weights[n, B]) -> (grad[B, P], log_g[B])`` over flat parameter vectors.
Builders:

- :func:`maxent_first_stage`: the paper's likelihood (maxent form, analytic gradient) for any
  :class:`~psirl.rewards.RewardModel` — linear for SIRL, an MLP for DSIRL, or the user's own;
- :func:`numpyro_first_stage`: any user likelihood written as a NumPyro model of the reward parameters,
  differentiated by ``jax.grad`` of its log density.

:func:`ascend` runs ``m`` steps ``W <- W + lr * grad`` for all samples at once, in fixed-size chunks so one
compiled function serves every Monte Carlo sample size ``N_t``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer.util import log_density

from psirl import rewards
from psirl.likelihood import demo_counts, maxent_reward_gradient, weighted_counts
from psirl.mdp import Demos, TabularMDP, check_demos, check_features

__all__ = ["FirstStage", "maxent_first_stage", "numpyro_first_stage", "ascend", "DEFAULT_CHUNK"]

#: Samples per compiled first-stage call (the benchmark's best throughput on 2 CPU cores was near here).
DEFAULT_CHUNK = 512


class FirstStage(NamedTuple):
    """A batched likelihood gradient over flat parameters.

    Attributes
    ----------
    gradient : callable
        ``(params[B, P], demo_weights[n, B]) -> (grad[B, P], log_g[B])``; jit-compatible. ``demo_weights``
        are 0/1 subset indicators (the representative trajectory class).
    n_params : int
        ``P``.
    n_demos : int
        ``n``: the number of demonstrations subsets are drawn from.
    reward : callable or None
        ``params[B, P] -> r[S, B]`` (rewards of a batch), used for EVD and saved reward maps.
    prepare : callable or None
        Optional ``demo_weights -> context`` computed once per ascent (hoisted out of the m steps);
        then ``gradient`` is called as ``gradient(params, context)``.
    """

    gradient: Callable
    n_params: int
    n_demos: int
    reward: Callable | None = None
    prepare: Callable | None = None


def _flat_spec(model: rewards.RewardModel):
    """``(P, unravel)`` of a reward model's flattened parameters."""
    shapes = jax.eval_shape(model.init, jax.random.key(0))
    n_params = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
    return n_params, rewards.unraveler(model)


def maxent_first_stage(
    mdp: TabularMDP, features, demos: Demos, model: rewards.RewardModel, *, discount: float = 1.0
) -> FirstStage:
    """The paper's first stage: maxent-form likelihood, analytic reward gradient pulled back by a VJP."""
    features = jnp.asarray(check_features(features, mdp.n_states))
    demos = check_demos(demos, mdp)
    counts = demo_counts(demos, mdp.n_states, dtype=features.dtype)
    n_params, unravel = _flat_spec(model)

    def reward(params):
        return jax.vmap(lambda p: model.apply(unravel(p), features), out_axes=1)(params)

    def prepare(demo_weights):
        return weighted_counts(counts, demo_weights)

    def gradient(params, context):
        empirical, starts = context
        r, pullback = jax.vjp(reward, params)
        g_r, log_g = maxent_reward_gradient(mdp, r, empirical, starts, discount=discount)
        (g,) = pullback(g_r)
        return g, log_g

    return FirstStage(gradient, n_params, demos.n_demos, reward, prepare)


def numpyro_first_stage(model: Callable, n_params: int, n_demos: int, *, reward: Callable | None = None):
    """A first stage from a NumPyro model ``model(params[P], demo_weights[n])`` of ``log g``.

    The model scores the weighted demos with ``numpyro.factor`` / observed sites; its log density is
    differentiated by ``jax.grad`` and vmapped over the sample batch.
    """

    def log_g(params, weights):
        return log_density(model, (params, weights), {}, {})[0]

    def gradient(params, demo_weights):
        value_and_grad = jax.vmap(jax.value_and_grad(log_g), in_axes=(0, 1))
        values, grads = value_and_grad(params, demo_weights)
        return grads, values

    return FirstStage(gradient, int(n_params), int(n_demos), reward, None)


def _ascent_fn(stage: FirstStage, m_steps: int, learning_rate: float):
    def run(params, demo_weights):
        context = demo_weights if stage.prepare is None else stage.prepare(demo_weights)

        def body(_, carry):
            p, _ = carry
            g, log_g = stage.gradient(p, context)
            return p + learning_rate * g, log_g

        init_log_g = jnp.zeros(params.shape[0], params.dtype)
        p, log_g = jax.lax.fori_loop(0, m_steps, body, (params, init_log_g))
        n_bad = jnp.sum(~jnp.all(jnp.isfinite(p), axis=1))
        return p, log_g, n_bad

    return jax.jit(run)


class Ascent:
    """Compiled m-step ascent for one (stage, m, lr, chunk): call it on any number of samples."""

    def __init__(self, stage: FirstStage, *, m_steps: int, learning_rate: float, chunk: int = DEFAULT_CHUNK):
        self.stage, self.chunk = stage, int(chunk)
        self._run = _ascent_fn(stage, int(m_steps), float(learning_rate))

    @classmethod
    @functools.lru_cache(maxsize=32)
    def cached(cls, stage: FirstStage, *, m_steps: int, learning_rate: float, chunk: int = DEFAULT_CHUNK):
        """A shared instance per (stage, m, lr, chunk): repeated fits on one stage compile once."""
        return cls(stage, m_steps=m_steps, learning_rate=learning_rate, chunk=chunk)

    def __call__(self, params: jax.Array, demo_weights: jax.Array):
        """``params[N, P]``, ``demo_weights[n, N]`` -> ``(W^m[N, P], log_g[N], n_nonfinite)``.

        Samples are processed in chunks of ``chunk`` (the last one padded), so each chunk size compiles once.
        ``log_g`` is the log-likelihood at the start of the m-th (last) ascent step.
        """
        n = params.shape[0]
        n_dev = jax.device_count()
        size = min(self.chunk * n_dev, _next_pow2(n))
        n_chunks = -(-n // size)
        pad = n_chunks * size - n
        if pad:
            params = jnp.concatenate([params, jnp.zeros((pad, params.shape[1]), params.dtype)])
            demo_weights = jnp.concatenate(
                [demo_weights, jnp.ones((demo_weights.shape[0], pad), demo_weights.dtype)], axis=1
            )
        place = _sample_sharding(size, n_dev)
        outs = [
            self._run(
                place(params[i * size : (i + 1) * size], 0),
                place(demo_weights[:, i * size : (i + 1) * size], 1),
            )
            for i in range(n_chunks)
        ]
        p = jnp.concatenate([o[0] for o in outs])[:n]
        log_g = jnp.concatenate([o[1] for o in outs])[:n]
        n_bad = jnp.sum(~jnp.all(jnp.isfinite(p), axis=1))
        return p, log_g, n_bad


def _sample_sharding(size: int, n_dev: int):
    """Split the sample axis over all devices when it divides evenly (several GPUs, or CPU cores exposed
    as host devices with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``); else a no-op."""
    if n_dev == 1 or size % n_dev:
        return lambda x, axis: x
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("samples",))

    def place(x, axis):
        spec = [None] * x.ndim
        spec[axis] = "samples"
        return jax.device_put(x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(*spec)))

    return place


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(np.ceil(np.log2(max(1, n)))))


def ascend(
    stage: FirstStage, params, demo_weights, *, m_steps: int, learning_rate: float, chunk=DEFAULT_CHUNK
):
    """One-off convenience wrapper of :class:`Ascent` (compiles on each call; loops should keep an Ascent)."""
    return Ascent(stage, m_steps=m_steps, learning_rate=learning_rate, chunk=chunk)(params, demo_weights)
