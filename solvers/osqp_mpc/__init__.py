"""Backend ``osqp-mpc``: condensed MPC, OSQP by default, any QP solver by name.

Two paths, chosen by the problem's structure (``CondensedMPC.nonlinear``): a problem with affine
dynamics and reset that do not use the parameters, convex quadratic costs and affine rows is
solved by one exact condensed QP per call, described below; any other twice-differentiable
problem goes through SQP and the real-time iteration on condensed QPs of its linearisation
(:mod:`solvers.osqp_mpc.nonlinear`, :mod:`solvers.osqp_mpc.sqp`, :mod:`solvers.osqp_mpc.linearize`),
with the same QP adapters and soft fallback.

Linear-quadratic problems. The decisions are the controls over the horizon; the planned states are affine in them,
``X = Phi x0 + Gamma U + e``, with the phase resets that fall inside the horizon built in
(see :mod:`solvers.osqp_mpc.condense`). The control box is the QP's variable bounds, the
reference enters the linear term, and every constraint row is an inequality (or equality) row
of ``U`` where the horizon rule imposes it: path rows of the states alone on ``x_1..x_H``,
mixed path rows on ``(x_j, u_j)``, terminal rows wherever the terminal cost is charged (at
phase ends before the reset, at the horizon's end). A declared soft row gets a slack
``s >= 0`` per place, priced ``l1 s + l2 s^2`` in the QP as the problem declares it (a row
priced by ``l1`` alone leaves its slack without curvature: OSQP, DAQP and ProxQP take that QP,
a solver that needs a positive-definite Hessian, such as quadprog, fails on it and the plan is
the safe one).

Hot path. Everything but three vectors depends only on where the phase boundaries fall in
the horizon, i.e. on the phase offset ``k % N`` (on the start ``min(k, K - 1)`` for a
time-invariant problem with a parameter trajectory of ``K`` rows, whose rows move with the
start). So one QP solver is set up per offset
(lazily on first use, or all at once, with the soft QPs, by :meth:`CondensedMPC.prepare`;
each set-up is logged at INFO on the ``ocp_toolbox.solvers.osqp_mpc`` logger with its time)
and a control call only evaluates ``q = F x0 + q0`` and the row bounds into preallocated
buffers, hands them to the set-up solver and warm starts it: no matrix is rebuilt and
nothing is refactorized. The receding-horizon controller calls
:meth:`CondensedMPC.control_plan` (the plan pipeline's), the plan's controls without its states and cost.

Infeasibility. When the hard QP has no solution (e.g. a velocity constraint that cannot
be met from the measured state), the same solver re-solves a soft QP in which every hard row
(path, mixed or terminal) gets a slack ``t >= 0`` priced by the exact L1 penalty
``soft_penalty * sum(t)`` plus a small ``soft_quadratic`` term so that dense solvers see a
positive-definite Hessian (the declared soft rows keep their own slacks and prices). The
answer is flagged ``Status.SOFT_FALLBACK`` and the violation reported in
``Solution.stats``. The control box is never softened: every returned plan lies in it. When no QP gives a
usable answer, the solution is the safe plan (see :func:`ocp_toolbox.contract.solution.safe_solution`).

Parameters at run time. :meth:`CondensedMPC.set_parameter_values` re-condenses the
prepared offsets with the new table and keeps their set-up QP solvers: the reference enters
only ``q0`` and the row bounds, which are handed to the solver at every call anyway. (Only a
path or terminal row's Jacobian that depends on the parameters changes a QP matrix; then the
offsets are set up again.) A time-invariant OCP has one offset (one per row of a parameter
trajectory).
"""

from __future__ import annotations

from .options import OSQPMPCOptions
from .solver import CondensedMPC

__all__ = ["CondensedMPC", "OSQPMPCOptions"]
