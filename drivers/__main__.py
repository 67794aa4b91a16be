"""``python -m drivers <driver> ...``: run a driver process without the runtime."""

import sys

from drivers.cli import main

sys.exit(main())
