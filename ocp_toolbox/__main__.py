"""``python -m ocp_toolbox``."""

import sys

from .cli import main

sys.exit(main())
