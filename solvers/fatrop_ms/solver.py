"""The ``fatrop-ms`` solver: the multiple-shooting NLP of the contract, solved by fatrop over its detected stages."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ocp_toolbox.contract.capabilities import Capabilities
from ocp_toolbox.contract.shooting import MultipleShootingSolver, NLPKind
from ocp_toolbox.contract.shooting_options import SOFT_MAX_ITER, plugin_options
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import UnsupportedProblemError
from ocp_toolbox.model.problem import OCP

from .options import (
    FATROP_DEFAULTS,
    FATROP_WARM,
    FatropOptions,
    casadi_options,
    check_fatrop_options,
    unknown_keyword_message,
)
from .stages import StageError, stage_order
from .status import EXCEPTION, fatrop_status

__all__ = ["FatropMultipleShooting"]


class FatropMultipleShooting(MultipleShootingSolver):
    """Multiple shooting with fatrop (structure-exploiting interior point) over a horizon that may cross resets.

    The NLP, its layouts, starts, soft fallback and pricing are ``ipopt-ms``'s, written once in
    :class:`~ocp_toolbox.contract.shooting.MultipleShootingSolver`; fatrop takes the NLP's
    stages from its sparsity (CasADi's ``structure_detection="auto"``, the dynamics rows flagged
    as equalities) and solves it with a Riccati-based linear algebra, so its time grows linearly
    with the horizon.

    Parameters
    ----------
    ocp : OCP
        Any problem ``ipopt-ms`` takes (nonlinear dynamics, costs, reset, every kind of row).
    horizon : int, optional
        Horizon in samples; default :attr:`OCP.default_horizon` (one phase).
    **options
        The fields of :class:`~solvers.fatrop_ms.FatropOptions` (``FatropOptions.describe()``
        lists them): ``warm_start``, ``soft_fallback``, ``soft_penalty``, ``soft_max_iter``,
        ``initial_guess``, and ``solver_options``, fatrop's own options (e.g.
        ``solver_options={"tol": 1e-10, "max_iter": 100}``). A fatrop option given as a keyword of
        its own is refused with a message saying to put it in ``solver_options``.

    Raises
    ------
    SolverOptionError
        For an unknown option, a bad value, or a fatrop option CasADi's fatrop interface does not take.
    UnsupportedProblemError
        Where fatrop's structure detection does not find the stages of the NLP (with its reason).

    Notes
    -----
    CasADi's fatrop interface takes no multipliers as a starting point: a warm start is the
    shifted primal plan, solved with :data:`~solvers.fatrop_ms.options.FATROP_WARM` (a small
    initial barrier parameter and bound push). fatrop reports one return status for every failure;
    the iteration count tells the iteration limit from the rest
    (:func:`~solvers.fatrop_ms.status.fatrop_status`). The layout of sample 0 is compiled by the
    constructor, so a problem whose stages fatrop cannot detect is refused at once.
    """

    name = "fatrop-ms"
    description = (
        "CasADi/fatrop multiple shooting (structure-exploiting interior point; ipopt-ms's NLP, every kind of row)"
    )
    Options = FatropOptions
    capabilities = Capabilities()
    logger = logging.getLogger("ocp_toolbox.solvers.fatrop_ms")
    plugin = "fatrop"
    solver_label = "fatrop"
    exception_status = EXCEPTION
    options: FatropOptions

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        # fatrop detects the stages when its nlpsol is built: a problem it cannot take is refused here, not mid-loop.
        first = next(iter(self._layouts.values()))
        try:
            self._solver(first, "cold")
        except RuntimeError as exc:
            reason = str(exc).strip().splitlines()[-1]
            raise UnsupportedProblemError(
                f"{self.name}: fatrop's structure detection did not take the multiple-shooting NLP of "
                f"{self.ocp.name!r} ({reason}); use ipopt-ms, which solves the same NLP without it."
            ) from exc

    def configure(self, nlp: dict[str, Any]) -> None:
        """fatrop's options (defaults, the warm-start ones), checked; the soft solve's iteration limit."""
        opts = self.options
        user = plugin_options(opts.solver_options, "fatrop")
        self.fatrop_options_cold = {**FATROP_DEFAULTS, **user}
        self.fatrop_options_warm = {**FATROP_DEFAULTS, **FATROP_WARM, **user}
        check_fatrop_options(self.name, self.fatrop_options_warm, user)
        check_fatrop_options(self.name, self.fatrop_options_cold, user)
        hard_iter = self.fatrop_options_cold["max_iter"]
        soft_iter = opts.soft_max_iter
        if soft_iter is None:
            soft_iter = max(SOFT_MAX_ITER, int(hard_iter))
        self.soft_max_iter = int(soft_iter)
        self.fatrop_options_soft = {**self.fatrop_options_cold, "max_iter": self.soft_max_iter}
        self.hard_max_iter = int(hard_iter)

    def nlpsol_options(self, kind: NLPKind, lbg: np.ndarray, ubg: np.ndarray) -> dict[str, Any]:
        """fatrop's cold, warm or soft options, with the NLP's equality rows flagged for the structure detection."""
        fatrop = {"cold": self.fatrop_options_cold, "warm": self.fatrop_options_warm, "soft": self.fatrop_options_soft}
        return casadi_options(fatrop[kind], [bool(lo == hi) for lo, hi in zip(lbg.tolist(), ubg.tolist())])

    def plugin_order(self, nlp: dict[str, Any], kind: NLPKind) -> tuple[np.ndarray, np.ndarray] | None:
        """fatrop's stages (:func:`~solvers.fatrop_ms.stages.stage_order`); a problem none fits is refused."""
        try:
            return stage_order(nlp, self.horizon, self.ocp.nu, self.ocp.nx)
        except StageError as exc:
            raise UnsupportedProblemError(
                f"{self.name}: the {kind} multiple-shooting NLP of {self.ocp.name!r} does not fall into fatrop's "
                f"stages: {exc}; use ipopt-ms, which solves the same NLP without them."
            ) from exc

    def status_of(self, raw_status: str, iterations: int, soft: bool) -> Status:
        """fatrop's return status (:func:`~solvers.fatrop_ms.status.fatrop_status`) against that solve's limit."""
        return fatrop_status(raw_status, iterations, self.soft_max_iter if soft else self.hard_max_iter)

    def misplaced_option_message(self, key: str, value: Any) -> str:
        """What to give instead, where the keyword is one of the solver's own options (solver_options={...})."""
        return unknown_keyword_message(self.name, key, value)
