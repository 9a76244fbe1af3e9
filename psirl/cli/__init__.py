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
    psirl experiment robustness [--full]    # recovery, robustness, hyperparameter, transfer, gym

Your own environment (:mod:`psirl.cli.user_worlds`, :mod:`psirl.cli.evaluation`)::

    psirl world --gym FrozenLake-v1 --gym-kwargs '{"map_name": "8x8", "is_slippery": true}' --out world.nc
    psirl demos world.nc --from-episodes episodes.json --out demos.nc
    psirl split demos.nc --test-fraction 0.25 --seed 0 --out-train train.nc --out-test test.nc
    psirl fit sirl world.nc train.nc --components 1,2,3 --select heldout --out sirl.nc
    psirl evaluate world.nc sirl.nc --demos test.nc
    psirl compare-fits maxent.nc sirl.nc birl.nc --demos test.nc

Every command that draws takes ``--seed`` (default 0) and builds ``jax.random.key(seed)``; the seed is
recorded in the files it writes. Errors are one line on stderr, ``psirl: error: ...``, with exit status 2
for usage errors and 1 for everything else (missing or invalid files, settings rejected by the library).
Progress messages go to stderr only when it is a terminal and ``--quiet`` is not given.

Extending
---------
- A fit method is one entry of :data:`FIT_METHODS`: ``name -> FitMethod(help, add_arguments, run)``.
  ``add_arguments(parser)`` adds the method's own options to ``psirl fit NAME`` (the positional world and
  demos files, ``--seed`` and ``--out`` are added for every method); ``run(args, world, demos)`` returns the
  result ``xarray.DataTree`` (:mod:`psirl.results` layout), which the command saves to ``--out``.
- Other packages add commands through the entry-point group :data:`COMMAND_GROUP` (``psirl.commands``):
  each entry is ``register(commands, parents)``; that is how analysis/ adds ``compare`` and ``experiment``
  without psirl importing it.
- ``FitMethod.evaluate(world, tree) -> dict``, optional, adds method-specific metrics to what
  :func:`evaluate_result` reports for results whose ``method`` attribute is that name.

Heavy modules (JAX and everything that imports it) are imported inside the commands so that ``psirl --help``
stays fast.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path

from psirl.cli.commands import FOUNDATION_METRICS, evaluate_result
from psirl.cli.methods import FIT_METHODS, FitMethod
from psirl.cli.options import UsageError, one_line
from psirl.cli.parser import COMMAND_GROUP, build_parser

__all__ = [
    "run",
    "COMMAND_GROUP",
    "FIT_METHODS",
    "FOUNDATION_METRICS",
    "FitMethod",
    "UsageError",
    "build_parser",
    "check_paths",
    "evaluate_result",
    "main",
]


#: Parsed options that name what a command writes, besides ``--out`` and every ``--out-*`` option (such as
#: split's ``--out-train`` / ``--out-test``). Every other path-valued option (``type=Path``: WORLD, DEMOS,
#: RESULT, ``--objects``, ``--world``, ...) is an input, and a ``--checkpoint`` is both: :func:`check_paths`
#: refuses an output that is an input, or two outputs that are one file, before anything is read or written.
OUTPUT_OPTIONS = ("plots", "checkpoint")


def _is_output(dest: str) -> bool:
    return dest == "out" or dest.startswith("out_") or dest in OUTPUT_OPTIONS


def _path_label(dest: str) -> str:
    """``WORLD`` for a positional argument, ``--objects`` for an option (argparse's own spelling)."""
    return dest.upper() if dest in POSITIONAL_PATHS else f"--{dest.replace('_', '-')}"


#: Path arguments given by position (labelled in capitals in messages).
POSITIONAL_PATHS = ("world", "demos", "result", "results", "fits")


def check_paths(args) -> None:
    """Raise ``ValueError`` if an output path of the parsed command is one of its input paths (the same file
    once resolved, through symbolic links or hard links: :func:`psirl.paths.same_file`)."""
    from psirl.paths import check_outputs

    outputs, inputs = {}, {}
    for dest, value in vars(args).items():
        values = value if isinstance(value, list | tuple) else [value]
        paths = [v for v in values if isinstance(v, Path)]
        for i, path in enumerate(paths):
            label = _path_label(dest) + (f"[{i}]" if len(paths) > 1 else "")
            if _is_output(dest):
                outputs[label] = path
            if not _is_output(dest) or dest == "checkpoint":
                inputs[label] = path
    check_outputs(outputs, inputs)


def main(argv: list[str] | None = None) -> int:
    """Run the ``psirl`` command with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # --help (0) or a usage error (2, already reported on one line)
        return 0 if exit_.code is None else int(exit_.code)
    try:
        check_paths(args)
    except ValueError as err:
        print(f"psirl: error: {one_line(err)}", file=sys.stderr)
        return 2
    if getattr(args, "memory_budget", None) is not None:  # read by psirl.memory.default_budget
        from psirl.memory import BUDGET_ENV

        os.environ[BUDGET_ENV] = str(args.memory_budget)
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
        print(f"psirl: error: {one_line(err)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("psirl: interrupted", file=sys.stderr)
        return 130


def _exit_quietly_on_interrupt() -> None:
    """From now on a Ctrl-C exits 130 at once, without a traceback: the command has finished and everything it
    wrote is complete (files are written atomically, results folders swapped in whole), so only the
    interpreter's shutdown (JAX's atexit hooks) is left to interrupt."""

    def handler(signum, frame):
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(130)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)


def run(argv: list[str] | None = None) -> int:
    """The ``psirl`` console script: :func:`main`, then a Ctrl-C during shutdown exits 130 quietly (a signal
    handler for the rest of the process, which is why tests call :func:`main` instead)."""
    status = main(argv)
    _exit_quietly_on_interrupt()
    return status
