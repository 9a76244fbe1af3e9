"""Bayesian IRL by MCMC (design.md section 8): NUTS, and BIRL's own sampler PolicyWalk as a NumPyro kernel.

The posterior is a NumPyro model of the reward weights (default: :func:`psirl.models.birl.model`, a Normal or
Laplace prior times the Boltzmann-rational likelihood ``P(a | s) ∝ exp(beta Q_W(s, a))`` of every demo
step). Both samplers run through :class:`numpyro.infer.MCMC`, so chains, warm-up, thinning, progress bars
and the conversion to ArviZ (:func:`arviz.from_numpyro`) are NumPyro's.

The samplers' details: :mod:`psirl.irl.policywalk` (the PolicyWalk kernel); the result as a DataTree and its
diagnostics: :mod:`psirl.irl.birl_io`. This module is the fit driver.

Compiled once, reused
---------------------
A fit runs through a :class:`BIRLSampler`, which owns the run as one compiled program whose inputs are the
world and the demonstrations: pass one sampler to every :func:`fit_birl` of one model and config on worlds of
the same shapes and discount, and only the first fit compiles (``fit_birl`` without one builds a new sampler,
so it compiles each time, as before). Reused or fresh, a sampler draws the same numbers for the same key.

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
``chain_method``): the chain is compiled once, and no ``vmap`` over the planning core. Every chain method
runs inside the sampler's one compiled program, so NumPyro's per-step progress bars are never shown
(:func:`fit_birl` prints its own lines). ``"mapped"`` was the fastest on the paper's world and on a small
gridworld (docs/design.md section 12, "Measured choices"); ``"sequential"`` puts one copy of the chain per
chain into the program.
``"vectorized"`` batches the planning core under ``vmap``, which hits a slow path on XLA:CPU (design.md
section 12); vectorized NUTS also waits for the longest trajectory of the batch at every draw. On a GPU
``"vectorized"`` may win:
measure. ``"parallel"`` needs one JAX device per chain (on CPU,
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` set before JAX starts, which psirl never does for
you). The chain method can change NUTS draws at round-off level (the chains are chaotic), so it is recorded
in the result's config. (On the paper's world, ``"sequential"`` NUTS draws also differ at that level from
those of psirl before the whole run became one program, whose per-chain programs held the world as
constants; ``"mapped"`` draws are bit for bit the same; ``"vectorized"`` was not compared.)
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import MCMC, NUTS

from psirl.irl.birl_config import (
    CHAIN_METHOD,
    CHAIN_METHODS,
    GUIDES,
    INFERENCES,
    PRIORS,
    SAMPLERS,
    BIRLConfig,
)
from psirl.irl.policywalk import PolicyWalk, PolicyWalkState, metropolis_acceptance
from psirl.mdp import Demos, TabularMDP, check_demos, check_features
from psirl.planning import planning_iterations

__all__ = [
    "SAMPLERS",
    "INFERENCES",
    "GUIDES",
    "PRIORS",
    "CHAIN_METHODS",
    "CHAIN_METHOD",
    "PolicyWalkState",
    "PolicyWalk",
    "metropolis_acceptance",
    "BIRLConfig",
    "BIRLResult",
    "BIRLSampler",
    "program_signature",
    "fit_birl",
]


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


def _signature(n_iter: int, args) -> tuple:
    """What a compiled program is specialised to: ``K = n_iter``, the discount (its value and type: it is a
    constant of the program) and the pytree structure, shapes and dtypes (weak types included) of the other
    model arguments (the program's inputs)."""
    mdp, *rest = args
    discount = (float(mdp.discount), str(jax.typeof(mdp.discount)))
    leaves, treedef = jax.tree.flatten((mdp._replace(discount=None), *rest))
    return n_iter, discount, treedef, tuple(str(jax.typeof(leaf)) for leaf in leaves)


def _describe(signature: tuple) -> str:
    n_iter, (discount, _), treedef, avals = signature
    return f"discount {discount:g} (K = {n_iter} backups), inputs of shapes [{', '.join(avals)}]"


class BIRLSampler:
    """One compiled MCMC program for the BIRL fits of one model and one :class:`BIRLConfig`.

    :func:`fit_birl` runs the chains through a sampler. The whole NumPyro run (initialisation, warm-up,
    sampling, every chain of every :data:`CHAIN_METHODS`) is one ``jax.jit`` program owned by this object,
    with the world and the demonstrations (``mdp``'s tables, ``features``, ``demos``) as its inputs (NumPyro's
    ``jit_model_args=True``) and the posterior's settings (``beta``, ``prior``, ``prior_scale``, ``K``) bound
    into the model. The discount stays a constant of the program, as in a run without reuse (so the default
    ``"mapped"`` chains draw bit for bit what they drew before samplers existed). The first fit compiles the
    program; later fits on worlds of the same shapes (number of states, actions, successors, features, demos
    and demo length) and the same discount reuse it, and give exactly the draws that fresh fits with the same
    keys give. A fit the program does not fit (another model or config, other shapes or dtypes, another
    discount) is refused with a ``ValueError``: build another sampler for it.

    NumPyro's own reuse across ``MCMC.run`` calls does not cover this: its mapped (callable) chain method
    re-traces per run, and its no-progress-bar loop recompiles per run (numpyro 0.22; pyro-ppl/numpyro#2171).

    Parameters
    ----------
    model : callable
        The NumPyro model (see :func:`fit_birl`).
    config : BIRLConfig
        The sampler's settings.
    """

    def __init__(self, model: Callable, config: BIRLConfig = BIRLConfig()):
        if not callable(model):
            raise TypeError(f"model must be callable, got {type(model).__name__}")
        if not isinstance(config, BIRLConfig):
            raise TypeError(f"config must be a BIRLConfig, got {type(config).__name__}")
        if config.inference not in SAMPLERS:
            raise ValueError(
                f"a BIRLSampler runs MCMC ({', '.join(SAMPLERS)}), not inference={config.inference!r}: "
                "fit_birl runs SVI without one"
            )
        self.model = model
        self.config = config
        self._signature: tuple | None = None
        self._program = None
        self._bound_model = None
        self._discount = None
        # host-side state of the run in progress, read by the per-chain callback of the compiled program
        self._progress = False
        self._t0 = 0.0

    @property
    def signature(self) -> tuple | None:
        """``(K, (discount, its type), treedef, avals)`` the program was compiled for (``None`` before the first
        fit): see :func:`program_signature`."""
        return self._signature

    def check(self, model: Callable | None = None, config: BIRLConfig | None = None) -> None:
        """Raise ``ValueError`` unless ``model`` and ``config`` (where given) are the ones this sampler was built
        for."""
        if model is not None and model is not self.model:
            raise ValueError(
                f"this BIRLSampler was built for model {_name(self.model)}, not {_name(model)}: build a sampler for it"
            )
        if config is not None and config != self.config:
            changed = [
                f"{f.name}={getattr(config, f.name)!r} (sampler: {getattr(self.config, f.name)!r})"
                for f in dataclasses.fields(BIRLConfig)
                if getattr(config, f.name) != getattr(self.config, f.name)
            ]
            raise ValueError(f"this BIRLSampler was built for another BIRLConfig: {', '.join(changed)}")

    def _kernel(self):
        config = self.config
        if config.inference == "nuts":
            return NUTS(
                self._bound_model,
                target_accept_prob=config.target_accept_prob,
                max_tree_depth=config.max_tree_depth,
                dense_mass=config.dense_mass,
            )
        return PolicyWalk(self._bound_model, step_size=config.step_size, bound=config.bound)

    def _mcmc(self, kernel) -> MCMC:
        config = self.config
        chain_method = config.chain_method
        if chain_method == "mapped":
            chain_method = _mapped_reporting(config.num_chains, self._chain_done) if config.num_chains > 1 else _mapped
        return MCMC(
            kernel,
            num_warmup=config.num_warmup,
            num_samples=config.num_samples,
            num_chains=config.num_chains,
            thinning=config.thinning,
            chain_method=chain_method,
            progress_bar=False,  # inside one compiled program: progress is reported by fit_birl's lines
            jit_model_args=True,
        )

    def _extra_fields(self) -> tuple[str, ...]:
        if self.config.inference == "nuts":
            return ("potential_energy", "accept_prob", "num_steps", "diverging")
        return ("potential_energy", "accept_prob", "accepted", "diverging")

    def _chains(self, key, args):
        """The compiled program: one NumPyro run; its draws, extra fields and last state. ``args`` is
        ``(mdp, features, demos)`` with the discount left out (it is the program's constant)."""
        mdp, *rest = args
        mcmc = self._mcmc(self._kernel())
        mcmc.run(key, mdp._replace(discount=self._discount), *rest, extra_fields=self._extra_fields())
        return mcmc.get_samples(group_by_chain=True), mcmc.get_extra_fields(group_by_chain=True), mcmc.last_state

    def _chain_done(self, index: int) -> None:
        if self._progress:
            elapsed = time.perf_counter() - self._t0
            message = f"[birl] chain {index + 1}/{self.config.num_chains} done ({elapsed:.1f}s)"
            print(message, file=sys.stderr, flush=True)

    def _prepare(self, n_iter: int, args) -> bool:
        """Fix (first fit) or check the program's signature; ``True`` when the program is still to compile."""
        signature = _signature(n_iter, args)
        if self._signature is None:
            config = self.config
            self._bound_model = functools.partial(
                self.model, beta=config.beta, prior=config.prior, prior_scale=config.prior_scale, n_iter=n_iter
            )
            self._program = jax.jit(self._chains)
            self._discount = args[0].discount
            self._signature = signature
            return True
        if signature != self._signature:
            raise ValueError(
                f"this BIRLSampler was compiled for {_describe(self._signature)}; this fit has "
                f"{_describe(signature)}: build a sampler for these shapes"
            )
        return False

    def run(self, key: jax.Array, mdp: TabularMDP, features, demos: Demos, *, progress: bool = False) -> BIRLResult:
        """Sample the posterior of ``(mdp, features, demos)`` (validated by :func:`fit_birl`, which calls this)."""
        config = self.config
        n_iter = planning_iterations(mdp.discount, config.planning_tol)
        args = (mdp, features, demos)
        compiling = self._prepare(n_iter, args)
        self._progress, self._t0 = bool(progress), time.perf_counter()
        if self._progress:
            what = "compiling, then sampling" if compiling else "sampling (compiled program reused)"
            print(
                f"[birl] {config.inference}: {config.num_chains} chain(s) x ({config.num_warmup} warm-up + "
                f"{config.num_samples}) steps, chain method {config.chain_method}; {what} ...",
                file=sys.stderr,
                flush=True,
            )
        samples, extra, last_state = self._program(key, (mdp._replace(discount=None), features, demos))
        w = np.asarray(jax.block_until_ready(samples["W"]))
        wall = time.perf_counter() - self._t0
        if self._progress:
            print(f"[birl] sampled {config.num_chains} chain(s) in {wall:.1f}s", file=sys.stderr, flush=True)
        mcmc = _finished_mcmc(self._mcmc(self._kernel()), samples, extra, last_state, args)
        return BIRLResult(mcmc, w, dataclasses.asdict(config), n_iter, wall)


def _validated(mdp: TabularMDP, features, demos: Demos):
    """``(features, demos)`` checked against ``mdp``, the features cast to the MDP's dtype."""
    demos = check_demos(demos, mdp)
    return jnp.asarray(check_features(features, mdp.n_states), dtype=mdp.probs.dtype), demos


def program_signature(config: BIRLConfig, mdp: TabularMDP, features, demos: Demos) -> tuple:
    """What a :class:`BIRLSampler`'s program is specialised to for a fit of ``config`` on ``(mdp, features,
    demos)``: ``K`` (from the discount and ``planning_tol``), the discount, and the structure, shapes and
    dtypes of the other validated arguments. Fits with equal signatures can share one sampler."""
    features, demos = _validated(mdp, features, demos)
    return _signature(planning_iterations(mdp.discount, config.planning_tol), (mdp, features, demos))


def _name(model) -> str:
    return getattr(model, "__qualname__", None) or repr(model)


def _finished_mcmc(mcmc: MCMC, samples, extra, last_state, args) -> MCMC:
    """``mcmc`` (never run) holding the draws of a run made elsewhere, as ``MCMC.run`` would leave it: for
    ``get_samples``, ``get_extra_fields``, ``print_summary`` and :func:`arviz.from_numpyro`. NumPyro has no
    public way to hand an MCMC object draws; these are the attributes its ``run`` sets (numpyro 0.22)."""
    mcmc._states = {mcmc._sample_field: samples, **extra}
    mcmc._states_flat = None
    mcmc._last_state = last_state
    mcmc._args, mcmc._kwargs = tuple(args), {}
    return mcmc


def fit_birl(
    key: jax.Array,
    mdp: TabularMDP,
    features,
    demos: Demos,
    *,
    model: Callable | None = None,
    config: BIRLConfig | None = None,
    progress: bool | None = None,
    sampler: BIRLSampler | None = None,
):
    """Infer the BIRL posterior over linear reward weights by NUTS, PolicyWalk or SVI (``config.inference``).

    MCMC returns a :class:`BIRLResult`; ``inference="svi"`` returns a
    :class:`psirl.irl.birl_svi.SVIResult` (an approximation: see :mod:`psirl.irl.birl_svi`), built without a
    sampler (``sampler`` is MCMC's).

    Parameters
    ----------
    key : jax.Array
        Seeds the chains (initial points and transitions); the same key gives the same draws.
    mdp, features, demos
        The world and the demonstrations (validated here).
    model : callable
        A NumPyro model ``model(mdp, features, demos, *, beta, prior, prior_scale, n_iter)`` with a latent
        site ``"W"``, such as :func:`psirl.models.birl.model` (the Ramachandran & Amir posterior, which the
        command line uses). The algorithm does not choose a model: the caller does. It must be traceable with
        the world and the demos as traced arrays (they are the compiled program's inputs).
    config : BIRLConfig
        The sampler (``"nuts"`` or ``"policywalk"``), chains (``num_samples`` steps per chain after warm-up,
        of which every ``thinning``-th is kept; ``chain_method`` default :data:`CHAIN_METHOD`, see the module
        docstring), the posterior (``beta``, ``prior``, ``prior_scale``, ``planning_tol``), NUTS's and
        PolicyWalk's settings. Default ``BIRLConfig()``.
    progress : bool, optional
        Progress on stderr (default: only when stderr is a terminal): a line when sampling starts (saying
        whether it compiles) and when it ends, and with several ``"mapped"`` chains a line as each chain
        finishes. The run is one compiled program, so NumPyro's per-step progress bars are not shown. The
        draws do not depend on it.
    sampler : BIRLSampler, optional
        The compiled program to run (:class:`BIRLSampler`): pass the same one to every fit of one model and
        config on worlds of the same shapes to compile once. ``model`` and ``config`` default to the sampler's;
        given, they must be the sampler's (else ``ValueError``). Default: a new sampler for this fit.
    """
    if sampler is None:
        if model is None:
            raise TypeError("fit_birl needs a model (or a sampler built for one)")
        config = BIRLConfig() if config is None else config
        if not isinstance(config, BIRLConfig):
            raise TypeError(f"config must be a BIRLConfig, got {type(config).__name__}")
        if config.inference == "svi":
            from psirl.irl.birl_svi import fit_birl_svi

            features, demos = _validated(mdp, features, demos)
            progress = sys.stderr.isatty() if progress is None else bool(progress)
            return fit_birl_svi(key, mdp, features, demos, model=model, config=config, progress=progress)
        sampler = BIRLSampler(model, config)
    elif not isinstance(sampler, BIRLSampler):
        raise TypeError(f"sampler must be a BIRLSampler, got {type(sampler).__name__}")
    else:
        if config is not None and not isinstance(config, BIRLConfig):
            raise TypeError(f"config must be a BIRLConfig, got {type(config).__name__}")
        sampler.check(model, config)
    features, demos = _validated(mdp, features, demos)
    progress = sys.stderr.isatty() if progress is None else bool(progress)
    return sampler.run(key, mdp, features, demos, progress=progress)
