"""``python -m psirl``: the ``psirl`` command."""

import sys

from psirl.cli import main

sys.exit(main())
