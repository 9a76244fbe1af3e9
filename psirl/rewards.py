"""Reward models over state features: ``r[s] = f(params, features[s])``.

A :class:`RewardModel` is the model-definition API for rewards: an ``init(key) -> params`` pytree and an
``apply(params, features) -> r[S]``. Linear (MaxEnt, SIRL) and MLP (Deep MaxEnt, DSIRL) models are provided;
a user's own model is any pair of functions with those signatures.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

#: Hidden widths of the MLP reward shared by Deep MaxEnt and DSIRL (the paper's "3-layer fully connected with
#: sigmoid" does not give widths; one network for both keeps the comparison fair).
DEFAULT_HIDDEN = (16, 16)


class RewardModel(NamedTuple):
    """``init(key) -> params``; ``apply(params, features[S, D]) -> r[S]``; ``name`` for records."""

    init: Callable[[jax.Array], Any]
    apply: Callable[[Any, jax.Array], jax.Array]
    name: str


@functools.lru_cache(maxsize=64)
def linear(n_features: int, *, init_scale: float = 1.0) -> RewardModel:
    """Linear reward ``r = features @ w`` with ``w ~ N(0, init_scale^2 I)`` at initialisation."""

    def init(key):
        return init_scale * jax.random.normal(key, (n_features,))

    def apply(w, features):
        return features @ w

    return RewardModel(init, apply, "linear")


@functools.lru_cache(maxsize=64)
def mlp(
    n_features: int,
    *,
    hidden: tuple[int, ...] = DEFAULT_HIDDEN,
    activation: Callable[[jax.Array], jax.Array] = jax.nn.sigmoid,
    init_scale: float = 1.0,
) -> RewardModel:
    """Fully connected network ``D -> hidden... -> 1`` (default two sigmoid hidden layers: the paper's
    "3-layer fully connected with sigmoid"). Weights ~ N(0, init_scale^2 / fan_in), biases 0.
    """
    sizes = [n_features, *hidden, 1]

    def init(key):
        keys = jax.random.split(key, len(sizes) - 1)
        return [
            (init_scale * jax.random.normal(k, (m, n)) / jnp.sqrt(m), jnp.zeros(n))
            for k, m, n in zip(keys, sizes[:-1], sizes[1:], strict=True)
        ]

    def apply(params, features):
        h = features
        for w, b in params[:-1]:
            h = activation(h @ w + b)
        w, b = params[-1]
        return (h @ w + b)[:, 0]

    return RewardModel(init, apply, f"mlp{tuple(hidden)}")


def flat(model: RewardModel, key: jax.Array) -> tuple[jax.Array, Callable[[jax.Array], Any]]:
    """Initial parameters flattened to a vector, and the function that unflattens such vectors.

    The unflatten function is shared by all calls for one model (so compiled code keyed on it is reused).
    """
    flat_params, _ = ravel_pytree(model.init(key))
    return flat_params, unraveler(model)


@functools.lru_cache(maxsize=64)
def unraveler(model: RewardModel) -> Callable[[jax.Array], Any]:
    """The function mapping a flat parameter vector of ``model`` back to its pytree."""
    shapes = jax.eval_shape(model.init, jax.random.key(0))
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return ravel_pytree(zeros)[1]


def batched_apply(model: RewardModel, unravel, features: jax.Array, flat_params: jax.Array) -> jax.Array:
    """Rewards ``r[s, b]`` for a batch of flattened parameter vectors ``flat_params[b, P]`` (batch last)."""
    return jax.vmap(lambda p: model.apply(unravel(p), features), out_axes=1)(flat_params)
