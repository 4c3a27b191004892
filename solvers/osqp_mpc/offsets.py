"""What ``osqp-mpc`` keeps per set-up QP (one per phase offset): :class:`QPOffset`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .condense import CondensedQP
from .qp_base import QPBackend

__all__ = ["MinimiserForm", "QPOffset"]


class MinimiserForm:
    """A QP posed about its unconstrained minimiser ``z_c(x0) = Zx x0 + z0``: ``z = z_c + d``.

    In ``d`` the linear term is zero whatever ``x0``; only the bounds move (``lb - z_c``,
    ``ub - z_c``, and the rows' ``l - C z_c``, ``u - C z_c``), which is what an adapter with
    :attr:`~.qp_base.QPBackend.bounds_form` updates cheaply. All of ``[z_c; lower; upper]`` is
    one affine map of ``x0``, applied by one product (the hot path pays per NumPy call, not per
    multiply-add).

    Parameters
    ----------
    Zx, z0 : ndarray
        The minimiser's map, ``(n, nx)`` and ``(n,)``.
    lb, ub : ndarray, shape (n,)
        The box of ``z`` (infinite entries allowed).
    C, Lx, l0, u0 : ndarray
        The rows ``l0 - Lx x0 <= C z <= u0 - Lx x0``.
    """

    def __init__(
        self,
        Zx: np.ndarray,
        z0: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
        C: np.ndarray,
        Lx: np.ndarray,
        l0: np.ndarray,
        u0: np.ndarray,
    ) -> None:
        n, nx = Zx.shape
        CZx, Cz0 = C @ Zx, C @ z0
        # Rows of [z_c; lower; upper] as [linear part, constant]; an infinite bound stays in the constant
        # column (its linear part is zero), so the product keeps it infinite.
        linear = np.vstack([Zx, -Zx, -(Lx + CZx), -Zx, -(Lx + CZx)])
        constant = np.concatenate([z0, lb - z0, l0 - Cz0, ub - z0, u0 - Cz0])
        infinite = ~np.isfinite(constant)
        linear[infinite] = 0.0
        self.map = np.ascontiguousarray(np.hstack([linear, constant[:, None]]))
        self.augmented = np.ones(nx + 1)  # [x0; 1]
        self.out = np.empty(self.map.shape[0])
        m = C.shape[0]
        self.n, self.nx = n, nx
        self.zc = self.out[:n]
        self.lower = self.out[n : 2 * n + m]
        self.upper = self.out[2 * n + m :]

    def place(self, x0: np.ndarray) -> None:
        """``z_c`` and the bounds of ``d`` for start ``x0`` into :attr:`zc`, :attr:`lower`, :attr:`upper`."""
        self.augmented[: self.nx] = x0
        self.map.dot(self.augmented, out=self.out)  # the same numbers as np.matmul, in 60% of its time here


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
    minimiser: MinimiserForm | None = None  # set where the adapter solves in the minimiser's coordinates
    soft_stale: bool = False  # the soft adapter holds the matrices of an earlier QP (SQP: new ones per iteration)
