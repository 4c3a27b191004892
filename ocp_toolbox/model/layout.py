"""The horizon rule: how a horizon of ``H`` samples is simulated and priced, stated once.

:class:`HorizonLayout` holds, per step of a horizon, the phase sample, whether the step ends a
phase, which parameter rows the stage and terminal costs and the path constraints use, and
where the reset falls; :meth:`HorizonLayout.walk` runs the rule step by step in whatever the
callables compute with (numbers, CasADi symbols, affine maps of the decisions).
:func:`horizon_layout` builds it from the phase length and the time structure;
:meth:`ocp_toolbox.OCP.horizon_layout` is the cached way every backend gets it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["HorizonLayout", "horizon_layout"]


@dataclass(frozen=True)
class HorizonLayout:
    """The horizon rule: what happens at each step of a horizon of ``H`` samples from ``start_sample``.

    This is the one statement of how a horizon is simulated and priced; every backend (and
    :meth:`OCP.plan_cost`, the Riccati recursion, the condensed QP, the NLP) reads it here,
    either step by step through :meth:`walk` or from the arrays. At step ``j = 0..H-1``, from
    the state ``x_j`` with the control ``u_j``:

    1. the stage cost ``dt * l(x_j, u_j, p[stage_row[j]])`` is charged, and the path-constraint
       rows that involve the controls are imposed on ``(x_j, u_j, p[stage_row[j]])``;
    2. the discrete step gives the state reached, ``y = F(x_j, u_j, p[stage_row[j]])``;
    3. where ``terminal_row[j] >= 0`` (a phase ends), the terminal cost ``g(y, p[terminal_row[j]])``
       is charged on it and the terminal constraints are imposed on it;
    4. where ``reset[j]`` (a phase ends before the horizon's last step), ``y = reset(y, p[terminal_row[j]])``;
    5. ``x_{j+1} = y``, on which the path-constraint rows of the states alone are imposed with
       ``p[state_row[j + 1]]``.

    After the last step, where ``final_row >= 0``, the terminal cost ``g(x_H, p[final_row])`` is
    charged on the horizon's final state and the terminal constraints imposed on it
    (``final_row`` is ``-1`` where the last step ended a phase: both happened in 3, once). ``p`` is the parameter table
    (:attr:`OCP.parameter_values`, or a solver's own, see :meth:`ocp_toolbox.Solver.set_parameter_values`).

    Attributes
    ----------
    start_sample : int
        Phase sample of ``x_0`` (``0`` for a time-invariant OCP; its global sample where it has a
        parameter trajectory).
    horizon : int
        ``H``.
    sample : ndarray of int, shape (H,)
        Phase sample of step ``j`` (``0..N-1``; all ``0`` for a time-invariant OCP).
    phase_end : ndarray of bool, shape (H,)
        Whether the transition out of step ``j`` ends a phase (never, for a time-invariant OCP).
    stage_row : ndarray of int, shape (H,)
        Parameter row of the stage cost of step ``j``.
    terminal_row : ndarray of int, shape (H,)
        Parameter row of the terminal cost charged on the state reached by step ``j``, ``-1`` for none.
    reset : ndarray of bool, shape (H,)
        Whether the reset follows step ``j`` (after its terminal cost).
    state_row : ndarray of int, shape (H + 1,)
        Parameter row of the state ``x_j`` (after any reset), for the path constraints on it;
        ``state_row[H]`` is that of the final state (``N`` where the horizon ends a phase).
    final_row : int
        Parameter row of the terminal cost on ``x_H``, ``-1`` for none.
    """

    start_sample: int
    horizon: int
    sample: np.ndarray
    phase_end: np.ndarray
    stage_row: np.ndarray
    terminal_row: np.ndarray
    reset: np.ndarray
    state_row: np.ndarray
    final_row: int

    @property
    def final_sample(self) -> int:
        """Phase sample (parameter row) of the horizon's final state (``N`` if it ends a phase; -1 for ``H = 0``)."""
        return -1 if self.horizon == 0 else int(self.state_row[-1])

    @property
    def ends_on_phase_end(self) -> bool:
        """Whether the horizon's last transition ends a phase."""
        return bool(self.horizon > 0 and self.phase_end[-1])

    @property
    def key(self) -> tuple[Any, ...]:
        """The layout's structure (where terminal costs and resets fall): the key of a compiled problem's cache."""
        return (
            tuple(int(j) for j in np.flatnonzero(self.terminal_row >= 0)),
            tuple(int(j) for j in np.flatnonzero(self.reset)),
            self.final_row >= 0,
        )

    def total(self, stage: Any, terminal: Any) -> float:
        """One horizon's cost from its terms, added in the rule's order (what :meth:`walk` adds up).

        Parameters
        ----------
        stage : sequence of float, length H
            The stage cost of each step.
        terminal : sequence of float, length H + 1
            The terminal cost charged after each step (read where ``terminal_row >= 0``) and, last,
            on the final state (read where ``final_row >= 0``); see
            :func:`ocp_toolbox.model.pricing.cost_terms`.
        """
        cost = 0.0
        for j in range(self.horizon):
            cost += float(stage[j])
            if self.terminal_row[j] >= 0:
                cost += float(terminal[j])
        if self.final_row >= 0:
            cost += float(terminal[self.horizon])
        return cost

    def walk(
        self,
        x0: Any,
        control: Callable[[int, Any], Any],
        step: Callable[[int, Any, Any], Any],
        reset: Callable[[int, Any], Any],
        stage: Callable[[int, Any, Any, int], Any] | None = None,
        terminal: Callable[[int, Any, int], Any] | None = None,
        link: Callable[[int, Any], Any] | None = None,
        zero: Any = 0.0,
    ) -> tuple[list[Any], Any]:
        """Simulate and price one horizon by the rule, in whatever the callables compute with.

        The same walk serves numbers (:meth:`OCP.plan_cost`), CasADi symbols (the NLP of
        ``ipopt-ms``) and affine maps of the decisions (the condensed QP).

        Parameters
        ----------
        x0 : object
            The start state.
        control : callable ``(j, x_j) -> u_j``
        step : callable ``(j, x, u) -> y``
            The discrete step of step ``j`` (with the parameter row ``stage_row[j]``).
        reset : callable ``(j, y) -> y``
            The reset map after step ``j`` (with the parameter row ``terminal_row[j]``).
        stage : callable ``(j, x_j, u_j, row) -> cost``, optional
            The stage cost of step ``j`` with the parameter row ``row`` (``dt`` included).
        terminal : callable ``(j, x, row) -> cost``, optional
            The terminal cost: for ``j < H`` on the state reached by step ``j`` at a phase end
            (before the reset), for ``j == H`` on the horizon's final state.
        link : callable ``(j, y) -> x_{j+1}``, optional
            The state the walk goes on from after step ``j`` (default ``y`` itself; multiple
            shooting returns its decision variable and records the defect).
        zero : object
            Start value of the cost.

        Returns
        -------
        states : list
            ``x_0..x_H`` (after any reset and ``link``).
        cost : object
            ``zero`` plus every cost charged, in the order of the rule.
        """
        x, cost, states = x0, zero, [x0]
        for j in range(self.horizon):
            u = control(j, x)
            if stage is not None:
                cost = cost + stage(j, x, u, int(self.stage_row[j]))
            y = step(j, x, u)
            if terminal is not None and self.terminal_row[j] >= 0:
                cost = cost + terminal(j, y, int(self.terminal_row[j]))
            if self.reset[j]:
                y = reset(j, y)
            x = y if link is None else link(j, y)
            states.append(x)
        if terminal is not None and self.final_row >= 0:
            cost = cost + terminal(self.horizon, x, int(self.final_row))
        return states, cost


def horizon_layout(N: int, time_invariant: bool, start_sample: int, horizon: int, rows: int = 1) -> HorizonLayout:
    """The horizon rule for ``horizon`` steps from phase sample ``start_sample`` (``0..N-1``) of ``N``-sample phases.

    ``time_invariant``: no phases (no terminal cost or reset inside the horizon). Its parameter
    rows: all ``0`` with one row; with a trajectory of ``rows > 1`` rows, the row of each state is
    its global sample ``start_sample + j``, held at ``rows - 1`` past the end. :meth:`OCP.horizon_layout`
    caches the answers per OCP.
    """
    H = int(horizon)
    steps = np.arange(H)
    if time_invariant:
        start = int(start_sample) if rows > 1 else 0
        by_sample = np.minimum(start + np.arange(H + 1), rows - 1)
        never = np.zeros(H, dtype=bool)
        arrays = {
            "sample": np.zeros(H, dtype=int),
            "phase_end": never,
            "stage_row": by_sample[:H].copy(),
            "terminal_row": np.full(H, -1),
            "reset": never.copy(),
            "state_row": by_sample,
        }
        final = int(by_sample[H]) if H else -1
    else:
        start = int(start_sample) % N
        samples = (start + steps) % N
        ends = samples == N - 1
        arrays = {
            "sample": samples,
            "phase_end": ends,
            "stage_row": samples.copy(),
            "terminal_row": np.where(ends, N, -1),
            "reset": ends & (steps < H - 1),
            # x_{j+1} is after the reset (row 0) inside the horizon, the phase end (row N) at its end.
            "state_row": np.concatenate([[start], samples[1:], [samples[-1] + 1]]) if H else np.array([start]),
        }
        final = -1 if H == 0 or ends[-1] else int(samples[-1]) + 1
    for arr in arrays.values():
        arr.setflags(write=False)
    return HorizonLayout(start_sample=start, horizon=H, final_row=final, **arrays)
