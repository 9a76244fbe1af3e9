"""Stochastic IRL by Monte Carlo EM (paper Section 3, Algorithm 1; design.md section 7).

The reward weights ``W`` follow a Gaussian mixture ``h(W | Theta2)``. Each MCEM iteration ``t``:

1. draws ``W_i ~ h(. | Theta2^t)``, ``i = 1..N_t`` (``numpyro`` mixture, :mod:`psirl.mixture`);
2. draws for each ``i`` a uniform random subset ``O_i`` of ``ceil(eps * n)`` demos;
3. first stage: ``m`` gradient-ascent steps of rate ``lambda`` on ``log g(O_i | W)`` for all ``i`` at once;
4. second stage: EM fit of the K-component mixture to ``{W_i^m}``, warm-started from ``Theta2^t``;
5. ``N_{t+1} = min(2 N_t, n_max)``.

It stops when ``max_j |Theta^t_j - Theta^{t-1}_j| / (|Theta^t_j| + delta) < eps_mcem`` holds
``n_consecutive`` (3) times in a row (Booth & Hobert 1999), or after ``max_iterations`` (flagged not
converged). ``Theta`` is the concatenation of (alpha, mu, Sigma) — or (alpha, mu) with ``stop_on="alpha_mu"``
— in the fixed component order. Label switching: EM is warm-started from the previous mixture, so component
``k`` keeps its identity from one iteration to the next; no relabelling is done, and the rule compares
components index by index.

``init`` / ``step`` are pure functions over :class:`MCEMState` (which carries its key); :func:`fit` is the
driver loop with the stopping rule, progress display and history.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl import mixture as gmm
from psirl.irl.first_stage import Ascent, FirstStage

__all__ = [
    "SIRLConfig",
    "MCEMState",
    "MCEMInfo",
    "SIRLResult",
    "init",
    "step",
    "fit",
    "relative_change",
    "subset_size",
    "draw_subsets",
    "sample_schedule",
]


@dataclasses.dataclass(frozen=True)
class SIRLConfig:
    """MCEM hyperparameters. Paper defaults: N_0 = 10 doubling, m = 20, lambda = 0.01, eps = 0.95, K = 3,
    at most 1000 EM iterations. Not given by the paper (design.md section 7): delta = 1e-3, eps_mcem = 1e-2,
    n_max = 5120, max_iterations = 15, EM tolerance 1e-6, covariance regularisation 1e-6.
    """

    n_components: int = 3
    n0: int = 10
    growth: int = 2
    n_max: int = 5120
    m_steps: int = 20
    learning_rate: float = 0.01
    eps: float = 0.95
    max_em_iter: int = 1000
    em_tol: float = 1e-6
    reg_covar: float = 1e-6
    covariance_type: str = "full"
    delta: float = 1e-3
    eps_mcem: float = 1e-2
    n_consecutive: int = 3
    max_iterations: int = 15
    stop_on: str = "all"
    init_scale: float = 1.0
    n_draws: int = 1000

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
            (self.covariance_type in ("full", "diag"), "covariance_type must be 'full' or 'diag'"),
            (self.delta > 0, "delta must be > 0"),
            (self.eps_mcem > 0, "eps_mcem must be > 0"),
            (self.n_consecutive >= 1, "n_consecutive must be >= 1"),
            (self.max_iterations >= 1, "max_iterations must be >= 1"),
            (self.stop_on in ("all", "alpha_mu"), "stop_on must be 'all' or 'alpha_mu'"),
            (self.init_scale > 0, "init_scale must be > 0"),
            (self.n_draws >= 1, "n_draws must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"SIRLConfig: {message}")


class MCEMState(NamedTuple):
    """The resumable state of the MCEM loop (it carries its own key)."""

    key: jax.Array
    mixture: gmm.GaussianMixture  # Theta2^t
    n_samples: int  # N_t
    iteration: int  # t
    stable_count: int  # consecutive iterations under eps_mcem
    converged: bool


class MCEMInfo(NamedTuple):
    """What one MCEM iteration measured (trouble reported as data)."""

    n_samples: int
    relative_change: float
    mean_log_likelihood: float
    em_iterations: int
    em_converged: bool
    n_empty: int
    n_nonfinite: int
    wall_time: float
    first_stage_time: float  # seconds in the m-step ascent (part of wall_time)


class SIRLResult(NamedTuple):
    """The fitted reward distribution Theta2* and the per-iteration history."""

    mixture: gmm.GaussianMixture
    converged: bool
    history: dict  # name -> np.ndarray over iterations
    draws: jax.Array  # W draws [n_draws, P] from the final mixture
    state: MCEMState
    config: dict


#: Smallest EM bucket (rows); smaller N_t are padded with zero-weight rows.
EM_MIN_ROWS = 512


def subset_size(n_demos: int, eps: float) -> int:
    """``ceil(eps * n)`` demos per representative subset (at least 1, at most n)."""
    return min(n_demos, max(1, math.ceil(eps * n_demos - 1e-9)))


def draw_subsets(key: jax.Array, n_demos: int, n_samples: int, size: int) -> jax.Array:
    """0/1 demo weights ``[n_demos, n_samples]``: per sample, a uniform random subset of ``size`` demos."""
    u = jax.random.uniform(key, (n_samples, n_demos))
    ranks = jnp.argsort(jnp.argsort(u, axis=1), axis=1)
    return (ranks < size).T.astype(jnp.float32)


def sample_schedule(config: SIRLConfig, n_iterations: int) -> list[int]:
    """``N_t`` for ``t = 0..n_iterations-1``: ``N_0`` multiplied by ``growth`` each iteration, capped."""
    return [min(config.n0 * config.growth**t, config.n_max) for t in range(n_iterations)]


def relative_change(new: jax.Array, old: jax.Array, delta: float) -> float:
    """``max_j |new_j - old_j| / (|new_j| + delta)``: the MCEM stopping statistic."""
    return float(jnp.max(jnp.abs(new - old) / (jnp.abs(new) + delta)))


def init(key: jax.Array, *, n_params: int, config: SIRLConfig = SIRLConfig()) -> MCEMState:
    """``Theta2^0``: alpha uniform, ``mu_k ~ N(0, s0^2 I)``, ``Sigma_k = s0^2 I``; ``N_0`` samples."""
    key, k_init = jax.random.split(key)
    mix = gmm.init_mixture(
        k_init, n_components=config.n_components, n_features=int(n_params), init_scale=config.init_scale
    )
    return MCEMState(key, mix, int(config.n0), 0, 0, False)


def _em(x, weight, init_mixture, config: SIRLConfig):
    """EM on the rows of ``x`` with weight 1 (the rest: padding and non-finite samples, weight 0). ``x``
    arrives padded to whole ascent blocks, so EM compiles once per padded size, not once per N_t."""
    return gmm.fit_em(
        x,
        init_mixture,
        covariance_type=config.covariance_type,
        max_iter=config.max_em_iter,
        tol=config.em_tol,
        reg_covar=config.reg_covar,
        sample_weight=weight,
    )


@jax.jit
def _usable(w_m, n):
    """Rows to fit: the first ``n`` (the rest pad the block) that are finite. Non-finite rows are zeroed,
    because a zero weight does not cancel a NaN. Returns ``(x, weight, n_nonfinite among the first n)``."""
    valid = jnp.arange(w_m.shape[0]) < n
    finite = jnp.all(jnp.isfinite(w_m), axis=1)
    x = jnp.where(finite[:, None], w_m, 0.0)
    return x, (valid & finite).astype(w_m.dtype), jnp.sum(valid & ~finite)


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _draw(key, mixture, size, n_demos, subset):
    """``size`` weight draws from the mixture and a demo subset for each (one compiled call)."""
    k_draw, k_subset = jax.random.split(key)
    return gmm.sample(k_draw, mixture, size), draw_subsets(k_subset, n_demos, size, subset)


@functools.partial(jax.jit, static_argnums=(4, 5))
def _iteration_stats(new, old, log_g, valid, stop_on, delta):
    change = jnp.max(
        jnp.abs(gmm.flatten_params(new, stop_on) - gmm.flatten_params(old, stop_on))
        / (jnp.abs(gmm.flatten_params(new, stop_on)) + delta)
    )
    return change, jnp.sum(jnp.where(valid, log_g, 0.0)) / jnp.sum(valid)


def step(
    state: MCEMState, stage: FirstStage, *, config: SIRLConfig = SIRLConfig(), ascent: Ascent | None = None
) -> tuple[MCEMState, MCEMInfo]:
    """One MCEM iteration (draw, first stage, second stage, stopping statistic, N_t growth).

    ``ascent`` is the compiled first stage; pass the same one on every call (``fit`` does) to avoid
    recompiling.
    """
    t0 = time.perf_counter()
    owned = ascent is None
    if owned:
        ascent = Ascent(stage, m_steps=config.m_steps, learning_rate=config.learning_rate)
    key, k_step = jax.random.split(state.key)
    n = state.n_samples
    padded = ascent.padded_size(n)  # draw whole blocks: the padding samples are real draws, never used
    w, weights = _draw(k_step, state.mixture, padded, stage.n_demos, subset_size(stage.n_demos, config.eps))
    t_stage = time.perf_counter()
    w_m, log_g, _ = jax.block_until_ready(ascent(w, weights))
    first_stage_time = time.perf_counter() - t_stage
    if owned:
        ascent.close()
    x, weight, n_bad = _usable(w_m, n)
    new_mixture, em_info = _em(x, weight, state.mixture, config)
    change, mean_ll = _iteration_stats(new_mixture, state.mixture, log_g, weight > 0, config.stop_on, config.delta)
    change = float(change)
    stable = state.stable_count + 1 if change < config.eps_mcem else 0
    converged = stable >= config.n_consecutive
    info = MCEMInfo(
        n_samples=n,
        relative_change=change,
        mean_log_likelihood=float(mean_ll),
        em_iterations=int(em_info.n_iter),
        em_converged=bool(em_info.converged),
        n_empty=int(em_info.n_empty),
        n_nonfinite=int(n_bad) + int(em_info.n_nonfinite),
        wall_time=time.perf_counter() - t0,
        first_stage_time=first_stage_time,
    )
    n_next = min(n * config.growth, config.n_max)
    return MCEMState(key, new_mixture, n_next, state.iteration + 1, stable, converged), info


def _progress(enabled: bool | None):
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return lambda *_: None

    def show(t, info: MCEMInfo, extra: str):
        print(
            f"[sirl] iter {t:3d}  N_t={info.n_samples:5d}  change={info.relative_change:9.3g}  "
            f"log g={info.mean_log_likelihood:10.4g}{extra}  ({info.wall_time:.2f}s)",
            file=sys.stderr,
        )

    return show


def fit(
    key: jax.Array,
    stage: FirstStage,
    *,
    config: SIRLConfig = SIRLConfig(),
    evd_fn: Any = None,
    progress: bool | None = None,
    state: MCEMState | None = None,
    callback: Any = None,
    checkpoint: Any = None,
    identity: dict | None = None,
    memory_budget: int | str | None = None,
) -> SIRLResult:
    """Run MCEM to the stopping rule or ``max_iterations``.

    Parameters
    ----------
    key : jax.Array
        Seeds the whole run (initial mixture, draws, subsets, final posterior draws).
    stage : FirstStage
        The batched likelihood gradient (see :mod:`psirl.irl.first_stage`).
    evd_fn : callable, optional
        ``W[P] -> float``: EVD of a weight vector, recorded per iteration for the mixture mean when a true
        reward is known.
    progress : bool, optional
        Print one line per iteration to stderr (default: only when stderr is a TTY).
    state : MCEMState, optional
        Start from this state instead of initialising from ``key``.
    callback : callable, optional
        ``callback(state, info)`` after each iteration.
    checkpoint : path, optional
        A netCDF file written atomically after every iteration (state, key, history and the run's
        fingerprint). If it exists when ``fit`` starts, the run resumes from it; with the same ``key`` and
        config, a resumed run gives the same result as an uninterrupted one. A checkpoint of another run
        (other world, demos, model, config or key) is refused, naming what differs; a raised
        ``max_iterations`` extends the run (said on stderr with ``progress``).
    identity : dict, optional
        Named parts of what determines the run beyond the first stage's arrays, config and key (e.g. the
        world, the demos and a model description), added to the checkpoint's fingerprint.
    memory_budget : int or str, optional
        Bytes (or ``"4GiB"``) the first stage's sample blocks may use (:class:`~psirl.irl.first_stage.Ascent`;
        default half the available memory). It sets the block size, not the result: draws are made in whole
        blocks of :data:`~psirl.irl.first_stage.DEFAULT_CHUNK` whatever the budget.
    """
    from psirl.io import fingerprint, resume_checkpoint, save_checkpoint

    k_init, k_draws = jax.random.split(key)
    config_dict = dataclasses.asdict(config)
    rows: list[dict] = []
    run_id = None
    if checkpoint is not None:
        gradient = stage.gradient
        parts = {
            "first_stage": (stage.data, stage.n_params, stage.n_demos),
            "model": f"{getattr(gradient, '__module__', '')}.{getattr(gradient, '__qualname__', '')}",
            "config": {k: v for k, v in config_dict.items() if k != "max_iterations"},
            "seed": key,
        }
        run_id = fingerprint(**{**parts, **(identity or {})})
    if checkpoint is not None and Path(checkpoint).exists():
        state, rows, notes = resume_checkpoint(checkpoint, config=config_dict, fingerprint=run_id)
        if progress or (progress is None and sys.stderr.isatty()):
            extra = f" ({'; '.join(notes)})" if notes else ""
            print(f"[sirl] resuming {checkpoint} at iteration {state.iteration}{extra}", file=sys.stderr)
    elif state is None:
        state = init(k_init, n_params=stage.n_params, config=config)
    show = _progress(progress)
    with Ascent(
        stage, m_steps=config.m_steps, learning_rate=config.learning_rate, memory_budget=memory_budget
    ) as ascent:
        while not state.converged and state.iteration < config.max_iterations:
            state, info = step(state, stage, config=config, ascent=ascent)
            row = info._asdict()
            row["evd_mixture_mean"] = float(evd_fn(mixture_mean(state.mixture))) if evd_fn is not None else np.nan
            row["stable_count"] = state.stable_count
            rows.append(row)
            extra = f"  EVD={row['evd_mixture_mean']:.4g}" if evd_fn is not None else ""
            show(state.iteration, info, extra)
            if checkpoint is not None:
                save_checkpoint(checkpoint, state, rows, config_dict, fingerprint=run_id)
            if callback is not None:
                callback(state, info)
    history = {k: np.asarray([r[k] for r in rows]) for k in rows[0]} if rows else {}
    draws = gmm.sample(k_draws, state.mixture, config.n_draws)
    return SIRLResult(state.mixture, bool(state.converged), history, draws, state, config_dict)


def mixture_mean(mixture: gmm.GaussianMixture) -> jax.Array:
    """``E[W] = sum_k alpha_k mu_k`` of the mixture."""
    return jnp.einsum("k,kp->p", mixture.weights, mixture.means)
