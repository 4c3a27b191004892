"""Simple controllers that need no solver: the open-loop nominal and friends."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import InvalidInputError
from ..model.problem import OCP
from .solver import Controller
from .status import Status

__all__ = ["ConstantController"]


class ConstantController(Controller):
    """Always the same control (default zero: for the LIPM, the CoP at the foot's centre, the open-loop nominal).

    Parameters
    ----------
    ocp : OCP
    u : array_like, shape (nu,), optional
        The control; zeros if omitted.
    """

    name = "constant"

    def __init__(self, ocp: OCP, u: Any = None) -> None:
        self.ocp = ocp
        value = np.zeros(ocp.nu) if u is None else np.asarray(u, dtype=float)
        if value.shape != (ocp.nu,) or not np.isfinite(value).all():
            raise InvalidInputError(f"u must be a finite vector of shape ({ocp.nu},); got {value!r}.")
        self.u = value

    def __call__(self, x: Any, k: int) -> np.ndarray:
        xs = np.asarray(x, dtype=float)
        rows = 1 if xs.ndim == 1 else xs.shape[0]
        self.last_status = (Status.SOLVED,) * rows
        return self.u.copy() if xs.ndim == 1 else np.tile(self.u, (rows, 1))
