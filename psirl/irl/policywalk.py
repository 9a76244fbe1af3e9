"""PolicyWalk (Ramachandran & Amir 2007) as a NumPyro MCMC kernel (design.md section 8).

A random walk on the grid ``delta * Z^P`` of (unconstrained) parameter values, optionally restricted to the
box ``[-R, R]^P``. One step:

1. pick a coordinate ``j`` uniformly and a direction ``±1`` with probability 1/2 each: ``W' = W ± delta e_j``
   (a symmetric proposal: ``q(W' | W) = q(W | W') = 1 / (2 P)``);
2. if ``|W'_j| > R`` reject (the chain stays; the target is the grid restricted to the box);
3. else accept with the Metropolis probability ``min(1, exp(log p(W' | O) - log p(W | O)))``.

Step 3 is the correct rule for a symmetric proposal: detailed balance ``pi(W) q(W'|W) a(W, W') =
pi(W') q(W|W') a(W', W)`` holds with ``a = min(1, pi(W') / pi(W))``. A published implementation accepts
with ``min(1, log p(W') / log p(W))``, the ratio of the *log* posteriors, which does not preserve the
posterior (tests/test_birl.py shows the difference). The stationary distribution of PolicyWalk is the
posterior restricted to the grid: its mean differs from the continuous posterior's by a discretisation
error that is negligible once ``delta`` is small against the posterior standard deviation.

The original algorithm re-uses the previous policy to speed up policy iteration; here each proposal
evaluates the model's potential (``-log p``) once with the planning core (the current state's potential is
carried in the state), which is the same chain.

Used by :func:`psirl.irl.birl.fit_birl` (``inference="policywalk"``); it is a plain
:class:`numpyro.infer.mcmc.MCMCKernel`, so any NumPyro model or potential function can use it.
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from numpyro.infer import init_to_uniform
from numpyro.infer.mcmc import MCMCKernel
from numpyro.infer.util import initialize_model
from numpyro.util import identity, is_prng_key

__all__ = ["PolicyWalkState", "PolicyWalk", "metropolis_acceptance"]


class PolicyWalkState(NamedTuple):
    """State of a PolicyWalk chain.

    ``z``: the current (unconstrained) parameters, a pytree such as ``{"W": w}``; ``index``: their grid
    coordinates, ``z = delta * index`` (int32, kept exactly so the chain never drifts off the grid);
    ``potential_energy``: ``-log p(z)`` (up to a constant); ``accept_prob``: the last step's acceptance
    probability (0 for a proposal outside the bounds); ``accepted``: whether the last proposal was taken;
    ``diverging``: the last proposal's potential was not finite (it was rejected).
    """

    i: jax.Array
    z: Any
    index: jax.Array
    potential_energy: jax.Array
    accept_prob: jax.Array
    mean_accept_prob: jax.Array
    accepted: jax.Array
    diverging: jax.Array
    rng_key: jax.Array


def metropolis_acceptance(potential, proposal_potential):
    """``min(1, exp(log p' - log p))`` with ``log p = -potential``: Metropolis for a symmetric proposal."""
    return jnp.minimum(1.0, jnp.exp(potential - proposal_potential))


class PolicyWalk(MCMCKernel):
    """PolicyWalk (Ramachandran & Amir 2007): a grid random walk with Metropolis acceptance.

    Parameters
    ----------
    model : callable, optional
        A NumPyro model; its potential comes from :func:`numpyro.infer.util.initialize_model`.
    potential_fn : callable, optional
        ``z -> -log p(z)`` instead of a model (then ``init_params`` must be given to ``MCMC.run``).
    step_size : float
        The grid step ``delta``.
    bound : float, optional
        ``R``: proposals with a coordinate outside ``[-R, R]`` are rejected (default: unbounded).
    init_strategy : callable
        NumPyro init strategy for the start (then snapped to the grid, and clipped into the bounds).

    Exactly one of ``model`` and ``potential_fn`` is given. The grid lives in NumPyro's unconstrained space
    (for BIRL's real-valued weights, the weights themselves). Warm-up steps are plain burn-in (no
    adaptation).
    """

    sample_field = "z"

    def __init__(
        self, model=None, potential_fn=None, *, step_size: float = 0.1, bound=None, init_strategy=init_to_uniform
    ):
        if (model is None) == (potential_fn is None):
            raise ValueError("give exactly one of model and potential_fn")
        if not step_size > 0:
            raise ValueError(f"step_size must be > 0, got {step_size}")
        if bound is not None and not bound >= step_size:
            raise ValueError(f"bound must be >= step_size ({step_size}), got {bound}")
        self._model = model
        self._potential_fn = potential_fn
        self._step_size = float(step_size)
        self._bound = None if bound is None else float(bound)
        # largest grid coordinate inside the bounds (the 1e-9 guards R = k * delta against round-off)
        self._max_index = None if bound is None else int(np.floor(self._bound / self._step_size + 1e-9))
        self._init_strategy = init_strategy
        self._potential_fn_gen = None
        self._postprocess_fn = None
        self._sample_fn = None

    @property
    def model(self):
        return self._model

    @property
    def default_fields(self):
        return ("z", "diverging")

    def get_diagnostics_str(self, state):
        return f"acc. prob={float(state.mean_accept_prob):.2f}"

    def postprocess_fn(self, model_args, model_kwargs):
        if self._postprocess_fn is None:
            return identity
        return self._postprocess_fn(*model_args, **model_kwargs)

    def acceptance_probability(self, potential, proposal_potential):
        """The acceptance rule (override only to study other rules; the default is Metropolis)."""
        return metropolis_acceptance(potential, proposal_potential)

    def _potential(self, model_args, model_kwargs):
        if self._model is None:
            return self._potential_fn
        return self._potential_fn_gen(*model_args, **model_kwargs)

    def init(self, rng_key, num_warmup, init_params=None, model_args=(), model_kwargs={}):  # noqa: B006 (NumPyro's signature)
        vectorized = not is_prng_key(rng_key)
        if vectorized:
            keys = jax.vmap(jax.random.split)(rng_key)
            rng_key, key_init = keys[:, 0], keys[:, 1]
        else:
            rng_key, key_init = jax.random.split(rng_key)
        if self._model is not None:
            info, potential_gen, postprocess_gen, _ = initialize_model(
                key_init,
                self._model,
                dynamic_args=True,
                init_strategy=self._init_strategy,
                model_args=model_args,
                model_kwargs=model_kwargs,
                validate_grad=False,
            )
            if init_params is None:
                init_params = info.z
            self._potential_fn_gen = potential_gen
            self._postprocess_fn = postprocess_gen
        elif init_params is None:
            raise ValueError("PolicyWalk with a potential_fn needs init_params")
        init_one = partial(self._init_one, model_args=model_args, model_kwargs=model_kwargs)
        if vectorized:
            self._sample_fn = jax.vmap(self._sample_one, in_axes=(0, None, None))
            return jax.vmap(init_one)(init_params, rng_key)
        self._sample_fn = self._sample_one
        return init_one(init_params, rng_key)

    def _snap(self, flat):
        index = jnp.round(flat / self._step_size).astype(jnp.int32)
        if self._max_index is not None:
            index = jnp.clip(index, -self._max_index, self._max_index)
        return index

    def _init_one(self, init_params, rng_key, model_args, model_kwargs):
        flat, unravel = ravel_pytree(init_params)
        index = self._snap(jnp.atleast_1d(flat))
        z = unravel((index * self._step_size).astype(flat.dtype).reshape(flat.shape))
        pe = jnp.asarray(self._potential(model_args, model_kwargs)(z))
        zero = jnp.zeros((), pe.dtype)
        return PolicyWalkState(
            i=jnp.zeros((), jnp.int32),
            z=z,
            index=index,
            potential_energy=pe,
            accept_prob=zero,
            mean_accept_prob=zero,
            accepted=jnp.array(False),
            diverging=~jnp.isfinite(pe),
            rng_key=rng_key,
        )

    def _sample_one(self, state: PolicyWalkState, model_args, model_kwargs) -> PolicyWalkState:
        flat, unravel = ravel_pytree(state.z)
        key, k_coord, k_direction, k_accept = jax.random.split(state.rng_key, 4)
        j = jax.random.randint(k_coord, (), 0, state.index.shape[0])
        direction = jnp.where(jax.random.bernoulli(k_direction), 1, -1).astype(state.index.dtype)
        index = state.index.at[j].add(direction)
        in_bounds = jnp.array(True) if self._max_index is None else jnp.abs(index[j]) <= self._max_index
        z_new = unravel((index * self._step_size).astype(flat.dtype).reshape(flat.shape))
        pe_new = jnp.asarray(self._potential(model_args, model_kwargs)(z_new), state.potential_energy.dtype)
        finite = jnp.isfinite(pe_new)
        prob = jnp.where(
            in_bounds & finite, self.acceptance_probability(state.potential_energy, jnp.where(finite, pe_new, 0.0)), 0.0
        ).astype(state.potential_energy.dtype)
        accept = jax.random.uniform(k_accept, dtype=prob.dtype) < prob
        i = state.i + 1
        return PolicyWalkState(
            i=i,
            z=jax.tree.map(lambda new, old: jnp.where(accept, new, old), z_new, state.z),
            index=jnp.where(accept, index, state.index),
            potential_energy=jnp.where(accept, pe_new, state.potential_energy),
            accept_prob=prob,
            mean_accept_prob=state.mean_accept_prob + (prob - state.mean_accept_prob) / i,
            accepted=accept,
            diverging=~finite,
            rng_key=key,
        )

    def sample(self, state, model_args, model_kwargs):
        return self._sample_fn(state, model_args, model_kwargs)
