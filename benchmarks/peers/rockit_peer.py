"""rockit (rockit-meco) as a peer: an ``Ocp`` with multiple shooting and IPOPT, called through ``to_function``.

Formulation: rockit's documentation and examples: ``Ocp(T=...)`` with ``ocp.state``/``ocp.control``,
a discrete model by ``ocp.set_next`` (the API docs of ``Stage.set_next``; the OCP's model is a
discrete step), ``ocp.add_objective(ocp.sum(...))`` and ``ocp.at_tf``, the initial state as an
``ocp.parameter`` fixed by ``ocp.subject_to(ocp.at_t0(x) == x0)`` and the box by
``ocp.subject_to(lb <= (u <= ub))`` (``examples/mpc_example.py``), ``ocp.method(MultipleShooting(N=H))``
and ``ocp.solver("ipopt", ...)``. The per-sample phase data are parameter signals
(``ocp.parameter(..., grid="control")``). For the closed loop the problem is turned into one CasADi
function with ``ocp.to_function`` (``examples/repeated_solve.py``, "Best practices for repeatedly
solved OCPs: the faster way"), warm started from its previous answer; the slow way
(``ocp.set_value`` + ``ocp.solve()`` per call, ``examples/mpc_example.py``) is not timed here.

``to_function`` returns the solution only; IPOPT's status is read from the function's ``stats()``
after each call (a CasADi function forwards the stats of the ``nlpsol`` call inside it). A failed
solve that makes the function raise is reported with the status its stats give (numerical error
where there are none) and answered with the safe control.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

import ocp_toolbox as ot

from .base import PeerController, horizon_signals, ipopt_status, symbolic_horizon

NAME = "rockit"
DIST = "rockit-meco"
IMPORT = "rockit"
INSTALL = "pip install 'ocp-toolbox[peers]'  (or: pip install rockit-meco)"
EXACT = True
DOCS = (
    "rockit examples mpc_example.py (Ocp, set_next/set_der, at_t0 == parameter, box, MultipleShooting, ipopt) "
    "and repeated_solve.py ('the faster way': ocp.to_function, warm started)"
)
HOW = "Ocp + MultipleShooting (IPOPT), ocp.to_function"


class RockitController(PeerController):
    """Receding-horizon MPC with one rockit ``Ocp``, called through its ``to_function`` CasADi function.

    The function takes the phase data and the guess as inputs; the guess is the previous answer
    (after a failed solve, the measured state held over the horizon and zero controls).
    """

    name = NAME

    def __init__(self, ocp: ot.OCP, horizon: int) -> None:
        import rockit

        super().__init__(ocp, horizon)
        H, nx, nu, npar = self.horizon, ocp.nx, ocp.nu, ocp.np
        step, stage, terminal = symbolic_horizon(ocp)
        r = rockit.Ocp(T=H * ocp.dt)
        x = r.state(nx)
        u = r.control(nu)
        x0 = r.parameter(nx)
        e = r.parameter(1, grid="control")  # phase ends after this step
        rs = r.parameter(1, grid="control")  # reset after this step
        f = r.parameter(1)  # terminal cost on the final state
        if npar:
            p = r.parameter(npar, grid="control")
            pe = r.parameter(npar, grid="control")
            pf = r.parameter(npar)
        else:
            p = pe = pf = ca.DM.zeros(0, 1)
        r.set_next(x, step(x, u, p, pe, rs))
        r.add_objective(r.sum(stage(x, u, p, pe, e)))
        r.add_objective(terminal(r.at_tf(x), pf, f))
        r.subject_to(r.at_t0(x) == x0)
        lb, ub = ocp.u_lb, ocp.u_ub
        for i in range(nu):
            if np.isfinite(lb[i]) or np.isfinite(ub[i]):
                r.subject_to(lb[i] <= (u[i] <= ub[i]))
        r.method(rockit.MultipleShooting(N=H))
        # Values before the problem is transcribed (rockit requires them); every call passes its own.
        sig = horizon_signals(ocp, 0, H)
        r.set_value(x0, ocp.initial_state)
        r.set_value(e, sig.ends.reshape(1, -1))
        r.set_value(rs, sig.resets.reshape(1, -1))
        r.set_value(f, sig.final)
        if npar:
            r.set_value(p, sig.stage.T)
            r.set_value(pe, sig.terminal.T)
            r.set_value(pf, sig.final_row)
        r.solver("ipopt", {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "expand": True})
        X = r.sample(x, grid="control")[1]
        Uc = r.sample(u, grid="control-")[1]
        inputs = [r.value(x0), r.sample(e, grid="control-")[1], r.sample(rs, grid="control-")[1], r.value(f)]
        names = ["x0", "ends", "resets", "final"]
        if npar:
            inputs += [r.sample(p, grid="control-")[1], r.sample(pe, grid="control-")[1], r.value(pf)]
            names += ["p", "p_end", "p_final"]
        inputs += [X, Uc]
        names += ["x_init", "u_init"]
        self.function = r.to_function("rockit_mpc", inputs, [X, Uc], names, ["x", "u"])
        self._rockit = r
        self.reset()

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm: tuple[np.ndarray, np.ndarray] | None = None

    def _stats(self) -> dict:
        """IPOPT's stats of the last call of the function ({} where there are none)."""
        try:
            return dict(self.function.stats())
        except RuntimeError:
            return {}

    def solve(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        """One call of the ``to_function`` function from ``x`` at global sample ``k``."""
        H, sig = self.horizon, horizon_signals(self.ocp, k, self.horizon)
        if self._warm is None:
            xw, uw = np.tile(x.reshape(-1, 1), (1, H + 1)), np.zeros((self.ocp.nu, H))
        else:
            xw, uw = self._warm
        args = [x, sig.ends.reshape(1, -1), sig.resets.reshape(1, -1), sig.final]
        if self.ocp.np:
            args += [sig.stage.T, sig.terminal.T, sig.final_row]
        try:
            X, U = self.function(*args, xw, uw)
        except RuntimeError:
            self._warm = None
            stats = self._stats()
            return np.full(self.ocp.nu, np.nan), ipopt_status(stats) if stats else ot.Status.NUMERICAL_ERROR
        status = ipopt_status(self._stats())
        X, U = np.array(X, dtype=float), np.array(U, dtype=float).reshape(self.ocp.nu, H)
        self._warm = (X, U) if status.success else None
        return U[:, 0], status


#: What :func:`peers.build` makes: ``CONTROLLER(ocp, horizon)``.
CONTROLLER = RockitController
