"""MPC built from CasADi's own parts: one stage-wise ``nlpsol`` per controller, as a CasADi user writes it.

The peers of ``benchmarks/bench_rti.py`` (issue 34, item 5): the OCP's step and costs
(:func:`~peers.base.symbolic_horizon`, with the phase data as per-step parameters, as the Opti
peer has them) written as one multiple-shooting NLP, stage-wise (``[u_0, x_1, u_1, x_2, ...]``,
``x_0`` a parameter, the rows ``x_{k+1} - F(x_k, u_k)``, the control box as variable bounds), and
solved at every call from the previous answer shifted by one sample:

- ``nlpsol ipopt``: IPOPT with its defaults (quiet), the shifted primal as the start: what a user
  gets without ``ipopt-ms``'s warm-start options;
- ``nlpsol fatrop``: fatrop with its defaults and ``structure_detection="auto"``;
- ``sqpmethod RTI``: CasADi's ``sqpmethod`` with ``qrqp``, one SQP iteration per call (the
  real-time iteration from CasADi's parts), started from the shifted primal and dual answer;
  each call's answer is reported ``REAL_TIME_ITERATE``; the first call runs SQP to convergence.

Problems with path or terminal rows are refused (as every peer adapter does).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

import ocp_toolbox as ot

from .base import PeerController, horizon_signals, ipopt_status, symbolic_horizon

__all__ = ["PartsController", "VARIANTS", "build"]

NAME = "casadi-parts"
DIST = "casadi"
IMPORT = "casadi"
INSTALL = "pip install casadi  (a core dependency of ocp-toolbox)"
EXACT = True
DOCS = "CasADi docs: nlpsol (ipopt, fatrop with structure_detection), sqpmethod with qrqp; multiple shooting"

#: Label -> (plugin, its options, one SQP iteration per call after the first).
VARIANTS: dict[str, dict[str, Any]] = {
    "nlpsol ipopt": {"plugin": "ipopt", "options": {"ipopt": {"print_level": 0, "sb": "yes"}}, "rti": False},
    "nlpsol fatrop": {"plugin": "fatrop", "options": {"fatrop": {"print_level": 0}}, "rti": False},
    "sqpmethod RTI": {
        "plugin": "sqpmethod",
        "options": {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
        },
        "rti": True,
    },
}


class PartsController(PeerController):
    """Receding-horizon MPC with one stage-wise CasADi ``nlpsol``, warm started from its shifted previous answer."""

    def __init__(self, ocp: ot.OCP, horizon: int, plugin: str, options: dict[str, Any], rti: bool) -> None:
        super().__init__(ocp, horizon)
        H, nx, nu, npar = self.horizon, ocp.nx, ocp.nu, ocp.np
        step, stage, terminal = symbolic_horizon(ocp)
        x0 = ca.SX.sym("x0", nx)
        P, PE = ca.SX.sym("P", npar, H), ca.SX.sym("PE", npar, H)
        E, Rf = ca.SX.sym("E", H), ca.SX.sym("Rf", H)
        PF, F = ca.SX.sym("PF", npar), ca.SX.sym("F")
        U, X = ca.SX.sym("U", nu, H), ca.SX.sym("X", nx, H)
        w, g, cost, x = [], [], 0, x0
        for j in range(H):
            w += [U[:, j], X[:, j]]
            g.append(X[:, j] - step(x, U[:, j], P[:, j], PE[:, j], Rf[j]))
            cost += stage(x, U[:, j], P[:, j], PE[:, j], E[j])
            x = X[:, j]
        cost += terminal(x, PF, F)
        p = ca.vertcat(x0, ca.vec(P), ca.vec(PE), E, Rf, PF, F)
        nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
        opts: dict[str, Any] = {"print_time": False, "error_on_fail": False, **options}
        if plugin == "fatrop":
            opts.update(structure_detection="auto", equality=[True] * (nx * H))
        self.first = ca.nlpsol("parts_first", plugin, nlp, {**opts, "max_iter": 100} if rti else opts)
        self.solver = ca.nlpsol("parts_rti", plugin, nlp, {**opts, "max_iter": 1}) if rti else self.first
        lb = np.where(np.isfinite(ocp.u_lb), ocp.u_lb, -np.inf)
        ub = np.where(np.isfinite(ocp.u_ub), ocp.u_ub, np.inf)
        self.lbx = np.tile(np.concatenate([lb, np.full(nx, -np.inf)]), H)
        self.ubx = np.tile(np.concatenate([ub, np.full(nx, np.inf)]), H)
        self.plugin, self.rti, self.nb = plugin, rti, nu + nx
        self.reset()

    def reset(self) -> None:
        """Forget the warm starts."""
        self._warm: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._row_index = 0

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for ``x`` (``(nx,)`` or ``(B, nx)``): each row warm started from its own previous answer."""
        xs = np.asarray(x, dtype=float)
        if xs.ndim != 2:
            self._row_index = 0
            return super().__call__(xs, k)
        out, statuses = np.empty((xs.shape[0], self.ocp.nu)), []
        for b, row in enumerate(xs):
            self._row_index = b
            out[b] = super().__call__(row, k)
            statuses += list(self.last_status)
        self.last_status = tuple(statuses)
        return out

    def prepare(self, k: int) -> None:  # noqa: D102 - the timed loop calls it; nothing is prepared here
        return None

    def _parameters(self, x: np.ndarray, k: int) -> np.ndarray:
        sig = horizon_signals(self.ocp, k, self.horizon)
        return np.concatenate(
            [x, sig.stage.reshape(-1), sig.terminal.reshape(-1), sig.ends, sig.resets, sig.final_row, [sig.final]]
        )  # ca.vec of the (np, H) parameters: step by step

    def solve(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        """One solve from ``x`` at global sample ``k`` (one SQP iteration for the RTI after the first call)."""
        args: dict[str, Any] = {"p": self._parameters(x, k), "lbx": self.lbx, "ubx": self.ubx, "lbg": 0, "ubg": 0}
        solver = self.first
        warm = self._warm.get(self._row_index)
        if warm is None:
            args["x0"] = np.tile(np.concatenate([np.zeros(self.ocp.nu), x]), self.horizon)
        else:
            w, lam_x, lam_g = warm  # shifted by one step, the last step repeated
            args["x0"] = np.concatenate([w[self.nb :], w[-self.nb :]])
            args["lam_x0"] = np.concatenate([lam_x[self.nb :], lam_x[-self.nb :]])
            args["lam_g0"] = np.concatenate([lam_g[self.ocp.nx :], lam_g[-self.ocp.nx :]])
            solver = self.solver
        res = solver(**args)
        stats = solver.stats()
        w = np.array(res["x"]).ravel()
        if self.rti and solver is self.solver:
            status = ot.Status.REAL_TIME_ITERATE if np.isfinite(w).all() else ot.Status.NUMERICAL_ERROR
        elif self.plugin == "ipopt":
            status = ipopt_status(stats)
        else:
            status = ot.Status.SOLVED if stats.get("success") else ot.Status.NUMERICAL_ERROR
        if status.success:
            self._warm[self._row_index] = (w, np.array(res["lam_x"]).ravel(), np.array(res["lam_g"]).ravel())
        else:
            self._warm.pop(self._row_index, None)
        return w[: self.ocp.nu], status


def build(ocp: ot.OCP, horizon: int, variant: str) -> PartsController:
    """The controller of one of :data:`VARIANTS`."""
    spec = VARIANTS[variant]
    return PartsController(ocp, horizon, spec["plugin"], spec["options"], spec["rti"])
