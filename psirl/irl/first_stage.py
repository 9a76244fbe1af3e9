"""SIRL's first stage: batched m-step gradient ascent on ``log g(O_i | W_i)`` (paper eq. for W^m).

A :class:`FirstStage` is the model-definition API of the likelihood side: a batched gradient
``gradient(params[B, P], demo_weights[n, B]) -> (grad[B, P], log_g[B])`` over flat parameter vectors.
Builders:

- :func:`maxent_first_stage`: the paper's likelihood (maxent form, analytic gradient) for any
  :class:`~psirl.rewards.RewardModel` — linear for SIRL, an MLP for DSIRL, or the user's own;
- :func:`numpyro_first_stage`: any user likelihood written as a NumPyro model of the reward parameters,
  differentiated by ``jax.grad`` of its log density.

:class:`Ascent` runs ``m`` steps ``W <- W + lr * grad`` for all samples at once, in blocks so one compiled
function serves every Monte Carlo sample size ``N_t``. The block size comes from a memory budget and the
stage's per-sample footprint (:mod:`psirl.memory`): for the maxent stage ``H x S x A`` floats per sample,
the time-dependent policies that the backward pass hands to the forward pass. An :class:`Ascent` owns its
compiled function and its thread pool; close it (or use it as a context manager) to release the threads.

``grad`` is that of ``(1/|O_i|) log g(O_i | W)`` (``gradient_scale="mean"``, the default: the average
per-demonstration log-likelihood) or of ``log g(O_i | W)`` (``"sum"``). A stage computes the sum and the
ascent applies the scale per sample, so any stage (also a user's NumPyro likelihood) gets both.
"""

from __future__ import annotations

import functools
import math
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer.util import log_density

from psirl import memory, rewards
from psirl.likelihood import check_gradient_scale, demo_counts, demo_scale, maxent_reward_gradient, weighted_counts
from psirl.mdp import Demos, TabularMDP, check_demos, check_features

__all__ = [
    "FirstStage",
    "Ascent",
    "AscentResult",
    "maxent_first_stage",
    "numpyro_first_stage",
    "maxent_footprint",
    "ascend",
    "DEFAULT_CHUNK",
]

#: The largest number of samples per compiled first-stage call (:data:`psirl.memory.MAX_BLOCK`); smaller
#: blocks are used when the memory budget requires it. MCEM draws samples in whole blocks of this size.
DEFAULT_CHUNK = memory.MAX_BLOCK


class FirstStage(NamedTuple):
    """A batched likelihood gradient over flat parameters.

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
        The arrays the functions read (MDP, features, demo counts). They are passed to compiled code as
        arguments, not baked in as constants, so one compilation serves every world of the same shapes.
    prepare : callable, optional
        ``(data, demo_weights) -> context``, computed once per ascent (hoisted out of the m steps).
    reward_fn : callable, optional
        ``(data, params[B, P]) -> r[S, B]``: rewards of a batch (EVD, saved reward maps).
    footprint : int, optional
        Bytes of working memory per sample of one gradient evaluation (sizes the blocks under a memory
        budget); ``None``: unknown, blocks of :data:`DEFAULT_CHUNK`.
    """

    gradient: Callable
    n_params: int
    n_demos: int
    data: Any = None
    prepare: Callable | None = None
    reward_fn: Callable | None = None
    footprint: int | None = None

    def reward(self, params) -> jax.Array:
        """Rewards ``r[S, B]`` of parameter vectors ``params[B, P]``."""
        if self.reward_fn is None:
            raise ValueError("this first stage has no reward function (reward_fn)")
        return _jit_reward(self.reward_fn, self.data, jnp.asarray(params))


@functools.partial(jax.jit, static_argnums=0)
def _jit_reward(reward_fn, data, params):
    return reward_fn(data, params)


def _flat_spec(model: rewards.RewardModel):
    """``(P, unravel)`` of a reward model's flattened parameters."""
    shapes = jax.eval_shape(model.init, jax.random.key(0))
    n_params = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
    return n_params, rewards.unraveler(model)


@functools.lru_cache(maxsize=64)
def _maxent_functions(model: rewards.RewardModel, discount: float):
    """The maxent first stage's functions for one reward model (shared by every world: cached)."""
    unravel = rewards.unraveler(model)

    def reward_fn(data, params):
        _, features, _ = data
        return jax.vmap(lambda p: model.apply(unravel(p), features), out_axes=1)(params)

    def prepare(data, demo_weights):
        return weighted_counts(data[2], demo_weights)

    def gradient(data, params, context):
        mdp = data[0]
        empirical, starts = context
        r, pullback = jax.vjp(lambda p: reward_fn(data, p), params)
        g_r, log_g = maxent_reward_gradient(mdp, r, empirical, starts, discount=discount)
        (g,) = pullback(g_r)
        return g, log_g

    return gradient, prepare, reward_fn


def maxent_first_stage(
    mdp: TabularMDP, features, demos: Demos, model: rewards.RewardModel, *, discount: float = 1.0
) -> FirstStage:
    """The paper's first stage: maxent-form likelihood, analytic reward gradient pulled back by a VJP."""
    features = jnp.asarray(check_features(features, mdp.n_states))
    demos = check_demos(demos, mdp)
    counts = demo_counts(demos, mdp.n_states, dtype=features.dtype)
    n_params, _ = _flat_spec(model)
    gradient, prepare, reward_fn = _maxent_functions(model, float(discount))
    footprint = maxent_footprint(mdp.n_states, mdp.n_actions, demos.horizon, n_params, features.dtype.itemsize)
    return FirstStage(gradient, n_params, demos.n_demos, (mdp, features, counts), prepare, reward_fn, footprint)


def maxent_footprint(n_states: int, n_actions: int, horizon: int, n_params: int, itemsize: int = 4) -> int:
    """Working bytes per sample of the maxent gradient: the policies ``pi_t[S, A]`` for t < H - 1 (kept from
    the backward to the forward pass), the values and start masses ``[H, S]``, and a few ``[S]`` and
    ``[S, A]`` temporaries of one backup (the exponentials of ``Q``)."""
    h, s, a = int(horizon), int(n_states), int(n_actions)
    return itemsize * (max(h - 1, 0) * s * a + 2 * h * s + 3 * s * a + 6 * s + 4 * int(n_params))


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

    return FirstStage(gradient, int(n_params), int(n_demos), data, None, reward)


@functools.lru_cache(maxsize=64)
def _ascent_fn(gradient: Callable, prepare: Callable | None, m_steps: int, learning_rate: float, gradient_scale: str):
    def run(data, params, demo_weights):
        context = demo_weights if prepare is None else prepare(data, demo_weights)
        # per-sample 1/|O_i| (mean scale) or 1 (sum): the step is lr * scale * grad of the sum log g
        scale = demo_scale(demo_weights, gradient_scale)
        rate = learning_rate * scale[:, None]

        def body(_, p):
            return p + rate * gradient(data, p, context)[0]

        # log g is computed at the first and the last step only (a falling log g flags a diverging ascent);
        # leaving it out of the loop lets XLA drop its computation there
        g, log_g_start = gradient(data, params, context)
        if m_steps == 1:
            return params + rate * g, log_g_start * scale, log_g_start * scale
        p = jax.lax.fori_loop(0, m_steps - 2, body, params + rate * g)
        g, log_g = gradient(data, p, context)
        return p + rate * g, log_g * scale, log_g_start * scale

    return jax.jit(run)


class AscentResult(NamedTuple):
    """What one m-step ascent returns (trouble reported as data).

    ``log_g`` and ``log_g_start`` are on the ascent's gradient scale (``(1/|O_i|) log g`` for ``"mean"``).
    """

    params: jax.Array  # W^m [N, P]
    log_g: jax.Array  # [N], at the start of the m-th (last) step
    n_nonfinite: jax.Array  # samples with a non-finite entry in W^m
    log_g_start: jax.Array  # [N], at the start W^0 of the ascent


class Ascent:
    """Compiled m-step ascent for one (stage, m, lr, gradient scale): call it on any number of samples.

    Parameters
    ----------
    stage : FirstStage
    m_steps, learning_rate
        ``m`` and ``lambda`` of the paper's first stage.
    gradient_scale : {"mean", "sum"}
        ``"mean"`` (default) ascends ``(1/|O_i|) log g(O_i | W)``: sample ``i`` steps by ``lr / |O_i| * grad``
        with ``|O_i| = sum_n demo_weights[n, i]``; ``"sum"`` ascends ``log g(O_i | W)`` itself (see
        :mod:`psirl.likelihood`).
    chunk : int, optional
        Samples per compiled call on each device. Default: the largest power of two ``<= DEFAULT_CHUNK``
        whose working memory (``stage.footprint`` per sample) fits ``memory_budget``.
    memory_budget : int or str, optional
        Bytes (or ``"4GiB"``) the blocks in flight may use together; default
        :func:`psirl.memory.default_budget` (half the available memory). On a CPU backend, blocks run
        concurrently on threads (one per core, at most 8) only as far as whole blocks fit the budget.

    The Ascent owns its thread pool: use it as a context manager or call :meth:`close` when done.
    """

    def __init__(
        self,
        stage: FirstStage,
        *,
        m_steps: int,
        learning_rate: float,
        chunk: int | None = None,
        memory_budget: int | str | None = None,
        gradient_scale: str = "mean",
    ):
        self.stage = stage
        self.gradient_scale = check_gradient_scale(gradient_scale)
        self.memory_budget = memory.default_budget() if memory_budget is None else memory.parse_bytes(memory_budget)
        per_sample = stage.footprint or 1
        max_workers = _cpu_workers()
        if chunk is None:
            block, workers = memory.block_plan(
                per_sample * jax.device_count(), self.memory_budget, max_block=DEFAULT_CHUNK, max_workers=max_workers
            )
        else:
            if int(chunk) < 1:
                raise ValueError(f"chunk must be >= 1, got {chunk}")
            block = int(chunk)
            workers = max(1, min(max_workers, self.memory_budget // max(1, block * per_sample * jax.device_count())))
        self.chunk, self.workers = block, workers
        # compiled functions are cached per (gradient, prepare, m, lr, scale): one compilation per shape serves
        # every Ascent and every world
        self._run = _ascent_fn(stage.gradient, stage.prepare, int(m_steps), float(learning_rate), gradient_scale)
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._closed = False

    @property
    def block(self) -> int:
        """Samples per compiled call: ``chunk`` on each device."""
        return self.chunk * jax.device_count()

    def padded_size(self, n: int) -> int:
        """``n`` rounded up to a whole number of blocks and of :data:`DEFAULT_CHUNK` blocks per device: the
        size MCEM draws, so the draws (and hence the fit) do not depend on the memory budget."""
        granule = math.lcm(self.block, DEFAULT_CHUNK * jax.device_count())
        return -(-int(n) // granule) * granule

    def _executor(self) -> ThreadPoolExecutor | None:
        if self.workers < 2 or jax.default_backend() != "cpu":
            return None
        with self._lock:
            if self._closed:
                raise RuntimeError("this Ascent is closed")
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="psirl-first-stage")
            return self._pool

    def close(self) -> None:
        """Shut the thread pool down (idempotent); the Ascent cannot run afterwards."""
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def __enter__(self) -> Ascent:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __call__(self, params: jax.Array, demo_weights: jax.Array) -> AscentResult:
        """``params[N, P]``, ``demo_weights[n, N]`` -> :class:`AscentResult` ``(W^m[N, P], log_g[N],
        n_nonfinite, log_g_start[N])``.

        Samples run in blocks of :attr:`block` (the last one padded), so the ascent compiles once for every
        ``N``; callers that pass ``N = padded_size(N)`` avoid the padding copies. ``log_g`` is the
        log-likelihood at the start of the m-th (last) ascent step, ``log_g_start`` at ``W^0``, both on the
        gradient scale. The result does not depend on the thread
        schedule (blocks are independent and joined in order).
        """
        if self._closed:
            raise RuntimeError("this Ascent is closed")
        n = params.shape[0]
        size = self.block
        padded = -(-n // size) * size
        if padded != n:
            params, demo_weights = _pad_samples(params, demo_weights, padded)
        place = _sample_sharding(size, jax.device_count())

        def run_block(i):
            args = place(_block(params, i, size, 0), 0), place(_block(demo_weights, i, size, 1), 1)
            return jax.block_until_ready(self._run(self.stage.data, *args))

        n_blocks = padded // size
        pool = self._executor() if n_blocks > 1 else None
        outs = list(pool.map(run_block, range(n_blocks))) if pool else [run_block(i) for i in range(n_blocks)]
        p, log_g, n_bad, log_g_start = _join(
            tuple(o[0] for o in outs), tuple(o[1] for o in outs), tuple(o[2] for o in outs), n
        )
        return AscentResult(p, log_g, n_bad, log_g_start)


@functools.partial(jax.jit, static_argnums=2)
def _pad_samples(params, demo_weights, size):
    pad = size - params.shape[0]
    return (
        jnp.concatenate([params, jnp.zeros((pad, params.shape[1]), params.dtype)]),
        jnp.concatenate([demo_weights, jnp.ones((demo_weights.shape[0], pad), demo_weights.dtype)], axis=1),
    )


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _block(x, i, size, axis):
    return jax.lax.slice_in_dim(x, i * size, (i + 1) * size, axis=axis)


@functools.partial(jax.jit, static_argnums=3)
def _join(params, log_g, log_g_start, n):
    p = jnp.concatenate(params)[:n]
    n_bad = jnp.sum(~jnp.all(jnp.isfinite(p), axis=1))
    return p, jnp.concatenate(log_g)[:n], n_bad, jnp.concatenate(log_g_start)[:n]


def _cpu_workers() -> int:
    """Concurrent blocks on a CPU backend: one per core, at most 8 (1 on accelerators).

    XLA's CPU backend spreads one small op over several cores poorly: on 2 cores, running two 512-sample
    blocks at once in two threads was 1.9x faster than one call per block (analysis/benchmark.py). On
    accelerators, calls are dispatched asynchronously and no pool is used.
    """
    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(8, os.cpu_count() or 1))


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


def ascend(
    stage: FirstStage,
    params,
    demo_weights,
    *,
    m_steps: int,
    learning_rate: float,
    chunk: int | None = None,
    memory_budget: int | str | None = None,
    gradient_scale: str = "mean",
) -> AscentResult:
    """One-off convenience wrapper of :class:`Ascent` (loops should keep one Ascent)."""
    options = dict(chunk=chunk, memory_budget=memory_budget, gradient_scale=gradient_scale)
    with Ascent(stage, m_steps=m_steps, learning_rate=learning_rate, **options) as a:
        return a(params, demo_weights)
