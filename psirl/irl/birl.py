"""Bayesian IRL by MCMC (design.md section 8): NUTS, and BIRL's own sampler PolicyWalk as a NumPyro kernel.

The posterior is a NumPyro model of the reward weights (default: :func:`psirl.models.birl.model`, a Normal or
Laplace prior times the Boltzmann-rational likelihood ``P(a | s) ∝ exp(beta Q_W(s, a))`` of every demo
step). Both samplers run through :class:`numpyro.infer.MCMC`, so chains, warm-up, thinning, progress bars
and the conversion to ArviZ (:func:`arviz.from_numpyro`) are NumPyro's.

The samplers' details: :mod:`psirl.irl.policywalk` (the PolicyWalk kernel); the result as a DataTree and its
diagnostics: :mod:`psirl.irl.birl_io`. This module is the fit driver.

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
import math
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import MCMC, NUTS

from psirl.config import option
from psirl.irl.policywalk import PolicyWalk, PolicyWalkState, metropolis_acceptance
from psirl.mdp import Demos, TabularMDP, check_demos, check_features

__all__ = [
    "SAMPLERS",
    "PRIORS",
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
]

SAMPLERS = ("nuts", "policywalk")
CHAIN_METHODS = ("mapped", "sequential", "vectorized", "parallel")

#: Prior families over each reward weight (:func:`psirl.models.birl.weight_prior`).
PRIORS = ("normal", "laplace")

#: Default chain method (measured on 2 CPU cores, 4 chains, the paper's world: see the module docstring).
CHAIN_METHOD = "mapped"


def _mapped(run_one_chain):
    """NumPyro ``chain_method`` callable: the chains one after the other in one program (``lax.map``)."""
    return lambda per_chain_inputs: jax.lax.map(run_one_chain, per_chain_inputs)


def _mapped_reporting(n_chains: int, done: Callable[[int], None]):
    """:func:`_mapped` that calls ``done(chain_index)`` on the host as each chain finishes (a
    ``jax.debug.callback`` fed by the chain's output, so it runs after it; the draws are unchanged)."""

    def chain_method(run_one_chain):
        def body(inputs):
            index, chain_inputs = inputs
            out = run_one_chain(chain_inputs)
            jax.debug.callback(lambda i, _: done(int(i)), index, jax.tree.leaves(out)[0], ordered=True)
            return out

        return lambda per_chain_inputs: jax.lax.map(body, (jnp.arange(n_chains), per_chain_inputs))

    return chain_method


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

    sampler: str = option("nuts", "MCMC sampler", choices=SAMPLERS)
    num_chains: int = option(4, "number of chains", flag="--chains", minimum=1)
    num_warmup: int = option(500, "warm-up (NUTS) / burn-in steps per chain", flag="--warmup", minimum=0)
    num_samples: int = option(1000, "steps per chain after warm-up, before thinning", cli=False)
    thinning: int = option(1, "keep every THIN-th step: DRAWS * THIN steps per chain", flag="--thin", minimum=1)
    chain_method: str = option(
        CHAIN_METHOD,
        "how chains run (mapped: one after the other in one compiled program; no progress bar)",
        choices=CHAIN_METHODS,
    )
    beta: float = option(1.0, "Boltzmann inverse temperature of the expert")
    prior: str = option("normal", "prior over each weight", choices=PRIORS)
    prior_scale: float = option(1.0, "prior standard deviation / Laplace scale")
    planning_tol: float = option(PLANNING_TOL, "gamma^K bound fixing the value-iteration backups K")
    target_accept_prob: float = option(0.8, "NUTS target acceptance probability", flag="--target-accept")
    max_tree_depth: int = option(10, "NUTS maximum tree depth", minimum=1)
    dense_mass: bool = option(False, "NUTS dense mass matrix")
    step_size: float = option(0.1, "PolicyWalk grid step delta")
    bound: float | None = option(None, "PolicyWalk box |W_d| <= BOUND", type=float, default_text="unbounded")

    def __post_init__(self):
        checks = [
            (self.sampler in SAMPLERS, f"sampler must be one of {', '.join(SAMPLERS)}"),
            (self.num_chains >= 1, "num_chains must be >= 1"),
            (self.num_warmup >= 0, "num_warmup must be >= 0"),
            (self.num_samples >= 1, "num_samples must be >= 1"),
            (self.thinning >= 1, "thinning must be >= 1"),
            (self.chain_method in CHAIN_METHODS, f"chain_method must be one of {', '.join(CHAIN_METHODS)}"),
            (self.beta > 0, "beta must be > 0"),
            (self.prior in PRIORS, f"prior must be one of {', '.join(PRIORS)}"),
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
    model: Callable,
    config: BIRLConfig = BIRLConfig(),
    progress: bool | None = None,
) -> BIRLResult:
    """Sample the BIRL posterior over linear reward weights by NUTS or PolicyWalk.

    Parameters
    ----------
    key : jax.Array
        Seeds the chains (initial points and transitions); the same key gives the same draws.
    mdp, features, demos
        The world and the demonstrations (validated here).
    model : callable
        A NumPyro model ``model(mdp, features, demos, *, beta, prior, prior_scale, n_iter)`` with a latent
        site ``"W"``, such as :func:`psirl.models.birl.model` (the Ramachandran & Amir posterior, which the
        command line uses). The algorithm does not choose a model: the caller does.
    config : BIRLConfig
        The sampler (``"nuts"`` or ``"policywalk"``), chains (``num_samples`` steps per chain after warm-up,
        of which every ``thinning``-th is kept; ``chain_method`` default :data:`CHAIN_METHOD`, see the module
        docstring), the posterior (``beta``, ``prior``, ``prior_scale``, ``planning_tol``), NUTS's and
        PolicyWalk's settings.
    progress : bool, optional
        Progress on stderr (default: only when stderr is a terminal): a line when sampling starts and when it
        ends, NumPyro's progress bars, and with several ``"mapped"`` chains (which have no bar) a line as
        each chain finishes. The draws do not depend on it.
    """
    if not isinstance(config, BIRLConfig):
        raise TypeError(f"config must be a BIRLConfig, got {type(config).__name__}")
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
    t0 = time.perf_counter()

    def say(message: str) -> None:
        if progress:
            print(f"[birl] {message}", file=sys.stderr, flush=True)

    def chain_done(index: int) -> None:
        say(f"chain {index + 1}/{config.num_chains} done ({time.perf_counter() - t0:.1f}s)")

    chain_method = config.chain_method
    if mapped:
        many = progress and config.num_chains > 1
        chain_method = _mapped_reporting(config.num_chains, chain_done) if many else _mapped
    mcmc = MCMC(
        kernel,
        num_warmup=config.num_warmup,
        num_samples=config.num_samples,
        num_chains=config.num_chains,
        thinning=config.thinning,
        chain_method=chain_method,
        # NumPyro has no progress bar for a callable chain method with several chains: a line per chain instead
        progress_bar=progress and not (mapped and config.num_chains > 1),
    )
    say(
        f"{config.sampler}: {config.num_chains} chain(s) x ({config.num_warmup} warm-up + {config.num_samples}) "
        f"steps, chain method {config.chain_method}; compiling, then sampling ..."
    )
    mcmc.run(key, mdp, features, demos, extra_fields=extra_fields, **model_kwargs)
    samples = mcmc.get_samples(group_by_chain=True)
    w = np.asarray(jax.block_until_ready(samples["W"]))
    wall = time.perf_counter() - t0
    say(f"sampled {config.num_chains} chain(s) in {wall:.1f}s")
    return BIRLResult(mcmc, w, dataclasses.asdict(config), n_iter, wall)
