"""Backend ``osqp-mpc``: condensed linear MPC, OSQP by default, any QP solver by name.

The decisions are the controls over the horizon; the planned states are affine in them,
``X = Phi x0 + Gamma U + e``, with the phase resets that fall inside the horizon built in
(see :mod:`solvers.osqp_mpc.condense`). The control box is the QP's variable bounds, the
path constraints are inequality rows, the reference enters the linear term.

Hot path. Everything but three vectors depends only on where the phase boundaries fall in
the horizon, i.e. on the phase offset ``k % N``. So one QP solver is set up per offset
(lazily, or all at once with :meth:`CondensedMPC.prepare`) and a control call only
evaluates ``q = F x0 + q0`` and the row bounds into preallocated buffers, hands them to
the set-up solver and warm starts it: no matrix is rebuilt and nothing is refactorized.

Infeasibility. When the hard QP has no solution (e.g. a velocity constraint that cannot
be met from the measured state), the same solver re-solves a soft QP in which every row
gets a slack ``s >= 0`` priced by the exact L1 penalty ``soft_penalty * sum(s)`` (plus a
small ``soft_quadratic`` term so that dense solvers see a positive-definite Hessian). The
answer is flagged ``Status.SOFT_FALLBACK`` and the violation reported in
``Solution.stats``. The control box is never softened: every returned plan lies in it.

Parameters at run time. :meth:`CondensedMPC.set_parameter_values` re-condenses the
prepared offsets with the new table and keeps their set-up QP solvers: the reference enters
only ``q0`` and the row bounds, which are handed to the solver at every call anyway. (Only a
path-constraint Jacobian that depends on the parameters changes a QP matrix; then the
offsets are set up again.) A time-invariant OCP has one offset.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ocp_toolbox.errors import SolverOptionError, UnsupportedProblemError
from ocp_toolbox.lq import LinearQuadraticData, linear_quadratic_data
from ocp_toolbox.problem import OCP
from ocp_toolbox.solver import RowwiseController, Solution, Solver, check_options, safe_control
from ocp_toolbox.status import Status

from .backends import QPBackend, QPResult, make_backend, qp_solver_names
from .condense import CondensedQP, condense

__all__ = ["CondensedMPC", "CondensedMPCController", "CondensedQP", "condense", "linear_quadratic_data"]

_OPTIONS: dict[str, Any] = {
    "qp_solver": "osqp",
    "interface": "direct",
    "eps": 1e-7,
    "max_iter": 10000,
    "warm_start": True,
    "soft_penalty": 1e3,
    "soft_quadratic": 1.0,
    "soft_qp_solver": "auto",
    "box_tolerance": 1e-6,
    "row_tolerance": 1e-4,
    "solver_options": None,
}


@dataclass
class _Offset:
    """Everything prepared for one phase offset: the QP, its set-up solver(s) and the work buffers."""

    qp: CondensedQP
    hard: QPBackend
    q: np.ndarray
    l: np.ndarray
    u: np.ndarray
    shift: np.ndarray
    soft: QPBackend | None = None
    soft_q: np.ndarray | None = None
    soft_l: np.ndarray | None = None
    soft_u: np.ndarray | None = None
    stats: dict[str, Any] = field(default_factory=dict)


class CondensedMPC(Solver):
    """Condensed linear MPC across phase resets, one set-up QP solver per phase offset.

    Parameters
    ----------
    ocp : OCP
        A problem with affine dynamics and reset, convex quadratic costs and path
        constraints affine in the state (the LIPM); anything else raises
        :class:`~ocp_toolbox.UnsupportedProblemError` saying why.
    horizon : int, optional
        Horizon in samples (default one phase); it may cross phase ends.
    qp_solver : str
        ``"osqp"`` (default), ``"daqp"``, ``"proxqp"`` (these three through their own
        APIs, set up once per offset and warm started), or any other solver name
        qpsolvers offers here (``quadprog``, ``piqp``, ``clarabel``, ...; set up at each
        call by qpsolvers). :func:`qp_solver_names` lists them.
    interface : {"direct", "qpsolvers"}
        ``"qpsolvers"`` routes even osqp/daqp/proxqp through qpsolvers (same formulation).
    eps : float
        Tolerance of iterative QP solvers (OSQP, ProxQP, PIQP, Clarabel, SCS).
    max_iter : int
        Iteration limit of the QP solver.
    warm_start : bool
        Warm start. The direct adapters (OSQP, DAQP, ProxQP) start from their own last
        solution of the same offset (one phase earlier; on a periodic gait a better guess
        than the shifted previous plan); qpsolvers backends get the previous plan shifted by
        one step as ``initvals``. ``False`` turns OSQP's warm starting off and passes no guess.
    soft_penalty : float
        Weight of the exact L1 penalty on row violations in the soft re-solve, per unit of
        ``h``. It must exceed the largest constraint multiplier for the soft QP to return
        the hard optimum whenever that exists; on the LIPM the multipliers stay near 10.
    soft_quadratic : float
        Small quadratic weight on the slacks (keeps dense solvers' Hessian positive definite).
    soft_qp_solver : str
        QP solver of the soft re-solve; ``"auto"`` (default) takes DAQP when the main solver is
        OSQP and DAQP is installed (OSQP's ADMM often hits its iteration limit on the nearly-LP
        exact-penalty QP), else the main solver.
    box_tolerance : float
        A QP answer further than this outside the control box counts as a failed solve;
        answers within it are clipped into the box.
    row_tolerance : float
        A hard answer violating a row by more than this is treated as failed (re-solved softly).
    solver_options : dict, optional
        Extra settings passed to the QP solver as they are.
    """

    name = "osqp-mpc"
    description = "condensed linear MPC across phase resets (OSQP, or any QP solver by name via qpsolvers)"

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon)
        opts = check_options(self.name, options, _OPTIONS)
        names = qp_solver_names()
        solver = opts["qp_solver"]
        if not isinstance(solver, str) or solver not in names:
            raise SolverOptionError(
                f"{self.name}: qp_solver {solver!r} is not available here; choose one of {', '.join(names)} "
                "(install more with pip install 'ocp-toolbox[qp]')."
            )
        soft = opts["soft_qp_solver"]
        if soft == "auto":
            # OSQP's ADMM needs thousands of iterations (or fails) on the exact-penalty QP, whose slack
            # costs make it nearly an LP; an active-set solver settles it in a few, so prefer DAQP there.
            soft = "daqp" if solver == "osqp" and "daqp" in names else solver
        if not isinstance(soft, str) or soft not in names:
            raise SolverOptionError(
                f"{self.name}: soft_qp_solver {soft!r} is not available here; choose one of {', '.join(names)} "
                "or 'auto'."
            )
        self.soft_qp_solver: str = soft
        if opts["interface"] not in ("direct", "qpsolvers"):
            raise SolverOptionError(
                f"{self.name}: interface must be 'direct' or 'qpsolvers'; got {opts['interface']!r}."
            )
        for key in ("eps", "soft_penalty", "soft_quadratic", "box_tolerance", "row_tolerance"):
            value = opts[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise SolverOptionError(f"{self.name}: {key} must be a positive finite number; got {value!r}.")
        if (
            isinstance(opts["max_iter"], bool)
            or not isinstance(opts["max_iter"], (int, np.integer))
            or opts["max_iter"] < 1
        ):
            raise SolverOptionError(f"{self.name}: max_iter must be a positive integer; got {opts['max_iter']!r}.")
        extra = opts["solver_options"]
        if extra is not None and not isinstance(extra, dict):
            raise SolverOptionError(f"{self.name}: solver_options must be a dict of solver settings; got {extra!r}.")
        self.options = opts
        self.qp_solver: str = solver
        self.interface: str = opts["interface"]
        self._solver_options: dict[str, Any] = dict(extra or {})
        self.data: LinearQuadraticData = linear_quadratic_data(ocp, self.name)
        self._offsets: dict[int, _Offset] = {}
        if (ocp.u_lb > ocp.u_ub).any():
            raise UnsupportedProblemError(f"{self.name}: the control box of {ocp.name!r} is empty (u_lb > u_ub).")

    @classmethod
    def check_problem(cls, ocp: OCP) -> None:
        """Raise :class:`UnsupportedProblemError` unless ``ocp`` is affine with convex quadratic costs."""
        linear_quadratic_data(ocp, cls.name)

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Re-condense the prepared offsets on ``table``; their QP solvers stay (only vectors change)."""
        data = linear_quadratic_data(self.ocp, self.name, table)
        if data.path_jacobian_varies:
            self._offsets = {}  # the constraint matrix moves with the parameters: set the offsets up again
        else:
            for i, off in self._offsets.items():
                off.qp = condense(self.ocp, data, i, self.horizon)
        self.data = data

    # ------------------------------------------------------------------ set-up per offset
    def qp(self, start_sample: int) -> CondensedQP:
        """The condensed QP of phase offset ``start_sample`` (prepared on first use)."""
        return self._offset(self.ocp.phase_sample(start_sample)).qp

    def prepare(self, offsets: Any = None) -> float:
        """Set up the QP solvers of ``offsets`` (default all ``N``) now, outside any timed loop.

        Returns
        -------
        float
            Wall time spent, in seconds.
        """
        t0 = time.perf_counter()
        for i in range(self.ocp.n_offsets) if offsets is None else offsets:
            self._offset(self.ocp.phase_sample(i))
        return time.perf_counter() - t0

    def _backend(self, P: np.ndarray, q, lb, ub, C, l, u, solver: str | None = None) -> QPBackend:
        solver = solver or self.qp_solver
        self.build_count += 1
        options = dict(self._solver_options) if solver == self.qp_solver else {}
        if solver == "osqp" and self.interface == "direct" and not self.options["warm_start"]:
            options.setdefault("warm_starting", False)
        return make_backend(
            solver,
            self.interface,
            P,
            q,
            lb,
            ub,
            C,
            l,
            u,
            self.options["eps"],
            self.options["max_iter"],
            options,
        )

    def _offset(self, i: int) -> _Offset:
        off = self._offsets.get(i)
        if off is not None:
            return off
        t0 = time.perf_counter()
        qp = condense(self.ocp, self.data, i, self.horizon)
        eig = np.linalg.eigvalsh(qp.P)
        if eig[0] <= 1e-12 * max(1.0, eig[-1]):
            raise UnsupportedProblemError(
                f"{self.name}: the condensed Hessian of {self.ocp.name!r} is not positive definite (smallest "
                f"eigenvalue {eig[0]:.3g}); the running cost needs a positive-definite control weight u^T R u."
            )
        x0 = self.ocp.initial_state
        q = qp.linear_term(x0)
        l, u = qp.row_bounds(x0)
        hard = self._backend(qp.P, q, qp.lb, qp.ub, qp.C, l, u)
        off = _Offset(qp, hard, q, l, u, np.empty(qp.m))
        off.stats["setup_time"] = time.perf_counter() - t0
        self._offsets[i] = off
        return off

    def _soft_backend(self, off: _Offset) -> QPBackend:
        """The soft QP of an offset: slack ``s >= 0`` per row, ``l - s <= C U``, ``C U - s <= u``."""
        if off.soft is None:
            qp = off.qp
            n, m = qp.n, qp.m
            P = np.zeros((n + m, n + m))
            P[:n, :n] = qp.P
            P[n:, n:] = self.options["soft_quadratic"] * np.eye(m)
            eye = np.eye(m)
            C = np.vstack([np.hstack([qp.C, eye]), np.hstack([qp.C, -eye])])
            off.soft_q = np.concatenate([off.q, np.full(m, float(self.options["soft_penalty"]))])
            off.soft_l = np.concatenate([off.l, np.full(m, -np.inf)])
            off.soft_u = np.concatenate([np.full(m, np.inf), off.u])
            lb = np.concatenate([qp.lb, np.zeros(m)])
            ub = np.concatenate([qp.ub, np.full(m, np.inf)])
            off.soft = self._backend(P, off.soft_q, lb, ub, C, off.soft_l, off.soft_u, self.soft_qp_solver)
        return off.soft

    # ------------------------------------------------------------------ the hot path
    def _update_vectors(self, off: _Offset, x0: np.ndarray) -> None:
        qp = off.qp
        np.matmul(qp.F, x0, out=off.q)
        off.q += qp.q0
        if qp.m:
            np.matmul(qp.Lx, x0, out=off.shift)
            np.subtract(qp.l0, off.shift, out=off.l)
            np.subtract(qp.u0, off.shift, out=off.u)

    def _accept(self, off: _Offset, z: np.ndarray | None) -> tuple[np.ndarray | None, float]:
        """Controls of a QP answer clipped into the box, and the largest row violation; ``None`` if unusable."""
        qp = off.qp
        if z is None:
            return None, np.inf
        U = np.asarray(z[: qp.n], dtype=float)
        # Clip into the box; the clipping distance is NaN for NaN or infinite entries, so one test covers all.
        V = np.maximum(U, qp.lb)
        np.minimum(V, qp.ub, out=V)
        if not np.abs(U - V).max() <= self.options["box_tolerance"]:
            return None, np.inf
        U = V
        if qp.m:
            r = qp.C @ U
            viol = max(0.0, float(np.max(off.l - r)), float(np.max(r - off.u)))
        else:
            viol = 0.0
        return U, viol

    def _solve_qp(
        self, off: _Offset, x0: np.ndarray, guess: np.ndarray | None
    ) -> tuple[np.ndarray | None, Status, dict[str, Any]]:
        """Solve the hard QP of an offset from ``x0``; on failure the soft QP. Returns ``(U, status, stats)``."""
        self._update_vectors(off, x0)
        res: QPResult = off.hard.solve(off.q, off.l, off.u, guess)
        U, viol = self._accept(off, res.z)
        stats: dict[str, Any] = {"iterations": res.iterations, "qp_status": res.raw_status}
        if U is not None and viol <= self.options["row_tolerance"]:
            stats["violation"] = viol
            return U, res.status, stats
        if not off.qp.m:
            stats["violation"] = 0.0
            return None, res.status if not res.status.success else Status.NUMERICAL_ERROR, stats
        soft = self._soft_backend(off)
        off.soft_q[: off.qp.n] = off.q
        off.soft_l[: off.qp.m] = off.l
        off.soft_u[off.qp.m :] = off.u
        sguess = None if guess is None or not soft.takes_guess else np.concatenate([guess, np.zeros(off.qp.m)])
        sres = soft.solve(off.soft_q, off.soft_l, off.soft_u, sguess)
        U, viol = self._accept(off, sres.z)
        stats.update(
            {
                "hard_status": res.status.value,
                "soft_iterations": sres.iterations,
                "soft_qp_status": sres.raw_status,
                "soft_qp_solver": self.soft_qp_solver,
                "violation": viol,
            }
        )
        if U is None:
            return None, sres.status if not sres.status.success else Status.NUMERICAL_ERROR, stats
        if viol <= self.options["row_tolerance"]:
            # The hard solve failed although the constraints can be met: the exact penalty's answer
            # is the hard optimum, but reached the long way round.
            return U, Status.SOLVED_INACCURATE, stats
        return U, Status.SOFT_FALLBACK, stats

    # ------------------------------------------------------------------ Solver API
    def _shifted_guess(self, warm_start: Any, start_sample: int) -> np.ndarray | None:
        if not self.options["warm_start"] or not isinstance(warm_start, dict) or "u" not in warm_start:
            return None
        U = np.asarray(warm_start["u"], dtype=float).reshape(-1)
        if U.shape != (self.horizon * self.ocp.nu,) or not np.isfinite(U).all():
            return None
        shift = (int(start_sample) - int(warm_start.get("start_sample", start_sample))) % self.ocp.N
        if shift >= self.horizon:
            return None
        nu = self.ocp.nu
        if shift == 0:
            return U
        return np.concatenate([U[shift * nu :], np.tile(U[-nu:], shift)])

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        i = int(start_sample) % self.ocp.N
        off = self._offset(self.ocp.phase_sample(i))
        guess = self._shifted_guess(warm_start, i) if off.hard.takes_guess else None
        U, status, stats = self._solve_qp(off, x0, guess)
        stats["qp_solver"] = self.qp_solver
        if U is None:
            U = np.tile(safe_control(self.ocp), self.horizon)
            stats["note"] = "the QP solve failed; the plan holds the safe control (zero projected onto the box)"
        X, cost = off.qp.plan(x0, U)
        solve_time = time.perf_counter() - t0
        return Solution(
            X,
            U.reshape(self.horizon, self.ocp.nu),
            cost,
            status,
            solve_time,
            stats=stats,
            warm_start={"u": U, "start_sample": i} if status.success else None,
            start_sample=i,
        )

    def controller(self) -> CondensedMPCController:
        """Lean receding-horizon feedback on the set-up QPs (see :class:`CondensedMPCController`)."""
        return CondensedMPCController(self)


class CondensedMPCController(RowwiseController):
    """Receding-horizon control on the per-offset set-up QPs: update vectors, warm start, solve, apply ``u_0``.

    Each row of a batch keeps its previous plan, used as a shifted warm start and, when a
    solve fails, as the fallback (its next control, else the safe control), reported
    ``Status.SAFE_FALLBACK``. ``last_stats`` holds the QP figures of the last call's rows.
    """

    def __init__(self, solver: CondensedMPC) -> None:
        self.solver = solver
        self.ocp = solver.ocp
        self._nu = solver.ocp.nu
        self._nx = solver.ocp.nx
        self._period = solver.ocp.n_offsets
        self._guess = bool(solver.options["warm_start"])
        self._safe = safe_control(solver.ocp)
        self.reset()

    def reset(self) -> None:
        """Forget the stored plans (call before a rollout)."""
        self._plans: dict[int, tuple[int, np.ndarray]] = {}
        self.last_status = ()
        self.last_stats: list[dict[str, Any]] = []

    def _row(self, x: np.ndarray, k: int, b: int) -> tuple[np.ndarray, Status]:
        solver = self.solver
        off = solver._offsets.get(k % self._period)
        if off is None:
            off = solver._offset(k % self._period)
        plan = self._plans.get(b)
        guess = None
        if self._guess and off.hard.takes_guess and plan is not None and plan[0] == k - 1:
            U = plan[1]
            guess = np.concatenate([U[self._nu :], U[-self._nu :]])
        U, status, stats = solver._solve_qp(off, x, guess)
        self.last_stats.append(stats)
        if U is not None:
            self._plans[b] = (k, U)
            return U[: self._nu].copy(), status
        if plan is not None and 0 <= k - plan[0] < solver.horizon:
            j = k - plan[0]
            return plan[1][j * self._nu : (j + 1) * self._nu].copy(), Status.SAFE_FALLBACK
        return self._safe.copy(), Status.SAFE_FALLBACK

    def __call__(self, x: Any, k: int) -> np.ndarray:
        """Control for ``x`` (``(nx,)`` or ``(B, nx)``) at global sample ``k``."""
        self.last_stats = []
        return super().__call__(x, k)

    def _fallback(self, b: int, k: int) -> np.ndarray:
        plan = self._plans.get(b)
        if plan is not None and 0 <= k - plan[0] < self.solver.horizon:
            j = k - plan[0]
            return plan[1][j * self._nu : (j + 1) * self._nu].copy()
        return self._safe.copy()
