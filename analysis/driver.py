"""The command line shared by every experiment driver (``python -m psirl.analysis.NAME`` and ``psirl experiment NAME``).

Each driver supplies its ``QUICK`` and ``FULL`` configs (frozen dataclasses with ``seed`` and ``n_trials``,
and ``methods`` where the user may choose them) and its ``run(config, out, *, executor, progress)``, and
declares its command line as an :class:`ExperimentCommand`.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
    parser.add_argument(
        "--resume",
        action="store_true",
        help="carry on an interrupted run of the same output folder: reuse its finished tasks (same config only)",
    )
    if quiet:
        parser.add_argument("--quiet", action="store_true", help="no progress lines")
    add_executor_arguments(parser)


def split_commas(text: str) -> tuple[str, ...]:
    """The non-empty items of comma-separated ``text``, stripped."""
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
        changes["methods"] = split_commas(args.methods)
    if getattr(args, "gradient_scale", None) is not None:
        changes["budget"] = dataclasses.replace(base.budget, gradient_scale=args.gradient_scale)
    return dataclasses.replace(base, **changes)


def run_and_print_report(args, run, config) -> int:
    """Run ``config`` into ``args.out`` (progress on a terminal unless ``--quiet``) and print the report."""
    from psirl.runtime import enable_compilation_cache

    enable_compilation_cache()
    progress = not getattr(args, "quiet", False) and sys.stderr.isatty()
    run(config, args.out, executor=executor_from_args(args), progress=progress, resume=args.resume)
    print((args.out / "report.md").read_text())
    print(f"results written to {args.out}/ (report.html, report.md, summary.json, figures/)")
    return 0


def progress_printer(enabled: bool, prefix: str):
    """A ``print``-like function writing ``[prefix] ...`` lines to stderr, or doing nothing."""

    def say(message: str) -> None:
        if enabled:
            print(f"[{prefix}] {message}", file=sys.stderr, flush=True)

    return say


def task_meter(say, store, *, total: int):
    """An executor's ``on_done``: after each finished unit of work, ``say`` how many of the run's ``total``
    tasks have finished (resumed ones included), the time elapsed and an estimate of the time left (from this
    run's pace)."""
    t0, start = time.perf_counter(), store.finished()

    def on_done(_index, _result) -> None:
        done = store.finished()
        elapsed = time.perf_counter() - t0
        line = f"tasks {done}/{total} done, {_duration(elapsed)} elapsed"
        if done > start and done < total:
            line += f", about {_duration(elapsed / (done - start) * (total - done))} left"
        say(line)

    return on_done


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    minutes, seconds = divmod(seconds, 60)
    return f"{minutes}m{seconds:02d}s" if minutes < 60 else f"{minutes // 60}h{minutes % 60:02d}m"


@dataclasses.dataclass(frozen=True)
class ExperimentCommand:
    """An experiment's command line, for ``python -m psirl.analysis.NAME`` and ``psirl experiment NAME``.

    ``doc`` is the experiment's module docstring (its first line describes the command); ``run`` its
    ``run(config, out, *, executor, progress)``; ``quick`` and ``full`` the configs run without and with
    ``--full``; ``out`` the default output folder; ``full_help`` what ``--full`` runs; ``methods`` the choices
    of ``--methods`` (``None``: no such option). An experiment with options of its own adds them with
    ``extra_arguments(parser)`` and applies them with ``apply_extra_arguments(args, config) -> config``.
    """

    doc: str
    run: Callable
    quick: Any
    full: Any
    out: str
    full_help: str
    methods: tuple[str, ...] | None = None
    extra_arguments: Callable[[argparse.ArgumentParser], None] | None = None
    apply_extra_arguments: Callable[[Any, Any], Any] | None = None

    @property
    def summary(self) -> str:
        """The first line of :attr:`doc`: the command's one-line description."""
        return self.doc.splitlines()[0]

    def add_arguments(self, parser: argparse.ArgumentParser, *, quiet: bool = True) -> None:
        """This experiment's options (``quiet=False``: the caller already has ``--quiet``)."""
        add_arguments(parser, out=self.out, full_help=self.full_help, methods=self.methods, quiet=quiet)
        if self.extra_arguments is not None:
            self.extra_arguments(parser)

    def config_from_args(self, args):
        """The config the parsed options ask for (:func:`config_from_args`, then the experiment's own)."""
        config = config_from_args(args, quick=self.quick, full=self.full)
        if self.apply_extra_arguments is not None:
            config = self.apply_extra_arguments(args, config)
        return config

    def main_from_args(self, args) -> int:
        """Run the config of the parsed options and print the report."""
        return run_and_print_report(args, self.run, self.config_from_args(args))

    def main(self, argv=None) -> int:
        """``python -m psirl.analysis.NAME``: parse ``argv`` with this experiment's options and run it."""
        parser = argparse.ArgumentParser(description=self.summary)
        self.add_arguments(parser)
        return self.main_from_args(parser.parse_args(argv))
