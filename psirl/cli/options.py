"""Shared pieces of the ``psirl`` command line: the parser class, option types and the one-line error text."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "UsageError",
    "Parser",
    "int_at_least",
    "hidden_sizes",
    "intent_weights",
    "add_seed",
    "add_out",
    "log_progress",
    "one_line",
    "check_world_fits_result",
]


class UsageError(Exception):
    """A bad combination of command-line options found after parsing (exit status 2)."""


class _LazySubParsers(argparse._SubParsersAction):
    """Sub-commands whose options are added only when the sub-command is chosen.

    ``add_parser(name, populate=fn, ...)`` registers ``fn(subparser)``, called just before ``name``'s own
    arguments are parsed. Listing the sub-commands (``psirl --help``) therefore imports nothing that only a
    sub-command's options need (JAX, the experiment modules).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._populate: dict[str, Callable[[argparse.ArgumentParser], None]] = {}

    def add_parser(self, name, *, populate=None, **kwargs):
        parser = super().add_parser(name, **kwargs)
        if populate is not None:
            self._populate[name] = populate
        return parser

    def __call__(self, parser, namespace, values, option_string=None):
        populate = self._populate.pop(values[0], None)
        if populate is not None:
            populate(self._name_parser_map[values[0]])
        super().__call__(parser, namespace, values, option_string)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit status 2) and whose sub-commands may
    add their options lazily (:class:`_LazySubParsers`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register("action", "parsers", _LazySubParsers)

    def error(self, message):
        self.exit(2, f"psirl: error: {message} (see '{self.prog} --help')\n")


def int_at_least(lowest: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ``>= lowest``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lowest}, got {value}")
        return value

    return parse


def hidden_sizes(text: str) -> tuple[int, ...]:
    """``"32,32"`` -> ``(32, 32)``: comma-separated positive layer widths."""
    try:
        sizes = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 32,32, got {text!r}") from None
    if min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"layer widths must be integers >= 1, got {text!r}")
    return sizes


def intent_weights(text: str) -> tuple[float, ...]:
    """``"0.5,0.5"`` -> ``(0.5, 0.5)``: comma-separated non-negative numbers (their sum is checked against the
    world's intents by :func:`psirl.intents.check_intent_weights`)."""
    try:
        weights = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers such as 0.5,0.5, got {text!r}") from None
    if not all(w >= 0 and w != float("inf") for w in weights):
        raise argparse.ArgumentTypeError(f"intent weights must be finite and non-negative, got {text!r}")
    return weights


def add_seed(parser: argparse.ArgumentParser) -> None:
    """The ``--seed`` option (default 0)."""
    parser.add_argument(
        "--seed",
        type=int_at_least(0),
        default=0,
        help="random seed: all randomness comes from jax.random.key(SEED) (default: 0)",
    )


def add_out(parser: argparse.ArgumentParser, what: str) -> None:
    """The required ``--out FILE`` option; ``what`` names the file in the help."""
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help=f"{what} file to write (.nc)")


def log_progress(args: argparse.Namespace, message: str) -> None:
    """Print a progress message to stderr when it is a terminal and ``--quiet`` was not given."""
    if not args.quiet and sys.stderr.isatty():
        print(message, file=sys.stderr)


def note_termination(demos, world, path) -> None:
    """Print :func:`psirl.episodes.termination_note`'s one-line note (demos that do not record which episodes
    terminated, on a world with terminal states) to stderr, naming the demos file."""
    import sys

    from psirl.episodes import termination_note

    note = termination_note(demos, world)
    if note is not None:
        print(f"{path}: {note}", file=sys.stderr)


def one_line(err: BaseException) -> str:
    """An exception as one line of text (``KeyError`` says which entry is missing)."""
    text = f"missing entry {err}" if isinstance(err, KeyError) else str(err) or type(err).__name__
    return " ".join(text.split())


def check_world_fits_result(world, tree, world_path, result_path) -> None:
    """Refuse a world whose state count differs from the result's rewards (the result was fitted elsewhere)."""
    for node in tree.subtree:
        n = node.dataset.sizes.get("state")
        if n is not None and n != world.mdp.n_states:
            raise ValueError(
                f"world {world_path} has {world.mdp.n_states} states but result {result_path} has rewards over {n} "
                "states: it was fitted on another world"
            )
