"""What every peer adapter shares: the controller wrapper, the horizon signals, the IPOPT statuses.

A peer is wrapped as an :class:`ocp_toolbox.Controller` (:class:`PeerController`), so it runs
through :func:`ocp_toolbox.simulate` and :func:`ocp_toolbox.evaluate` like the toolbox's own
backends: the same starts, the same noise draws, the same control clipping, the same metrics.

The adapters take every number from the OCP object (its discrete step, stage and terminal cost
functions, control box, parameter table, horizon rule), never from a second copy of the problem.
:func:`horizon_signals` turns the toolbox's horizon rule (:class:`ocp_toolbox.HorizonLayout`) at a
global sample ``k`` into per-step signals a peer can take as time-varying parameters: the parameter
row of each step, whether a phase ends after it (terminal cost charged on the state reached) and
whether the reset follows, plus the horizon's final terminal cost. That is how the LIPM's footstep
inside the horizon reaches a peer that has no notion of phases.
"""

from __future__ import annotations

import abc
import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

import ocp_toolbox as ot
from solvers.ipopt_ms.status import ipopt_status as _ipopt_status

__all__ = [
    "has_affine_terms",
    "PeerController",
    "HorizonSignals",
    "horizon_signals",
    "symbolic_horizon",
    "ipopt_status",
    "quiet_stdout",
    "check_peer_problem",
]


def ipopt_status(stats: dict[str, Any] | None) -> ot.Status:
    """The toolbox status of a CasADi ``nlpsol`` call from its ``stats()`` (unknown or missing: ``NOT_SOLVED``).

    The table is ``ipopt-ms``'s (``solvers/ipopt_ms/status.py``): one mapping of IPOPT's outcomes for
    the toolbox's backend and for the peers that call IPOPT.

    Parameters
    ----------
    stats : dict or None
        What ``solver.stats()`` returned after the call.

    Returns
    -------
    ot.Status
    """
    if not stats:
        return ot.Status.NOT_SOLVED
    return _ipopt_status(str(stats.get("return_status", "")))


def has_affine_terms(ocp: ot.OCP, terminal: bool = True) -> bool:
    """Whether the LQ data have linear cost terms (the running cost's, and the terminal one's) or a model offset.

    The LQ peers are written about zero (regulation, no reference): such terms they cannot take.
    """
    p = ocp.parameter_values[0]
    parts = [np.array(ocp.quadratic_running_cost().linear(p)).ravel(), np.asarray(ocp.affine_dynamics().c).ravel()]
    if terminal:
        parts.append(np.array(ocp.quadratic_terminal_cost().linear(p)).ravel())
    return bool(np.abs(np.concatenate(parts)).max(initial=0.0) > 0)


def check_peer_problem(ocp: ot.OCP) -> None:
    """Refuse what the peer adapters do not write: path or terminal constraints, soft rows.

    Raises
    ------
    ot.UnsupportedProblemError
        If the OCP has path or terminal constraints (the three problems of the comparison have neither).
    """
    if ocp.nh or ocp.terminal_rows.n:
        raise ot.UnsupportedProblemError(
            f"the peer adapters write the control box only; {ocp.name!r} has path or terminal constraints."
        )


@dataclass(frozen=True)
class HorizonSignals:
    """The horizon rule at one global sample as per-step signals (``H`` steps).

    Attributes
    ----------
    stage : ndarray, shape (H, np)
        Parameter row of step ``j`` (stage cost and step).
    terminal : ndarray, shape (H, np)
        Parameter row of the terminal cost charged after step ``j`` (the phase end's row; row 0
        where none is charged).
    ends : ndarray, shape (H,)
        1 where a phase ends after step ``j``: the terminal cost is charged on the state reached.
    resets : ndarray, shape (H,)
        1 where the reset follows step ``j`` (a phase end before the horizon's last step).
    final : float
        1 when the terminal cost is charged on the horizon's final state (0 where the last step
        ended a phase: charged once, by ``ends``).
    final_row : ndarray, shape (np,)
        Its parameter row.
    """

    stage: np.ndarray
    terminal: np.ndarray
    ends: np.ndarray
    resets: np.ndarray
    final: float
    final_row: np.ndarray


def horizon_signals(ocp: ot.OCP, k: int, horizon: int, table: np.ndarray | None = None) -> HorizonSignals:
    """The per-step signals of the horizon of ``horizon`` steps from global sample ``k``.

    Parameters
    ----------
    ocp : ot.OCP
    k : int
        Global sample index of the plan's first state.
    horizon : int
        ``H``.
    table : ndarray, optional
        Parameter table (default the OCP's own).

    Returns
    -------
    HorizonSignals
    """
    table = ocp.parameter_values if table is None else table
    layout = ocp.horizon_layout(ocp.horizon_offset(k), int(horizon))
    ends = (layout.terminal_row >= 0).astype(float)
    terminal_rows = np.where(layout.terminal_row >= 0, layout.terminal_row, 0)
    final = float(layout.final_row >= 0)
    final_row = table[layout.final_row] if layout.final_row >= 0 else table[0]
    return HorizonSignals(
        stage=table[layout.stage_row],
        terminal=table[terminal_rows],
        ends=ends,
        resets=layout.reset.astype(float),
        final=final,
        final_row=np.asarray(final_row, dtype=float),
    )


def symbolic_horizon(ocp: ot.OCP) -> tuple[ca.Function, ca.Function, ca.Function]:
    """The OCP's model and costs as CasADi functions of one step with the phase flags.

    Returns
    -------
    step : casadi.Function
        ``(x, u, p, p_end, reset) -> x+``: the OCP's discrete step, then, where ``reset`` is 1, its
        reset map with the phase end's parameters ``p_end`` (``x + reset * (reset(x) - x)``).
    stage : casadi.Function
        ``(x, u, p, p_end, end) -> cost``: the OCP's stage cost (``dt`` times the running cost), plus,
        where ``end`` is 1, its terminal cost on the state the step reaches.
    terminal : casadi.Function
        ``(x, p, final) -> final * g(x, p)``: the terminal cost on the horizon's final state.
    """
    x = ca.SX.sym("x", ocp.nx)
    u = ca.SX.sym("u", ocp.nu)
    p = ca.SX.sym("p", ocp.np)
    pe = ca.SX.sym("p_end", ocp.np)
    flag = ca.SX.sym("flag")
    y = ocp.step(x, u, p)
    step = ca.Function("peer_step", [x, u, p, pe, flag], [y + flag * (ocp.reset(y, pe) - y)])
    stage = ca.Function("peer_stage", [x, u, p, pe, flag], [ocp.stage_cost(x, u, p) + flag * ocp.terminal_cost(y, pe)])
    terminal = ca.Function("peer_terminal", [x, p, flag], [flag * ocp.terminal_cost(x, p)])
    return step, stage, terminal


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Send what C code prints on file descriptor 1 to ``/dev/null`` meanwhile (C stdio flushed before and after).

    TinyMPC's C++ core prints a line at every converged solve, whatever its ``verbose``; this keeps
    the benchmark's output readable. Python's own ``sys.stdout`` is flushed first. Where the C
    library cannot be loaded (``fflush`` unavailable) the descriptor is still redirected.
    """
    try:
        fflush = ctypes.CDLL(None).fflush
    except (OSError, AttributeError, TypeError):
        fflush = None
    sys.stdout.flush()
    if fflush is not None:
        fflush(None)
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        if fflush is not None:
            fflush(None)
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


class PeerController(ot.Controller):
    """A peer toolbox's MPC as an :class:`ocp_toolbox.Controller`: ``u = ctrl(x, k)``, ``last_status``.

    Subclasses implement :meth:`solve` (one state, global sample ``k`` -> the peer's first control
    and the toolbox status its outcome maps to) and :meth:`reset`. This class handles shapes,
    non-finite input and a non-finite answer: a row whose state is not finite gets the safe
    control (``INVALID_INPUT``); a peer answer that is not finite is replaced by the safe control
    and reported ``SAFE_FALLBACK``. A failed solve with a finite answer is applied as the peer
    returned it (what its user gets), reported with the failure's status, never ``SOLVED``.

    A batch ``(B, nx)`` is answered row by row with the one peer object, whose warm start then
    comes from the previous row; the benchmark calls every controller one rollout at a time.

    Parameters
    ----------
    ocp : ot.OCP
    horizon : int
        Steps of the peer's horizon.
    """

    #: The row label of the comparison.
    name: str = "peer"

    def __init__(self, ocp: ot.OCP, horizon: int) -> None:
        check_peer_problem(ocp)
        self.ocp = ocp
        self.horizon = int(horizon)
        self._safe = ot.safe_control(ocp)
        self.last_status = ()

    @abc.abstractmethod
    def solve(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        """The peer's first control from state ``x`` at global sample ``k``, and its status."""

    def reset(self) -> None:  # noqa: B027 - adapters without state need nothing
        """Forget warm starts (a new rollout)."""

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for ``x`` (``(nx,)`` or ``(B, nx)``) at global sample ``k``."""
        xs = np.asarray(x, dtype=float)
        if xs.ndim == 1:
            u, status = self._row(xs, int(k))
            self.last_status = (status,)
            return u
        out = np.empty((xs.shape[0], self.ocp.nu))
        statuses = []
        for b, row in enumerate(xs):
            out[b], status = self._row(row, int(k))
            statuses.append(status)
        self.last_status = tuple(statuses)
        return out

    def _row(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        if x.shape != (self.ocp.nx,):
            raise ot.InvalidInputError(f"x must have shape ({self.ocp.nx},) or (B, {self.ocp.nx}); got {x.shape}.")
        if not np.isfinite(x).all():
            return self._safe.copy(), ot.Status.INVALID_INPUT
        u, status = self.solve(x, k)
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.ocp.nu,) or not np.isfinite(u).all():
            return self._safe.copy(), ot.Status.SAFE_FALLBACK
        return u, status
