"""The main job: the recovery experiment (paper Fig. 1) for all five methods, quick by default.

``psirl compare`` (or ``python -m psirl.analysis.compare``) runs :data:`psirl.analysis.recovery.QUICK`
(2 random worlds of
the paper's setting; BIRL with a reduced MCMC budget) and writes ``results/compare/`` with ``report.html``,
``report.md``, ``summary.json``, every fit as netCDF and the figures; ``--full`` runs the paper's scale
(:data:`psirl.analysis.recovery.FULL`: 10 worlds). See :mod:`psirl.analysis.recovery` for what is computed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from psirl.analysis import recovery

#: Where the main job writes by default.
DEFAULT_OUT = Path("results/compare")

#: The command line: ``psirl compare`` and ``python -m psirl.analysis.compare`` (the recovery experiment's
#: options, writing to :data:`DEFAULT_OUT`).
COMMAND = dataclasses.replace(recovery.COMMAND, doc=__doc__, out=str(DEFAULT_OUT))


if __name__ == "__main__":
    raise SystemExit(COMMAND.main())
