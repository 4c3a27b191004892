"""python-control as a peer: the LQ MPC of its ``control.optimal`` module, as its MPC example writes it.

Formulation: python-control's documentation, "Optimization-based control" (``control.optimal``) and
its example "Model predictive control: aircraft model" (``mpc_aircraft``): a discrete-time
state-space system ``ct.ss(A, B, C, D, dt)``, ``opt.quadratic_cost(sys, Q, R)`` for the trajectory
cost and ``opt.quadratic_cost(sys, P, None)`` for the terminal cost, ``opt.input_range_constraint`` for
the box, ``timepts`` of the horizon, and ``opt.create_mpc_iosystem(...)``. The I/O system that
``create_mpc_iosystem`` returns solves the problem in its output function *and* again in its update
function (each calls ``compute_trajectory``), so a closed loop driven by
``ct.input_output_response`` solves twice per sample. Here the controller calls the
``OptimalControlProblem`` that ``create_mpc_iosystem`` builds (``opt.OptimalControlProblem``, the same
arguments) once per sample, ``compute_trajectory(x, initial_guess=...)`` with the previous inputs
shifted by one sample, which is what the I/O system's update does; this halves its time and changes
nothing else. The optimiser is scipy's default for the problem (SLSQP, finite-difference gradients),
its stopping tolerance tightened the documented way (``minimize_options={"ftol": 1e-10}``, passed
to ``scipy.optimize.minimize``): with scipy's default ``ftol = 1e-6`` the closed-loop cost stays
about 1e-4 relative off the optimum's (7.7e-5 over 10 samples from the nominal start, controls
2e-3 off), which is not solving the problem to optimality; at 1e-10 it is 2e-7 off, for about twice
the time per call.

It takes time-invariant problems only: ``integral_cost(x, u)`` has no time argument, and
``compute_trajectory`` always starts from ``timepts[0]``, so a reference that moves along the loop
and a phase end inside the horizon (the LIPM's footstep, the cart-pole's terminal cost at its phase
end) are out of its reach.
"""

from __future__ import annotations

import numpy as np

import ocp_toolbox as ot

from .base import PeerController, has_affine_terms

NAME = "python-control"
DIST = "control"
IMPORT = "control"
INSTALL = "pip install 'ocp-toolbox[peers]'  (or: pip install control)"
EXACT = True
DOCS = (
    "python-control docs 'Optimization-based control' and example mpc_aircraft: ss(A, B, C, D, dt), "
    "quadratic_cost, input_range_constraint, create_mpc_iosystem (its OptimalControlProblem called once a sample), "
    "minimize_options={'ftol': 1e-10}"
)
HOW = "optimal.OptimalControlProblem, scipy SLSQP ftol 1e-10"
#: scipy.optimize.minimize's options (SLSQP's ftol; its default 1e-6 stops short of the optimum).
MINIMIZE_OPTIONS = {"ftol": 1e-10}


def cannot_express(ocp: ot.OCP) -> str | None:
    """What keeps python-control's MPC example from writing ``ocp``: time variation, a non-LQ model or costs.

    Parameters
    ----------
    ocp : ot.OCP
        A problem of the comparison.

    Returns
    -------
    str or None
        The reasons, joined by ``"; "`` (None: the adapter writes ``ocp`` with ``ss`` and ``quadratic_cost``).
    """
    why = []
    if not ocp.time_invariant:
        why.append(
            "integral_cost(x, u) has no time argument and compute_trajectory always starts at timepts[0]: the phase "
            "end inside the horizon (terminal cost, reset) and a per-sample reference cannot be written"
        )
    f = ocp.features
    if not (f.affine_dynamics and f.quadratic_costs):
        why.append("this adapter writes the LQ formulation of the MPC example (ss + quadratic_cost)")
    elif not why and has_affine_terms(ocp):
        why.append("the costs or the model have affine terms; the adapter writes ss and quadratic_cost about zero")
    return "; ".join(why) or None


class PythonControlController(PeerController):
    """Receding-horizon MPC with python-control's ``OptimalControlProblem`` (scipy SLSQP)."""

    name = NAME

    def __init__(self, ocp: ot.OCP, horizon: int) -> None:
        import control as ct
        import control.optimal as opt

        super().__init__(ocp, horizon)
        why = cannot_express(ocp)
        if why:
            raise ot.UnsupportedProblemError(f"python-control: {why}")
        H, nx, nu = self.horizon, ocp.nx, ocp.nu
        model = ocp.affine_dynamics("python-control")
        sys = ct.ss(model.A, model.B, np.eye(nx), np.zeros((nx, nu)), ocp.dt)
        # quadratic_cost is x'Qx + u'Ru; the OCP's stage cost is dt * (1/2 z'Hz) and its terminal 1/2 x'H_T x.
        Hr = ocp.quadratic_running_cost("python-control").hessian
        Ht = ocp.quadratic_terminal_cost("python-control").hessian
        stage = opt.quadratic_cost(sys, 0.5 * ocp.dt * Hr[:nx, :nx], 0.5 * ocp.dt * Hr[nx:, nx:])
        if np.abs(Hr[:nx, nx:]).max(initial=0.0) > 0:
            raise ot.UnsupportedProblemError("python-control: quadratic_cost has no x-u cross term")
        terminal = opt.quadratic_cost(sys, 0.5 * Ht, None)
        lb = np.where(np.isfinite(ocp.u_lb), ocp.u_lb, -np.inf)
        ub = np.where(np.isfinite(ocp.u_ub), ocp.u_ub, np.inf)
        constraints = [opt.input_range_constraint(sys, lb, ub)]
        timepts = np.arange(H + 1) * ocp.dt  # H + 1 points: H steps, the last input unused (no cost, free)
        self.problem = opt.OptimalControlProblem(
            sys, timepts, stage, constraints, terminal_cost=terminal, minimize_options=dict(MINIMIZE_OPTIONS)
        )
        self.reset()

    def reset(self) -> None:
        """Forget the warm start."""
        self._guess: np.ndarray | None = None

    def solve(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        """One ``compute_trajectory`` from ``x`` (global sample ``k`` is not used: the problem is time-invariant)."""
        res = self.problem.compute_trajectory(x, initial_guess=self._guess, print_summary=False)
        inputs = np.asarray(res.inputs, dtype=float).reshape(self.ocp.nu, -1)
        ok = bool(res.success)
        # The I/O system's update: the inputs shifted by one sample, the last repeated.
        self._guess = np.hstack([inputs[:, 1:], inputs[:, -1:]]) if ok else None
        if ok:
            return inputs[:, 0], ot.Status.SOLVED
        status = int(getattr(res, "status", -1))
        return inputs[:, 0], ot.Status.ITERATION_LIMIT if status == 9 else ot.Status.NUMERICAL_ERROR


#: What :func:`peers.build` makes: ``CONTROLLER(ocp, horizon)``.
CONTROLLER = PythonControlController
