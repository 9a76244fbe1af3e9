"""The ``psirl`` command: build worlds, sample demos, fit rewards, evaluate results.

::

    psirl world --preset sirl --grid-size 10 --n-objects 25 --seed 0 --out world.nc
    psirl world --objects layout.json --grid-size 10 --out world.nc
    psirl demos world.nc --n 20 --length 5 --expert optimal --seed 1 --out demos.nc
    psirl fit maxent world.nc demos.nc --seed 2 --out maxent.nc
    psirl evaluate world.nc maxent.nc --json
    psirl diagnose maxent.nc --plots figures/ --world world.nc
    psirl report results/compare            # report.md + self-contained report.html from report.json
    psirl compare [--full]                  # the main job (added by analysis/, see below)
    psirl experiment robustness [--full]    # recovery, robustness, hyperparameter, transfer

Every command that draws takes ``--seed`` (default 0) and builds ``jax.random.key(seed)``; the seed is
recorded in the files it writes. Errors are one line on stderr, ``psirl: error: ...``, with exit status 2
for usage errors and 1 for everything else (missing or invalid files, settings rejected by the library).
Progress messages go to stderr only when it is a terminal and ``--quiet`` is not given.

Extending
---------
- A fit method is one entry of :data:`FIT_METHODS`: ``name -> FitMethod(help, add_arguments, run)``.
  ``add_arguments(parser)`` adds the method's own options to ``psirl fit NAME`` (the positional world and
  demos files, ``--seed`` and ``--out`` are added for every method); ``run(args, world, demos)`` returns the
  result ``xarray.DataTree`` (:mod:`psirl.io` layout), which the command saves to ``--out``.
- Other packages add commands through the entry-point group :data:`COMMAND_GROUP` (``psirl.commands``):
  each entry is ``register(commands, parents)``; that is how analysis/ adds ``compare`` and ``experiment``
  without psirl importing it.
- ``FitMethod.evaluate(world, tree) -> dict``, optional, adds method-specific metrics to what
  :func:`evaluate_result` reports for results whose ``method`` attribute is that name.

Heavy modules (JAX and everything that imports it) are imported inside the commands so that ``psirl --help``
stays fast.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

__all__ = ["FIT_METHODS", "FitMethod", "build_parser", "evaluate_result", "main"]

# Choices offered by argparse; the library's own tables (imported lazily) are the source of truth and
# tests/test_cli.py checks these agree with them.
PRESET_CHOICES = ("sirl", "levine")  # psirl.envs.PRESETS
FEATURE_CHOICES = ("continuous", "discrete")  # psirl.envs.objectworld.OBJECTWORLD_FEATURES
EXPERT_CHOICES = ("optimal", "boltzmann", "noisy")  # psirl.demos.EXPERTS
OPTIMIZER_CHOICES = ("sgd", "adam")  # psirl.irl.maxent.OPTIMIZERS

#: Order of the foundation metrics in the table printed by ``psirl evaluate``.
FOUNDATION_METRICS = ("evd_mean", "evd_sum", "evd_l2", "reward_correlation", "misprediction")


# --------------------------------------------------------------------------------------------- parsing


class UsageError(Exception):
    """A bad combination of command-line options found after parsing (exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit status 2)."""

    def error(self, message):
        self.exit(2, f"psirl: error: {message} (see '{self.prog} --help')\n")


def _int_at_least(lowest: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lowest}, got {value}")
        return value

    return parse


def _hidden_sizes(text: str) -> tuple[int, ...]:
    """``"32,32"`` -> ``(32, 32)``: comma-separated positive layer widths."""
    try:
        sizes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 32,32, got {text!r}") from None
    if min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"layer widths must be integers >= 1, got {text!r}")
    return sizes


def _add_seed(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--seed",
        type=_int_at_least(0),
        default=0,
        help="random seed: all randomness comes from jax.random.key(SEED) (default: 0)",
    )


def _add_out(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help=f"{what} file to write (.nc)")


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


def _point_fit_config(args: argparse.Namespace):
    from psirl.irl.maxent import PointFitConfig

    return PointFitConfig(
        epochs=args.epochs, learning_rate=args.lr, optimizer=args.optimizer, init_scale=args.init_scale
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
    return point_fit_datatree(result, demos, seed=args.seed)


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
    return point_fit_datatree(result, demos, seed=args.seed)


def _add_sirl_arguments(parser: argparse.ArgumentParser, *, covariance: str = "full") -> None:
    """Every :class:`psirl.irl.sirl.SIRLConfig` field (defaults: design.md section 7 / the paper)."""
    pos = _int_at_least(1)
    add = parser.add_argument
    add("--components", type=pos, default=3, help="mixture components K (default: 3)")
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
    add("--draws", type=pos, default=1000, help="posterior draws saved from the final mixture (default: 1000)")
    add(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="FILE",
        help="write the MCEM state here after every iteration; if FILE exists, resume from it",
    )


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
        n_components=args.components,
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
    )


def _run_mcem(args, world, demos, *, hidden=None):
    import jax

    from psirl.io import sirl_datatree
    from psirl.irl import sirl
    from psirl.metrics import evd_function

    config = _sirl_config(args)
    stage = _first_stage(world, demos, hidden)
    evd_of = evd_function(world.mdp, world.true_reward)
    result = sirl.fit(
        jax.random.key(args.seed),
        stage,
        config=config,
        evd_fn=lambda w: evd_of(stage.reward(w[None]))[0][0],
        progress=not args.quiet and sys.stderr.isatty(),
        checkpoint=args.checkpoint,
    )
    extra = {"reward_model": "linear" if hidden is None else "mlp", "hidden": json.dumps(list(hidden or []))}
    return sirl_datatree(result, stage, demos, method=args.method, seed=args.seed, extra_attrs=extra)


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
    draws = tree["posterior"]["reward"].values.reshape(-1, world.mdp.n_states).T  # [state, draw]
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

    from psirl.irl.birl import birl_datatree, fit_birl

    result = fit_birl(
        jax.random.key(args.seed),
        world.mdp,
        world.features,
        demos,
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
        progress=not args.quiet and sys.stderr.isatty(),
    )
    return birl_datatree(result, demos, world.features, seed=args.seed)


def _evaluate_birl(world, tree) -> dict:
    """EVD over the posterior draws (``evd_draws``) and MCMC diagnostics (``mcmc``) of a BIRL result."""
    from psirl.irl.birl import evaluate_tree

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


def build_parser() -> argparse.ArgumentParser:
    # --quiet is accepted before or after the command; SUPPRESS keeps a subcommand from resetting it
    quiet = _Parser(add_help=False)
    quiet.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress messages")

    parser = _Parser(
        prog="psirl",
        description="Stochastic inverse reinforcement learning on tabular MDPs.",
        epilog="Run 'psirl COMMAND --help' for a command's options.",
    )
    parser.add_argument("-q", "--quiet", action="store_true", default=False, help="no progress messages")
    commands = parser.add_subparsers(dest="command_name", metavar="COMMAND", required=True)

    world = commands.add_parser(
        "world",
        parents=[quiet],
        help="build an objectworld and save it",
        description="Build an objectworld (random, or from an explicit object layout) and save it.",
    )
    world.add_argument("--preset", choices=PRESET_CHOICES, default="sirl", help="objectworld preset (default: sirl)")
    world.add_argument("--grid-size", type=_int_at_least(2), default=10, help="grid side N (default: 10)")
    world.add_argument(
        "--n-objects",
        type=_int_at_least(0),
        default=None,
        help="number of random objects, preset sirl (default: 25; not with --objects)",
    )
    world.add_argument("--n-colours", type=_int_at_least(2), default=2, help="number of colours (default: 2)")
    world.add_argument(
        "--features", choices=FEATURE_CHOICES, default="continuous", help="feature kind (default: continuous)"
    )
    world.add_argument("--discount", type=float, default=0.9, help="discount gamma in [0, 1) (default: 0.9)")
    world.add_argument("--wind", type=float, default=None, help="wind in [0, 1] (default: the preset's, 0.3)")
    world.add_argument(
        "--objects",
        type=Path,
        default=None,
        metavar="LAYOUT.json",
        help='explicit layout: a JSON list of {"x": .., "y": .., "inner": .., "outer": ..} or of '
        "[x, y, inner, outer] (replaces the random objects)",
    )
    _add_seed(world)
    _add_out(world, "world")
    world.set_defaults(command=_cmd_world)

    demos = commands.add_parser(
        "demos",
        parents=[quiet],
        help="sample expert demonstrations in a world",
        description="Sample expert demonstrations from a policy over the world's true reward.",
    )
    demos.add_argument("world", type=Path, help="world file")
    demos.add_argument("--n", type=_int_at_least(1), default=20, help="number of demos (default: 20)")
    demos.add_argument("--length", type=_int_at_least(1), default=5, help="steps per demo (default: 5)")
    demos.add_argument("--expert", choices=EXPERT_CHOICES, default="optimal", help="expert policy (default: optimal)")
    demos.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="Boltzmann temperature (--expert boltzmann; default: 1.0)",
    )
    demos.add_argument(
        "--epsilon", type=float, default=None, help="random-action probability (--expert noisy; default: 0.1)"
    )
    _add_seed(demos)
    _add_out(demos, "demos")
    demos.set_defaults(command=_cmd_demos)

    fit = commands.add_parser(
        "fit",
        parents=[quiet],
        help="fit a reward to demos",
        description="Fit a reward to demonstrations and save the result (a DataTree) as netCDF.",
    )
    methods = fit.add_subparsers(dest="method", metavar="METHOD", required=True)
    for name, method in FIT_METHODS.items():
        sub = methods.add_parser(name, parents=[quiet], help=method.help, description=method.help)
        sub.add_argument("world", type=Path, help="world file")
        sub.add_argument("demos", type=Path, help="demos file")
        _add_seed(sub)
        _add_out(sub, "result")
        method.add_arguments(sub)
        sub.set_defaults(command=_cmd_fit, fit_method=method)

    evaluate = commands.add_parser(
        "evaluate",
        parents=[quiet],
        help="evaluate a result's reward in a world",
        description="Evaluate the posterior-mean reward of a result against the world's true reward "
        f"({', '.join(FOUNDATION_METRICS)}).",
    )
    evaluate.add_argument("world", type=Path, help="world file")
    evaluate.add_argument("result", type=Path, help="result file (from psirl fit)")
    evaluate.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    evaluate.set_defaults(command=_cmd_evaluate)

    solutions = commands.add_parser(
        "solutions",
        parents=[quiet],
        help="robust solution set from a SIRL/DSIRL result (paper Algorithm 2)",
        description="Draw weights from a fitted mixture; keep those with EVD below a threshold that are "
        "farther than a minimum distance from every member kept so far.",
    )
    solutions.add_argument("world", type=Path, help="world file")
    solutions.add_argument("result", type=Path, help="SIRL or DSIRL result file")
    solutions.add_argument("--n", type=_int_at_least(1), default=5, help="members wanted (default: 5)")
    solutions.add_argument("--evd-below", type=float, required=True, help="EVD threshold (aggregate below)")
    solutions.add_argument(
        "--aggregate", choices=("mean", "sum", "l2"), default="mean", help="EVD aggregate (default: mean)"
    )
    solutions.add_argument(
        "--min-distance", type=float, required=True, help="minimum Frobenius distance between members"
    )
    solutions.add_argument("--max-draws", type=_int_at_least(1), default=10_000, help="draw budget (default: 10000)")
    _add_seed(solutions)
    _add_out(solutions, "solution set")
    solutions.set_defaults(command=_cmd_solutions)

    diagnose = commands.add_parser(
        "diagnose",
        parents=[quiet],
        help="diagnostics of a result: summary of W, warnings, plots",
        description="Print an ArviZ summary of a result's reward weights W and the diagnostics' warnings "
        "(R-hat, ESS, divergences, chains; MCEM convergence, empty/collapsed/near-singular components; "
        "optimiser convergence; non-finite values). See psirl.diagnostics.",
    )
    diagnose.add_argument("result", type=Path, help="result file (from psirl fit)")
    diagnose.add_argument(
        "--json", action="store_true", help="print one JSON object with keys method, summary, warnings"
    )
    diagnose.add_argument(
        "--plots",
        type=Path,
        default=None,
        metavar="DIR",
        help="write the method's PNGs into DIR (trace, mcem, mixture, optimization, reward)",
    )
    diagnose.add_argument(
        "--world",
        type=Path,
        default=None,
        metavar="WORLD.nc",
        help="world file: grid size and true reward for the reward heat map of --plots",
    )
    diagnose.set_defaults(command=_cmd_diagnose)

    report = commands.add_parser(
        "report",
        parents=[quiet],
        help="render a results folder's report (report.md and a self-contained report.html)",
        description="Render RESULTS_DIR/report.json (written by every experiment) as report.md and report.html "
        "(figures embedded, no external resources). A folder of experiment folders gets one combined report.",
    )
    report.add_argument("results", type=Path, metavar="RESULTS_DIR", help="an experiment's output folder")
    report.set_defaults(command=_cmd_report)

    for register in _plugin_commands():
        register(commands, [quiet])
    return parser


#: Entry-point group through which other packages add commands (``register(commands, parents)``); the
#: experiments in analysis/ add ``compare`` and ``experiment`` this way (psirl does not import analysis/).
COMMAND_GROUP = "psirl.commands"


def _plugin_commands() -> list[Callable]:
    from importlib.metadata import entry_points

    found = []
    for entry in sorted(entry_points(group=COMMAND_GROUP), key=lambda e: e.name):
        try:
            found.append(entry.load())
        except ImportError as err:  # an installed plugin that cannot load must not break the other commands
            print(f"psirl: warning: command {entry.name!r} unavailable: {_one_line(err)}", file=sys.stderr)
    return found


# -------------------------------------------------------------------------------------------- commands


def _log(args: argparse.Namespace, message: str) -> None:
    if not args.quiet and sys.stderr.isatty():
        print(message, file=sys.stderr)


def _read_layout(path: Path) -> list:
    """The object list of a layout JSON file (validated further by the objectworld builder)."""
    try:
        layout = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"layout file {path} is not valid JSON ({err})") from None
    except FileNotFoundError:
        raise FileNotFoundError(f"layout file not found: {path}") from None
    if not isinstance(layout, list):
        raise ValueError(f"layout file {path} must hold a JSON list of objects, got {type(layout).__name__}")
    for i, obj in enumerate(layout):
        if not isinstance(obj, dict | list):
            raise ValueError(
                f'layout file {path}: object {i} must be {{"x": .., "y": .., "inner": .., "outer": ..}} or '
                f"[x, y, inner, outer], got {obj!r}"
            )
    return layout


def _cmd_world(args: argparse.Namespace) -> int:
    if args.objects is not None and args.n_objects is not None:
        raise UsageError("give either --objects or --n-objects, not both")
    import jax

    from psirl.envs import objectworld, objectworld_from_objects
    from psirl.io import save_world

    options = dict(
        preset=args.preset,
        grid_size=args.grid_size,
        n_colours=args.n_colours,
        discount=args.discount,
        features=args.features,
        wind=args.wind,
    )
    if args.objects is not None:
        world = objectworld_from_objects(_read_layout(args.objects), **options)
    else:
        n_objects = 25 if args.n_objects is None else args.n_objects
        world = objectworld(jax.random.key(args.seed), n_objects=n_objects, **options)
        world.settings["seed"] = args.seed
    save_world(world, args.out)
    _log(args, f"wrote {args.out}: {args.grid_size}x{args.grid_size} objectworld, {len(world.objects)} objects")
    return 0


def _cmd_demos(args: argparse.Namespace) -> int:
    if args.temperature is not None and args.expert != "boltzmann":
        raise UsageError("--temperature applies to --expert boltzmann only")
    if args.epsilon is not None and args.expert != "noisy":
        raise UsageError("--epsilon applies to --expert noisy only")
    import jax

    from psirl.demos import expert_policy, sample_demos
    from psirl.io import load_world, save_demos

    world = load_world(args.world)
    options = {k: v for k, v in (("temperature", args.temperature), ("epsilon", args.epsilon)) if v is not None}
    policy = expert_policy(world.mdp, world.true_reward, args.expert, **options)
    demos = sample_demos(jax.random.key(args.seed), world.mdp, policy, n=args.n, length=args.length)
    attrs = {
        "seed": args.seed,
        "expert": args.expert,
        "expert_options": json.dumps(options),
        "world_file": str(args.world),
    }
    save_demos(demos, args.out, attrs=attrs)
    _log(args, f"wrote {args.out}: {args.n} demos of {args.length} steps ({args.expert} expert)")
    return 0


def _load_world_and_demos(world_path: Path, demos_path: Path):
    from psirl.io import load_demos, load_world
    from psirl.mdp import check_demos

    world = load_world(world_path)
    demos = load_demos(demos_path)
    try:
        demos = check_demos(demos, world.mdp)
    except ValueError as err:
        raise ValueError(f"demos {demos_path} do not fit world {world_path}: {err}") from None
    return world, demos


def _cmd_fit(args: argparse.Namespace) -> int:
    from psirl.io import save_result

    world, demos = _load_world_and_demos(args.world, args.demos)
    _log(args, f"fitting {args.method} to {demos.n_demos} demos ...")
    tree = args.fit_method.run(args, world, demos)
    tree.attrs.update(world_file=str(args.world), demos_file=str(args.demos))
    save_result(tree, args.out)
    _log(args, f"wrote {args.out}")
    return 0


def evaluate_result(world, tree) -> dict:
    """Metrics of a result DataTree's reward in ``world``.

    The reward evaluated is the posterior mean of ``posterior["reward"]`` over ``(chain, draw)`` (the single
    draw of a point fit). Returns the foundation keys :data:`FOUNDATION_METRICS` from
    :func:`psirl.metrics.evaluate_reward`, plus whatever the result method's ``FitMethod.evaluate`` adds.
    """
    from psirl.metrics import evaluate_reward

    posterior = tree["posterior"]
    if "reward" not in posterior.data_vars:
        raise ValueError("result has no posterior reward (variable posterior/reward)")
    if "mixture" in tree.children:  # SIRL / DSIRL: the paper's headline is the mixture mean's reward
        reward = tree["mixture"]["mean_reward"].values
    else:
        reward = posterior["reward"].mean(("chain", "draw")).values
    if reward.shape != (world.mdp.n_states,):
        raise ValueError(f"result reward has shape {reward.shape} but the world has {world.mdp.n_states} states")
    metrics = evaluate_reward(world.mdp, world.true_reward, reward)
    method = FIT_METHODS.get(tree.attrs.get("method"))
    if method is not None and method.evaluate is not None:
        metrics.update(method.evaluate(world, tree))
    return metrics


def _json_value(value):
    """Plain JSON: NumPy scalars become Python numbers, NaN and infinities become ``null``."""
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from psirl.io import load_result, load_world

    world = load_world(args.world)
    tree = load_result(args.result)
    metrics = evaluate_result(world, tree)
    if args.json:
        print(json.dumps({k: _json_value(v) for k, v in metrics.items()}, allow_nan=False))
    else:
        width = max(map(len, metrics))
        for key, value in metrics.items():
            text = f"{value:.6g}" if isinstance(value, float) else str(value)
            print(f"{key:<{width}}  {text}")
    return 0


def _cmd_solutions(args: argparse.Namespace) -> int:
    import jax
    import numpy as np
    import xarray as xr

    from psirl.io import atomic_write, load_result, load_world
    from psirl.irl.generative import solution_set
    from psirl.metrics import evd_function
    from psirl.mixture import GaussianMixture

    world = load_world(args.world)
    tree = load_result(args.result)
    if "mixture" not in tree.children:
        raise ValueError(f"{args.result} has no mixture group: solution sets need a SIRL or DSIRL result")
    m = tree["mixture"]
    mixture = GaussianMixture(*(jax.numpy.asarray(m[k].values) for k in ("weights", "means", "covariances")))
    stage = _stage_from_tree(world, tree)
    evd_of = evd_function(world.mdp, world.true_reward)
    which = {"mean": 0, "sum": 1, "l2": 2}[args.aggregate]
    result = solution_set(
        jax.random.key(args.seed),
        mixture,
        lambda w: evd_of(stage.reward(w))[which],
        size=args.n,
        evd_below=args.evd_below,
        min_distance=args.min_distance,
        max_draws=args.max_draws,
    )
    rewards = (
        np.asarray(stage.reward(jax.numpy.asarray(result.members))).T
        if len(result.members)
        else np.zeros((0, world.mdp.n_states))
    )
    ds = xr.Dataset(
        {
            "W": (("member", "weight"), result.members),
            "reward": (("member", "state"), rewards),
            "evd": (("member",), result.evds),
        },
        attrs={
            "kind": "psirl.solutions",
            "evd_aggregate": args.aggregate,
            "evd_below": args.evd_below,
            "min_distance": args.min_distance,
            "n_requested": args.n,
            "n_drawn": result.n_drawn,
            "n_below_threshold": result.n_below_threshold,
            "n_rejected_separation": result.n_rejected_separation,
            "complete": int(result.complete),
            "seed": args.seed,
            "source": str(args.result),
        },
    )
    atomic_write(args.out, lambda tmp: ds.to_netcdf(tmp, engine="h5netcdf"))
    print(
        f"{len(result.members)}/{args.n} members after {result.n_drawn} draws "
        f"({result.n_below_threshold} below EVD {args.evd_below}, {result.n_rejected_separation} too close)"
    )
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    from psirl.report import write_report

    for path in write_report(args.results):
        print(path)
    return 0


def _cmd_diagnose(args: argparse.Namespace) -> int:
    from psirl import diagnostics
    from psirl.io import load_result, load_world

    tree = load_result(args.result)
    world = load_world(args.world) if args.world is not None else None
    if args.json:
        print(json.dumps(diagnostics.diagnose(tree), allow_nan=False))
    else:
        table = diagnostics.summary(tree)
        shown = [c for c in table.columns if not c.startswith("mcse_")]
        print(f"method: {tree.attrs.get('method', 'unknown')}")
        print(table[shown].to_string(float_format=lambda v: f"{v:.4g}"))
        found = diagnostics.check(tree)
        print(f"warnings: {len(found)}" if found else "warnings: none")
        for warning in found:
            print(f"  [{warning.code}] {warning.message}")
    if args.plots is not None:
        import matplotlib

        matplotlib.use("Agg")
        from psirl.plots import write_plots

        for path in write_plots(tree, args.plots, world=world):
            _log(args, f"wrote {path}")
    return 0


# ---------------------------------------------------------------------------------------------- main


def _one_line(err: BaseException) -> str:
    text = f"missing entry {err}" if isinstance(err, KeyError) else str(err) or type(err).__name__
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    """Run the ``psirl`` command with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a usage error (2, already reported on one line)
        return 0 if exit_.code is None else int(exit_.code)
    try:
        if args.command_name not in ("world", "report"):  # commands that compute: reuse compiled code across runs
            from psirl.runtime import enable_compilation_cache

            enable_compilation_cache()
        return args.command(args)
    except UsageError as err:
        print(f"psirl: error: {err} (see '{parser.prog} {args.command_name} --help')", file=sys.stderr)
        return 2
    # ValueError covers json.JSONDecodeError, OSError covers FileNotFoundError; RuntimeError covers JAX's
    # runtime failures (e.g. out of memory)
    except (ValueError, OSError, KeyError, RuntimeError, ImportError) as err:
        print(f"psirl: error: {_one_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("psirl: interrupted", file=sys.stderr)
        return 130
