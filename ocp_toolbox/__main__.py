"""``python -m ocp_toolbox``."""

import sys

from .lab.cli import main

sys.exit(main())
