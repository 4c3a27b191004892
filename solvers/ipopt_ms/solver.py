"""The ``ipopt-ms`` solver: the multiple-shooting NLP of the contract, solved by IPOPT with its warm-start options."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ocp_toolbox.contract.capabilities import Capabilities
from ocp_toolbox.contract.shooting import MultipleShootingSolver, NLPKind
from ocp_toolbox.contract.shooting_options import SOFT_MAX_ITER, plugin_options
from ocp_toolbox.contract.status import Status
from ocp_toolbox.model.shooting import is_linear_quadratic

from .options import (
    IPOPT_DEFAULTS,
    IPOPT_LQ,
    IPOPT_WARM,
    IpoptOptions,
    casadi_options,
    check_ipopt_options,
    unknown_keyword_message,
)
from .status import NO_SOFTEN, ipopt_status

__all__ = ["IpoptMultipleShooting"]


class IpoptMultipleShooting(MultipleShootingSolver):
    """Multiple shooting with IPOPT over a horizon that may cross phase resets.

    Parameters
    ----------
    ocp : OCP
        Any problem of the toolbox (nonlinear dynamics, costs, reset, path constraints of the states
        and mixed ones, terminal constraints and declared soft rows allowed).
    horizon : int, optional
        Horizon in samples; default :attr:`OCP.default_horizon` (one phase).
    **options
        The fields of :class:`~solvers.ipopt_ms.IpoptOptions` (``IpoptOptions.describe()``
        lists them): ``warm_start``, ``soft_fallback``, ``soft_penalty``, ``soft_max_iter``,
        ``initial_guess``, ``linear_quadratic``, and ``solver_options``, IPOPT's own options
        (e.g. ``solver_options={"tol": 1e-10, "max_iter": 100}``). An IPOPT option given as a
        keyword of its own is refused with a message saying to put it in ``solver_options``.

    Raises
    ------
    SolverOptionError
        For an unknown option, a bad value, or an IPOPT option IPOPT rejects (named).

    Notes
    -----
    A solve given a warm start with multipliers (the controller's shifted plan) runs a second
    ``nlpsol`` of the same NLP with IPOPT's warm-start options (``warm_start_init_point yes``,
    bound pushes of 1e-8, ``mu_init 1e-5``, adaptive barrier); ``solver_options`` apply to
    both. IPOPT options cannot be changed after construction: build another solver.

    One NLP is compiled per layout (where the phase ends fall in the horizon), on first use or
    all at once by :meth:`prepare`; each compilation is logged at INFO on the
    ``ocp_toolbox.solvers.ipopt_ms`` logger with its time. On the LIPM with a horizon of 60,
    a closed loop that compiles as it goes pays about 0.2 s at each new phase offset.

    Constraint rows are imposed where the horizon rule of :class:`ocp_toolbox.HorizonLayout`
    imposes them (see :mod:`ocp_toolbox.model.shooting`): the path rows of the states alone on
    ``x_1..x_H``, the mixed rows on ``(x_j, u_j)``, the terminal rows on the state reached at
    each phase end (before the reset) and on ``x_H`` where the terminal cost is charged, each
    with its parameter row. A declared soft row is relaxed by a slack ``s >= 0`` per place,
    priced ``l1 s + l2 s**2`` in the objective of every solve.

    ``sol.x`` and ``sol.cost`` are those of the returned controls simulated on the OCP's
    discrete model (exactly :meth:`OCP.plan_cost`, the prices of the soft rows included).
    ``stats``: the shared keys (``iterations`` and ``solver_time`` summed over the hard and
    soft solves, ``solver_status`` IPOPT's return status of the last one, ``violation`` the
    largest violation of a hard row), ``warm_started``, ``dual_warm_started``, ``defect`` (the
    largest gap between that simulation and IPOPT's own state iterate), ``violation_per_sample``
    (of the hard rows imposed at each step); on a problem with soft rows ``soft_violation`` (the
    largest violation of a soft row); after a soft re-solve also the plan pipeline's
    ``hard_status`` (the toolbox status of the hard solve), ``hard_solver_status`` (IPOPT's),
    ``hard_iterations``, ``soft_solver_status``, ``soft_iterations``, and ``violation_sum`` and
    ``violated_samples``. The steps from IPOPT's answer to the returned plan (acceptance, soft
    re-solve, statuses, the safe plan) are those of :mod:`ocp_toolbox.contract.pipeline`; the NLP,
    its starts and the attempt are :class:`~ocp_toolbox.contract.shooting.MultipleShootingSolver`'s.
    """

    name = "ipopt-ms"
    description = "CasADi/IPOPT multiple shooting, open loop and receding horizon (nonlinear, every kind of row)"
    Options = IpoptOptions
    # Any model (nonlinear, discrete-time, using the parameters), with or without phases; every kind of row.
    capabilities = Capabilities()
    logger = logging.getLogger("ocp_toolbox.solvers.ipopt_ms")
    plugin = "ipopt"
    solver_label = "IPOPT"
    exception_status = "NonIpopt_Exception_Thrown"
    no_soften = NO_SOFTEN
    options: IpoptOptions

    def configure(self, nlp: dict[str, Any]) -> None:
        """IPOPT's options (defaults, warm-start ones, the constant-derivative ones where the NLP is LQ), checked."""
        opts = self.options
        self.user_ipopt_options: dict[str, Any] = plugin_options(opts.solver_options, "ipopt")
        if opts.linear_quadratic == "auto":
            self.linear_quadratic = is_linear_quadratic(nlp)
        else:
            self.linear_quadratic = bool(opts.linear_quadratic)
        base = dict(IPOPT_DEFAULTS)
        if self.linear_quadratic:
            base.update(IPOPT_LQ)
        self.ipopt_options_cold = {**base, **self.user_ipopt_options}
        self.ipopt_options_warm = {**base, **IPOPT_WARM, **self.user_ipopt_options}
        check_ipopt_options(self.name, self.ipopt_options_warm, self.user_ipopt_options)
        check_ipopt_options(self.name, self.ipopt_options_cold, self.user_ipopt_options)
        soft_iter = opts.soft_max_iter
        if soft_iter is None:
            hard_iter = self.ipopt_options_cold["max_iter"]
            soft_iter = max(SOFT_MAX_ITER, int(hard_iter)) if isinstance(hard_iter, (int, np.integer)) else None
        self.soft_max_iter = SOFT_MAX_ITER if soft_iter is None else int(soft_iter)
        self.ipopt_options_soft = {**self.ipopt_options_cold, "max_iter": self.soft_max_iter}

    def nlpsol_options(self, kind: NLPKind, lbg: np.ndarray, ubg: np.ndarray) -> dict[str, Any]:
        """IPOPT's cold, warm (``warm_start_init_point`` and small bound pushes) or soft options, quiet."""
        ipopt = {"cold": self.ipopt_options_cold, "warm": self.ipopt_options_warm, "soft": self.ipopt_options_soft}
        return casadi_options(ipopt[kind])

    def status_of(self, raw_status: str, iterations: int, soft: bool) -> Status:
        """IPOPT's return status through :data:`~solvers.ipopt_ms.status.IPOPT_STATUS`."""
        return ipopt_status(raw_status)

    def misplaced_option_message(self, key: str, value: Any) -> str:
        """What to give instead, where the keyword is one of the solver's own options (solver_options={...})."""
        return unknown_keyword_message(self.name, key, value)
