"""Stochastic IRL by Monte Carlo EM (paper Section 3, Algorithm 1; design.md section 7): the driver.

The MCEM iteration itself is a set of pure kernels in :mod:`psirl.irl.mcem` (re-exported here): one per
equation — the first stage (:class:`~psirl.irl.ascent.Ascent`, ``W^m``), :func:`second_stage` (EM),
:func:`mcem_relative_change` (stopping statistic), :func:`next_sample_size` (``N_t``) — and :func:`init` /
:func:`build_step` over :class:`MCEMState` (which carries its key). :func:`fit` is the driver: the loop to the
stopping rule, the threads the first stage's blocks run on, the one host synchronisation per iteration, the
timing of each iteration (its ``wall_time`` and ``first_stage_time`` history columns), the progress display,
checkpoint I/O, the EVD hook and the history.

Divergence: the kernels report it as data (:class:`MCEMInfo` ``n_nonfinite``, ``n_falling``,
``em_degenerate``, ``em_log_likelihood``); :func:`fit` stops with a :class:`DivergenceError` (naming the
iteration, the likely cause and the remedy) at the first iteration whose mixture is non-finite, whose
first-stage samples are all non-finite or which EM cannot fit; the checkpoint keeps the last good state.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl import mixture as gmm
from psirl.files import fingerprint
from psirl.irl.ascent import Ascent, block_map, share_ascent
from psirl.irl.first_stage import FirstStage
from psirl.irl.mcem import (
    MCEMInfo,
    MCEMState,
    SIRLConfig,
    build_step,
    capacity,
    draw,
    draw_subsets,
    init,
    mcem_relative_change,
    mixture_mean,
    next_sample_size,
    second_stage,
    subset_size,
)
from psirl.irl.sirl_io import checkpoint_lock, resume_checkpoint, save_checkpoint

__all__ = [
    "SIRLConfig",
    "DivergenceError",
    "MCEMState",
    "MCEMInfo",
    "SIRLResult",
    "init",
    "build_step",
    "fit",
    "second_stage",
    "mcem_relative_change",
    "next_sample_size",
    "subset_size",
    "draw_subsets",
    "mixture_mean",
]


class SIRLResult(NamedTuple):
    """The fitted reward distribution Theta2* and the per-iteration history."""

    mixture: gmm.GaussianMixture
    converged: bool
    history: dict  # name -> np.ndarray over iterations
    draws: jax.Array  # W draws [n_draws, P] from the final mixture
    state: MCEMState
    config: dict


class DivergenceError(ValueError):
    """MCEM stopped because an iteration produced a non-finite mixture, only non-finite first-stage samples,
    or samples EM could not fit.

    ``iteration`` is the failing iteration (1-based), ``info`` its :class:`MCEMInfo`, ``state`` the last good
    state and ``history`` the rows of the good iterations before it (the data, kept for inspection).
    """

    def __init__(self, message: str, *, iteration: int, info: MCEMInfo, state: MCEMState, history: list[dict]):
        super().__init__(message)
        self.iteration, self.info, self.state, self.history = iteration, info, state, history


def remedy(gradient_scale: str) -> str:
    """What to try against a diverging first stage, for a run on ``gradient_scale``."""
    if gradient_scale == "sum":
        return (
            "use gradient_scale='mean' (--gradient-scale mean: a step on the average per-demonstration "
            "log-likelihood) or a smaller learning rate (--lr)"
        )
    return "use a smaller learning rate (--lr) or fewer ascent steps (--m-steps), or a smaller --init-scale"


def _divergence(state: MCEMState, info: MCEMInfo, config: SIRLConfig) -> str | None:
    """The message of a diverged iteration, else None."""
    mix_finite = all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in state.mixture)
    all_bad = mix_finite and info.n_nonfinite >= info.n_samples
    em_failed = mix_finite and not all_bad and not math.isfinite(info.em_log_likelihood)
    if mix_finite and not all_bad and not em_failed:
        return None
    if all_bad:
        what = "every first-stage sample was non-finite"
    elif em_failed:
        what = (
            f"EM could not fit the first-stage samples (log-likelihood {info.em_log_likelihood}: they lie far "
            "outside every mixture component)"
        )
    else:
        what = "the mixture became non-finite (NaN or inf)"
    cause = []
    if info.n_falling:
        cause.append(f"log g fell during the ascent for {info.n_falling} of {info.n_samples} samples")
    if mix_finite and info.n_nonfinite:
        cause.append(f"{info.n_nonfinite} of {info.n_samples} first-stage samples were non-finite")
    likely = (
        "the first-stage gradient ascent diverged (" + "; ".join(cause) + ")"
        if cause
        else "the first-stage samples are too spread out for EM in float32"
    )
    return (
        f"SIRL stopped at MCEM iteration {state.iteration} (N_t={info.n_samples}): {what}. Likely cause: "
        f"{likely}, e.g. a learning rate {config.learning_rate} too large for gradient_scale={config.gradient_scale!r} "
        f"or an init scale {config.init_scale} too wide. Remedy: {remedy(config.gradient_scale)}."
    )


def _timed(map_blocks):
    """``map_blocks`` that also records how long its last call took (the first stage's blocks; each block
    waits for its result, so the map's time is the first stage's)."""

    def run(fn, items):
        t0 = time.perf_counter()
        out = list(map_blocks(fn, items))
        run.seconds += time.perf_counter() - t0
        return out

    run.seconds = 0.0
    return run


def _on_host(state: MCEMState, info: MCEMInfo) -> tuple[MCEMState, MCEMInfo]:
    """The step's JAX scalars as Python numbers: the one host synchronisation of an iteration."""
    state = state._replace(
        n_samples=int(state.n_samples),
        iteration=int(state.iteration),
        stable_count=int(state.stable_count),
        converged=bool(state.converged),
    )
    kinds = {"em_converged": bool, "relative_change": float, "mean_log_likelihood": float, "em_log_likelihood": float}
    return state, MCEMInfo(**{k: kinds.get(k, int)(v) for k, v in info._asdict().items()})


def _progress(enabled: bool | None, gradient_scale: str = "mean"):
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return lambda *_: None
    label = "log g/demo" if gradient_scale == "mean" else "log g"

    def show(t, info: MCEMInfo, extra: str, seconds: float):
        falling = f"  falling={info.n_falling}" if info.n_falling else ""
        print(
            f"[sirl] iter {t:3d}  N_t={info.n_samples:5d}  change={info.relative_change:9.3g}  "
            f"{label}={info.mean_log_likelihood:10.4g}{falling}{extra}  ({seconds:.2f}s)",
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
    notify: Any = None,
    memory_budget: int | str | None = None,
    ascent: Ascent | None = None,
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
        ``max_iterations`` extends the run (said on stderr with ``progress``). A checkpoint in use by another
        running fit is refused (:func:`psirl.irl.sirl_io.checkpoint_lock`).
    identity : dict, optional
        Named parts of what determines the run beyond the first stage's arrays, config and key (e.g. the
        world, the demos and a model description), added to the checkpoint's fingerprint.
    notify : callable, optional
        ``notify(message)`` receives one-line notices such as resuming (and extending) a checkpoint; by
        default they are printed to stderr with the progress lines.
    memory_budget : int or str, optional
        Bytes (or ``"4GiB"``) the first stage's sample blocks may use (:class:`~psirl.irl.ascent.Ascent`;
        default half the available memory, at most 2 GiB). It sets the block size, not the result: draws are made
        in whole blocks of :data:`~psirl.memory.MAX_BLOCK` whatever the budget, and blocks of 32
        or more samples give bit-identical ascents (:data:`psirl.memory.MIN_PARALLEL_BLOCK`).
    ascent : Ascent, optional
        A compiled first stage to reuse, e.g. from an earlier fit on another world with the same reward model
        (:func:`~psirl.irl.ascent.share_ascent` is applied to ``stage``; its ``m_steps``, learning rate and
        gradient scale must be the config's); by default ``fit`` builds its own, compiling once per fit.
    """
    with checkpoint_lock(checkpoint):  # two runs must not share a checkpoint
        return _fit(
            key,
            stage,
            config=config,
            evd_fn=evd_fn,
            progress=progress,
            state=state,
            callback=callback,
            checkpoint=checkpoint,
            identity=identity,
            notify=notify,
            memory_budget=memory_budget,
            ascent=ascent,
        )


def _own_ascent(stage: FirstStage, config: SIRLConfig, memory_budget, ascent: Ascent | None) -> Ascent:
    """The fit's Ascent: ``ascent`` shared onto ``stage`` (its compiled function) or a new one."""
    if ascent is None:
        options = dict(m_steps=config.m_steps, learning_rate=config.learning_rate, memory_budget=memory_budget)
        return Ascent(stage, gradient_scale=config.gradient_scale, **options)
    return share_ascent(ascent, stage)


def _fit(key, stage, *, config, evd_fn, progress, state, callback, checkpoint, identity, notify, memory_budget, ascent):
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
        extra = f"; {'; '.join(notes)}" if notes else ""
        message = f"resuming {checkpoint} at iteration {state.iteration}{extra}"
        if notify is not None:
            notify(message)
        elif progress or (progress is None and sys.stderr.isatty()):
            print(f"[sirl] {message}", file=sys.stderr)
    elif state is None:
        state = init(k_init, n_params=stage.n_params, config=config)
    show = _progress(progress, config.gradient_scale)
    compiled = _own_ascent(stage, config, memory_budget, ascent)
    with block_map(compiled) as pool_map:
        timed = _timed(pool_map)
        step = build_step(stage, config, ascent=compiled, map_blocks=timed)
        while not state.converged and state.iteration < config.max_iterations:
            t0, timed.seconds = time.perf_counter(), 0.0
            previous = state
            state, info = _on_host(*step(state))
            wall = time.perf_counter() - t0
            trouble = _divergence(state, info, config)
            if trouble is not None:  # stop at the first non-finite mixture; the checkpoint keeps the last good one
                raise DivergenceError(trouble, iteration=state.iteration, info=info, state=previous, history=rows)
            row = {**info._asdict(), "wall_time": wall, "first_stage_time": timed.seconds}
            row["evd_mixture_mean"] = float(evd_fn(mixture_mean(state.mixture))) if evd_fn is not None else np.nan
            row["stable_count"] = state.stable_count
            rows.append(row)
            extra = f"  EVD={row['evd_mixture_mean']:.4g}" if evd_fn is not None else ""
            show(state.iteration, info, extra, wall)
            if checkpoint is not None:
                save_checkpoint(checkpoint, state, rows, config_dict, fingerprint=run_id)
            if callback is not None:
                callback(state, info)
    # the posterior draws: the first n_draws rows of one iteration's draw (the same compiled function)
    size = max(capacity(config, compiled), compiled.padded_size(config.n_draws))
    subset = subset_size(stage.n_demos, config.eps)
    draws = draw(k_draws, state.mixture, size, stage.n_demos, subset, n_valid=config.n_draws)[0]
    history = {k: np.asarray([r[k] for r in rows]) for k in rows[0]} if rows else {}
    draws = draws[: config.n_draws]
    return SIRLResult(state.mixture, bool(state.converged), history, draws, state, config_dict)
