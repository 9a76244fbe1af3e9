"""The bootstrap of a point fit (MaxEnt, Deep MaxEnt): refits on demos resampled with replacement, so that a
point method has reward draws too (docs/design.md section 9, "Bounds").

Resample ``b`` draws ``n`` demos uniformly with replacement; demo ``i`` then enters with weight ``c[i, b]``, its
number of copies (``sum_i c[i, b] = n``). The maxent likelihood of a weighted set is
``sum_i c[i, b] log g_i``, so the B refits are B weight columns of the same batched gradient
(:func:`psirl.likelihood.weighted_counts`, as SIRL's subsets): one compiled program runs all of them, each from
the point fit's own start and with its config, stopping rule included.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from psirl import rewards
from psirl.irl.maxent import PointFitConfig, ascend_epochs, ascend_until_converged
from psirl.likelihood import demo_counts, demo_scale, weighted_counts
from psirl.mdp import Demos, check_demos, check_features

__all__ = ["MAX_BOOTSTRAP", "BootstrapResult", "bootstrap_counts", "check_n_boot", "bootstrap_point", "resample_key"]

#: The most bootstrap refits one fit runs (a sanity bound checked before any compile).
MAX_BOOTSTRAP = 10_000


class BootstrapResult(NamedTuple):
    """B refits: ``params[B, P]``, ``reward[B, S]``, ``converged[B]``, ``steps[B]`` (optimiser steps run),
    ``counts[n, B]`` (each resample's copies of each demo) and the wall time of all B together."""

    params: np.ndarray
    reward: np.ndarray
    converged: np.ndarray
    steps: np.ndarray
    counts: np.ndarray
    wall_time: float


def bootstrap_counts(key: jax.Array, n_demos: int, n_boot: int) -> np.ndarray:
    """``counts[n, B]``: how many copies of each of ``n`` demos resample ``b`` drew (``n`` uniform draws with
    replacement per resample, keyed by ``key``); every column sums to ``n``."""
    n, b = int(n_demos), int(n_boot)
    picks = np.asarray(jax.random.randint(key, (b, n), 0, n))
    counts = np.zeros((n, b), dtype=np.int64)
    np.add.at(counts, (picks, np.arange(b)[:, None]), 1)
    return counts


def resample_key(key: jax.Array) -> jax.Array:
    """The key of the resamples, derived from the point fit's key (which draws its start)."""
    return jax.random.fold_in(key, 1)


def check_n_boot(n_boot) -> int:
    """``n_boot`` as an int in ``[2, MAX_BOOTSTRAP]``, else a ``ValueError`` naming the value."""
    try:
        b = int(n_boot)
    except (TypeError, ValueError):
        raise ValueError(f"bootstrap must be an integer number of refits, got {n_boot!r}") from None
    if b != n_boot or not 2 <= b <= MAX_BOOTSTRAP:
        raise ValueError(f"bootstrap must be an integer in [2, {MAX_BOOTSTRAP}], got {n_boot!r}")
    return b


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _refits(model, unravel, config, mdp, features, empirical, starts, params0, n_steps, scale):
    """The B refits at once: ``vmap`` of the point fit's own ascent over weight columns ``empirical[B, S, 1]``,
    ``starts[B, H, S, 1]`` and each resample's step count ``n_steps[B]``."""
    if config.stop_at_grad_tol:

        def one(emp, st, steps):
            p, _, gn, t = ascend_until_converged(model, unravel, config, mdp, features, emp, st, params0, steps, scale)
            return p, gn[jnp.maximum(t - 1, 0)], t

    else:

        def one(emp, st, steps):
            p, _, gn = ascend_epochs(model, unravel, config, mdp, features, emp, st, params0, steps, scale)
            return p, gn[-1], jnp.asarray(config.epochs)

    return jax.vmap(one)(empirical, starts, n_steps)


def bootstrap_point(
    key: jax.Array,
    mdp,
    features,
    demos: Demos,
    model: rewards.RewardModel,
    *,
    config: PointFitConfig,
    n_boot: int,
    init_key: jax.Array,
) -> BootstrapResult:
    """``n_boot`` refits of the point fit (:func:`psirl.irl.maxent.fit_point`) on resampled demos.

    Parameters
    ----------
    key : jax.Array
        Draws the resamples (:func:`bootstrap_counts`).
    mdp, features, demos, model, config
        As the point fit's.
    n_boot : int
        The number of refits B, in ``[2, MAX_BOOTSTRAP]``.
    init_key : jax.Array
        The point fit's key: every refit starts from the point fit's initial parameters.

    Returns
    -------
    BootstrapResult
        The refits' parameters and rewards ``[B, S]``, whether each met ``grad_tol``, and the resample counts.
    """
    b = check_n_boot(n_boot)
    features = jnp.asarray(check_features(features, mdp.n_states))
    demos = check_demos(demos, mdp)
    counts = bootstrap_counts(key, demos.n_demos, b)
    weights = jnp.asarray(counts, features.dtype)
    empirical, starts = weighted_counts(demo_counts(demos, mdp.n_states, dtype=features.dtype), weights)
    scale = demo_scale(weights[:, :1], config.gradient_scale)[0]  # 1/n (every resample has n demos) or 1
    lengths = np.asarray(demos.mask).sum(axis=1)
    n_steps = jnp.asarray(lengths @ counts, features.dtype)  # demo steps of each resample
    params0, unravel = rewards.flat(model, init_key)
    t0 = time.perf_counter()
    params, grad_norm, steps = jax.block_until_ready(
        _refits(
            model,
            unravel,
            config,
            mdp,
            features,
            jnp.moveaxis(empirical, -1, 0)[..., None],
            jnp.moveaxis(starts, -1, 0)[..., None],
            params0,
            n_steps,
            scale,
        )
    )
    wall = time.perf_counter() - t0
    reward = jax.vmap(lambda p: model.apply(unravel(p), features))(params)
    return BootstrapResult(
        params=np.asarray(params),
        reward=np.asarray(reward),
        converged=np.asarray(grad_norm) < config.grad_tol,
        steps=np.asarray(steps),
        counts=counts,
        wall_time=wall,
    )
