"""Backend ``ipopt-ms``: CasADi/IPOPT multiple shooting, open loop and receding horizon.

The general nonlinear backend and the exact optimum the others are measured against.
Over a horizon of ``H`` samples the decisions are the controls ``u_0..u_{H-1}`` and the
states ``x_1..x_H`` (``x_0`` is data), with a slack per place of each declared soft row; the
OCP's discrete step links them as equality constraints, the reset map is applied where a
phase ends inside the horizon, the terminal cost is charged at every phase end and at the
horizon's end and the control box is a variable bound. The constraint rows are inequality
rows where the horizon rule imposes them: the path rows of the states alone on
``x_1..x_H``, the mixed path rows on ``(x_j, u_j)``, the terminal rows on the state reached
at each phase end (before the reset) and on ``x_H`` where the terminal cost is charged, each
with its parameter row; a declared soft row may be violated by its slack ``s >= 0`` at the
price ``l1 s + l2 s**2`` per place, in the objective of every solve.

Each NLP is a CasADi ``nlpsol`` built once per *layout* (where the phase ends fall inside
the horizon, which depends on the start sample's offset in its phase) with the start state
and the time-varying parameters as NLP parameters: a re-solve only passes numbers. Layouts
are built on first use and cached, each build logged at INFO with its time on the
``ocp_toolbox.solvers.ipopt_ms`` logger; :meth:`IpoptMultipleShooting.prepare` builds them
all up front, so that no closed-loop call pays for one.

When the problem is linear-quadratic (affine dynamics and reset, quadratic costs and soft
prices, affine constraint rows: checked on the NLP with CasADi) IPOPT is told that its
Hessian and constraint Jacobians are constant, so it evaluates them once per solve.

When the hard solve ends without a usable answer (infeasible from the current state, but
also an iteration or time limit, a failed restoration, numerical trouble: anything except
a user interrupt), every finite side of every hard path and terminal row is softened by a
non-negative slack under an exact (L1) penalty (``soft_penalty``) and the problem re-solved
with its own iteration budget; the answer carries :attr:`ocp_toolbox.Status.SOFT_FALLBACK`
and the size of the violation in ``stats``, so a closed loop keeps running and the caller
can see what happened. A solve that ends without a usable answer returns the safe plan (see
:func:`ocp_toolbox.contract.solution.safe_solution`).

IPOPT's own options go in ``solver_options={...}``; the backend's own are keywords
(:class:`IpoptOptions`).

The NLP follows the horizon rule of :class:`ocp_toolbox.HorizonLayout` (walked with
:meth:`~ocp_toolbox.HorizonLayout.walk`, linking each step to its decision variable); on a
time-invariant OCP there is one layout. The parameter table enters only the NLP's parameter
vector, so :meth:`IpoptMultipleShooting.set_parameter_values` compiles nothing: it changes the
numbers passed at the next solve (and the cold-start targets, from one parameterised NLP).

The package, one job per module: :mod:`.status` (IPOPT's return statuses), :mod:`.options`
(the options and their checks), :mod:`.solver` (:class:`IpoptMultipleShooting`: IPOPT's part;
its controller is the toolbox's receding-horizon controller). The NLP of a layout, hard and
softened, is the contract's (:mod:`ocp_toolbox.model.shooting`), as are its starts and the
pipeline's attempt (:class:`ocp_toolbox.contract.shooting.MultipleShootingSolver`): shared with
the other NLP backends.
"""

from __future__ import annotations

from .options import IpoptOptions
from .solver import IpoptMultipleShooting
from .status import IPOPT_STATUS, ipopt_status

__all__ = ["IpoptMultipleShooting", "IpoptOptions", "IPOPT_STATUS", "ipopt_status"]
