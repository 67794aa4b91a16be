"""``python -m teleop_rt`` runs the CLI."""

import sys

from teleop_rt.cli import main

sys.exit(main())
