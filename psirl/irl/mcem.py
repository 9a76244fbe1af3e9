"""MCEM for SIRL as pure kernels, one function per equation of the paper (paper Section 3, Algorithm 1;
design.md section 7).

The reward weights ``W`` follow a Gaussian mixture ``h(W | Theta2)``. Each MCEM iteration ``t``
(the ``step`` of :func:`build_step`):

1. draws ``W_i ~ h(. | Theta2^t)``, ``i = 1..N_t`` (:mod:`psirl.mixture`), and for each ``i`` a uniform
   random subset ``O_i`` of ``ceil(eps * n)`` demos (:func:`subset_size`, :func:`draw_subsets`);
2. first stage, :class:`~psirl.irl.ascent.Ascent`: ``W_i^m``, ``m`` gradient-ascent steps of rate ``lambda`` on
   ``(1/|O_i|) log g(O_i | W)``, the average per-demonstration log-likelihood (``gradient_scale="mean"``, the
   default; ``"sum"``: on ``log g(O_i | W)``, design.md section 6) for all ``i`` at once;
3. second stage, :func:`second_stage`: EM fit of the K-component mixture to ``{W_i^m}``, warm-started from
   ``Theta2^t``;
4. the stopping statistic, :func:`mcem_relative_change`:
   ``max_j |Theta^t_j - Theta^{t-1}_j| / (|Theta^t_j| + delta)``;
5. the next sample size, :func:`next_sample_size`: ``N_{t+1} = min(growth * N_t, n_max)``.

MCEM stops when the statistic is below ``eps_mcem`` ``n_consecutive`` (3) times in a row (Booth & Hobert
1999), or after ``max_iterations`` (flagged not converged). ``Theta`` is the concatenation of (alpha, mu,
Sigma) — or (alpha, mu) with ``stop_on="alpha_mu"`` — in the fixed component order. Label switching: EM is
warm-started from the previous mixture, so component ``k`` keeps its identity from one iteration to the next;
no relabelling is done, and the rule compares components index by index.

BlackJAX-style kernels: :func:`init` gives the :class:`MCEMState` (which carries its key) and
:func:`build_step` ``(stage, config)`` gives ``step(state) -> (state, info)``, whose inputs and outputs are
arrays and NamedTuples: no clock, no thread pool, no wait for the device. The driver
:func:`psirl.irl.sirl.fit` runs the loop and owns the threads the first stage's blocks run on, the host
synchronisation, the timing, the progress display, checkpoint I/O and the EVD hook.

Divergence is reported as data in :class:`MCEMInfo`: ``n_nonfinite`` first-stage samples (dropped from EM),
``n_falling`` samples whose ``log g`` fell during their m-step ascent (the step is too large for the
likelihood), ``em_degenerate`` components whose covariance update EM refused, and EM's own log-likelihood
``em_log_likelihood`` (non-finite when the samples lie far outside every component). The driver stops at the
first iteration whose mixture is non-finite or whose samples cannot be fitted.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from psirl import mixture as gmm
from psirl.config import option
from psirl.irl.ascent import Ascent
from psirl.irl.first_stage import FirstStage
from psirl.likelihood import GRADIENT_SCALE_HELP, GRADIENT_SCALES
from psirl.memory import MAX_BLOCK

__all__ = [
    "SIRLConfig",
    "MCEMState",
    "MCEMInfo",
    "init",
    "build_step",
    "count_falling",
    "second_stage",
    "mcem_relative_change",
    "next_sample_size",
    "subset_size",
    "draw_subsets",
    "draw",
    "capacity",
    "mixture_mean",
]


#: Covariance types of the mixture components (:func:`psirl.mixture.fit_em`).
COVARIANCE_TYPES = ("full", "diag")
#: What the stopping rule compares: all of (alpha, mu, Sigma), or (alpha, mu).
STOP_ON = ("all", "alpha_mu")


@dataclasses.dataclass(frozen=True)
class SIRLConfig:
    """MCEM hyperparameters. Paper defaults: N_0 = 10 doubling, m = 20, lambda = 0.01, eps = 0.95, K = 3,
    at most 1000 EM iterations. Not given by the paper (design.md section 7): delta = 1e-3, eps_mcem = 1e-2,
    n_max = 5120, max_iterations = 15, EM tolerance 1e-6, covariance regularisation 1e-6.
    ``gradient_scale``: the first stage ascends ``(1/|O_i|) log g(O_i | W)`` (``"mean"``, default) or
    ``log g(O_i | W)`` (``"sum"``), design.md section 6; ``mean_log_likelihood`` is reported on that scale.
    """

    n_components: int = option(3, "mixture components K", flag="--components", minimum=1)
    n0: int = option(10, "initial Monte Carlo sample size N_0", minimum=1)
    growth: int = option(2, "N_{t+1} = growth * N_t", minimum=1)
    n_max: int = option(5120, "cap on N_t", minimum=1)
    m_steps: int = option(20, "first-stage ascent steps m", minimum=1)
    learning_rate: float = option(0.01, "first-stage learning rate lambda", flag="--lr")
    eps: float = option(0.95, "demo fraction of each representative subset")
    max_em_iter: int = option(1000, "EM iterations per second stage", minimum=1)
    em_tol: float = option(1e-6, "EM log-likelihood tolerance")
    reg_covar: float = option(1e-6, "covariance regularisation")
    covariance_type: str = option("full", "covariance type", flag="--covariance", choices=COVARIANCE_TYPES)
    delta: float = option(1e-3, "delta of the stopping rule")
    eps_mcem: float = option(1e-2, "threshold of the stopping rule")
    n_consecutive: int = option(3, "consecutive iterations under eps-mcem", flag="--consecutive", minimum=1)
    max_iterations: int = option(15, "MCEM iteration cap", minimum=1)
    stop_on: str = option("all", "parameters the rule watches", choices=STOP_ON)
    init_scale: float = option(1.0, "s0 of the initial mixture")
    n_draws: int = option(1000, "posterior draws saved from the final mixture", flag="--draws", minimum=1)
    gradient_scale: str = option("mean", GRADIENT_SCALE_HELP, choices=GRADIENT_SCALES)

    def __post_init__(self):
        checks = [
            (self.n_components >= 1, "n_components must be >= 1"),
            (self.n0 >= 1, "n0 must be >= 1"),
            (self.growth >= 1, "growth must be >= 1"),
            (self.n_max >= self.n0, "n_max must be >= n0"),
            (self.m_steps >= 1, "m_steps must be >= 1"),
            (self.learning_rate > 0, "learning_rate must be > 0"),
            (0 < self.eps <= 1, "eps must be in (0, 1]"),
            (self.max_em_iter >= 1, "max_em_iter must be >= 1"),
            (self.em_tol > 0, "em_tol must be > 0"),
            (self.reg_covar >= 0, "reg_covar must be >= 0"),
            (self.covariance_type in COVARIANCE_TYPES, "covariance_type must be 'full' or 'diag'"),
            (self.delta > 0, "delta must be > 0"),
            (self.eps_mcem > 0, "eps_mcem must be > 0"),
            (self.n_consecutive >= 1, "n_consecutive must be >= 1"),
            (self.max_iterations >= 1, "max_iterations must be >= 1"),
            (self.stop_on in STOP_ON, "stop_on must be 'all' or 'alpha_mu'"),
            (self.init_scale > 0, "init_scale must be > 0"),
            (self.n_draws >= 1, "n_draws must be >= 1"),
            (self.gradient_scale in GRADIENT_SCALES, f"gradient_scale must be one of {', '.join(GRADIENT_SCALES)}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"SIRLConfig: {message}")

    @classmethod
    def long_first_stage(cls, **changes) -> SIRLConfig:
        """The paper's config with a longer first stage, :data:`LONG_FIRST_STAGE` (m = 100 steps of 0.05 per
        sample instead of 20 of 0.01): on the paper's world the paper's stage leaves the mixture mean's gradient
        norm 20-80 times MaxEnt's ``grad_tol``, the long one reaches a converged MaxEnt's log-likelihood
        (``analysis/first_stage_check.py``; design.md section 7). ``changes`` override fields."""
        return cls(**{**LONG_FIRST_STAGE, **changes})


#: A first stage that converges on the paper's world (:meth:`SIRLConfig.long_first_stage`).
LONG_FIRST_STAGE = {"m_steps": 100, "learning_rate": 0.05}
#: SIRL's first-stage budgets by name (``psirl fit sirl --budget``): the paper's (default) and the long one.
SIRL_BUDGETS = ("paper", "long")


class MCEMState(NamedTuple):
    """The resumable state of the MCEM loop (it carries its own key).

    Attributes
    ----------
    key : jax.Array
        The key the next iteration splits.
    mixture : GaussianMixture
        ``Theta2^t``.
    n_samples : int32 scalar
        ``N_t``, the next iteration's Monte Carlo sample size.
    iteration : int32 scalar
        ``t``, iterations done.
    stable_count : int32 scalar
        Consecutive iterations with the stopping statistic under ``eps_mcem``.
    converged : bool scalar
        ``stable_count >= n_consecutive``.
    """

    key: jax.Array
    mixture: gmm.GaussianMixture
    n_samples: jax.Array
    iteration: jax.Array
    stable_count: jax.Array
    converged: jax.Array


class MCEMInfo(NamedTuple):
    """What one MCEM iteration measured (trouble reported as data; every field a JAX scalar).

    ``mean_log_likelihood`` is the mean over the (finite) samples of ``log g`` at the start of their last
    ascent step, on the config's gradient scale (per demonstration for ``"mean"``). ``n_nonfinite``: samples
    with a non-finite ``W^m`` (dropped from EM) plus non-finite mixture entries; ``n_falling``: finite samples
    whose ``log g`` fell during the ascent (a diverging ascent: the step is too large); ``em_degenerate``:
    components whose covariance update EM refused (not positive definite in float32; they kept their previous
    parameters); ``em_log_likelihood``: EM's mean log-likelihood of the samples (non-finite when the samples
    lie far outside every component: EM then keeps the previous mixture).
    """

    n_samples: jax.Array
    relative_change: jax.Array
    mean_log_likelihood: jax.Array
    em_iterations: jax.Array
    em_converged: jax.Array
    n_empty: jax.Array
    n_nonfinite: jax.Array
    n_falling: jax.Array
    em_degenerate: jax.Array
    em_log_likelihood: jax.Array


#: A sample's ascent counts as falling when its log g dropped by more than this fraction of ``|log g|`` plus
#: 1e-3 (an absolute floor for log g near 0): float32 round-off of a converged ascent stays far below it.
FALLING_TOLERANCE = 1e-4


def subset_size(n_demos: int, eps: float) -> int:
    """``ceil(eps * n)`` demos per representative subset (at least 1, at most n)."""
    return min(n_demos, max(1, math.ceil(eps * n_demos - 1e-9)))


def draw_subsets(key: jax.Array, n_demos: int, n_samples: int, size: int) -> jax.Array:
    """0/1 demo weights ``[n_demos, n_samples]``: per sample, a uniform random subset of ``size`` demos."""
    u = jax.random.uniform(key, (n_samples, n_demos))
    ranks = jnp.argsort(jnp.argsort(u, axis=1), axis=1)
    return (ranks < size).T.astype(jnp.float32)


def next_sample_size(n_samples: int, config: SIRLConfig) -> int:
    """``N_{t+1} = min(growth * N_t, n_max)``: the Monte Carlo sample size of the next iteration."""
    return min(int(n_samples) * config.growth, config.n_max)


def mcem_relative_change(new, old, delta: float, *, stop_on: str = "all") -> jax.Array:
    """``max_j |new_j - old_j| / (|new_j| + delta)``: the MCEM stopping statistic.

    ``new`` and ``old`` are parameter vectors, or two :class:`~psirl.mixture.GaussianMixture` whose
    parameters (alpha, mu, Sigma; ``stop_on="alpha_mu"``: alpha, mu) are flattened in component order.
    Returns a JAX scalar (no host synchronisation).
    """
    if isinstance(new, gmm.GaussianMixture):
        return _mixture_change(new, old, stop_on, float(delta))
    return _vector_change(jnp.asarray(new), jnp.asarray(old), float(delta))


@functools.partial(jax.jit, static_argnums=2)
def _vector_change(new, old, delta):
    return jnp.max(jnp.abs(new - old) / (jnp.abs(new) + delta))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _mixture_change(new, old, stop_on, delta):
    flat_new, flat_old = gmm.flatten_params(new, stop_on), gmm.flatten_params(old, stop_on)
    return jnp.max(jnp.abs(flat_new - flat_old) / (jnp.abs(flat_new) + delta))


def second_stage(
    samples: jax.Array, sample_weight: jax.Array, init_mixture: gmm.GaussianMixture, config: SIRLConfig
) -> tuple[gmm.GaussianMixture, gmm.EMInfo]:
    """The second stage: EM fit of the K-component mixture to the weighted samples ``W^m``, warm-started from
    ``init_mixture`` (``Theta2^t``), with the config's covariance type, iteration cap, tolerance and
    regularisation. Rows of weight 0 (padding, non-finite samples) do not count. Returns
    ``(mixture, EMInfo)`` (:func:`psirl.mixture.fit_em`)."""
    return gmm.fit_em(
        samples,
        init_mixture,
        covariance_type=config.covariance_type,
        max_iter=config.max_em_iter,
        tol=config.em_tol,
        reg_covar=config.reg_covar,
        sample_weight=sample_weight,
    )


def init(key: jax.Array, *, n_params: int, config: SIRLConfig = SIRLConfig()) -> MCEMState:
    """``Theta2^0``: alpha uniform, ``mu_k ~ N(0, s0^2 I)``, ``Sigma_k = s0^2 I``; ``N_0`` samples."""
    key, k_init = jax.random.split(key)
    mix = gmm.init_mixture(
        k_init, n_components=config.n_components, n_features=int(n_params), init_scale=config.init_scale
    )
    zero = jnp.zeros((), jnp.int32)
    return MCEMState(key, mix, jnp.asarray(config.n0, jnp.int32), zero, zero, jnp.zeros((), bool))


@jax.jit
def count_falling(log_g, log_g_start, valid):
    """Valid samples whose log g fell during the ascent, from ``log_g_start`` to ``log_g``, by more than the
    round-off tolerance ``FALLING_TOLERANCE |log_g_start| + 1e-3`` (a JAX scalar)."""
    return _count_falling(log_g, log_g_start, valid)


def _count_falling(log_g, log_g_start, valid):
    drop = log_g_start - log_g
    tol = FALLING_TOLERANCE * jnp.abs(log_g_start) + 1e-3
    return jnp.sum(valid & jnp.isfinite(log_g_start) & ~(drop <= tol))


@jax.jit
def _usable(w_m, log_g, log_g_start, n):
    """Rows to fit: the first ``n`` (the rest fill the fixed capacity) that are finite. Non-finite rows are
    zeroed, because a zero weight does not cancel a NaN. Returns ``(x, weight, n_nonfinite among the first n,
    mean log g of the fitted rows, n_falling)``; ``n`` is traced, so one compilation serves every ``N_t``."""
    valid = jnp.arange(w_m.shape[0]) < n
    finite = jnp.all(jnp.isfinite(w_m), axis=1)
    x = jnp.where(finite[:, None], w_m, 0.0)
    fitted = valid & finite
    mean_log_g = jnp.sum(jnp.where(fitted, log_g, 0.0)) / jnp.sum(fitted)
    return x, fitted.astype(w_m.dtype), jnp.sum(valid & ~finite), mean_log_g, _count_falling(log_g, log_g_start, fitted)


def capacity(config: SIRLConfig, ascent: Ascent) -> int:
    """Rows of every iteration's arrays: ``n_max`` (``N_t <= n_max``) rounded up to whole blocks
    (:meth:`Ascent.padded_size`). A fixed size makes the draws, the first stage's bookkeeping and EM one
    compilation each for the whole run; rows past ``N_t`` have weight 0 (and past its blocks, no ascent)."""
    return ascent.padded_size(int(config.n_max))


def draw(
    key: jax.Array, mixture: gmm.GaussianMixture, size: int, n_demos: int, subset: int, *, n_valid: int | None = None
):
    """``size`` weight draws ``W[size, P]`` from the mixture and a demo subset ``[n_demos, size]`` for each.

    Drawn in blocks of :data:`~psirl.memory.MAX_BLOCK` (``size`` must be a multiple), block ``b``
    from ``fold_in(key, b)``: the first rows do not depend on ``size``, so the draws of an iteration do not
    depend on the capacity (nor on ``n_max``). ``n_valid``: only the blocks covering the first ``n_valid`` rows
    are drawn (the rest are 0, with empty subsets); one compilation serves every ``n_valid``."""
    if size % MAX_BLOCK:
        raise ValueError(f"draw: size {size} is not a multiple of {MAX_BLOCK}")
    n_blocks = size // MAX_BLOCK
    if n_valid is not None:
        n_blocks = min(n_blocks, -(-int(n_valid) // MAX_BLOCK))
    return _draw(key, mixture, int(size), int(n_demos), int(subset), n_blocks)


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _draw(key, mixture, size, n_demos, subset, n_blocks):
    def body(b, buffers):
        w, weights = buffers
        k_draw, k_subset = jax.random.split(jax.random.fold_in(key, b))
        w_b = gmm.sample(k_draw, mixture, MAX_BLOCK)
        s_b = draw_subsets(k_subset, n_demos, MAX_BLOCK, subset)
        start = b * MAX_BLOCK
        return (
            jax.lax.dynamic_update_slice_in_dim(w, w_b.astype(w.dtype), start, axis=0),
            jax.lax.dynamic_update_slice_in_dim(weights, s_b, start, axis=1),
        )

    # a traced trip count: the work is that of the wanted blocks, the compilation one for every N_t
    init = (jnp.zeros((size, mixture.means.shape[1]), mixture.means.dtype), jnp.zeros((n_demos, size), jnp.float32))
    return jax.lax.fori_loop(0, n_blocks, body, init)


def build_step(
    stage: FirstStage, config: SIRLConfig = SIRLConfig(), *, ascent: Ascent | None = None, map_blocks: Any = map
) -> Callable[[MCEMState], tuple[MCEMState, MCEMInfo]]:
    """The MCEM kernel: ``step(state) -> (state, info)``, one iteration of draws (:func:`draw`), first stage,
    :func:`second_stage`, :func:`mcem_relative_change` and :func:`next_sample_size`.

    Parameters
    ----------
    stage : FirstStage
        The batched likelihood gradient.
    config : SIRLConfig
    ascent : Ascent, optional
        The compiled first stage, built here when not given (pass one to share a compilation across fits,
        :func:`~psirl.irl.ascent.share_ascent`); its ``m_steps``, learning rate and gradient scale must be
        the config's.
    map_blocks : callable, optional
        How the first stage's sample blocks run (:meth:`Ascent.__call__`): the built-in ``map`` (one after
        another) by default; the driver passes a thread pool's (:func:`~psirl.irl.ascent.block_map`).

    Notes
    -----
    ``step`` reads no clock and does not wait for the device: the new state's and the info's numbers are JAX
    scalars. Every iteration's arrays have one size (:func:`capacity`), so the run compiles each function once;
    the state's ``N_t`` is read on the host only to choose how many sample blocks to run.
    """
    if ascent is None:
        ascent = Ascent(
            stage, m_steps=config.m_steps, learning_rate=config.learning_rate, gradient_scale=config.gradient_scale
        )
    wanted = (config.m_steps, config.learning_rate, config.gradient_scale)
    given = (ascent.m_steps, ascent.learning_rate, ascent.gradient_scale)
    if given != wanted:
        raise ValueError(
            f"the ascent runs (m_steps, learning_rate, gradient_scale) = {given}, the config asks {wanted}"
        )
    size = capacity(config, ascent)
    subset = subset_size(stage.n_demos, config.eps)

    def step(state: MCEMState) -> tuple[MCEMState, MCEMInfo]:
        key, k_step = jax.random.split(state.key)
        n = int(state.n_samples)  # fixes how many sample blocks run, not an array shape
        # N_t rows are used, the rest are real draws that get weight 0
        w, weights = draw(k_step, state.mixture, size, stage.n_demos, subset, n_valid=n)
        w_m, log_g, _, log_g_start = ascent(w, weights, n_valid=n, map_blocks=map_blocks)
        x, weight, n_bad, mean_log_g, n_falling = _usable(w_m, log_g, log_g_start, n)
        new_mixture, em_info = second_stage(x, weight, state.mixture, config)
        change = mcem_relative_change(new_mixture, state.mixture, config.delta, stop_on=config.stop_on)
        stable = jnp.where(change < config.eps_mcem, state.stable_count + 1, 0).astype(jnp.int32)
        info = MCEMInfo(
            n_samples=jnp.asarray(n, jnp.int32),
            relative_change=change,
            mean_log_likelihood=mean_log_g,
            em_iterations=em_info.n_iter,
            em_converged=em_info.converged,
            n_empty=em_info.n_empty,
            n_nonfinite=n_bad + em_info.n_nonfinite,
            n_falling=n_falling,
            em_degenerate=em_info.n_degenerate,
            em_log_likelihood=em_info.log_likelihood,
        )
        new_state = MCEMState(
            key,
            new_mixture,
            jnp.asarray(next_sample_size(n, config), jnp.int32),
            jnp.asarray(state.iteration, jnp.int32) + 1,
            stable,
            stable >= config.n_consecutive,
        )
        return new_state, info

    return step


def mixture_mean(mixture: gmm.GaussianMixture) -> jax.Array:
    """``E[W] = sum_k alpha_k mu_k`` of the mixture."""
    return jnp.einsum("k,kp->p", mixture.weights, mixture.means)
