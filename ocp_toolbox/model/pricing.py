"""Evaluating a problem's compiled functions on many rows at once, and pricing horizons by the horizon rule.

:func:`map_rows` is the one batched way to evaluate an OCP's CasADi functions (the harness's
simulator and evaluator, the plan's constraint check and the pricing below all use it): one
mapped CasADi call, which gives bit for bit what one call per row gives.

:func:`cost_terms` prices horizons (an open-loop plan, a closed-loop rollout) term by term:
the stage cost of every step and the terminal costs where the rule of
:class:`~ocp_toolbox.model.layout.HorizonLayout` charges them. Summing the terms is the
caller's: :meth:`HorizonLayout.total` adds one horizon's terms in the rule's order (the cost
of a plan), the evaluator adds them phase by phase.
"""

from __future__ import annotations

from typing import Any, Protocol

import casadi as ca
import numpy as np

from .constraints import ConstraintRows, violation
from .layout import HorizonLayout

__all__ = ["map_rows", "cost_terms", "row_violations", "soft_penalty_of", "priced_walk", "PricedProblem"]


class PricedProblem(Protocol):
    """What :func:`cost_terms` reads of a problem (an :class:`~ocp_toolbox.model.problem.OCP` has it)."""

    nx: int
    nu: int
    step: ca.Function
    reset: ca.Function
    stage_cost: ca.Function
    terminal_cost: ca.Function
    path_constraints: ca.Function
    terminal_constraints: ca.Function
    path_rows: ConstraintRows
    terminal_rows: ConstraintRows


def map_rows(fun: ca.Function, *rows: Any) -> np.ndarray:
    """``fun`` (first output) on ``n`` rows at once: arguments ``(n, k_i)``, result ``(n, n_out)``.

    Parameters
    ----------
    fun : casadi.Function
        One of the problem's compiled functions (``step``, ``stage_cost``, ``path_constraints``, ...).
    *rows : array_like, shape (n, k_i)
        One row of arguments per evaluation (a problem without parameters passes ``(n, 0)``).

    Returns
    -------
    ndarray, shape (n, n_out)
    """
    args = [np.asarray(r, dtype=float) for r in rows]
    n = args[0].shape[0]
    if n == 0:  # nothing to evaluate (e.g. no rollout reached a phase end)
        return np.zeros((0, fun.numel_out(0)))
    out = fun.map(n)(*(a.reshape(n, -1).T if a.size else np.zeros((0, n)) for a in args))
    return np.array(out, dtype=float).T.reshape(n, -1)


def cost_terms(
    ocp: PricedProblem,
    layout: HorizonLayout,
    X: np.ndarray,
    U: np.ndarray,
    table: np.ndarray,
    ends: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The cost terms of ``B`` horizons of ``layout``: every stage cost and every terminal cost it charges.

    Parameters
    ----------
    ocp : OCP
    layout : HorizonLayout
        The horizon rule of the ``H`` steps priced.
    X : ndarray, shape (B, H + 1, nx)
        States, after the reset where a phase starts inside the horizon.
    U : ndarray, shape (B, H, nu)
        Controls.
    table : ndarray
        Checked parameter table (rows as the layout names them).
    ends : ndarray, shape (B, E, nx), optional
        The states reached before the reset at the ``E`` steps after which a terminal cost falls
        (``layout.terminal_row >= 0``), in order; default the noiseless step from ``X`` and ``U``
        (what an open-loop plan reaches). A simulated rollout passes its own (noisy) phase ends.

    Returns
    -------
    stage : ndarray, shape (B, H)
        ``dt`` times the running cost of each step, with the step's parameter row, plus the price of
        the soft path-constraint rows the rule imposes at that step (see :func:`row_violations`).
    terminal : ndarray, shape (B, H + 1)
        ``[:, j]`` for ``j < H``: the terminal cost charged on the state reached by step ``j`` (0
        where none); ``[:, H]``: the one on the final state (0 where none); each plus the price of
        the soft terminal-constraint rows imposed there.
    """
    B, H = X.shape[0], layout.horizon
    nx = ocp.nx
    stage = map_rows(
        ocp.stage_cost, X[:, :H].reshape(B * H, nx), U.reshape(B * H, -1), np.tile(table[layout.stage_row], (B, 1))
    ).reshape(B, H)
    terminal = np.zeros((B, H + 1))
    charged, at_ends, at_final = _at_terminals(ocp, ocp.terminal_cost, layout, X, U, table, ends)
    if at_ends is not None:
        terminal[:, charged] = at_ends[..., 0]
    if at_final is not None:
        terminal[:, H] = at_final[:, 0]
    if ocp.path_rows.any_soft or ocp.terminal_rows.any_soft:  # the declared prices of the soft rows
        path, term = row_violations(ocp, layout, X, U, table, ends)
        stage = stage + soft_penalty_of(path, ocp.path_rows)
        terminal = terminal + soft_penalty_of(term, ocp.terminal_rows)
    return stage, terminal


def soft_penalty_of(amounts: np.ndarray, rows: ConstraintRows) -> np.ndarray:
    """``sum l1 * s + l2 * s**2`` over the soft rows of violation amounts ``s`` ``(..., n)``, shape ``(...)``."""
    s = amounts * rows.soft
    return s @ rows.l1 + (s * s) @ rows.l2


def _at_terminals(
    ocp: PricedProblem,
    fun: ca.Function,
    layout: HorizonLayout,
    X: np.ndarray,
    U: np.ndarray,
    table: np.ndarray,
    ends: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``fun`` of ``(x, p)`` (the terminal cost or constraints) wherever the rule charges the terminal cost.

    Returns the steps ``charged`` after which a phase ends, ``fun`` on the states reached there
    (``(B, E, n_out)``, ``None`` without any) and on the final state (``(B, n_out)``, ``None`` where
    ``final_row < 0``); the states reached are ``ends`` where given, else the noiseless step.
    """
    B = X.shape[0]
    charged = np.flatnonzero(layout.terminal_row >= 0)
    at_ends = at_final = None
    if charged.size:
        reached = _reached(ocp, layout, X, U, table) if ends is None else np.asarray(ends, dtype=float)
        rows = np.tile(table[layout.terminal_row[charged]], (B, 1))
        at_ends = map_rows(fun, reached.reshape(-1, ocp.nx), rows).reshape(B, charged.size, -1)
    if layout.final_row >= 0:
        at_final = map_rows(fun, X[:, layout.horizon], np.tile(table[layout.final_row], (B, 1)))
    return charged, at_ends, at_final


def _reached(ocp: PricedProblem, layout: HorizonLayout, X: np.ndarray, U: np.ndarray, table: np.ndarray) -> np.ndarray:
    """The states reached (before any reset) by the steps after which a terminal cost falls, ``(B, E, nx)``."""
    B, nx = X.shape[0], ocp.nx
    charged = np.flatnonzero(layout.terminal_row >= 0)
    xs, us = X[:, charged].reshape(-1, nx), U[:, charged].reshape(B * charged.size, -1)
    return map_rows(ocp.step, xs, us, np.tile(table[layout.stage_row[charged]], (B, 1))).reshape(B, charged.size, nx)


def row_violations(
    ocp: PricedProblem,
    layout: HorizonLayout,
    X: np.ndarray,
    U: np.ndarray,
    table: np.ndarray,
    ends: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """How far each constraint row is violated wherever the horizon rule imposes it, for ``B`` horizons.

    Parameters
    ----------
    ocp, layout, X, U, table, ends
        As for :func:`cost_terms`.

    Returns
    -------
    path : ndarray, shape (B, H, nh)
        At step ``j``: the rows of the states alone on ``x_{j+1}`` (parameter row ``state_row[j + 1]``),
        the rows that involve the controls on ``(x_j, u_j)`` (``stage_row[j]``).
    terminal : ndarray, shape (B, H + 1, nT)
        ``[:, j]`` for ``j < H``: the terminal constraints on the state reached by step ``j`` where a
        terminal cost falls (before the reset; 0 elsewhere); ``[:, H]``: on the final state where
        ``final_row >= 0``.
    """
    B, H = X.shape[0], layout.horizon
    path_rows, term_rows = ocp.path_rows, ocp.terminal_rows
    path = np.zeros((B, H, path_rows.n))
    terminal = np.zeros((B, H + 1, term_rows.n))
    if path_rows.n and H:
        states = map_rows(
            ocp.path_constraints,
            X[:, 1:].reshape(B * H, -1),
            np.zeros((B * H, ocp.nu)),  # the rows of the states alone do not read u
            np.tile(table[layout.state_row[1:]], (B, 1)),
        ).reshape(B, H, -1)
        values = states
        if path_rows.mixed.any():
            pairs = map_rows(
                ocp.path_constraints,
                X[:, :H].reshape(B * H, -1),
                U.reshape(B * H, -1),
                np.tile(table[layout.stage_row], (B, 1)),
            ).reshape(B, H, -1)
            values = np.where(path_rows.mixed, pairs, states)
        path = violation(values, path_rows.lb, path_rows.ub)
    if term_rows.n:
        charged, at_ends, at_final = _at_terminals(ocp, ocp.terminal_constraints, layout, X, U, table, ends)
        if at_ends is not None:
            terminal[:, charged] = violation(at_ends, term_rows.lb, term_rows.ub)
        if at_final is not None:
            terminal[:, H] = violation(at_final, term_rows.lb, term_rows.ub)
    return path, terminal


def priced_walk(
    ocp: PricedProblem, layout: HorizonLayout, x0: np.ndarray, control: Any, table: np.ndarray, link: Any = None
) -> tuple[np.ndarray, float]:
    """One horizon simulated by the rule from a checked ``x0`` under ``u_j = control(j, x_j)``, and its cost.

    The states come from one walk of the rule (:meth:`HorizonLayout.walk`) on the discrete model
    without noise, the cost from their terms (:func:`cost_terms`) added in the rule's order
    (:meth:`HorizonLayout.total`); what :meth:`ocp_toolbox.OCP.rollout` returns.

    Parameters
    ----------
    ocp : OCP
    layout : HorizonLayout
    x0 : ndarray, shape (nx,)
    control : callable ``(j, x_j) -> u_j``
    table : ndarray
        Checked parameter table.
    link : callable ``(j, y) -> x_{j+1}``, optional
        Called on each state the walk goes on from (e.g. to stop a diverging plan by raising).

    Returns
    -------
    x : ndarray, shape (H + 1, nx)
    cost : float
    """
    H, nu = layout.horizon, ocp.nu
    step, reset = ocp.step, ocp.reset
    controls: list[np.ndarray] = []

    def applied(j: int, x: np.ndarray) -> np.ndarray:
        controls.append(np.asarray(control(j, x), dtype=float).reshape(nu))
        return controls[-1]

    srow, trow = layout.stage_row, layout.terminal_row
    states, _ = layout.walk(
        x0,
        control=applied,
        step=lambda j, x, uj: np.array(step(x, uj, table[srow[j]])).reshape(-1),
        reset=lambda j, x: np.array(reset(x, table[trow[j]])).reshape(-1),
        link=link,
    )
    X = np.array(states).reshape(H + 1, ocp.nx)
    stage, terminal = cost_terms(ocp, layout, X[None], np.array(controls).reshape(1, H, nu), table)
    return X, layout.total(stage[0], terminal[0])
