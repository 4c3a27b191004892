"""Problem factories for the sweep tests, found as ``sweep_cells:NAME`` (the workers have this folder on their path).

Not a test module: pytest collects only ``test_*.py``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import ocp_toolbox as ot


def slow_wall(delay: float = 0.0, marker: str = "", **keywords: Any) -> ot.OCP:
    """The point mass against a wall, built after ``delay`` seconds; each start leaves a file in the folder ``marker``.

    The file is named ``<pid>-<nanoseconds>``, so a test sees which worker process is in the middle of a cell.
    """
    if marker:
        Path(marker).mkdir(parents=True, exist_ok=True)
        (Path(marker) / f"{os.getpid()}-{time.time_ns()}").write_text("")
    time.sleep(delay)
    return ot.make_problem("point-mass-wall", **keywords)
