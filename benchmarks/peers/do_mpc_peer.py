"""do-mpc as a peer: a model and an MPC object, as its getting-started guide teaches, called by ``make_step``.

Formulation: do-mpc's "Getting started: MPC" guide (``do_mpc.model.Model``, ``set_variable`` for
``_x``, ``_u`` and ``_tvp``, ``set_rhs``, ``model.setup()``; ``do_mpc.controller.MPC(model)``,
``mpc.settings`` (``n_horizon``, ``t_step``, ``store_full_solution``,
``settings.supress_ipopt_output()``), ``mpc.set_objective(lterm=..., mterm=...)``, ``mpc.set_rterm``,
``mpc.bounds``, ``mpc.get_tvp_template`` / ``mpc.set_tvp_fun``, ``mpc.setup()``, ``mpc.x0`` +
``mpc.set_initial_guess()``, then ``u0 = mpc.make_step(x0)`` per sample), with the model type
``"discrete"`` of its discrete-time example (``examples/oscillating_masses_discrete``): the OCP's
model is a discrete step, so ``set_rhs`` takes it as ``x_next``. The horizon's per-sample data
(parameter rows, phase-end and reset flags) are time-varying parameters (``_tvp``) filled by the
tvp function from the current time; ``make_step`` advances that time by ``t_step`` per call, which
matches the global sample of the closed loop (checked at each call). The tvp function returns one
template per phase offset, filled when the controller is built (``set_tvp_fun``'s docstring example
returns templates filled beforehand the same way): filling the template entry by entry at every
call, the usual tvp function (``for k in range(n_horizon + 1): tvp_template["_tvp", k, name] =
...``), costs about 10 ms on the LIPM at horizon 60 (305 struct assignments), more than do-mpc's
solve. No input-change penalty: ``set_rterm(u=0)``, the OCP has none.

Status: ``mpc.solver_stats["return_status"]`` after each call (IPOPT's), mapped as ``ipopt-ms``
maps it.
"""

from __future__ import annotations

import numpy as np

import ocp_toolbox as ot

from .base import PeerController, horizon_signals, ipopt_status, symbolic_horizon

NAME = "do-mpc"
DIST = "do-mpc"
IMPORT = "do_mpc"
INSTALL = "pip install 'ocp-toolbox[peers]'  (or: pip install do-mpc)"
EXACT = True
DOCS = (
    "do-mpc 'Getting started: MPC' (Model, set_variable/_tvp, set_rhs, MPC, settings, set_objective, set_rterm, "
    "bounds, set_tvp_fun, set_initial_guess, make_step), model type 'discrete' as in "
    "examples/oscillating_masses_discrete"
)
HOW = "Model('discrete') + MPC (IPOPT), make_step"


class DoMPCController(PeerController):
    """Receding-horizon MPC with a do-mpc ``MPC`` object, one ``make_step`` per call.

    do-mpc keeps its own clock and warm start between calls; :meth:`reset` clears both, and a call
    at another sample than its clock's puts the clock there first.
    """

    name = NAME

    def __init__(self, ocp: ot.OCP, horizon: int) -> None:
        import do_mpc

        super().__init__(ocp, horizon)
        H, nx, nu, npar = self.horizon, ocp.nx, ocp.nu, ocp.np
        step, stage, terminal = symbolic_horizon(ocp)
        model = do_mpc.model.Model("discrete")
        x = model.set_variable(var_type="_x", var_name="x", shape=(nx, 1))
        u = model.set_variable(var_type="_u", var_name="u", shape=(nu, 1))
        end = model.set_variable(var_type="_tvp", var_name="end")  # a phase ends after this step
        rst = model.set_variable(var_type="_tvp", var_name="reset")  # the reset follows this step
        fin = model.set_variable(var_type="_tvp", var_name="final")  # terminal cost on the final state
        if npar:
            p = model.set_variable(var_type="_tvp", var_name="p", shape=(npar, 1))
            pe = model.set_variable(var_type="_tvp", var_name="p_end", shape=(npar, 1))
        else:
            import casadi as ca

            p = pe = ca.DM.zeros(0, 1)
        model.set_rhs("x", step(x, u, p, pe, rst))
        model.setup()

        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = H
        mpc.settings.t_step = ocp.dt
        mpc.settings.store_full_solution = False
        mpc.settings.supress_ipopt_output()
        # The final state's terminal cost reads the tvp of index H (filled with the final row and flag).
        mpc.set_objective(lterm=stage(x, u, p, pe, end), mterm=terminal(x, p, fin))
        mpc.set_rterm(u=0.0)
        lb, ub = ocp.u_lb, ocp.u_ub
        if np.isfinite(lb).any():
            mpc.bounds["lower", "_u", "u"] = np.where(np.isfinite(lb), lb, -1e20)
        if np.isfinite(ub).any():
            mpc.bounds["upper", "_u", "u"] = np.where(np.isfinite(ub), ub, 1e20)
        dt = ocp.dt

        def filled(sample: int):
            """A tvp template filled for the horizon from global sample ``sample``."""
            template = mpc.get_tvp_template()
            sig = horizon_signals(ocp, sample, H)
            for j in range(H + 1):
                last = j == H
                template["_tvp", j, "end"] = 0.0 if last else sig.ends[j]
                template["_tvp", j, "reset"] = 0.0 if last else sig.resets[j]
                template["_tvp", j, "final"] = sig.final if last else 0.0
                if npar:
                    template["_tvp", j, "p"] = sig.final_row if last else sig.stage[j]
                    template["_tvp", j, "p_end"] = sig.final_row if last else sig.terminal[j]
            return template

        # One filled template per phase offset, kept (set_tvp_fun's docstring example returns kept templates by
        # time the same way): filling do-mpc's struct entry by entry costs ~10 ms at H = 60, more than the solve.
        templates = {s: filled(s) for s in range(ocp.n_offsets)}

        def tvp_fun(t_now: float):
            k = int(round(float(np.asarray(t_now).reshape(-1)[0]) / dt))
            return templates[ocp.horizon_offset(k)]

        mpc.set_tvp_fun(tvp_fun)
        mpc.setup()
        self.mpc = mpc
        self.reset()

    def reset(self) -> None:
        """A new rollout: do-mpc's history and time reset, the initial guess set again from the nominal start."""
        self.mpc.reset_history()
        self.mpc.x0 = self.ocp.initial_state
        self.mpc.u0 = self._safe
        self.mpc.set_initial_guess()

    def solve(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        """One ``make_step`` from ``x`` at global sample ``k``."""
        mpc = self.mpc
        if int(round(float(np.asarray(mpc._t0).reshape(-1)[0]) / self.ocp.dt)) != k:
            # The closed loop skipped or repeated a sample: put do-mpc's clock (its tvp time) on k.
            mpc._t0 = np.array([k * self.ocp.dt])
        u0 = mpc.make_step(x.reshape(-1, 1))
        return np.asarray(u0, dtype=float).reshape(-1), ipopt_status(mpc.solver_stats)


#: What :func:`peers.build` makes: ``CONTROLLER(ocp, horizon)``.
CONTROLLER = DoMPCController
