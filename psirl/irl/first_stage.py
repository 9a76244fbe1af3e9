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
stage's per-sample footprint (:mod:`psirl.memory`, :func:`maxent_footprint`): for the maxent stage about
``H x S x A`` floats per sample for short demos (the policies the backward pass hands to the forward pass,
or on large worlds the temporaries of recomputing them) and ``2 H x S`` for long ones (values and start
masses; the policies are recomputed). An :class:`Ascent` owns its
compiled function and its thread pool; close it (or use it as a context manager) to release the threads.
:meth:`Ascent.bind` gives an Ascent over another stage of the same kind (equal :attr:`FirstStage.signature`,
e.g. the same reward model on another world) that shares the compiled function, so a loop over worlds or
trials compiles once.

``grad`` is that of ``(1/|O_i|) log g(O_i | W)`` (``gradient_scale="mean"``, the default: the average
per-demonstration log-likelihood) or of ``log g(O_i | W)`` (``"sum"``). A stage computes the sum and the
ascent applies the scale per sample, so any stage (also a user's NumPyro likelihood) gets both.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer.util import log_density

from psirl import memory, rewards
from psirl.likelihood import (
    KEEP_POLICIES_MAX_STATES,
    check_gradient_scale,
    demo_counts,
    demo_scale,
    maxent_reward_gradient,
    weighted_counts,
)
from psirl.mdp import Demos, TabularMDP, check_demos, check_features
from psirl.planning import UNROLL_MAX_HORIZON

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

#: XLA compile options of every compiled ascent on a CPU backend: let LLVM use 512-bit vectors where the CPU
#: has them (AVX-512; elsewhere the widest available). On the 2-core AVX-512 development machine this made the
#: ascent 1.16x faster at 10x10 (length 5, 2 x 256 samples) and 1.06x at 128x128 (length 64, 2 x 32), with
#: the same compile time and bit-identical results (in-process A/B, medians of 21 and 3 calls).
CPU_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}

#: Added for stages whose gradient is unrolled over time (maxent, ``H <=`` UNROLL_MAX_HORIZON) and keeps its
#: policies (worlds of at most :data:`psirl.likelihood.KEEP_POLICIES_MAX_STATES` states, the program the
#: option suits): XLA's YNNPACK fusions take single dots only, not the reductions and elementwise tails around
#: them. Same machine, in-process A/B at length 5: 1.34x faster at
#: 10x10, 1.14x at 32x32 and 1.19x at 64x64, bit-identical, about 0.08 s longer to compile; at 128x128 it
#: ran 0.68x as fast, and the scanned gradient (longer demos) 0.84-0.93x (32x32, 128x128), so neither uses it.
#: The option is experimental in XLA: where a jaxlib does not know an option, the ascent compiles without
#: the options (with a warning) instead of failing.
UNROLLED_CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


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
    max_block : int, optional
        The largest useful block (e.g. :func:`psirl.memory.cache_block` of the world's states); ``None``:
        :data:`DEFAULT_CHUNK`. Blocks of 32 or more samples give bit-identical ascents, so this sets speed only.
    compiler_options : dict, optional
        XLA CPU compile options that suit this stage's program, added to :data:`CPU_COMPILER_OPTIONS` on a CPU
        backend (speed only; e.g. :data:`UNROLLED_CPU_COMPILER_OPTIONS` for short maxent demos).
    signature : hashable, optional
        What the functions compute, ``data`` aside: stages with equal signatures may share one compiled
        ascent (:meth:`Ascent.bind`). :func:`maxent_first_stage` uses ``("maxent", model, discount)``;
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


def _maxent_functions(model: rewards.RewardModel, discount: float):
    """The maxent first stage's functions for one reward model (pure functions of the stage's data)."""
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
    data = (mdp, features, counts)
    signature = ("maxent", model, float(discount))
    max_block = memory.cache_block(mdp.n_states)
    unrolled_small = demos.horizon <= UNROLL_MAX_HORIZON and mdp.n_states <= KEEP_POLICIES_MAX_STATES
    options = UNROLLED_CPU_COMPILER_OPTIONS if unrolled_small else None
    return FirstStage(
        gradient, n_params, demos.n_demos, data, prepare, reward_fn, footprint, signature, max_block, options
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

    return FirstStage(gradient, int(n_params), int(n_demos), data, None, reward)


def _ascent_program(
    gradient: Callable, prepare: Callable | None, m_steps: int, learning_rate: float, gradient_scale: str
) -> Callable:
    """``run(data, params[B, P], demo_weights[n, B]) -> (W^m, log_g, log_g_start)``: one block's m steps."""

    def run(data, params, demo_weights):
        context = demo_weights if prepare is None else prepare(data, demo_weights)
        # per-sample 1/|O_i| (mean scale) or 1 (sum): the step is lr * scale * grad of the sum log g
        scale = demo_scale(demo_weights, gradient_scale)
        rate = learning_rate * scale[:, None]

        def body(i, carry):
            p, log_g_start, _ = carry
            g, log_g = gradient(data, p, context)
            # log g at the first step's start (W^0) and at the last step's (a falling log g flags divergence)
            return p + rate * g, jnp.where(i == 0, log_g, log_g_start), log_g

        # one gradient call site in one loop: XLA then reuses one set of buffers for every step (a separate
        # first and last call each kept their own, 1.7x the working memory at 64x64, length 32)
        nan = jnp.full(params.shape[:1], jnp.nan, params.dtype)
        p, log_g_start, log_g = jax.lax.fori_loop(0, m_steps, body, (params, nan, nan))
        return p, log_g * scale, log_g_start * scale

    return run


def _compiler_options(stage: FirstStage) -> dict | None:
    """The XLA options of a stage's compiled ascent: :data:`CPU_COMPILER_OPTIONS` and the stage's own, on CPU."""
    if jax.default_backend() != "cpu":
        return None
    return {**CPU_COMPILER_OPTIONS, **(stage.compiler_options or {})}


class _CompiledAscent:
    """``jax.jit(program)`` with XLA compile options, falling back to none where this jaxlib rejects one (the
    options set speed, and float rounding at most)."""

    def __init__(self, program: Callable, options: dict | None):
        self._program, self._lock = program, threading.Lock()
        self._fn = jax.jit(program, compiler_options=options) if options else jax.jit(program)
        self._plain = not options

    def lower(self, *args):
        """The jitted program's ``lower`` (``.compile().memory_analysis()`` in the footprint test)."""
        return self._fn.lower(*args)

    def __call__(self, *args):
        try:
            return self._fn(*args)
        except jax.errors.JaxRuntimeError as err:
            # jaxlib names an option it does not know ("No such compile option") or a value it rejects ("While
            # setting option ..."); any other error is the program's own
            if self._plain or not any(m in str(err) for m in ("compile option", "setting option")):
                raise
            with self._lock:
                if not self._plain:
                    warnings.warn(
                        f"first stage compiled without its XLA speed options ({err}); results differ by rounding only",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                    self._fn, self._plain = jax.jit(self._program), True
            return self._fn(*args)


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
        Samples per compiled call on each device. Default: the largest power of two ``<= DEFAULT_CHUNK`` and
        ``<= stage.max_block`` (cache-aware) whose working memory (``stage.footprint`` per sample) fits
        ``memory_budget``.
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
            largest = min(DEFAULT_CHUNK, stage.max_block or DEFAULT_CHUNK)
            block, workers = memory.block_plan(
                per_sample * jax.device_count(), self.memory_budget, max_block=largest, max_workers=max_workers
            )
        else:
            if int(chunk) < 1:
                raise ValueError(f"chunk must be >= 1, got {chunk}")
            block = int(chunk)
            workers = max(1, min(max_workers, self.memory_budget // max(1, block * per_sample * jax.device_count())))
        self.chunk, self.workers = block, workers
        self.m_steps, self.learning_rate = int(m_steps), float(learning_rate)
        # the compiled m-step ascent is owned by this Ascent (and the ones bind() derives from it): one
        # compilation per block shape, whatever the world's data
        program = _ascent_program(stage.gradient, stage.prepare, self.m_steps, self.learning_rate, gradient_scale)
        self._run = _CompiledAscent(program, _compiler_options(stage))
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._closed = False

    def bind(self, stage: FirstStage) -> Ascent:
        """An Ascent over ``stage`` with this one's compiled function, settings and block plan (a new thread
        pool). ``stage`` must compute the same functions (:meth:`FirstStage.shares_functions_with`); data of
        other shapes compile once more, in the shared function. Raises ``ValueError`` otherwise."""
        if not self.stage.shares_functions_with(stage):
            raise ValueError(
                "Ascent.bind: the stage computes other functions than this Ascent's "
                f"(signature {stage.signature!r}, this Ascent's {self.stage.signature!r})"
            )
        if stage.n_params != self.stage.n_params:
            raise ValueError(
                f"Ascent.bind: the stage has {stage.n_params} parameters, this Ascent's {self.stage.n_params}"
            )
        other = object.__new__(Ascent)
        other.__dict__.update(self.__dict__)
        other.stage, other._pool, other._lock, other._closed = stage, None, threading.Lock(), False
        return other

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

    def __call__(self, params: jax.Array, demo_weights: jax.Array, *, n_valid: int | None = None) -> AscentResult:
        """``params[N, P]``, ``demo_weights[n, N]`` -> :class:`AscentResult` ``(W^m[N, P], log_g[N],
        n_nonfinite, log_g_start[N])``.

        Samples run in blocks of :attr:`block` (the last one padded), so the ascent compiles once for every
        ``N``; callers that pass ``N = padded_size(N)`` avoid the padding copies. ``log_g`` is the
        log-likelihood at the start of the m-th (last) ascent step, ``log_g_start`` at ``W^0``, both on the
        gradient scale. The result does not depend on the thread schedule (blocks are independent and joined
        in order).

        ``n_valid``: only the first ``n_valid`` samples are wanted. The blocks covering them are run and the
        outputs keep the input's ``N`` rows (one compiled shape for every ``n_valid``: MCEM passes arrays of a
        fixed capacity); rows past the last run block keep ``W^0`` and get NaN ``log_g``, and ``n_nonfinite``
        counts the first ``n_valid`` rows only.
        """
        if self._closed:
            raise RuntimeError("this Ascent is closed")
        n = params.shape[0]
        size = self.block
        padded = -(-n // size) * size
        if padded != n:
            params, demo_weights = _pad_samples(params, demo_weights, padded)
        wanted = n if n_valid is None else max(0, min(int(n_valid), n))
        n_blocks = -(-wanted // size)
        place = _sample_sharding(size, jax.device_count())

        def run_block(i):
            args = place(_block(params, i * size, size, 0), 0), place(_block(demo_weights, i * size, size, 1), 1)
            return jax.block_until_ready(self._run(self.stage.data, *args))

        pool = self._executor() if n_blocks > 1 else None
        outs = list(pool.map(run_block, range(n_blocks))) if pool else [run_block(i) for i in range(n_blocks)]
        if n_blocks == 1 and padded == size:  # one block: its outputs are the result
            p, log_g, log_g_start = outs[0]
        else:  # written in order into buffers of the input's (padded) size: one compiled shape for every N
            buffers = _buffers(params)
            for i, out in enumerate(outs):
                buffers = _write(buffers, out, i * size)
            p, log_g, log_g_start = buffers
        if padded != n:
            p, log_g, log_g_start = p[:n], log_g[:n], log_g_start[:n]
        return AscentResult(p, log_g, _count_nonfinite(p, wanted), log_g_start)


@functools.partial(jax.jit, static_argnums=2)
def _pad_samples(params, demo_weights, size):
    pad = size - params.shape[0]
    return (
        jnp.concatenate([params, jnp.zeros((pad, params.shape[1]), params.dtype)]),
        jnp.concatenate([demo_weights, jnp.ones((demo_weights.shape[0], pad), demo_weights.dtype)], axis=1),
    )


@functools.partial(jax.jit, static_argnums=(2, 3))
def _block(x, start, size, axis):
    # the start is traced: one compilation per (array, block) shape serves every block
    return jax.lax.dynamic_slice_in_dim(x, start, size, axis=axis)


@jax.jit
def _buffers(params):
    """Output buffers ``(W^m, log_g, log_g_start)`` of a call: ``W^0`` and NaN until blocks are written."""
    nan = jnp.full(params.shape[:1], jnp.nan, params.dtype)
    return jnp.array(params, copy=True), nan, nan


@functools.partial(jax.jit, donate_argnums=0)
def _write(buffers, out, start):
    return tuple(jax.lax.dynamic_update_slice_in_dim(b, o, start, axis=0) for b, o in zip(buffers, out, strict=True))


@jax.jit
def _count_nonfinite(params, n):
    """Rows among the first ``n`` with a non-finite entry."""
    rows = jnp.arange(params.shape[0]) < n
    return jnp.sum(rows & ~jnp.all(jnp.isfinite(params), axis=1))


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
