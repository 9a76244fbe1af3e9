"""The ``psirl`` argument parser: every command, its options and its handler."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from psirl import __version__
from psirl.choices import EXPERTS, INTENT_KINDS, OBJECTWORLD_FEATURES, OBJECTWORLD_PRESETS
from psirl.cli.commands import (
    FOUNDATION_METRICS,
    cmd_demos,
    cmd_diagnose,
    cmd_evaluate,
    cmd_fit,
    cmd_report,
    cmd_solutions,
    cmd_world,
)
from psirl.cli.decide import add_bound_parser, add_policy_parser, add_query_parser
from psirl.cli.evaluation import add_compare_fits_parser, add_split_parser
from psirl.cli.methods import FIT_METHODS
from psirl.cli.options import Parser, add_out, add_seed, int_at_least, intent_weights, one_line
from psirl.cli.user_worlds import add_world_gym_arguments

__all__ = ["COMMAND_GROUP", "build_parser"]

MEMORY_BUDGET_HELP = (
    "memory the first stage's sample blocks and EVD's reward blocks may use, e.g. 4GiB "
    "(default: half the available memory, at most 2 GiB); it sets block sizes, not results"
)


def _memory_budget(text: str) -> int:
    from psirl.memory import parse_bytes

    try:
        return parse_bytes(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def build_parser() -> argparse.ArgumentParser:
    """The ``psirl`` argument parser: every command, its options and its handler (plugins included)."""
    # --quiet is accepted before or after the command; SUPPRESS keeps a subcommand from resetting it
    quiet = Parser(add_help=False)
    quiet.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress messages")
    quiet.add_argument(
        "--memory-budget", type=_memory_budget, default=argparse.SUPPRESS, metavar="SIZE", help=MEMORY_BUDGET_HELP
    )

    parser = Parser(
        prog="psirl",
        description="Stochastic inverse reinforcement learning on tabular MDPs.",
        epilog="Run 'psirl COMMAND --help' for a command's options.",
    )
    parser.add_argument("-q", "--quiet", action="store_true", default=False, help="no progress messages")
    parser.add_argument("--memory-budget", type=_memory_budget, default=None, metavar="SIZE", help=MEMORY_BUDGET_HELP)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = parser.add_subparsers(dest="command_name", metavar="COMMAND", required=True)

    world = commands.add_parser(
        "world",
        parents=[quiet],
        help="build an objectworld (or a gymnasium environment's world) and save it",
        description="Build an objectworld (random, or from an explicit object layout), or with --gym the world of "
        "a gymnasium environment with a tabular model, and save it.",
    )
    # choice tables come from psirl.choices, the JAX-free module the library reads them from too
    world.add_argument(
        "--preset", choices=tuple(OBJECTWORLD_PRESETS), default="sirl", help="objectworld preset (default: sirl)"
    )
    world.add_argument("--grid-size", type=int_at_least(2), default=10, help="grid side N (default: 10)")
    world.add_argument(
        "--n-objects",
        type=int_at_least(0),
        default=None,
        help="number of random objects, preset sirl (default: 25; not with --objects)",
    )
    world.add_argument("--n-colours", type=int_at_least(2), default=2, help="number of colours (default: 2)")
    world.add_argument(
        "--features", choices=OBJECTWORLD_FEATURES, default="continuous", help="feature kind (default: continuous)"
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
    world.add_argument(
        "--intents",
        type=int_at_least(1),
        default=1,
        metavar="K",
        help="true rewards (intents) of the world, one per expert: intent 0 is the preset's rule (default: 1; "
        "psirl.intents)",
    )
    world.add_argument(
        "--intent-kind",
        choices=INTENT_KINDS,
        default="rule",
        help="rule: objectworld's rule with the colour roles permuted or re-weighted; linear: K linear rewards in "
        "the features (default: rule)",
    )
    add_world_gym_arguments(world)
    add_seed(world)
    add_out(world, "world")
    world.set_defaults(command=cmd_world)

    demos = commands.add_parser(
        "demos",
        parents=[quiet],
        help="sample expert demonstrations in a world (or read recorded episodes)",
        description="Sample expert demonstrations from a policy over the world's true reward, or with "
        "--from-episodes read recorded episodes (validated against the world).",
    )
    demos.add_argument("world", type=Path, help="world file")
    demos.add_argument("--n", type=int_at_least(1), default=20, help="number of demos (default: 20)")
    demos.add_argument("--length", type=int_at_least(1), default=5, help="steps per demo (default: 5)")
    demos.add_argument("--expert", choices=EXPERTS, default="optimal", help="expert policy (default: optimal)")
    demos.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="Boltzmann temperature (--expert boltzmann; default: 1.0)",
    )
    demos.add_argument(
        "--epsilon", type=float, default=None, help="random-action probability (--expert noisy; default: 0.1)"
    )
    demos.add_argument(
        "--from-episodes",
        type=Path,
        default=None,
        metavar="FILE",
        help="recorded episodes instead of sampling: JSON list of [states, actions] (or {states, actions}) "
        "episodes of any lengths, or NPZ (psirl.demos.load_episodes); --n/--length/--expert are not used",
    )
    demos.add_argument(
        "--from-minari",
        default=None,
        metavar="DATASET_ID",
        help="a local Minari dataset (Discrete spaces; MINARI_DATASETS_PATH; never downloaded) instead of "
        "sampling (psirl.demos.from_minari; needs psirl[minari])",
    )
    demos.add_argument(
        "--intent-weights",
        type=intent_weights,
        default=None,
        metavar="P[,P...]",
        help="probability of each intent of a world with several (summing to 1): each demo's intent is drawn, then "
        "the demo from that intent's expert (default: uniform over the world's intents)",
    )
    add_seed(demos)
    add_out(demos, "demos")
    demos.set_defaults(command=cmd_demos)

    fit = commands.add_parser(
        "fit",
        parents=[quiet],
        help="fit a reward to demos",
        description="Fit a reward to demonstrations and save the result (a DataTree) as netCDF.",
    )
    methods = fit.add_subparsers(dest="method", metavar="METHOD", required=True)
    for name, method in FIT_METHODS.items():
        # a method's options come from its settings dataclass (a heavy import): added only when it is chosen
        sub = methods.add_parser(
            name, parents=[quiet], help=method.help, description=method.help, populate=method.add_arguments
        )
        sub.add_argument("world", type=Path, help="world file")
        sub.add_argument("demos", type=Path, help="demos file")
        add_seed(sub)
        add_out(sub, "result")
        sub.add_argument(
            "--keep-nonfinite",
            action="store_true",
            help="write the result even if its parameters are NaN or infinite (default: refuse, write nothing)",
        )
        sub.set_defaults(command=cmd_fit, fit_method=method)

    evaluate = commands.add_parser(
        "evaluate",
        parents=[quiet],
        help="evaluate a result's reward in a world",
        description="Evaluate the posterior-mean reward of a result against the world's true reward "
        f"({', '.join(FOUNDATION_METRICS)}).",
    )
    evaluate.add_argument("world", type=Path, help="world file")
    evaluate.add_argument("result", type=Path, help="result file (from psirl fit)")
    evaluate.add_argument(
        "--demos",
        type=Path,
        default=None,
        metavar="HELDOUT.nc",
        help="held-out demos: add held-out log predictive density per step, action agreement and visitation "
        "distance (psirl.heldout; no true reward needed)",
    )
    evaluate.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    evaluate.set_defaults(command=cmd_evaluate)

    solutions = commands.add_parser(
        "solutions",
        parents=[quiet],
        help="robust solution set from a SIRL/DSIRL result (paper Algorithm 2)",
        description="Draw weights from a fitted mixture; keep those with EVD below a threshold that are "
        "farther than a minimum distance from every member kept so far.",
    )
    solutions.add_argument("world", type=Path, help="world file")
    solutions.add_argument("result", type=Path, help="SIRL or DSIRL result file")
    solutions.add_argument("--n", type=int_at_least(1), default=5, help="members wanted (default: 5)")
    solutions.add_argument("--evd-below", type=float, required=True, help="EVD threshold (aggregate below)")
    solutions.add_argument(
        "--aggregate", choices=("mean", "sum", "l2"), default="mean", help="EVD aggregate (default: mean)"
    )
    solutions.add_argument(
        "--min-distance", type=float, required=True, help="minimum Frobenius distance between members"
    )
    solutions.add_argument("--max-draws", type=int_at_least(1), default=10_000, help="draw budget (default: 10000)")
    add_seed(solutions)
    add_out(solutions, "solution set")
    solutions.set_defaults(command=cmd_solutions)

    diagnose = commands.add_parser(
        "diagnose",
        parents=[quiet],
        help="diagnostics of a result: summary of W, warnings, plots",
        description="Print an ArviZ summary of a result's reward weights W and the diagnostics' warnings "
        "(R-hat, ESS, divergences, chains; MCEM convergence, empty/collapsed/near-singular components; "
        "optimiser convergence; non-finite values). See psirl.checks and psirl.diagnostics.",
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
    diagnose.set_defaults(command=cmd_diagnose)

    report = commands.add_parser(
        "report",
        parents=[quiet],
        help="render a results folder's report (report.md and a self-contained report.html)",
        description="Render RESULTS_DIR/report.json (written by every experiment) as report.md and report.html "
        "(figures embedded, no external resources). A folder of experiment folders gets one combined report.",
    )
    report.add_argument("results", type=Path, metavar="RESULTS_DIR", help="an experiment's output folder")
    report.set_defaults(command=cmd_report)

    add_split_parser(commands, [quiet])
    add_compare_fits_parser(commands, [quiet])
    add_bound_parser(commands, [quiet])
    add_query_parser(commands, [quiet])
    add_policy_parser(commands, [quiet])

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
            print(f"psirl: warning: command {entry.name!r} unavailable: {one_line(err)}", file=sys.stderr)
    return found
