"""TinyMPC as a peer: ``tinympc.TinyMPC().setup(A, B, Q, R, N, rho, u_min, u_max)``, then ``set_x0`` and ``solve``.

Formulation: the tinympc-python README, "Basic MPC workflow" (``solver.setup(A, B, Q, R, N,
rho=1.0)``, ``solver.set_x0(x0)``, ``solution = solver.solve()``, ``solution["controls"]``) and its
constrained example (``u_min``/``u_max`` given to ``setup``), with its documented defaults: ``rho =
1.0``, ``abs_pri_tol = abs_dua_tol = 1e-3``, ``max_iter = 1000``. ``N`` counts knot points, so a
horizon of ``H`` steps is ``N = H + 1``. ``A``, ``B`` are the OCP's discrete model and ``Q``, ``R`` the
Hessian of its discrete stage cost (``dt`` times the running cost, which TinyMPC writes as
``1/2 x'Qx + 1/2 u'Ru``); TinyMPC wants them diagonal.

TinyMPC is ADMM on the box with one precomputed Riccati gain, so two things differ from the exact
MPC: its tolerance, and its terminal cost, which it builds in rather than takes: the
infinite-horizon cost-to-go of ``Q + rho I``, ``R + rho I`` (its cache's ``Pinf``), which is not the
OCP's terminal weight for ``rho > 0`` (the constant gain is exact only for that terminal cost, so the
OCP's cannot be given). The row ``tinympc tol=1e-7`` (tolerances 1e-7, ``max_iter`` 100000) tells
the two apart: what remains there is the terminal cost.

TinyMPC keeps its ADMM iterates between solves (its warm start); :meth:`TinyMPCController.reset`
sets it up again, so each rollout starts from the same state. Its C++ core prints a line at every
converged solve whatever ``verbose`` says; the benchmark sends file descriptor 1 to ``/dev/null``
around its rollouts.
"""

from __future__ import annotations

from typing import Any

import numpy as np

import ocp_toolbox as ot

from .base import PeerController, has_affine_terms, quiet_stdout

NAME = "tinympc"
DIST = "tinympc"
IMPORT = "tinympc"
INSTALL = (
    "pip install --no-deps tinympc  (not in the 'peers' extra: its metadata pins scipy<1.12 for Python<3.13, "
    "which would pull numpy below 2 and break cvxpy; it runs with the scipy here)"
)
EXACT = False
DOCS = (
    "tinympc-python README 'Basic MPC workflow' (setup(A, B, Q, R, N, rho=1.0), set_x0, solve) with "
    "u_min/u_max, documented default tolerances"
)
HOW = "ADMM, documented defaults (rho 1, tol 1e-3)"
#: Prints on file descriptor 1 at every solve (the benchmark silences it around the rollouts).
PRINTS = True
#: The variants the benchmark runs: label -> (settings passed to setup, formulation in the report).
VARIANTS: dict[str, tuple[dict[str, Any], str]] = {
    "tinympc": ({}, HOW),
    "tinympc tol=1e-7": (
        {"abs_pri_tol": 1e-7, "abs_dua_tol": 1e-7, "max_iter": 100000},
        "ADMM, rho 1, tol 1e-7, max_iter 1e5",
    ),
}


def cannot_express(ocp: ot.OCP) -> str | None:
    """What TinyMPC's ``setup(A, B, Q, R, N)`` cannot take from ``ocp`` (None where it takes all of it).

    Parameters
    ----------
    ocp : ot.OCP

    Returns
    -------
    str or None
        Every reason that applies, ``"; "`` between them: a horizon that is not one LTI model, a
        nonlinear model, non-quadratic or non-diagonal costs, a reference or model offset.
    """
    why = []
    if not ocp.time_invariant:
        why.append(
            "one LTI model for the whole horizon: the phase end inside the horizon (the reset, the terminal cost "
            "there) cannot be written"
        )
    f = ocp.features
    if not f.affine_dynamics:
        why.append("linear dynamics only (x+ = A x + B u)")
    if not f.quadratic_costs:
        why.append("quadratic costs only")
    elif f.affine_dynamics and not why:
        H = ocp.quadratic_running_cost().hessian
        if np.abs(H - np.diag(np.diag(H))).max(initial=0.0) > 0:
            why.append("diagonal Q and R only (no cross terms)")
        if has_affine_terms(ocp, terminal=False):  # TinyMPC builds its own terminal cost
            why.append("the adapter writes regulation to zero (no reference, no model offset)")
    return "; ".join(why) or None


class TinyMPCController(PeerController):
    """Receding-horizon MPC with TinyMPC (ADMM), one ``set_x0`` + ``solve`` per call."""

    name = NAME

    def __init__(self, ocp: ot.OCP, horizon: int, settings: dict[str, Any] | None = None, label: str = NAME) -> None:
        super().__init__(ocp, horizon)
        why = cannot_express(ocp)
        if why:
            raise ot.UnsupportedProblemError(f"tinympc: {why}")
        self.name = label
        nx = ocp.nx
        model = ocp.affine_dynamics("tinympc")
        Hs = ocp.dt * ocp.quadratic_running_cost("tinympc").hessian  # the discrete stage cost, 1/2 z' Hs z
        self._setup_args = (model.A, model.B, Hs[:nx, :nx], Hs[nx:, nx:], self.horizon + 1)
        self._settings = dict(settings or {})
        self.reset()

    def reset(self) -> None:
        """Set TinyMPC up afresh (its ADMM iterates are its warm start between solves)."""
        import tinympc

        solver = tinympc.TinyMPC()
        with quiet_stdout():
            solver.setup(
                *self._setup_args,
                rho=1.0,
                u_min=np.asarray(self.ocp.u_lb, dtype=float),
                u_max=np.asarray(self.ocp.u_ub, dtype=float),
                **self._settings,
            )
        self.solver = solver

    def solve(self, x: np.ndarray, k: int) -> tuple[np.ndarray, ot.Status]:
        """One ``set_x0`` + ``solve`` from ``x`` (global sample ``k`` is not used: the problem is time-invariant)."""
        self.solver.set_x0(np.ascontiguousarray(x, dtype=float))
        solution = self.solver.solve()
        solved = bool(self.solver._solver.solution.solved)
        return np.asarray(solution["controls"], dtype=float), ot.Status.SOLVED if solved else ot.Status.ITERATION_LIMIT


def build(ocp: ot.OCP, horizon: int, variant: str = NAME) -> TinyMPCController:
    """The TinyMPC controller of ``ocp`` with ``horizon`` steps (``variant``: a key of :data:`VARIANTS`).

    Parameters
    ----------
    ocp : ot.OCP
    horizon : int
        Steps of the MPC's horizon.
    variant : str
        A key of :data:`VARIANTS`.

    Returns
    -------
    TinyMPCController
    """
    return TinyMPCController(ocp, horizon, VARIANTS[variant][0], variant)
