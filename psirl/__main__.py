"""``python -m psirl``: the ``psirl`` command."""

import sys

from psirl.cli import run

sys.exit(run())
