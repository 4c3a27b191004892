"""Where a multiple-shooting NLP starts: the cold-start point of the option ``initial_guess``, and shifted warm starts.

Shared by the backends on :class:`~ocp_toolbox.contract.shooting.MultipleShootingSolver`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..model.constraints import violation
from ..model.problem import OCP
from ..model.shooting import Layout, RowPlan
from .pipeline import WarmStart
from .solution import guessed_plan, safe_control

__all__ = ["NLPWarmStart", "StartPoints"]

#: CasADi's IPOPT for the small NLP of the terminal target (CasADi's own plugin, whichever backend asks): quiet,
#: failures answered as a status.
_TARGET_OPTIONS: dict[str, Any] = {
    "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 500},
    "print_time": False,
    "error_on_fail": False,
}

#: The solver a :class:`StartPoints` serves: its name (for messages) and its build-count hook.
Owner = tuple[str, Callable[[], None]]


@dataclass
class NLPWarmStart(WarmStart):
    """What a later solve starts from: the plan (hard layout's blocks) and, if known, its multipliers."""

    start_sample: int
    horizon: int
    w: np.ndarray  # (H, nb) blocks [u_j, x_{j+1}, s_j] (s_j: slacks of the declared soft rows, if any)
    lam_x: np.ndarray | None  # (H, nb)
    lam_g: np.ndarray | None  # (H, ngb): one constraint block per step


class StartPoints:
    """The starting points of one solver's NLPs (its horizon, cold-start rule and parameter table).

    Parameters
    ----------
    ocp : OCP
    horizon : int
    initial_guess : str or callable
        The option ``initial_guess``.
    rows : RowPlan
        Which rows are hard and soft (the slacks' places in a block ``[u_j, x_{j+1}, s_j]``).
    owner : (str, callable)
        The solver these points serve: its name, for messages, and the hook called once for each
        NLP compiled here (the terminal-cost minimiser's), which counts it among its builds.
    """

    def __init__(self, ocp: OCP, horizon: int, initial_guess: Any, rows: RowPlan, owner: Owner) -> None:
        self.ocp, self.horizon, self.initial_guess = ocp, int(horizon), initial_guess
        self._rows = rows
        self._name, self._count_build = owner
        self._nb = ocp.nu + ocp.nx + rows.n_slacks  # variables per block [u_j, x_{j+1}, s_j]
        self.parameter_values: np.ndarray = ocp.parameter_values
        self._targets: dict[int, np.ndarray | None] = {}
        self._target_solver: tuple[ca.Function | None] | None = None
        self._guess_u = safe_control(ocp)

    def set_table(self, table: np.ndarray) -> None:
        """Follow a new parameter table (the terminal targets are found again; nothing is recompiled)."""
        self.parameter_values = table
        self._targets.clear()

    def terminal_target(self, row: int) -> np.ndarray | None:
        """Minimiser of the terminal cost with the parameter row ``row`` (``None`` if there is none)."""
        if row in self._targets:
            return self._targets[row]
        ocp = self.ocp
        if self._target_solver is None:
            # One NLP in (z; p), compiled once: a new parameter table only changes the numbers passed.
            z = ca.SX.sym("z", ocp.nx)
            g = ocp.terminal_cost(z, ocp.p)
            fn = None
            if ca.depends_on(g, z):
                nlp = {"x": z, "p": ocp.p, "f": g}
                fn = ca.nlpsol("shooting_target", "ipopt", nlp, _TARGET_OPTIONS)
                self._count_build()
            self._target_solver = (fn,)
        (fn,) = self._target_solver
        target = None
        if fn is not None:
            try:
                res = fn(x0=np.zeros(ocp.nx), p=self.parameter_values[int(row)])
                if fn.stats().get("success", False):
                    target = np.array(res["x"]).reshape(-1)
            except RuntimeError:
                target = None
            if target is not None and not np.isfinite(target).all():
                target = None
        self._targets[row] = target
        return target

    def initial_guess_of(self, x0: np.ndarray, start_sample: int) -> np.ndarray:
        """Cold-start primal guess, blocks ``[u_j, x_{j+1}]`` flattened."""
        ocp, H = self.ocp, self.horizon
        U = np.tile(self._guess_u, (H, 1))
        X = np.tile(x0, (H, 1))
        if callable(self.initial_guess):
            X, U = guessed_plan(self._name, self.initial_guess, ocp, x0, start_sample, H)
        elif self.initial_guess == "terminal":
            target = self.terminal_target(ocp.horizon_layout(start_sample, H).final_sample)
            if target is not None:
                s = (np.arange(1, H + 1) / H)[:, None]
                X = (1.0 - s) * x0 + s * target
        return np.concatenate([U, X], axis=1).reshape(-1)

    def cold_start(self, lay: Layout, P: np.ndarray, x0: np.ndarray, start_sample: int) -> np.ndarray:
        """Cold-start primal point, blocks ``(H, nb)``: :meth:`initial_guess_of` and the declared soft rows' slacks.

        Each slack starts at its row's violation by the guess (0 where its row is not imposed).
        """
        guess = self.initial_guess_of(x0, start_sample).reshape(self.horizon, -1)
        rp = self._rows
        if not rp.n_slacks:
            return guess
        hv, tv = self.row_values(lay, P, guess)
        ocp = self.ocp
        prows, trows = ocp.path_rows, ocp.terminal_rows
        s_path = violation(hv[:, rp.soft_path], prows.lb[rp.soft_path], prows.ub[rp.soft_path])
        s_term = violation(tv[:, rp.soft_terminal], trows.lb[rp.soft_terminal], trows.ub[rp.soft_terminal])
        s_term[~lay.imposed] = 0.0
        return np.concatenate([guess, s_path, s_term], axis=1)

    def row_values(self, lay: Layout, P: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The path rows ``(H, nh)`` and terminal rows ``(H, nT)`` at the decisions ``blocks`` (as the NLP has them)."""
        ocp = self.ocp
        U, X = blocks[:, : ocp.nu], blocks[:, ocp.nu : ocp.nu + ocp.nx]
        hv, tv = lay.values(U.T, X.T, P)
        return np.array(hv).T.reshape(self.horizon, -1), np.array(tv).T.reshape(self.horizon, -1)

    def shift(self, ws: NLPWarmStart, start_sample: int) -> NLPWarmStart | None:
        """The warm start moved to ``start_sample`` (the plan shifted, its tail extended by the last control)."""
        ocp, H, N = self.ocp, self.horizon, self.ocp.N
        if ws.horizon != H or ws.w.shape != (H, self._nb):
            return None
        d = int(start_sample) - ws.start_sample
        if not ocp.parameter_trajectory:  # starts are phase samples: the shift wraps around the phase
            d %= N
        if d == 0:
            return ws
        if not 0 < d < H:
            return None
        w = ws.w.copy()
        lam_x = None if ws.lam_x is None else ws.lam_x.copy()
        lam_g = None if ws.lam_g is None else ws.lam_g.copy()
        nu, table = ocp.nu, self.parameter_values
        xs = slice(nu, nu + ocp.nx)  # the state in a block (the slacks of the new last block are the old last's)
        s = ws.start_sample
        for _ in range(d):
            ends = ocp.horizon_layout(s, H).ends_on_phase_end
            w[:-1] = w[1:]
            u_last = w[-1, :nu].copy()
            x_prev = w[-1, xs].copy()
            if ends and H > 1:
                x_prev = np.array(ocp.reset(x_prev, table[ocp.end_row])).reshape(-1)
                w[-2, xs] = x_prev
            w[-1, :nu] = u_last
            last_row = ocp.horizon_layout(s + 1, H).stage_row[-1]  # the new last step's parameter row
            w[-1, xs] = np.array(ocp.step(x_prev, u_last, table[last_row])).reshape(-1)
            if lam_x is not None:
                lam_x[:-1] = lam_x[1:]
            if lam_g is not None:
                lam_g[:-1] = lam_g[1:]
            s = ocp.horizon_offset(s + 1)
        return NLPWarmStart(int(start_sample), H, w, lam_x, lam_g)
