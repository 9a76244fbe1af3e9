"""Gradient ascent: the update every fit in psirl takes, and the compiled, batched first-stage ascent.

- :func:`make_optimizer` and :func:`ascent_step`: one optax transformation, applied to ascend. MaxEnt and Deep
  MaxEnt (:mod:`psirl.irl.maxent`) and SIRL's first stage all maximise a log-likelihood with them; plain
  gradient ascent (``"sgd"``) is the paper's, and the default of both.
- :class:`Ascent`: a :class:`~psirl.irl.first_stage.FirstStage`'s ``m`` ascent steps for all Monte Carlo
  samples at once, in blocks, so one compiled function serves every sample size ``N_t``. An Ascent holds its
  compiled function and no threads: the caller chooses how blocks run (:func:`block_map`).
  :func:`share_ascent` gives an Ascent over another stage of the same kind (equal
  :attr:`~psirl.irl.first_stage.FirstStage.signature`, e.g. the same reward model on another world) that
  shares the compiled function, so a loop over worlds or trials compiles once.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from psirl import memory
from psirl.irl.first_stage import FirstStage
from psirl.likelihood import check_gradient_scale, demo_scale

__all__ = [
    "OPTIMIZERS",
    "OPTIMIZER_NAMES",
    "check_ascent_options",
    "make_optimizer",
    "ascent_step",
    "CPU_COMPILER_OPTIONS",
    "Ascent",
    "AscentResult",
    "share_ascent",
    "block_map",
]

OPTIMIZERS = {"sgd": optax.sgd, "adam": optax.adam}
#: Names of the optimisers (:data:`OPTIMIZERS`).
OPTIMIZER_NAMES = tuple(OPTIMIZERS)


def check_ascent_options(config) -> None:
    """Raise ``ValueError`` naming the bad setting of a gradient-ascent config (``learning_rate`` > 0, a known
    ``optimizer``, ``init_scale`` > 0, a known ``gradient_scale``): the settings MaxEnt's and EM-MLIRL's M-step
    share."""
    if not config.learning_rate > 0:
        raise ValueError(f"learning_rate must be > 0, got {config.learning_rate}")
    if config.optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {config.optimizer!r}; expected one of {', '.join(OPTIMIZERS)}")
    if not config.init_scale > 0:
        raise ValueError(f"init_scale must be > 0, got {config.init_scale}")
    check_gradient_scale(config.gradient_scale)


def make_optimizer(name: str, learning_rate) -> optax.GradientTransformation:
    """An optax optimiser by name (``sgd``: plain gradient steps, as in the paper).

    ``learning_rate`` is a number, or an array that broadcasts against the parameters: SIRL's first stage
    gives each sample its own rate, ``lambda / |O_i|`` on the mean scale, so that ``sgd`` steps each sample by
    ``lambda`` times the gradient of its average per-demonstration log-likelihood.
    """
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {name!r}; expected one of {', '.join(OPTIMIZERS)}")
    return OPTIMIZERS[name](learning_rate)


def ascent_step(
    optimizer: optax.GradientTransformation, grad, opt_state, params, *, scale=None
) -> tuple[jax.Array, optax.OptState]:
    """One step of ``optimizer`` **up** the gradient ``scale * grad`` of the objective (``scale``: the
    objective's factor, e.g. ``1/n`` on the mean gradient scale; ``None``: 1). Returns ``(params, opt_state)``."""
    descent = -grad if scale is None else -scale * grad
    updates, opt_state = optimizer.update(descent, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


#: XLA compile options of every compiled ascent on a CPU backend: let LLVM use 512-bit vectors where the CPU
#: has them (AVX-512; elsewhere the widest available): faster, same compile time, bit-identical results
#: (docs/design.md section 12, "Measured choices").
CPU_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}


def _ascent_program(
    gradient: Callable, prepare: Callable | None, m_steps: int, learning_rate: float, gradient_scale: str
) -> Callable:
    """``run(data, params[B, P], demo_weights[n, B]) -> (W^m, log_g, log_g_start)``: one block's m steps."""

    def run(data, params, demo_weights):
        context = demo_weights if prepare is None else prepare(data, demo_weights)
        # per-sample 1/|O_i| (mean scale) or 1 (sum): sample i's rate is lr * scale_i, so plain SGD on the
        # gradient of the sum log g steps it by lr times the gradient of its scaled log g
        scale = demo_scale(demo_weights, gradient_scale)
        optimizer = make_optimizer("sgd", learning_rate * scale[:, None])

        def body(i, carry):
            p, opt_state, log_g_start, _ = carry
            g, log_g = gradient(data, p, context)
            p, opt_state = ascent_step(optimizer, g, opt_state, p)
            # log g at the first step's start (W^0) and at the last step's (a falling log g flags divergence)
            return p, opt_state, jnp.where(i == 0, log_g, log_g_start), log_g

        # one gradient call site in one loop: XLA then reuses one set of buffers for every step (a separate
        # first and last call each kept their own)
        nan = jnp.full(params.shape[:1], jnp.nan, params.dtype)
        init = (params, optimizer.init(params), nan, nan)
        p, _, log_g_start, log_g = jax.lax.fori_loop(0, m_steps, body, init)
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
    block : int, optional
        Samples per compiled call on each device. Default: the largest power of two ``<=``
        :data:`psirl.memory.MAX_BLOCK` and ``<= stage.max_block`` (cache-aware) whose working memory
        (``stage.footprint`` per sample) fits ``memory_budget``.
    memory_budget : int or str, optional
        Bytes (or ``"4GiB"``) the blocks in flight may use together; default
        :func:`psirl.memory.default_budget` (half the available memory). :attr:`workers` is how many whole
        blocks fit it at once (at most one per CPU core, 8 in all; 1 on accelerators).
    workers : int, optional
        Overrides that count (:func:`share_ascent` copies it).
    program : callable, optional
        A compiled ascent to reuse (:func:`share_ascent` passes the shared one); built here by default.

    Notes
    -----
    An Ascent holds no threads: a caller that wants blocks to run concurrently passes a ``map_blocks``
    (e.g. :func:`block_map`'s) to each call.
    """

    def __init__(
        self,
        stage: FirstStage,
        *,
        m_steps: int,
        learning_rate: float,
        block: int | None = None,
        memory_budget: int | str | None = None,
        gradient_scale: str = "mean",
        workers: int | None = None,
        program: Callable | None = None,
    ):
        self.stage = stage
        self.gradient_scale = check_gradient_scale(gradient_scale)
        self.memory_budget = memory.default_budget() if memory_budget is None else memory.parse_bytes(memory_budget)
        per_sample = stage.footprint or 1
        max_workers = _cpu_workers()
        if block is None:
            largest = min(memory.MAX_BLOCK, stage.max_block or memory.MAX_BLOCK)
            size, fit = memory.block_plan(
                per_sample * jax.device_count(), self.memory_budget, max_block=largest, max_workers=max_workers
            )
        else:
            if int(block) < 1:
                raise ValueError(f"block must be >= 1, got {block}")
            size = int(block)
            fit = max(1, min(max_workers, self.memory_budget // max(1, size * per_sample * jax.device_count())))
        self.block_per_device = size
        self.workers = fit if workers is None else max(1, int(workers))
        self.m_steps, self.learning_rate = int(m_steps), float(learning_rate)
        if program is None:
            # one compilation per block shape, whatever the world's data (shared by share_ascent)
            source = _ascent_program(stage.gradient, stage.prepare, self.m_steps, self.learning_rate, gradient_scale)
            program = _CompiledAscent(source, _compiler_options(stage))
        self.program = program

    @property
    def block(self) -> int:
        """Samples per compiled call: :attr:`block_per_device` on each device."""
        return self.block_per_device * jax.device_count()

    def padded_size(self, n: int) -> int:
        """``n`` rounded up to a whole number of blocks and of :data:`psirl.memory.MAX_BLOCK` blocks per device:
        the size MCEM draws, so the draws (and hence the fit) do not depend on the memory budget."""
        granule = math.lcm(self.block, memory.MAX_BLOCK * jax.device_count())
        return -(-int(n) // granule) * granule

    def __call__(
        self, params: jax.Array, demo_weights: jax.Array, *, n_valid: int | None = None, map_blocks: Callable = map
    ) -> AscentResult:
        """``params[N, P]``, ``demo_weights[n, N]`` -> :class:`AscentResult` ``(W^m[N, P], log_g[N],
        n_nonfinite, log_g_start[N])``.

        Samples run in blocks of :attr:`block` (the last one padded), so the ascent compiles once for every
        ``N``; callers that pass ``N = padded_size(N)`` avoid the padding copies. ``log_g`` is the
        log-likelihood at the start of the m-th (last) ascent step, ``log_g_start`` at ``W^0``, both on the
        gradient scale. ``map_blocks(run, indices)`` runs the blocks (default: one after another; :func:`block_map`
        gives a thread pool's map). The result does not depend on the schedule: blocks are independent and
        joined in order.

        ``n_valid``: only the first ``n_valid`` samples are wanted. The blocks covering them are run and the
        outputs keep the input's ``N`` rows (one compiled shape for every ``n_valid``: MCEM passes arrays of a
        fixed capacity); rows past the last run block keep ``W^0`` and get NaN ``log_g``, and ``n_nonfinite``
        counts the first ``n_valid`` rows only.
        """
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
            return jax.block_until_ready(self.program(self.stage.data, *args))

        outs = list(map_blocks(run_block, range(n_blocks)))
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


def share_ascent(ascent: Ascent, stage: FirstStage) -> Ascent:
    """An Ascent over ``stage`` with ``ascent``'s compiled program, settings and block plan, so a loop over
    worlds or trials compiles once. ``stage`` must compute the same functions
    (:meth:`FirstStage.shares_functions_with`, e.g. the same reward model on another world) with as many
    parameters; data of other shapes compile once more, in the shared program. Raises ``ValueError``
    otherwise."""
    if not ascent.stage.shares_functions_with(stage):
        raise ValueError(
            "share_ascent: the stage computes other functions than the ascent's "
            f"(signature {stage.signature!r}, the ascent's {ascent.stage.signature!r})"
        )
    if stage.n_params != ascent.stage.n_params:
        raise ValueError(
            f"share_ascent: the stage has {stage.n_params} parameters, the ascent's {ascent.stage.n_params}"
        )
    return Ascent(
        stage,
        m_steps=ascent.m_steps,
        learning_rate=ascent.learning_rate,
        block=ascent.block_per_device,
        memory_budget=ascent.memory_budget,
        gradient_scale=ascent.gradient_scale,
        workers=ascent.workers,
        program=ascent.program,
    )


@contextlib.contextmanager
def block_map(ascent: Ascent):
    """A ``map_blocks`` for ``ascent``'s calls: a thread pool's ``map`` with :attr:`Ascent.workers` threads on
    a CPU backend (XLA's CPU backend spreads one small op over several cores poorly, so whole blocks run side
    by side), the built-in ``map`` otherwise. The pool is shut down when the block ends."""
    if ascent.workers < 2 or jax.default_backend() != "cpu":
        yield map
        return
    with ThreadPoolExecutor(max_workers=ascent.workers, thread_name_prefix="psirl-first-stage") as pool:
        yield pool.map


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

    XLA's CPU backend spreads one small op over several cores poorly, so whole blocks run side by side
    (:func:`block_map`; docs/design.md section 12). On accelerators, calls are dispatched asynchronously and no
    pool is used.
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
