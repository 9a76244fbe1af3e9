"""The command line shared by every experiment driver (``python -m psirl.analysis.NAME`` and ``psirl experiment``).

Each driver supplies its ``QUICK`` and ``FULL`` configs (frozen dataclasses with ``seed`` and ``n_trials``,
and ``methods`` where the user may choose them) and its ``run(config, out, *, executor, progress)``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from psirl.analysis.executor import add_executor_arguments, executor_from_args
from psirl.choices import GRADIENT_SCALES


def add_arguments(
    parser: argparse.ArgumentParser, *, out: str, full_help: str, methods=None, quiet: bool = True
) -> None:
    """``--full``, ``--trials``, ``--seed``, ``--methods`` (when ``methods`` lists the choices),
    ``--gradient-scale``, ``--out``, ``--quiet`` (unless the caller has it: ``quiet=False``) and the executor
    options."""
    parser.add_argument("--full", action="store_true", help=full_help)
    parser.add_argument("--trials", type=int, default=None, help="number of trials (random worlds)")
    parser.add_argument("--seed", type=int, default=0, help="base seed; every trial's seed derives from it")
    if methods is not None:
        parser.add_argument("--methods", default=None, help=f"comma-separated subset of {','.join(methods)}")
    parser.add_argument(
        "--gradient-scale",
        choices=GRADIENT_SCALES,
        default=None,
        help="likelihood scale every gradient-based method ascends: the average per-demonstration (1/|O|) log g "
        "(mean, default) or the sum log g (sum); see docs/design.md",
    )
    parser.add_argument("--out", type=Path, default=Path(out), help=f"output folder (default: {out})")
    if quiet:
        parser.add_argument("--quiet", action="store_true", help="no progress lines")
    add_executor_arguments(parser)


def split_list(text: str) -> tuple[str, ...]:
    return tuple(item.strip() for item in text.split(",") if item.strip())


def config_from_args(args, *, quick, full):
    """``full`` with ``--full``, else ``quick``, with ``--seed``, ``--trials``, ``--methods`` and
    ``--gradient-scale`` (into the config's ``budget``) applied."""
    base = full if args.full else quick
    changes: dict = {"seed": args.seed}
    if args.trials is not None:
        if args.trials < 1:
            raise ValueError("--trials must be >= 1")
        changes["n_trials"] = args.trials
    if getattr(args, "methods", None):
        changes["methods"] = split_list(args.methods)
    if getattr(args, "gradient_scale", None) is not None:
        changes["budget"] = dataclasses.replace(base.budget, gradient_scale=args.gradient_scale)
    return dataclasses.replace(base, **changes)


def main_from_args(args, run, config) -> int:
    """Run ``config`` into ``args.out`` (progress on a terminal unless ``--quiet``) and print the report."""
    from psirl.runtime import enable_compilation_cache

    enable_compilation_cache()
    progress = not getattr(args, "quiet", False) and sys.stderr.isatty()
    run(config, args.out, executor=executor_from_args(args), progress=progress)
    print((args.out / "report.md").read_text())
    print(f"results written to {args.out}/ (report.html, report.md, summary.json, figures/)")
    return 0


def main(doc: str, add_arguments, main_from_args, argv=None) -> int:
    """``python -m psirl.analysis.NAME``: parse ``argv`` with the driver's options and run it."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    add_arguments(parser)
    return main_from_args(parser.parse_args(argv))
