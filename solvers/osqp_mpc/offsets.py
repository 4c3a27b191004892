"""What ``osqp-mpc`` keeps per set-up QP (one per phase offset): :class:`QPOffset`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .backends import QPBackend
from .condense import CondensedQP

__all__ = ["QPOffset"]


@dataclass
class QPOffset:
    """Everything prepared for one QP: the condensed QP, its set-up solver(s) (hard, soft) and the work buffers."""

    qp: CondensedQP
    hard: QPBackend
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    shift: np.ndarray
    soft: QPBackend | None = None
    soft_q: np.ndarray | None = None
    soft_l: np.ndarray | None = None
    soft_u: np.ndarray | None = None
    stats: dict[str, Any] = field(default_factory=dict)
    loaded: Any = None  # the SQP linearisation whose matrices the adapter holds
