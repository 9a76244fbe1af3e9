"""Bayesian IRL by MCMC (design.md section 8): NUTS, and BIRL's own sampler PolicyWalk as a NumPyro kernel.

The posterior is a NumPyro model of the reward weights (default: :func:`psirl.models.birl.model`, a Normal or
Laplace prior times the Boltzmann-rational likelihood ``P(a | s) ∝ exp(beta Q_W(s, a))`` of every demo
step). Both samplers run through :class:`numpyro.infer.MCMC`, so chains, warm-up, thinning, progress bars
and the conversion to ArviZ (:func:`arviz.from_numpyro`) are NumPyro's.

PolicyWalk (Ramachandran & Amir 2007)
-------------------------------------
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

Starts and multimodality
------------------------
Both samplers start each chain from NumPyro's ``init_to_uniform`` (weights uniform in ``[-2, 2]``;
PolicyWalk snaps the start to its grid). The BIRL posterior with a hard-max ``Q`` can have several modes:
on the paper's world (beta 1, Normal(0, 1) prior) a minor mode has a mean log density of about -153.5
against -145 at the main one. A NUTS chain started in its basin stays there (R-hat 1.48 in
``analysis/benchmark.py``; the result's ``converged`` attr is 0); PolicyWalk chains of 10,000 steps left
it. Check R-hat (``psirl evaluate`` reports it) before trusting a posterior.

Chain method
------------
``chain_method="mapped"`` (default, :data:`CHAIN_METHOD`) runs the chains one after the other inside one
compiled program (``jax.lax.map`` over the chains, passed to :class:`numpyro.infer.MCMC` as its callable
``chain_method``): compiled once, and no ``vmap`` over the planning core. NumPyro shows no progress bar
in this mode with several chains. Measured on 2 CPU cores, 4 chains, wall times including compilation:

=====================================================  ==========  ==========  ==========
run                                                      mapped    sequential  vectorized
=====================================================  ==========  ==========  ==========
paper's world, NUTS, 100 warm-up + 200 draws / chain      14.1 s      22.1 s    > 16 min
paper's world, PolicyWalk, 1000 + 2000 steps / chain       5.2 s       9.7 s      22.9 s
3x3 gridworld (gamma 0.5), NUTS, 300 + 1000 / chain        3.8 s      13.3 s       6.8 s
=====================================================  ==========  ==========  ==========

(the paper's world: 10x10 objectworld, 20 demos x 5 steps, K = 132 backups; the vectorized NUTS run was
stopped after 16 minutes.) ``"sequential"`` compiles once per chain. ``"vectorized"`` batches the planning
core under ``vmap``, which hits a slow path on XLA:CPU: one 132-backup value iteration takes 0.27 ms for
one reward but 6-7 ms for a batch of 2 or 4 (1.5 ms for 16); vectorized NUTS also waits for the longest
trajectory of the batch at every draw. On a GPU ``"vectorized"`` may win: measure. ``"parallel"`` needs
one JAX device per chain (on CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set before JAX
starts, which psirl never does for you). The chain method can change NUTS draws at round-off level (the
chains are chaotic), so it is recorded in the result's config.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from jax.flatten_util import ravel_pytree
from numpyro.infer import MCMC, NUTS, init_to_uniform
from numpyro.infer.mcmc import MCMCKernel
from numpyro.infer.util import initialize_model
from numpyro.util import identity, is_prng_key

from psirl.mdp import Demos, TabularMDP, check_demos, check_features

__all__ = [
    "SAMPLERS",
    "PLANNING_TOL",
    "planning_iterations",
    "CHAIN_METHODS",
    "CHAIN_METHOD",
    "PolicyWalkState",
    "PolicyWalk",
    "metropolis_acceptance",
    "BIRLConfig",
    "BIRLResult",
    "fit_birl",
    "birl_datatree",
    "draws_evd",
    "mcmc_diagnostics",
    "evaluate_tree",
    "config_from_tree",
]

SAMPLERS = ("nuts", "policywalk")
CHAIN_METHODS = ("mapped", "sequential", "vectorized", "parallel")

#: Default chain method (measured on 2 CPU cores, 4 chains, the paper's world: see the module docstring).
CHAIN_METHOD = "mapped"


def _mapped(run_one_chain):
    """NumPyro ``chain_method`` callable: the chains one after the other in one program (``lax.map``)."""
    return lambda per_chain_inputs: jax.lax.map(run_one_chain, per_chain_inputs)


#: Default ``gamma^K`` bound that fixes the number of value-iteration backups ``K`` per potential evaluation.
PLANNING_TOL = 1e-6


def planning_iterations(discount: float, tol: float = PLANNING_TOL) -> int:
    """``K = ceil(log(tol) / log(gamma))``: backups after which ``gamma^K <= tol`` (1 when ``gamma = 0``)."""
    gamma = float(discount)
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"discount must be in [0, 1), got {gamma}")
    if not 0.0 < tol < 1.0:
        raise ValueError(f"tol must be in (0, 1), got {tol}")
    if gamma == 0.0:
        return 1
    return max(1, math.ceil(math.log(tol) / math.log(gamma) - 1e-9))


# ------------------------------------------------------------------------------------------ PolicyWalk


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


# ----------------------------------------------------------------------------------------------- fitting


@dataclasses.dataclass(frozen=True)
class BIRLConfig:
    """Settings of a BIRL fit (recorded in the result's attrs).

    ``beta``, ``prior``, ``prior_scale`` define the posterior (:func:`psirl.models.birl.model`); ``planning_tol``
    fixes the number of value-iteration backups ``K = ceil(log(tol) / log(gamma))``. NUTS: ``target_accept_prob``,
    ``max_tree_depth``, ``dense_mass``. PolicyWalk: ``step_size`` (the grid step delta) and ``bound`` (R).
    ``num_warmup`` is NUTS's adaptation phase, PolicyWalk's burn-in (no adaptation: choose ``step_size``
    near the posterior's per-weight standard deviation; an acceptance rate of 0.2-0.6 is a good range, and
    ``thinning`` saves memory on long walks). The default 0.1 suits the paper's world (posterior standard
    deviations 0.1-0.2 at beta = 1, acceptance about 0.6).
    """

    sampler: str = "nuts"
    num_chains: int = 4
    num_warmup: int = 500
    num_samples: int = 1000
    thinning: int = 1
    chain_method: str = CHAIN_METHOD
    beta: float = 1.0
    prior: str = "normal"
    prior_scale: float = 1.0
    planning_tol: float = PLANNING_TOL
    target_accept_prob: float = 0.8
    max_tree_depth: int = 10
    dense_mass: bool = False
    step_size: float = 0.1
    bound: float | None = None

    def __post_init__(self):
        checks = [
            (self.sampler in SAMPLERS, f"sampler must be one of {', '.join(SAMPLERS)}"),
            (self.num_chains >= 1, "num_chains must be >= 1"),
            (self.num_warmup >= 0, "num_warmup must be >= 0"),
            (self.num_samples >= 1, "num_samples must be >= 1"),
            (self.thinning >= 1, "thinning must be >= 1"),
            (self.chain_method in CHAIN_METHODS, f"chain_method must be one of {', '.join(CHAIN_METHODS)}"),
            (self.beta > 0, "beta must be > 0"),
            (self.prior in ("normal", "laplace"), "prior must be 'normal' or 'laplace'"),
            (self.prior_scale > 0, "prior_scale must be > 0"),
            (0 < self.planning_tol < 1, "planning_tol must be in (0, 1)"),
            (0 < self.target_accept_prob < 1, "target_accept_prob must be in (0, 1)"),
            (self.max_tree_depth >= 1, "max_tree_depth must be >= 1"),
            (self.step_size > 0, "step_size must be > 0"),
            (self.bound is None or self.bound >= self.step_size, "bound must be >= step_size"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"BIRLConfig: {message}")


class BIRLResult(NamedTuple):
    """An MCMC run over the BIRL posterior.

    ``mcmc`` is the :class:`numpyro.infer.MCMC` object (for ``print_summary``, ``get_samples``,
    :func:`arviz.from_numpyro`); ``W`` the draws ``[chain, draw, weight]``; ``n_iter`` the value-iteration
    backups per potential evaluation; ``wall_time`` seconds of ``MCMC.run`` (compilation included).
    """

    mcmc: MCMC
    W: np.ndarray
    config: dict
    n_iter: int
    wall_time: float


def fit_birl(
    key: jax.Array,
    mdp: TabularMDP,
    features,
    demos: Demos,
    *,
    sampler: str = "nuts",
    num_chains: int = 4,
    num_warmup: int = 500,
    num_samples: int = 1000,
    thinning: int = 1,
    chain_method: str = CHAIN_METHOD,
    beta: float = 1.0,
    prior: str = "normal",
    prior_scale: float = 1.0,
    planning_tol: float = 1e-6,
    target_accept_prob: float = 0.8,
    max_tree_depth: int = 10,
    dense_mass: bool = False,
    step_size: float = 0.1,
    bound: float | None = None,
    model=None,
    progress: bool | None = None,
) -> BIRLResult:
    """Sample the BIRL posterior over linear reward weights by NUTS or PolicyWalk.

    Parameters
    ----------
    key : jax.Array
        Seeds the chains (initial points and transitions); the same key gives the same draws.
    mdp, features, demos
        The world and the demonstrations (validated here).
    sampler : {"nuts", "policywalk"}
    num_chains, num_warmup, num_samples, thinning, chain_method
        As in :class:`numpyro.infer.MCMC`: ``num_samples`` steps per chain after warm-up, of which every
        ``thinning``-th is kept (``num_samples // thinning`` draws); ``chain_method`` default
        :data:`CHAIN_METHOD`, plus ``"mapped"`` (see the module docstring).
    beta, prior, prior_scale, planning_tol
        The posterior (see :mod:`psirl.models.birl`).
    target_accept_prob, max_tree_depth, dense_mass
        NUTS settings.
    step_size, bound
        PolicyWalk's grid step ``delta`` and box ``[-R, R]`` (``None``: unbounded).
    model : callable, optional
        A NumPyro model ``model(mdp, features, demos, *, beta, prior, prior_scale, n_iter)`` with a latent
        site ``"W"``; default :func:`psirl.models.birl.model` (imported here, on call: psirl does not import
        models/ at import time).
    progress : bool, optional
        NumPyro progress bars (default: only when stderr is a terminal).
    """
    config = BIRLConfig(
        sampler=sampler,
        num_chains=int(num_chains),
        num_warmup=int(num_warmup),
        num_samples=int(num_samples),
        thinning=int(thinning),
        chain_method=chain_method,
        beta=float(beta),
        prior=prior,
        prior_scale=float(prior_scale),
        planning_tol=float(planning_tol),
        target_accept_prob=float(target_accept_prob),
        max_tree_depth=int(max_tree_depth),
        dense_mass=bool(dense_mass),
        step_size=float(step_size),
        bound=None if bound is None else float(bound),
    )
    if model is None:
        from psirl.models.birl import model

    demos = check_demos(demos, mdp)
    features = jnp.asarray(check_features(features, mdp.n_states), dtype=mdp.probs.dtype)
    n_iter = planning_iterations(mdp.discount, config.planning_tol)
    model_kwargs = dict(beta=config.beta, prior=config.prior, prior_scale=config.prior_scale, n_iter=n_iter)
    if config.sampler == "nuts":
        kernel = NUTS(
            model,
            target_accept_prob=config.target_accept_prob,
            max_tree_depth=config.max_tree_depth,
            dense_mass=config.dense_mass,
        )
        extra_fields = ("potential_energy", "accept_prob", "num_steps", "diverging")
    else:
        kernel = PolicyWalk(model, step_size=config.step_size, bound=config.bound)
        extra_fields = ("potential_energy", "accept_prob", "accepted", "diverging")
    progress = sys.stderr.isatty() if progress is None else bool(progress)
    mapped = config.chain_method == "mapped"
    mcmc = MCMC(
        kernel,
        num_warmup=config.num_warmup,
        num_samples=config.num_samples,
        num_chains=config.num_chains,
        thinning=config.thinning,
        chain_method=_mapped if mapped else config.chain_method,
        # NumPyro has no progress bar for a callable chain method with several chains
        progress_bar=progress and not (mapped and config.num_chains > 1),
    )
    t0 = time.perf_counter()
    mcmc.run(key, mdp, features, demos, extra_fields=extra_fields, **model_kwargs)
    samples = mcmc.get_samples(group_by_chain=True)
    w = np.asarray(jax.block_until_ready(samples["W"]))
    return BIRLResult(mcmc, w, dataclasses.asdict(config), n_iter, time.perf_counter() - t0)


def _bind_numpyro_initialization() -> None:
    """Work around an import-order bug: arviz-base 1.3 reads ``numpyro.infer.initialization`` as an attribute,
    which is unbound when arviz was imported before numpyro (arviz's lazy loader stands in for numpyro while
    numpyro.infer loads its submodules)."""
    import numpyro.infer
    import numpyro.infer.initialization as initialization

    if not hasattr(numpyro.infer, "initialization"):
        numpyro.infer.initialization = initialization


def birl_datatree(
    result: BIRLResult, demos: Demos, features, *, seed=None, log_likelihood: bool = False, extra_attrs=None
) -> xr.DataTree:
    """A :class:`BIRLResult` as a DataTree (psirl.io layout), built by :func:`arviz.from_numpyro`.

    ``posterior``: ``W[chain, draw, weight]`` and ``reward[chain, draw, state] = features @ W``;
    ``sample_stats``: NumPyro's per-draw statistics in ArviZ names (``lp``, ``acceptance_rate``,
    ``diverging``; NUTS: ``n_steps``, ``tree_depth``; PolicyWalk: ``accepted``); ``log_likelihood`` (only
    with ``log_likelihood=True``): ``actions[chain, draw, demo, step]`` (0 at padded steps);
    ``observed_data``: the demos; root attrs: method ``"birl"``, the sampler, config JSON, seed, version,
    ``n_iter``, ``wall_time``, ``n_divergent``, ``rhat_max``, ``ess_bulk_min`` (over the weights) and
    ``converged`` (1 when R-hat < 1.01 and bulk ESS >= 400 for every weight, the thresholds of Vehtari et
    al. 2021; a chain stuck in a minor mode of the posterior shows up here).
    """
    import arviz as az

    from psirl.io import _root_attrs, demos_dataset

    _bind_numpyro_initialization()
    tree = az.from_numpyro(
        result.mcmc, log_likelihood=log_likelihood, dims={"W": ["weight"], "actions": ["demo", "step"]}
    )
    posterior = tree["posterior"].to_dataset()
    features = np.asarray(features)
    w = posterior["W"].values
    posterior["reward"] = (("chain", "draw", "state"), np.einsum("cdw,sw->cds", w, features).astype(w.dtype))
    sample_stats = tree["sample_stats"].to_dataset()
    n_divergent = int(sample_stats["diverging"].values.sum()) if "diverging" in sample_stats else 0
    extra = {
        "sampler": result.config["sampler"],
        "chain_method": result.config["chain_method"],
        "n_iter": int(result.n_iter),
        "wall_time": float(result.wall_time),
        "n_divergent": n_divergent,
        "reward_model": "linear",
        **(extra_attrs or {}),
    }
    groups = {
        "/": xr.Dataset(attrs=_root_attrs("birl", result.config, seed, extra)),
        "posterior": posterior,
        "sample_stats": sample_stats,
        "observed_data": demos_dataset(demos),
    }
    if log_likelihood:
        ll = tree["log_likelihood"].to_dataset()
        # NumPyro's log_likelihood ignores the mask handler: zero the padded steps explicitly
        ll["actions"] = ll["actions"].where(np.asarray(demos.mask)[None, None], 0.0)
        groups["log_likelihood"] = ll
    out = xr.DataTree.from_dict(groups)
    diagnostics = mcmc_diagnostics(out)
    rhat, ess = diagnostics["rhat_max"], diagnostics["ess_bulk_min"]
    out.attrs.update(
        rhat_max=np.nan if rhat is None else rhat,
        ess_bulk_min=np.nan if ess is None else ess,
        converged=int(rhat is not None and ess is not None and rhat < 1.01 and ess >= 400),
    )
    return out


# ------------------------------------------------------------------------------------------- evaluation


def draws_evd(mdp: TabularMDP, true_reward, rewards, *, chunk_size: int = 256) -> np.ndarray:
    """``EVD.mean`` of each reward ``rewards[n, S]`` (:func:`psirl.metrics.evd_of_rewards`)."""
    from psirl.metrics import evd_function, evd_of_rewards

    return evd_of_rewards(evd_function(mdp, true_reward), rewards, chunk_size=chunk_size).mean


def _finite_or_none(x: float):
    x = float(x)
    return x if np.isfinite(x) else None


def mcmc_diagnostics(tree: xr.DataTree) -> dict:
    """R-hat (rank-normalised split), bulk and tail ESS of ``W`` (worst over weights), divergences and mean
    acceptance rate of a BIRL result. Non-finite values (e.g. R-hat of a single chain) become ``None``."""
    import arviz as az

    rhat = az.rhat(tree, var_names=["W"])["W"].values
    ess_bulk = az.ess(tree, var_names=["W"], method="bulk")["W"].values
    ess_tail = az.ess(tree, var_names=["W"], method="tail")["W"].values
    stats = tree["sample_stats"]
    return {
        "rhat_max": _finite_or_none(np.max(rhat)),
        "ess_bulk_min": _finite_or_none(np.min(ess_bulk)),
        "ess_tail_min": _finite_or_none(np.min(ess_tail)),
        "divergences": int(stats["diverging"].values.sum()) if "diverging" in stats else 0,
        "acceptance_rate": _finite_or_none(stats["acceptance_rate"].values.mean())
        if "acceptance_rate" in stats
        else None,
    }


def evaluate_tree(mdp: TabularMDP, true_reward, tree: xr.DataTree) -> dict:
    """``evd_draws`` (mean, q05, q50, q95 of EVD over all posterior draws) and :func:`mcmc_diagnostics`."""
    rewards = tree["posterior"]["reward"].values
    evd = draws_evd(mdp, true_reward, rewards.reshape(-1, rewards.shape[-1]))
    summary = {
        "mean": float(evd.mean()),
        "q05": float(np.quantile(evd, 0.05)),
        "q50": float(np.quantile(evd, 0.50)),
        "q95": float(np.quantile(evd, 0.95)),
    }
    return {"evd_draws": summary, "mcmc": mcmc_diagnostics(tree)}


def config_from_tree(tree: xr.DataTree) -> BIRLConfig:
    """The :class:`BIRLConfig` recorded in a BIRL result's attrs."""
    return BIRLConfig(**json.loads(tree.attrs["config"]))
