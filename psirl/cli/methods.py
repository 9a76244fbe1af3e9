"""``psirl fit`` methods: each is a :class:`FitMethod` (its options, its run, optional extra metrics)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from psirl.cli.evaluation import add_select_arguments, components_list, select_components
from psirl.cli.options import hidden_sizes, int_at_least, log_progress
from psirl.config import add_arguments, from_args

__all__ = ["FIT_METHODS", "FitMethod", "first_stage_from_tree"]


class FitMethod(NamedTuple):
    """One ``psirl fit`` method (see the module docstring)."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace, Any, Any], Any]  # (args, World, Demos) -> xarray.DataTree
    evaluate: Callable[[Any, Any], dict] | None = None  # (World, DataTree) -> extra metrics


def _add_point_fit_arguments(parser: argparse.ArgumentParser, *, defaults=None) -> None:
    """Options of :class:`psirl.irl.maxent.PointFitConfig` (from its fields: defaults, help, choices) and
    ``--budget``: ``converge`` (the defaults) or ``paper`` (:meth:`PointFitConfig.paper`), the base that the
    options given explicitly change."""
    from psirl.irl.maxent import BUDGETS, PointFitConfig

    parser.add_argument(
        "--budget",
        choices=BUDGETS,
        default="converge",
        help="converge: train until the gradient norm is below --grad-tol (default); paper: the paper's 20 plain "
        "gradient steps of 0.01 (options set to other values than their defaults still apply)",
    )
    add_arguments(parser, PointFitConfig, defaults=defaults)
    parser.add_argument(
        "--bootstrap",
        type=int_at_least(2),
        default=None,
        metavar="B",
        help="also refit on B resamples of the demos (with replacement, keyed by --seed): the result keeps the "
        "point fit as its headline and the B refits as its reward draws (for psirl bound, EVD over draws, held-out "
        "lpd); all B in one compiled batch",
    )


def _add_hidden(parser: argparse.ArgumentParser, default: tuple[int, ...], what: str) -> None:
    parser.add_argument(
        "--hidden",
        type=hidden_sizes,
        default=tuple(default),
        metavar="N[,N...]",
        help=f"hidden layer widths of the sigmoid MLP reward (default: {','.join(map(str, default))}{what})",
    )


def _add_deep_maxent_arguments(parser: argparse.ArgumentParser) -> None:
    from psirl.irl.maxent import DEEP_MAXENT_CONFIG
    from psirl.rewards import DEFAULT_HIDDEN

    _add_point_fit_arguments(parser, defaults=DEEP_MAXENT_CONFIG)
    _add_hidden(parser, DEFAULT_HIDDEN, ", as DSIRL")


def _point_fit_config(args: argparse.Namespace, *, default=None):
    """The config of ``--budget`` (``default``: the converge budget's config) with the options given."""
    from psirl.irl.maxent import PointFitConfig

    converge = default or PointFitConfig()
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(PointFitConfig) if hasattr(args, f.name)}
    if args.budget == "paper":  # the paper's values, except where an option asks for another than the default
        paper = PointFitConfig.paper()
        given = {k: (getattr(paper, k) if v == getattr(converge, k) else v) for k, v in given.items()}
    return dataclasses.replace(converge, **given)


def _fit_and_warn(fit, *args, **kwargs):
    """``fit(*args, **kwargs)``, its :class:`~psirl.irl.maxent.ConvergenceWarning` printed as one line."""
    from psirl.irl.maxent import ConvergenceWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        result = fit(*args, **kwargs)
    for warning in caught:
        if issubclass(warning.category, ConvergenceWarning):
            print(f"psirl: warning: {warning.message}", file=sys.stderr)
        else:
            warnings.showwarning(warning.message, warning.category, warning.filename, warning.lineno)
    return result


def _with_bootstrap(args, world, demos, tree, config, model):
    """``tree`` with ``--bootstrap B`` refits (:func:`psirl.irl.bootstrap.bootstrap_point`), or as it is."""
    if getattr(args, "bootstrap", None) is None:
        return tree
    import jax

    from psirl.irl.bootstrap import bootstrap_point, resample_key
    from psirl.irl.point_io import bootstrap_datatree

    key = jax.random.key(args.seed)
    log_progress(args, f"bootstrap: {args.bootstrap} refits on resampled demos ...")
    boot = bootstrap_point(
        resample_key(key), world.mdp, world.features, demos, model, config=config, n_boot=args.bootstrap, init_key=key
    )
    if not boot.converged.all():
        print(
            f"psirl: warning: bootstrap: {int((~boot.converged).sum())} of {args.bootstrap} refits stopped at "
            "--epochs without meeting --grad-tol",
            file=sys.stderr,
        )
    return bootstrap_datatree(tree, boot, mdp=world.mdp)


def _run_maxent(args, world, demos):
    import jax

    from psirl.irl.maxent import fit_maxent, maxent_model
    from psirl.irl.point_io import point_fit_datatree

    config = _point_fit_config(args)
    result = _fit_and_warn(fit_maxent, jax.random.key(args.seed), world.mdp, world.features, demos, config=config)
    tree = point_fit_datatree(result, demos, seed=args.seed, mdp=world.mdp)
    return _with_bootstrap(args, world, demos, tree, config, maxent_model(world.features, config))


def _run_deep_maxent(args, world, demos):
    import jax

    from psirl.irl.maxent import DEEP_MAXENT_CONFIG, deep_maxent_model, fit_deep_maxent
    from psirl.irl.point_io import point_fit_datatree

    config = _point_fit_config(args, default=DEEP_MAXENT_CONFIG)
    result = _fit_and_warn(
        fit_deep_maxent,
        jax.random.key(args.seed),
        world.mdp,
        world.features,
        demos,
        config=config,
        hidden=args.hidden,
    )
    tree = point_fit_datatree(result, demos, seed=args.seed, mdp=world.mdp)
    return _with_bootstrap(args, world, demos, tree, config, deep_maxent_model(world.features, config, args.hidden))


def _add_sirl_arguments(parser: argparse.ArgumentParser, *, defaults=None) -> None:
    """Every :class:`psirl.irl.sirl.SIRLConfig` field (defaults: the config's, design.md section 7 / the paper);
    ``--components`` takes several K for ``--select``."""
    from psirl.irl.mcem import SIRL_BUDGETS
    from psirl.irl.sirl import SIRLConfig

    config = SIRLConfig() if defaults is None else defaults
    parser.add_argument(
        "--budget",
        choices=SIRL_BUDGETS,
        default="paper",
        help="first-stage budget: paper (m = 20 steps of 0.01 per sample, default) or long (m = 100 steps of "
        "0.05, which converges on the paper's world; docs/design.md section 7); --m-steps / --lr set to other "
        "values than their defaults still apply",
    )
    parser.add_argument(
        "--components",
        type=components_list,
        default=(config.n_components,),
        metavar="K[,K...]",
        help=f"mixture components K (default: {config.n_components}); several (e.g. 1,2,3,4) with --select",
    )
    add_arguments(parser, SIRLConfig, defaults=config, skip=("n_components",))
    _add_checkpoint(parser)
    add_select_arguments(parser)


def _add_dsirl_arguments(parser: argparse.ArgumentParser) -> None:
    """SIRL's options with DSIRL's defaults (:data:`psirl.models.dsirl.CONFIG`: diagonal covariances)."""
    import psirl.models.dsirl as model

    _add_sirl_arguments(parser, defaults=model.CONFIG)
    _add_hidden(parser, model.HIDDEN, "")


def _add_checkpoint(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the MCEM state here after every iteration; if FILE exists, resume from it",
    )


def _sirl_config(args: argparse.Namespace):
    from psirl.irl.mcem import LONG_FIRST_STAGE
    from psirl.irl.sirl import SIRLConfig

    config = from_args(SIRLConfig, args, n_components=args.components[0])
    if getattr(args, "budget", "paper") == "long":  # the long stage, except where an option asks otherwise
        default = SIRLConfig()
        long = {k: v for k, v in LONG_FIRST_STAGE.items() if getattr(config, k) == getattr(default, k)}
        config = dataclasses.replace(config, **long)
    return config


def _run_mcem(args, world, demos, *, hidden=None):
    """One MCEM fit, or with several ``--components`` one per K and the best by ``--select``."""

    def fit_one(fit_demos, k):
        return _fit_mcem(args, world, fit_demos, hidden=hidden, n_components=k)

    return select_components(args, world, demos, fit_one)


def _fit_mcem(args, world, demos, *, hidden=None, n_components: int):
    import dataclasses

    import jax

    from psirl.cli.user_worlds import has_true_reward
    from psirl.irl import sirl
    from psirl.irl.sirl_io import sirl_datatree
    from psirl.metrics import evd_function

    config = dataclasses.replace(_sirl_config(args), n_components=int(n_components))
    first_stage = _first_stage(world, demos, hidden)
    evd_of = evd_function(world.mdp, world.true_reward) if has_true_reward(world) else None
    result = sirl.fit(
        jax.random.key(args.seed),
        first_stage,
        config=config,
        evd_fn=None if evd_of is None else (lambda w: evd_of(first_stage.reward(w[None]))[0][0]),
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
    return sirl_datatree(
        result, first_stage, demos, method=args.method, seed=args.seed, extra_attrs=extra, mdp=world.mdp
    )


def _first_stage(world, demos, hidden):
    if hidden is None:
        import psirl.models.sirl as model
    else:
        import psirl.models.dsirl as model

        return model.first_stage(world.mdp, world.features, demos, hidden=tuple(hidden))
    return model.first_stage(world.mdp, world.features, demos)


def first_stage_from_tree(world, tree):
    """Rebuild a SIRL/DSIRL result's first stage (its reward function) from the file's attrs and demos."""
    from psirl.mdp import make_demos

    obs = tree["observed_data"]
    demos = make_demos(obs["states"].values, obs["actions"].values, obs["mask"].values.astype(bool))
    hidden = json.loads(tree.attrs.get("hidden", "[]"))
    return _first_stage(world, demos, tuple(hidden) if tree.attrs.get("reward_model") == "mlp" else None)


def _evaluate_distribution(world, tree) -> dict:
    """EVD of each component mean and the EVD distribution over the saved posterior draws."""
    import numpy as np

    from psirl.metrics import draws_summary, evd_function
    from psirl.results import reward_draws

    evd_of = evd_function(world.mdp, world.true_reward)
    components = tree["mixture"]["component_reward"].values.T  # [state, component]
    draws = reward_draws(tree).values.reshape(-1, world.mdp.n_states).T  # [state, draw]
    evd_draws = np.asarray(evd_of(draws)[0])
    return {
        "evd_component_means": [float(v) for v in np.asarray(evd_of(components)[0])],
        "evd_draws": draws_summary(evd_draws),
    }


def _run_sirl(args, world, demos):
    return _run_mcem(args, world, demos)


def _run_dsirl(args, world, demos):
    return _run_mcem(args, world, demos, hidden=args.hidden)


def _add_birl_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of :class:`psirl.irl.birl.BIRLConfig` (from its fields); ``--draws`` counts draws kept per chain,
    after thinning (``num_samples = DRAWS * THIN``)."""
    from psirl.irl.birl import BIRLConfig

    defaults = BIRLConfig()
    add_arguments(parser, BIRLConfig)
    draws = defaults.num_samples // defaults.thinning
    parser.add_argument(
        "--draws", type=int_at_least(1), default=draws, help=f"draws kept per chain, after thinning (default: {draws})"
    )


def _run_birl(args, world, demos):
    import jax

    from psirl.irl.birl import BIRLConfig, fit_birl
    from psirl.irl.birl_io import birl_datatree
    from psirl.models.birl import model

    config = from_args(BIRLConfig, args, num_samples=args.draws * args.thinning)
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


def _add_gpirl_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of :class:`psirl.irl.gpirl.GPIRLConfig` (from its fields: defaults, help, choices)."""
    from psirl.irl.gpirl import GPIRLConfig

    add_arguments(parser, GPIRLConfig)


def _run_gpirl(args, world, demos):
    import jax

    from psirl.irl.gpirl import GPIRLConfig, fit_gpirl
    from psirl.irl.gpirl_io import gpirl_datatree

    result = fit_gpirl(jax.random.key(args.seed), world.mdp, world.features, demos, config=from_args(GPIRLConfig, args))
    if not result.converged:
        print(
            f"psirl: warning: gpirl: the kept restart's L-BFGS stopped at --max-iterations {args.max_iterations} "
            "without meeting --grad-tol or --rel-tol; see psirl diagnose",
            file=sys.stderr,
        )
    return gpirl_datatree(result, demos, seed=args.seed, mdp=world.mdp)


def _add_emirl_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of :class:`psirl.irl.emirl.EMIRLConfig` (from its fields; ``--components K``)."""
    from psirl.irl.emirl import EMIRLConfig

    add_arguments(parser, EMIRLConfig)


def _run_emirl(args, world, demos):
    import jax

    from psirl.irl.emirl import EMIRLConfig, fit_emirl
    from psirl.irl.emirl_io import emirl_datatree

    config = from_args(EMIRLConfig, args)
    result = _fit_and_warn(fit_emirl, jax.random.key(args.seed), world.mdp, world.features, demos, config=config)
    return emirl_datatree(result, demos, seed=args.seed, mdp=world.mdp)


def _evaluate_emirl(world, tree) -> dict:
    """EVD of each component's reward (``evd_components``) and the components' weights of an EM-MLIRL result."""
    import numpy as np

    from psirl.metrics import evd_function

    rewards = tree["components"]["component_reward"].values  # [component, state]
    evd_of = evd_function(world.mdp, world.true_reward)
    return {
        "evd_components": [float(v) for v in np.asarray(evd_of(rewards.T)[0])],
        "component_weights": [float(v) for v in tree["components"]["weights"].values],
    }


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
        "Bayesian IRL (linear reward; NUTS or PolicyWalk MCMC, or SVI)",
        _add_birl_arguments,
        _run_birl,
        _evaluate_birl,
    ),
    "emirl": FitMethod(
        "EM-MLIRL (Babes-Vroman et al. 2011: K linear rewards, one per intention, by EM)",
        _add_emirl_arguments,
        _run_emirl,
        _evaluate_emirl,
    ),
    "gpirl": FitMethod(
        "GPIRL (Levine et al. 2011: Gaussian-process reward over the features, L-BFGS with restarts)",
        _add_gpirl_arguments,
        _run_gpirl,
    ),
}
