"""Backend ``cvxpy-mpc``: the same linear MPC as ``osqp-mpc``, written in cvxpy's modelling layer.

This is the seed paper's "CVX" comparator, made a fair one: the same horizon, costs,
constraints and phase resets as ``osqp-mpc``, posed as a cvxpy user would pose them:

- the sparse formulation (states and controls as variables, the dynamics as equality
  constraints) in vectorised expressions, costs in tracking form (:mod:`.model`);
- ``cp.Parameter`` objects for the measured state and for the reference, so that each problem
  is canonicalised once and re-solved with new parameter values (DPP compliant), and
  :meth:`~solvers.cvxpy_mpc.solver.CvxpyMPC.set_parameter_values` only assigns new values
  (unless the new table changes a problem's structure, e.g. a row's Jacobian that moves with
  the parameters, when the problems are built again);
- one problem per phase offset (the reset rows move with the offset), built lazily, or all at
  once by ``prepare()`` (each compilation is logged at INFO on the
  ``ocp_toolbox.solvers.cvxpy_mpc`` logger with its time);
- cvxpy's warm start (``warm_start=True``: cvxpy re-uses the solver's set-up and updates its data);
- an interior-point solver, CLARABEL (it ships with cvxpy), by default;
- direct re-solves (``direct_resolve=True``), the one part past cvxpy's public API, isolated in
  :mod:`.clarabel_direct`: after a problem's first solve a call updates only the rows of
  Clarabel's right-hand side that the measured state enters, once a check has shown that this
  gives ``Problem.solve``'s answers to the bit.

Each call runs the contract's plan pipeline (:mod:`ocp_toolbox.contract.pipeline`), whose one
backend method is :meth:`~solvers.cvxpy_mpc.solver.CvxpyMPC.attempt`. Only an ``optimal``
answer counts as solved (:mod:`.status`): an inaccurate one is re-solved with
``retry_qp_solver``. On infeasible hard rows a soft problem (every finite side of every hard path
and terminal row relaxed by a slack under the same exact L1 penalty as ``osqp-mpc``; declared
soft rows keep their prices) is solved and its answer flagged ``Status.SOFT_FALLBACK``.

The numbers come from the core's :func:`ocp_toolbox.lq.tables.linear_quadratic_data` and the
horizon's structure from :meth:`ocp_toolbox.OCP.horizon_layout`.
"""

from __future__ import annotations

from .options import CvxpyMPCOptions
from .solver import CvxpyMPC

__all__ = ["CvxpyMPC", "CvxpyMPCOptions"]
