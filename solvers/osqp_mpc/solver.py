"""The ``osqp-mpc`` solver: a set-up QP per phase offset, vector updates and warm starts per call, soft fallback."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.contract.capabilities import LINEAR_QUADRATIC, Capabilities
from ocp_toolbox.contract.pipeline import Attempt, AttemptKind, PipelineSolver, PricedPlan, WarmStart
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError, UnsupportedProblemError
from ocp_toolbox.lq.tables import LinearQuadraticData, linear_quadratic_data
from ocp_toolbox.model.problem import OCP

from .condense import CondensedQP, condense
from .nonlinear import SQPDriver
from .offsets import QPOffset
from .options import OSQPMPCOptions
from .qp_workspace import QPWorkspace
from .sparse_qp import refusal as sparse_refusal
from .sqp import Iterate

__all__ = ["CondensedMPC", "QPWarmStart"]


#: What osqp-mpc takes: every problem whose expressions are twice differentiable (affine-quadratic ones
#: by the exact condensed QP, the others by SQP and the real-time iteration on the same QPs).
SMOOTH_PROBLEMS = Capabilities(
    needs=("smooth",),
    hints={"smooth": "SQP linearises every expression; write a kink as a smooth function or use a soft row"},
)


@dataclass(slots=True)
class QPWarmStart(WarmStart):
    """The linear MPC's warm start: a plan's controls and the plan start they were planned at."""

    start_sample: int
    U: np.ndarray  # (H, nu)


class CondensedMPC(PipelineSolver):
    """Condensed MPC across phase resets: the exact QP of affine-quadratic problems, SQP and RTI for the others.

    Parameters
    ----------
    ocp : OCP
        A problem whose dynamics, reset, costs and constraints are twice differentiable. One with
        affine dynamics and reset that do not use the parameters, convex quadratic costs and
        affine rows is solved by one condensed QP per call (the linear MPC); any other goes
        through SQP on condensed QPs of its linearisation (:mod:`solvers.osqp_mpc.sqp`): ``solve``
        to the KKT tolerance, the controller by the real-time iteration. A problem with a kink
        (``fabs``, ``fmax``, ``if_else``...) raises :class:`~ocp_toolbox.UnsupportedProblemError`.
    horizon : int, optional
        Horizon in samples (default one phase); it may cross phase ends.
    **options
        The fields of :class:`OSQPMPCOptions` (``OSQPMPCOptions.describe()`` lists them):
        ``qp_solver``, ``interface``, ``eps``, ``max_iter``, ``warm_start``,
        ``soft_penalty``, ``soft_quadratic``, ``soft_qp_solver``, ``box_tolerance``,
        ``row_tolerance`` and ``solver_options`` (the QP solver's own settings); for nonlinear
        problems also ``hessian``, ``kkt_tol``, ``sqp_max_iter``, ``sqp_iterations_per_call``,
        ``hessian_floor``, ``jit`` and ``initial_guess``.

    Attributes
    ----------
    qp_solver, soft_qp_solver : str
        The QP solvers of the hard and of the soft QP (``"auto"`` resolved).
    takes_guess : bool
        Whether the QP solver uses a primal guess (the others warm start from their own last solve).

    nonlinear : bool
        Whether the problem goes through SQP (it is not affine-quadratic).

    Notes
    -----
    Nonlinear problems: ``solve`` runs SQP to ``kkt_tol`` (``stats``: ``sqp_iterations``,
    ``qp_iterations``, ``kkt_residual``, ``line_search_steps``, ``merit_penalty``, ``hessian``;
    ``SOLVED`` only at the tolerance, ``ITERATION_LIMIT`` otherwise, with the safe plan). The
    controller's first call from a row runs SQP to convergence from ``initial_guess``; each later
    call is one real-time iteration (``sqp_iterations_per_call`` = 1) about the row's previous
    plan shifted by one sample, answered ``Status.REAL_TIME_ITERATE`` (``stats``:
    ``preparation_time`` (linearising, condensing and loading the QP's matrices), ``feedback_time``
    and ``kkt_residual_before``, the KKT residual of the plan the previous call answered with,
    under its own linearisation, NaN where none is known). A QP that fails about the shifted plan
    is followed, in the same call, by SQP to convergence from that plan (``stats["rti_qp_status"]``
    says why); only when that fails too does the controller fall back. ``ctrl.prepare(k)``
    between samples does the preparation ahead, so that ``ctrl(x, k)`` is the feedback alone.

    ``stats``: the shared keys (``iterations`` and ``solver_time`` summed over the hard and
    soft QP, ``solver_status`` the raw status of the last QP solved, ``violation`` the plan's
    largest violation of a hard row) and ``qp_solver``; for a problem with declared soft rows
    ``soft_violation``, the plan's largest violation of a soft row (its largest slack); after a
    soft re-solve also the plan pipeline's ``hard_status`` (the toolbox status of the hard QP),
    ``hard_solver_status``, ``hard_iterations``, ``soft_solver_status``, ``soft_iterations``
    and ``soft_qp_solver`` (:mod:`ocp_toolbox.contract.pipeline` runs the steps from a QP's
    answer to the returned plan).
    """

    name = "osqp-mpc"
    description = (
        "condensed MPC across phase resets: the exact QP of linear-quadratic problems, SQP and the real-time "
        "iteration for smooth nonlinear ones (OSQP, DAQP, or any QP solver by name via qpsolvers)"
    )
    Options = OSQPMPCOptions
    options: OSQPMPCOptions
    capabilities = SMOOTH_PROBLEMS
    logger = logging.getLogger("ocp_toolbox.solvers.osqp_mpc")
    # The linear MPC checks its rows in the condensed QP; SQP's converged answers meet them to kkt_tol, and a
    # real-time iterate is one QP step (its rows are those of the linearisation): not priced in the loop.
    certifies_rows = True

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        opts = self.options
        sparse = opts.stage_wise_qp
        if sparse and (why := sparse_refusal(ocp)):
            raise SolverOptionError(f"{self.name}: {why}.")
        # The stage-wise QP lives in the SQP driver: an affine-quadratic problem takes it too (its first QP answers).
        self.nonlinear: bool = sparse or LINEAR_QUADRATIC.refusal(self.name, ocp.features) is not None
        self.qp_workspace = QPWorkspace(opts, self.name, self._count_build, self.nonlinear)
        self.qp_solver: str = opts.qp_solver if sparse else self.qp_workspace.qp_solver
        self.soft_qp_solver: str = self.qp_workspace.soft_qp_solver
        self.interface: str = opts.interface
        self.takes_guess: bool = self.qp_workspace.takes_guess
        self.box_tolerance = float(opts.box_tolerance)
        self.row_tolerance = float(opts.row_tolerance)
        self._offsets: dict[int, QPOffset] = {}
        self._by_start: dict[int, QPOffset] = {}  # plan start -> its offset's QP (the hot path's look-up)
        self.WarmStart = Iterate if self.nonlinear else QPWarmStart
        self.sqp: SQPDriver | None = None
        if self.nonlinear:
            self.data: LinearQuadraticData | None = None
            self.sqp = SQPDriver(ocp, self.horizon, opts, self.qp_workspace, self.name, self._count_build)
        else:
            self.data = linear_quadratic_data(ocp, self.name)

    def _count_build(self) -> None:
        self.build_count += 1

    @property
    def hessian(self) -> str | None:
        """The QP Hessian SQP uses (``"gauss-newton"`` or ``"exact"``; ``None`` for the linear MPC's exact QP)."""
        return None if self.sqp is None else self.sqp.hessian

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Re-condense the prepared offsets on ``table``; their QP solvers stay (only vectors change).

        Where a path or terminal row's Jacobian depends on the parameters the QP matrices change
        with the table, so the offsets are set up again (on first use, or by :meth:`prepare`).
        """
        if self.sqp is not None:
            self.sqp.set_table(table)  # the linearisations read their parameter rows from the table
            return
        data = linear_quadratic_data(self.ocp, self.name, table)
        if data.constraint_matrices_vary:
            self._offsets, self._by_start = {}, {}  # the constraint matrix moves with the parameters: set up again
        else:
            for i, off in self._offsets.items():
                off.qp = condense(self.ocp, data, i, self.horizon)
                self.qp_workspace.minimiser_form(off)  # its map holds the rows' bounds and the linear term
        self.data = data

    # ------------------------------------------------------------------ set-up per offset
    def qp(self, start_sample: int) -> CondensedQP:
        """The condensed QP of phase offset ``start_sample`` (prepared on first use).

        For a nonlinear problem: the QP of its linearisation about the cold-start plan from the
        OCP's initial state (every SQP iteration and control call poses its own).
        """
        i = self.ocp.horizon_offset(start_sample)
        if self.sqp is not None:
            x0 = self.ocp.initial_state
            X, U = self.sqp.cold_start(x0, i)
            zero = np.zeros((self.horizon, self.ocp.nx))
            return self.sqp.workspace(i).linearize(X, U, zero, zero).qp
        return self.qp_offset(i).qp

    def _prepare(self, offsets: list[int]) -> str:
        """Set up the QP solvers (hard and soft) of ``offsets``; otherwise each offset is set up on first use."""
        if self.sqp is not None:
            for i in offsets:
                self.sqp.workspace(i)
            return f"{len(offsets)} phase offsets of the horizon model"
        for i in offsets:
            off = self.qp_offset(i)
            if off.qp.m_hard:
                self.qp_workspace.soft_adapter(off)
        return f"{len(self._offsets)} phase offsets"

    def qp_offset(self, i: int) -> QPOffset:
        """The set-up QP of phase offset ``i`` (linear MPC; set up on first use): what benchmarks time directly."""
        off = self._offsets.get(i)
        if off is not None:
            return off
        t0 = time.perf_counter()
        qp = condense(self.ocp, self.data, i, self.horizon)
        nc = qp.n_controls
        eig = np.linalg.eigvalsh(qp.P[:nc, :nc])  # the controls' block (a slack priced by l1 alone has none)
        if eig[0] <= 1e-12 * max(1.0, eig[-1]):
            raise UnsupportedProblemError(
                f"{self.name}: the condensed Hessian of {self.ocp.name!r} is not positive definite (smallest "
                f"eigenvalue {eig[0]:.3g}); the running cost needs a positive-definite control weight u^T R u."
            )
        off = self.qp_workspace.setup(qp, self.ocp.initial_state)
        off.stats["setup_time"] = time.perf_counter() - t0
        self._offsets[i] = off
        self.logger.info(
            "%s: set up the %s QP of phase offset %d (%d variables, %d rows) in %.3f s",
            self.name,
            self.qp_solver,
            i,
            qp.n,
            qp.m,
            off.stats["setup_time"],
        )
        return off

    # ------------------------------------------------------------------ the pipeline's attempt
    def _shifted_guess(self, ws: QPWarmStart, start: int) -> np.ndarray | None:
        """The warm start's controls moved to ``start`` (its tail extended by the last control), flat."""
        if ws.U.shape != (self.horizon, self.ocp.nu):
            return None
        shift = int(start) - ws.start_sample
        if not self.ocp.parameter_trajectory:
            shift %= self.ocp.N
        if not 0 <= shift < self.horizon:
            return None
        U = ws.U.reshape(-1)
        if shift == 0:
            return U
        nu = self.ocp.nu
        return np.concatenate([U[shift * nu :], np.tile(U[-nu:], shift)])

    def attempt(
        self,
        kind: AttemptKind,
        x0: np.ndarray,
        start: int,
        guess: Any,
        hard: Attempt | None = None,
        sample: int | None = None,
    ) -> Attempt:
        """The hard or the soft QP of ``start``'s phase offset (linear MPC), or SQP / the RTI (nonlinear)."""
        if self.sqp is not None:
            return self._sqp_attempt(x0, start, guess, sample)
        if hard is None:
            off = self._by_start.get(start)
            if off is None:  # the offset fixes the QP; the start, the warm start's shift
                off = self._by_start[start] = self.qp_offset(self.ocp.horizon_offset(start))
            flat = self._shifted_guess(guess, start) if guess is not None and self.takes_guess else None
            z, res, seconds = self.qp_workspace.solve_hard(off, x0, flat)
        else:
            off, flat = hard.context
            z, res, seconds = self.qp_workspace.solve_soft(off, x0, flat)
        violations = warm = None
        note = "the QP solve failed"
        if res.status.success:
            # The rows are exact in the condensed QP: measured there, not on a priced plan.
            U, violation, soft_violation = self.qp_workspace.accepted(off, z)
            if U is None:
                note = "the QP's answer is not finite, or lies outside the control box by more than box_tolerance"
            else:
                U = U.reshape(self.horizon, -1)
                violations = violation, soft_violation
                warm = QPWarmStart(start, U)
        else:
            U = None
        stats = {"qp_solver": self.qp_solver} if hard is None else {"soft_qp_solver": self.soft_qp_solver}
        # The first eight fields by position (U, status, raw_status, iterations, seconds, warm_start, stats, note):
        # keywords cost a fifth of the construction on the controller's path.
        return Attempt(
            U,
            res.status,
            res.raw_status,
            res.iterations,
            seconds,
            warm,
            stats,
            note,
            context=(off, flat),
            in_box=U is not None,
            violations=violations,
        )

    def has_soft_problem(self, hard: Attempt) -> bool:
        return self.sqp is None and QPWorkspace.has_soft(hard.context[0])

    def price(self, x0: np.ndarray, start: int, U: np.ndarray, attempt: Attempt) -> PricedPlan:
        """The linear MPC's plan from the condensed QP (``X = Phi x0 + Gamma U + e``); SQP's by the OCP's pricing."""
        if self.sqp is not None:
            priced = super().price(x0, start, U, attempt)
            it = attempt.warm_start
            if isinstance(it, Iterate):  # the iterate's nodes differ from the model's trajectory by the defects
                priced.stats["defect"] = float(np.abs(priced.X - it.X).max())
            return priced
        off = attempt.context[0]
        X, cost = off.qp.plan(x0, U.reshape(-1))
        # The attempt measured its rows on these controls already (QPWorkspace.accepted).
        violation, soft = attempt.violations or QPWorkspace.row_violations(off, U.reshape(-1))
        return PricedPlan(X, cost, violation, soft)

    def _sqp_attempt(self, x0: np.ndarray, start: int, guess: Any, sample: int | None) -> Attempt:
        """SQP to ``kkt_tol`` (``solve``), or the real-time iteration about the row's last plan (the controller's call
        at global ``sample``: the iterates carry global samples, so a plan shifts across phase ends too)."""
        sqp = self.sqp
        assert sqp is not None
        if sample is not None:
            it, status, stats = self._control_iterate(x0, sample, guess)
        else:
            moved = sqp.shifted(guess, start) if guess is not None else None
            if moved is None:
                it, status, stats = sqp.cold_iterate(x0, start)
            else:
                it, status, stats = sqp.sqp(x0, start, *moved, sqp.max_iter)
        U = None
        if it is not None and status.success and np.isfinite(it.U).all():
            U = it.U
        note = ""
        if status is Status.ITERATION_LIMIT:
            note = (
                f"SQP stopped after {stats['sqp_iterations']} iterations with KKT residual "
                f"{stats.get('kkt_residual', np.inf):.3g} > kkt_tol {sqp.kkt_tol:g}"
            )
        elif not status.success:
            note = f"the QP of SQP iteration {stats.get('sqp_iterations', 0)} failed ({status})"
        stats["qp_solver"] = self.qp_solver
        # A real-time iteration's stats are its QP's; an SQP run's sum its QPs' (qp_iterations, qp_time).
        return Attempt(
            U,
            status,
            str(stats.get("solver_status", stats.get("qp_status", ""))),
            int(stats.get("iterations", stats.get("qp_iterations", 0))),
            float(stats.get("solver_time", stats.get("qp_time", 0.0))),
            warm_start=it,
            stats=stats,
            note=note,
            resumable=sample is None,  # a later solve may go on from the last iterate
            in_box=U is not None,  # each QP's answer is clipped into the box, and checked finite above
        )

    def _control_iterate(self, x: np.ndarray, k: int, warm_start: Any) -> tuple[Iterate | None, Status, dict[str, Any]]:
        """The controller's iterate: one RTI step about the row's previous plan, else SQP to convergence."""
        sqp = self.sqp
        assert sqp is not None
        if warm_start is not None and 0 <= int(k) - warm_start.sample < self.horizon:
            it, status, stats = sqp.feedback(x, k, warm_start)
            if it is None:
                # The QP about the shifted plan failed: rather than the fallback, SQP to convergence now, from
                # that plan (or, where it is not finite, from the cold start, as the first call of a loop does).
                failed = {"rti_qp_status": str(status), "rti_feedback_time": stats.get("feedback_time")}
                moved = sqp.shifted(warm_start, k)
                if moved is not None and all(np.isfinite(a).all() for a in moved[:4]):
                    it, status, stats = sqp.sqp(x, k, *moved, sqp.max_iter)
                else:
                    it, status, stats = sqp.cold_iterate(x, k)
                stats.update(failed)
            return it, status, stats
        return sqp.cold_iterate(x, k)

    def prepare_plan(self, warm_start: Any, k: int) -> Any:
        """The real-time iteration's preparation for global sample ``k`` (nonlinear problems; see the class notes)."""
        if self.sqp is not None and isinstance(warm_start, Iterate):
            return self.sqp.prepare(warm_start, k)
        return warm_start
