"""``psirl fit`` methods: each is a :class:`FitMethod` (its options, its run, optional extra metrics)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from psirl.cli.options import _hidden_sizes, _int_at_least
from psirl.cli.outside import add_select_arguments, components_list, select_components

__all__ = ["FIT_METHODS", "FitMethod"]

OPTIMIZER_CHOICES = ("sgd", "adam")  # psirl.irl.maxent.OPTIMIZERS
GRADIENT_SCALE_CHOICES = ("mean", "sum")  # psirl.likelihood.GRADIENT_SCALES (tests/test_gradient_scale.py checks)


class FitMethod(NamedTuple):
    """One ``psirl fit`` method (see the module docstring)."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace, Any, Any], Any]  # (args, World, Demos) -> xarray.DataTree
    evaluate: Callable[[Any, Any], dict] | None = None  # (World, DataTree) -> extra metrics


def _add_point_fit_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of :class:`psirl.irl.maxent.PointFitConfig` (defaults: the paper's baseline budget)."""
    parser.add_argument("--epochs", type=_int_at_least(1), default=20, help="gradient steps (default: 20)")
    parser.add_argument("--lr", type=float, default=0.01, help="learning rate (default: 0.01)")
    parser.add_argument(
        "--optimizer",
        choices=OPTIMIZER_CHOICES,
        default="sgd",
        help="optimiser (default: sgd, as in the paper)",
    )
    parser.add_argument(
        "--init-scale", type=float, default=1.0, help="scale of the random initial weights (default: 1.0)"
    )
    _add_gradient_scale_argument(parser)


def _add_gradient_scale_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--gradient-scale",
        choices=GRADIENT_SCALE_CHOICES,
        default="mean",
        help="ascend the average per-demonstration log-likelihood (1/|O|) log g (mean, default) or the sum "
        "log g (sum); see docs/design.md",
    )


def _point_fit_config(args: argparse.Namespace):
    from psirl.irl.maxent import PointFitConfig

    return PointFitConfig(
        epochs=args.epochs,
        learning_rate=args.lr,
        optimizer=args.optimizer,
        init_scale=args.init_scale,
        gradient_scale=args.gradient_scale,
    )


def _add_deep_maxent_arguments(parser: argparse.ArgumentParser) -> None:
    _add_point_fit_arguments(parser)
    parser.add_argument(
        "--hidden",
        type=_hidden_sizes,
        default=(16, 16),
        metavar="N[,N...]",
        help="hidden layer widths of the sigmoid MLP reward (default: 16,16, as DSIRL)",
    )


def _run_maxent(args, world, demos):
    import jax

    from psirl.io import point_fit_datatree
    from psirl.irl.maxent import fit_maxent

    result = fit_maxent(jax.random.key(args.seed), world.mdp, world.features, demos, config=_point_fit_config(args))
    return point_fit_datatree(result, demos, seed=args.seed, mdp=world.mdp)


def _run_deep_maxent(args, world, demos):
    import jax

    from psirl.io import point_fit_datatree
    from psirl.irl.maxent import fit_deep_maxent

    result = fit_deep_maxent(
        jax.random.key(args.seed),
        world.mdp,
        world.features,
        demos,
        config=_point_fit_config(args),
        hidden=args.hidden,
    )
    return point_fit_datatree(result, demos, seed=args.seed, mdp=world.mdp)


def _add_sirl_arguments(parser: argparse.ArgumentParser, *, covariance: str = "full") -> None:
    """Every :class:`psirl.irl.sirl.SIRLConfig` field (defaults: design.md section 7 / the paper)."""
    pos = _int_at_least(1)
    add = parser.add_argument
    add(
        "--components",
        type=components_list,
        default=(3,),
        metavar="K[,K...]",
        help="mixture components K (default: 3); several (e.g. 1,2,3,4) with --select",
    )
    add("--n0", type=pos, default=10, help="initial Monte Carlo sample size N_0 (default: 10)")
    add("--growth", type=pos, default=2, help="N_{t+1} = growth * N_t (default: 2)")
    add("--n-max", type=pos, default=5120, help="cap on N_t (default: 5120)")
    add("--m-steps", type=pos, default=20, help="first-stage ascent steps m (default: 20)")
    add("--lr", type=float, default=0.01, help="first-stage learning rate lambda (default: 0.01)")
    add("--eps", type=float, default=0.95, help="demo fraction of each representative subset (default: 0.95)")
    add("--max-em-iter", type=pos, default=1000, help="EM iterations per second stage (default: 1000)")
    add("--em-tol", type=float, default=1e-6, help="EM log-likelihood tolerance (default: 1e-6)")
    add("--reg-covar", type=float, default=1e-6, help="covariance regularisation (default: 1e-6)")
    add(
        "--covariance",
        choices=("full", "diag"),
        default=covariance,
        help=f"covariance type (default: {covariance})",
    )
    add("--delta", type=float, default=1e-3, help="delta of the stopping rule (default: 1e-3)")
    add("--eps-mcem", type=float, default=1e-2, help="threshold of the stopping rule (default: 1e-2)")
    add("--consecutive", type=pos, default=3, help="consecutive iterations under eps-mcem (default: 3)")
    add("--max-iterations", type=pos, default=15, help="MCEM iteration cap (default: 15)")
    add(
        "--stop-on",
        choices=("all", "alpha_mu"),
        default="all",
        help="parameters the rule watches (default: all)",
    )
    add("--init-scale", type=float, default=1.0, help="s0 of the initial mixture (default: 1.0)")
    _add_gradient_scale_argument(parser)
    add("--draws", type=pos, default=1000, help="posterior draws saved from the final mixture (default: 1000)")
    add(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the MCEM state here after every iteration; if FILE exists, resume from it",
    )
    add_select_arguments(parser)


def _add_dsirl_arguments(parser: argparse.ArgumentParser) -> None:
    _add_sirl_arguments(parser, covariance="diag")
    parser.add_argument(
        "--hidden",
        type=_hidden_sizes,
        default=(16, 16),
        metavar="N[,N...]",
        help="hidden layer widths of the sigmoid MLP reward (default: 16,16)",
    )


def _sirl_config(args: argparse.Namespace):
    from psirl.irl.sirl import SIRLConfig

    return SIRLConfig(
        n_components=args.components[0],
        n0=args.n0,
        growth=args.growth,
        n_max=args.n_max,
        m_steps=args.m_steps,
        learning_rate=args.lr,
        eps=args.eps,
        max_em_iter=args.max_em_iter,
        em_tol=args.em_tol,
        reg_covar=args.reg_covar,
        covariance_type=args.covariance,
        delta=args.delta,
        eps_mcem=args.eps_mcem,
        n_consecutive=args.consecutive,
        max_iterations=args.max_iterations,
        stop_on=args.stop_on,
        init_scale=args.init_scale,
        n_draws=args.draws,
        gradient_scale=args.gradient_scale,
    )


def _run_mcem(args, world, demos, *, hidden=None):
    """One MCEM fit, or with several ``--components`` one per K and the best by ``--select``."""

    def fit_one(fit_demos, k):
        return _fit_mcem(args, world, fit_demos, hidden=hidden, n_components=k)

    return select_components(args, world, demos, fit_one)


def _fit_mcem(args, world, demos, *, hidden=None, n_components: int):
    import dataclasses

    import jax

    from psirl.cli.outside import has_true_reward
    from psirl.io import sirl_datatree
    from psirl.irl import sirl
    from psirl.metrics import evd_function

    config = dataclasses.replace(_sirl_config(args), n_components=int(n_components))
    stage = _first_stage(world, demos, hidden)
    evd_of = evd_function(world.mdp, world.true_reward) if has_true_reward(world) else None
    result = sirl.fit(
        jax.random.key(args.seed),
        stage,
        config=config,
        evd_fn=None if evd_of is None else (lambda w: evd_of(stage.reward(w[None]))[0][0]),
        progress=not args.quiet and sys.stderr.isatty(),
        checkpoint=args.checkpoint,
        identity={
            "world": (world.mdp, world.features),
            "demos": demos,
            "model": "linear" if hidden is None else f"mlp{list(hidden)}",
        },
        notify=None if args.quiet else lambda message: print(f"psirl: {message}", file=sys.stderr),
    )
    extra = {"reward_model": "linear" if hidden is None else "mlp", "hidden": json.dumps(list(hidden or []))}
    return sirl_datatree(result, stage, demos, method=args.method, seed=args.seed, extra_attrs=extra, mdp=world.mdp)


def _first_stage(world, demos, hidden):
    if hidden is None:
        import psirl.models.sirl as model
    else:
        import psirl.models.dsirl as model

        return model.first_stage(world.mdp, world.features, demos, hidden=tuple(hidden))
    return model.first_stage(world.mdp, world.features, demos)


def _stage_from_tree(world, tree):
    """Rebuild a SIRL/DSIRL result's first stage (its reward function) from the file's attrs and demos."""
    from psirl.mdp import make_demos

    obs = tree["observed_data"]
    demos = make_demos(obs["states"].values, obs["actions"].values, obs["mask"].values.astype(bool))
    hidden = json.loads(tree.attrs.get("hidden", "[]"))
    return _first_stage(world, demos, tuple(hidden) if tree.attrs.get("reward_model") == "mlp" else None)


def _evaluate_distribution(world, tree) -> dict:
    """EVD of each component mean and the EVD distribution over the saved posterior draws."""
    import numpy as np

    from psirl.metrics import evd_function

    evd_of = evd_function(world.mdp, world.true_reward)
    components = tree["mixture"]["component_reward"].values.T  # [state, component]
    from psirl.io import reward_draws

    draws = reward_draws(tree).values.reshape(-1, world.mdp.n_states).T  # [state, draw]
    evd_draws = np.asarray(evd_of(draws)[0])
    return {
        "evd_component_means": [float(v) for v in np.asarray(evd_of(components)[0])],
        "evd_draws": {
            "mean": float(evd_draws.mean()),
            "q05": float(np.quantile(evd_draws, 0.05)),
            "q50": float(np.quantile(evd_draws, 0.50)),
            "q95": float(np.quantile(evd_draws, 0.95)),
        },
    }


def _run_sirl(args, world, demos):
    return _run_mcem(args, world, demos)


def _run_dsirl(args, world, demos):
    return _run_mcem(args, world, demos, hidden=args.hidden)


# BIRL's argparse choices; psirl.irl.birl.SAMPLERS / CHAIN_METHODS and psirl.models.birl.PRIORS are the source of
# truth (tests/test_birl.py checks they agree).
BIRL_SAMPLER_CHOICES = ("nuts", "policywalk")
BIRL_CHAIN_METHOD_CHOICES = ("mapped", "sequential", "vectorized", "parallel")
BIRL_PRIOR_CHOICES = ("normal", "laplace")


def _add_birl_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of :func:`psirl.irl.birl.fit_birl` (defaults: :class:`psirl.irl.birl.BIRLConfig`)."""
    pos = _int_at_least(1)
    add = parser.add_argument
    add("--sampler", choices=BIRL_SAMPLER_CHOICES, default="nuts", help="MCMC sampler (default: nuts)")
    add("--chains", type=pos, default=4, help="number of chains (default: 4)")
    add("--draws", type=pos, default=1000, help="draws kept per chain, after thinning (default: 1000)")
    add("--warmup", type=_int_at_least(0), default=500, help="warm-up (NUTS) / burn-in steps per chain (default: 500)")
    add("--thin", type=pos, default=1, help="keep every THIN-th step: DRAWS * THIN steps per chain (default: 1)")
    add(
        "--chain-method",
        choices=BIRL_CHAIN_METHOD_CHOICES,
        default="mapped",
        help="how chains run (default: mapped, one after the other in one compiled program; no progress bar)",
    )
    add("--beta", type=float, default=1.0, help="Boltzmann inverse temperature of the expert (default: 1.0)")
    add("--prior", choices=BIRL_PRIOR_CHOICES, default="normal", help="prior over each weight (default: normal)")
    add("--prior-scale", type=float, default=1.0, help="prior standard deviation / Laplace scale (default: 1.0)")
    add("--step-size", type=float, default=0.1, help="PolicyWalk grid step delta (default: 0.1)")
    add("--bound", type=float, default=None, help="PolicyWalk box |W_d| <= BOUND (default: unbounded)")
    add("--target-accept", type=float, default=0.8, help="NUTS target acceptance probability (default: 0.8)")


def _run_birl(args, world, demos):
    import jax

    from psirl.irl.birl import BIRLConfig, fit_birl
    from psirl.irl.birl_io import birl_datatree
    from psirl.models.birl import model

    config = BIRLConfig(
        sampler=args.sampler,
        num_chains=args.chains,
        num_warmup=args.warmup,
        num_samples=args.draws * args.thin,
        thinning=args.thin,
        chain_method=args.chain_method,
        beta=args.beta,
        prior=args.prior,
        prior_scale=args.prior_scale,
        step_size=args.step_size,
        bound=args.bound,
        target_accept_prob=args.target_accept,
    )
    result = fit_birl(
        jax.random.key(args.seed),
        world.mdp,
        world.features,
        demos,
        model=model,
        config=config,
        progress=not args.quiet and sys.stderr.isatty(),
    )
    return birl_datatree(result, demos, world.features, seed=args.seed)


def _evaluate_birl(world, tree) -> dict:
    """EVD over the posterior draws (``evd_draws``) and MCMC diagnostics (``mcmc``) of a BIRL result."""
    from psirl.irl.birl_io import evaluate_tree

    return evaluate_tree(world.mdp, world.true_reward, tree)


#: ``psirl fit`` methods by name; add an entry to add a method.
FIT_METHODS: dict[str, FitMethod] = {
    "maxent": FitMethod("MaxEnt IRL (linear reward)", _add_point_fit_arguments, _run_maxent),
    "deepmaxent": FitMethod(
        "Deep MaxEnt IRL (MLP reward, sigmoid hidden layers)", _add_deep_maxent_arguments, _run_deep_maxent
    ),
    "sirl": FitMethod(
        "SIRL by Monte Carlo EM (linear reward, Gaussian mixture)",
        _add_sirl_arguments,
        _run_sirl,
        _evaluate_distribution,
    ),
    "dsirl": FitMethod(
        "Deep SIRL by Monte Carlo EM (MLP reward, diagonal mixture)",
        _add_dsirl_arguments,
        _run_dsirl,
        _evaluate_distribution,
    ),
    "birl": FitMethod(
        "Bayesian IRL by MCMC (linear reward; NUTS or PolicyWalk)",
        _add_birl_arguments,
        _run_birl,
        _evaluate_birl,
    ),
}
