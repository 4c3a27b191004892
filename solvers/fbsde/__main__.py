"""``python -m solvers.fbsde ...``: the FBSDE training command (same as ``ocp-toolbox train fbsde``)."""

import sys

from .cli import train_cli

sys.exit(train_cli(prog="python -m solvers.fbsde"))
