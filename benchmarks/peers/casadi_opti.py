"""CasADi's Opti stack as a peer: the MPC written as CasADi's documentation teaches it.

Formulation: the CasADi documentation, chapter "Opti stack" (``opti.variable`` for the states and
controls of the horizon, ``opti.parameter`` for the measured state and the time-varying data,
``opti.minimize``, ``opti.subject_to`` for the dynamics, the initial state and the box,
``opti.solver("ipopt")``; per call ``opti.set_value`` and ``opti.solve()``, warm started with
``opti.set_initial(sol.value_variables())`` and the constraint multipliers, as its "Extras" section
shows). The per-sample phase data (parameter rows, phase-end and reset flags) are Opti parameters,
so one Opti problem serves every phase offset.

``opti.solve()`` raises when IPOPT fails; the answer is then read from ``opti.debug`` and reported
with IPOPT's status.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

import ocp_toolbox as ot

from .base import PeerController, horizon_signals, ipopt_status, symbolic_horizon

NAME = "casadi-opti"
DIST = "casadi"
IMPORT = "casadi"
INSTALL = "pip install casadi  (a core dependency of ocp-toolbox)"
EXACT = True
DOCS = (
    "CasADi docs, 'Opti stack': opti.variable/parameter/minimize/subject_to, opti.solver('ipopt'), "
    "per call opti.set_value + opti.solve(), warm start with opti.set_initial(sol.value_variables())"
)
HOW = "Opti (IPOPT), opti.solve() per call"


class OptiController(PeerController):
    """Receding-horizon MPC with one CasADi ``Opti`` problem, solved by ``opti.solve()`` at each call.

    The horizon's phase data are Opti parameters, set at every call; the warm start is the previous
    answer's variables and constraint multipliers (none after a failed solve).
    """

    name = NAME

    def __init__(self, ocp: ot.OCP, horizon: int) -> None:
        super().__init__(ocp, horizon)
        H, nx, nu, npar = self.horizon, ocp.nx, ocp.nu, ocp.np
        step, stage, terminal = symbolic_horizon(ocp)
        opti = ca.Opti()
        X = opti.variable(nx, H + 1)
        U = opti.variable(nu, H)
        self.x0 = opti.parameter(nx)
        self.P = opti.parameter(npar, H)  # parameter row of each step
        self.PE = opti.parameter(npar, H)  # parameter row of the phase end after each step
        self.E = opti.parameter(1, H)  # phase ends after step j
        self.Rf = opti.parameter(1, H)  # reset after step j
        self.PF = opti.parameter(npar)  # parameter row of the final state
        self.F = opti.parameter()  # terminal cost on the final state
        cost = 0
        for j in range(H):
            cost += stage(X[:, j], U[:, j], self.P[:, j], self.PE[:, j], self.E[j])
            opti.subject_to(X[:, j + 1] == step(X[:, j], U[:, j], self.P[:, j], self.PE[:, j], self.Rf[j]))
        cost += terminal(X[:, H], self.PF, self.F)
        opti.minimize(cost)
        opti.subject_to(X[:, 0] == self.x0)
        lb, ub = ocp.u_lb, ocp.u_ub
        for i in range(nu):
            if np.isfinite(lb[i]) or np.isfinite(ub[i]):
                opti.subject_to(opti.bounded(lb[i], U[i, :], ub[i]))
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self.opti, self.X, self.U = opti, X, U
        self.reset()

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm: tuple[np.ndarray, np.ndarray] | None = None

    def solve(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        """One ``opti.solve()`` from ``x`` at global sample ``k``."""
        opti, sig = self.opti, horizon_signals(self.ocp, k, self.horizon)
        opti.set_value(self.x0, x)
        if self.ocp.np:
            opti.set_value(self.P, sig.stage.T)
            opti.set_value(self.PE, sig.terminal.T)
            opti.set_value(self.PF, sig.final_row)
        opti.set_value(self.E, sig.ends.reshape(1, -1))
        opti.set_value(self.Rf, sig.resets.reshape(1, -1))
        opti.set_value(self.F, sig.final)
        if self._warm is not None:
            opti.set_initial(opti.x, self._warm[0])
            opti.set_initial(opti.lam_g, self._warm[1])
        else:
            opti.set_initial(self.X, np.tile(x.reshape(-1, 1), (1, self.horizon + 1)))
            opti.set_initial(self.U, np.zeros((self.ocp.nu, self.horizon)))
        try:
            sol = opti.solve()
        except RuntimeError:
            sol = opti.debug
        status = ipopt_status(sol.stats())
        u = np.array(sol.value(self.U), dtype=float).reshape(self.ocp.nu, self.horizon)
        if status.success:
            self._warm = (np.array(sol.value(opti.x)), np.array(sol.value(opti.lam_g)))
        else:
            self._warm = None
        return u[:, 0], status


#: What :func:`peers.build` makes: ``CONTROLLER(ocp, horizon)``.
CONTROLLER = OptiController
