"""The main job: the recovery experiment (paper Fig. 1) for all five methods, quick by default.

``psirl compare`` (or ``python -m psirl.analysis.compare``) runs :data:`psirl.analysis.recovery.QUICK`
(2 random worlds of
the paper's setting; BIRL with a reduced MCMC budget) and writes ``results/compare/`` with ``report.html``,
``report.md``, ``summary.json``, every fit as netCDF and the figures; ``--full`` runs the paper's scale
(:data:`psirl.analysis.recovery.FULL`: 10 worlds). See :mod:`psirl.analysis.recovery` for what is computed.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from psirl.analysis import driver, recovery

#: Where the main job writes by default.
DEFAULT_OUT = Path("results/compare")


def add_arguments(parser: argparse.ArgumentParser, *, quiet: bool = True) -> None:
    recovery.add_arguments(parser, quiet=quiet)
    parser.set_defaults(out=DEFAULT_OUT)


def main_from_args(args) -> int:
    return recovery.main_from_args(args)


def main(argv=None) -> int:
    return driver.main(__doc__, add_arguments, main_from_args, argv)


if __name__ == "__main__":
    raise SystemExit(main())
