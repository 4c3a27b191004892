"""The ``ipopt-ms`` solver: layouts built per phase offset, warm starts, the soft fallback, the plan's pricing."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.contract.capabilities import Capabilities
from ocp_toolbox.contract.controllers import ControlPlan, RecedingHorizonController
from ocp_toolbox.contract.options import SolverOptions
from ocp_toolbox.contract.solution import (
    Solution,
    check_finite,
    guessed_plan,
    plan_violations,
    safe_control,
    safe_solution,
    solver_stats,
)
from ocp_toolbox.contract.solver import Solver
from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.model.buffered import BufferedFunction
from ocp_toolbox.model.constraints import violation
from ocp_toolbox.model.pricing import soft_penalty_of
from ocp_toolbox.model.problem import OCP

from .nlp import Layout, SoftLayout, build_layout, is_linear_quadratic, layout_expressions, row_plan
from .options import (
    IPOPT_DEFAULTS,
    IPOPT_LQ,
    IPOPT_WARM,
    SOFT_MAX_ITER,
    IpoptOptions,
    casadi_options,
    check_ipopt_options,
    ipopt_names,
    own_option_names,
    unknown_keyword_message,
)
from .status import NO_SOFTEN, ipopt_status

__all__ = ["IpoptMultipleShooting"]

# Stats that describe an IPOPT iterate's plan; a failed solve answers with the safe plan instead, so they go.
_ITERATE_STATS = ("defect", "violation_per_sample", "violation_sum", "violated_samples")


@dataclass
class _WarmStart:
    """What a later solve starts from: the plan (hard layout) and, if known, its multipliers."""

    start_sample: int
    horizon: int
    w: np.ndarray  # (H, nb) blocks [u_j, x_{j+1}, s_j] (s_j: slacks of the declared soft rows, if any)
    lam_x: np.ndarray | None  # (H, nb)
    lam_g: np.ndarray | None  # (H, ngb): one constraint block per step


@dataclass
class _Attempt:
    """One run of the hard NLP: its layout and parameters, the shifted warm start, IPOPT's answer and figures."""

    lay: Layout
    P: np.ndarray
    ws: _WarmStart | None
    ret: str
    iters: int
    t_ipopt: float
    stats: dict[str, Any]
    w: np.ndarray | None
    lam_x: np.ndarray | None
    lam_g: np.ndarray | None


class IpoptMultipleShooting(Solver):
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
    imposes them (see :mod:`solvers.ipopt_ms.nlp`): the path rows of the states alone on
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
    largest violation of a soft row); after a soft re-solve also ``hard_status``,
    ``hard_result``, ``hard_iterations``, ``soft_status``, ``soft_iterations``,
    ``violation_sum`` and ``violated_samples``. A solve without a usable answer returns the
    safe plan (:func:`~ocp_toolbox.contract.solution.safe_solution`).
    """

    name = "ipopt-ms"
    description = "CasADi/IPOPT multiple shooting, open loop and receding horizon (nonlinear, every kind of row)"
    Options = IpoptOptions
    # Any model (nonlinear, discrete-time, using the parameters), with or without phases; every kind of row.
    capabilities = Capabilities()
    logger = logging.getLogger("ocp_toolbox.solvers.ipopt_ms")
    options: IpoptOptions

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        opts = self.options
        self.soft_fallback = opts.soft_fallback
        self.soft_penalty = float(opts.soft_penalty)
        self.initial_guess = opts.initial_guess
        self.user_ipopt_options: dict[str, Any] = ipopt_names(opts.solver_options)
        self._targets: dict[int, np.ndarray | None] = {}
        self._target_solver: tuple[ca.Function | None] | None = None

        ocp = self.ocp
        self._rows = row_plan(ocp)
        self._nb = ocp.nu + ocp.nx + self._rows.n_slacks  # variables per block [u_j, x_{j+1}, s_j]
        self._layouts: dict[tuple[int, ...], Layout] = {}
        self._by_start: dict[int, Layout] = {}
        self._params: dict[int, np.ndarray] = {}
        self._guess_u = safe_control(ocp)
        self._preparing = False
        bounds = np.concatenate([ocp.h_lb, ocp.h_ub, ocp.terminal_rows.lb, ocp.terminal_rows.ub])
        # A returned plan may break a hard row by at most this (IPOPT relaxes bounds by ~1e-8).
        self._viol_tol = 1e-6 * (1.0 + float(np.abs(bounds[np.isfinite(bounds)]).max(initial=0.0)))

        # Build the layout of sample 0 now: structure detection, option checks, first errors early.
        t0 = time.perf_counter()
        first = layout_expressions(ocp, self.horizon, 0)
        if opts.linear_quadratic == "auto":
            self.linear_quadratic = is_linear_quadratic(first["nlp"])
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
        self._add_layout(0, first, t0)

    def _parse_options(self, given: dict[str, Any]) -> SolverOptions:
        # A keyword that is one of IPOPT's own options is refused with where it goes (solver_options={...}).
        own = set(own_option_names())
        for key, value in given.items():
            if key not in own:
                raise SolverOptionError(unknown_keyword_message(self.name, str(key), value))
        return super()._parse_options(given)

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Only numbers change: the NLPs take the table through their parameter vector."""
        self._params.clear()
        self._targets.clear()

    # ------------------------------------------------------------------ NLPs per layout
    def _add_layout(self, start_sample: int, expr: dict[str, Any] | None = None, t0: float | None = None) -> Layout:
        t0 = time.perf_counter() if t0 is None else t0
        lay = build_layout(self.ocp, self.horizon, start_sample, self.soft_penalty, expr)
        self._layouts[lay.key] = lay
        self._log_build(f"the NLP expressions of the layout of phase offset {start_sample}", t0)
        return lay

    def _log_build(self, what: str, t0: float) -> None:
        if self.logger.isEnabledFor(logging.INFO):
            hint = "" if self._preparing else " (prepare() builds every layout up front)"
            self.logger.info(
                "%s: built %s on %r (horizon %d) in %.3f s%s",
                self.name,
                what,
                self.ocp.name,
                self.horizon,
                time.perf_counter() - t0,
                hint,
            )

    def _layout(self, start_sample: int) -> Layout:
        lay = self._by_start.get(start_sample)
        if lay is None:
            layout = self.ocp.horizon_layout(start_sample, self.horizon)
            lay = self._layouts.get(layout.key)
            if lay is None:
                lay = self._add_layout(start_sample)
            self._by_start[start_sample] = lay
        return lay

    def _solver(self, lay: Layout, kind: str) -> BufferedFunction:
        fn = lay.solvers.get(kind)
        if fn is None:
            t0 = time.perf_counter()
            ipopt = self.ipopt_options_warm if kind == "warm" else self.ipopt_options_cold
            fn = BufferedFunction(ca.nlpsol(f"ipopt_ms_{kind}", "ipopt", lay.nlp, casadi_options(ipopt)))
            self.build_count += 1
            lay.solvers[kind] = fn
            self._log_build(f"the {kind}-start nlpsol of a layout ({len(self._layouts)} layouts so far)", t0)
        return fn

    def _soft_solver(self, soft: SoftLayout) -> BufferedFunction:
        if soft.solver is None:
            t0 = time.perf_counter()
            nlpsol = ca.nlpsol("ipopt_ms_soft", "ipopt", soft.nlp, casadi_options(self.ipopt_options_soft))
            soft.solver = BufferedFunction(nlpsol)
            self.build_count += 1
            self._log_build("the softened nlpsol of a layout", t0)
        return soft.solver

    def _prepare(self, offsets: list[int]) -> str:
        """Build every NLP a later call from ``offsets`` may need: what no closed loop should pay for inside a call.

        For each offset: its layout's cold-start ``nlpsol``, the warm-start one (when the option
        ``warm_start`` is on), the softened one (when ``soft_fallback`` is on and there are hard
        rows to soften) and the cold-start target of ``initial_guess="terminal"``.
        Otherwise each is built at its first use, inside that call.
        """
        self._preparing = True
        try:
            for i in offsets:
                lay = self._layout(i)
                self._solver(lay, "cold")
                if self.options.warm_start:
                    self._solver(lay, "warm")
                if self.soft_fallback and lay.soft is not None:
                    self._soft_solver(lay.soft)
                if self.initial_guess == "terminal":
                    self._terminal_target(self.ocp.horizon_layout(i, self.horizon).final_sample)
        finally:
            self._preparing = False
        return f"{len(self._layouts)} layouts ({self.build_count} nlpsol instances)"

    def _parameters(self, x0: np.ndarray, start_sample: int) -> np.ndarray:
        tail = self._params.get(start_sample)
        if tail is None:
            ocp, table = self.ocp, self.parameter_values
            layout = ocp.horizon_layout(start_sample, self.horizon)
            rows = [table[int(i)] for i in layout.stage_row]
            tail = np.concatenate(
                [
                    np.concatenate(rows) if rows else np.zeros(0),
                    table[ocp.end_row],
                    table[int(layout.state_row[-1])],
                ]
            )
            self._params[start_sample] = tail
        return np.concatenate([x0, tail])

    # ------------------------------------------------------------------ warm starts
    def _terminal_target(self, row: int) -> np.ndarray | None:
        """Minimiser of the terminal cost with the parameter row ``row`` (``None`` if there is none)."""
        if row in self._targets:
            return self._targets[row]
        ocp = self.ocp
        if self._target_solver is None:
            # One NLP in (z; p), compiled once: a new parameter table only changes the numbers passed.
            z = ca.SX.sym("z", ocp.nx)
            g = ocp.terminal_cost(z, ocp.p)
            fn = None
            if ca.depends_on(g, z):
                nlp = {"x": z, "p": ocp.p, "f": g}
                fn = ca.nlpsol("ipopt_ms_target", "ipopt", nlp, casadi_options(dict(IPOPT_DEFAULTS)))
                self.build_count += 1
            self._target_solver = (fn,)
        (fn,) = self._target_solver
        target = None
        if fn is not None:
            try:
                res = fn(x0=np.zeros(ocp.nx), p=self.parameter_values[int(row)])
                if fn.stats().get("success", False):
                    target = np.array(res["x"]).reshape(-1)
            except RuntimeError:
                target = None
            if target is not None and not np.isfinite(target).all():
                target = None
        self._targets[row] = target
        return target

    def _initial_guess(self, x0: np.ndarray, start_sample: int) -> np.ndarray:
        """Cold-start primal guess, blocks ``[u_j, x_{j+1}]`` flattened."""
        ocp, H = self.ocp, self.horizon
        U = np.tile(self._guess_u, (H, 1))
        X = np.tile(x0, (H, 1))
        if callable(self.initial_guess):
            X, U = guessed_plan(self.name, self.initial_guess, ocp, x0, start_sample, H)
        elif self.initial_guess == "terminal":
            target = self._terminal_target(ocp.horizon_layout(start_sample, H).final_sample)
            if target is not None:
                s = (np.arange(1, H + 1) / H)[:, None]
                X = (1.0 - s) * x0 + s * target
        return np.concatenate([U, X], axis=1).reshape(-1)

    def _cold_start(self, lay: Layout, P: np.ndarray, x0: np.ndarray, start_sample: int) -> np.ndarray:
        """Cold-start primal point, blocks ``(H, nb)``: :meth:`_initial_guess` and the slacks of the declared soft rows.

        Each slack starts at its row's violation by the guess (0 where its row is not imposed).
        """
        guess = self._initial_guess(x0, start_sample).reshape(self.horizon, -1)
        rp = self._rows
        if not rp.n_slacks:
            return guess
        hv, tv = self._row_values(lay, P, guess)
        ocp = self.ocp
        prows, trows = ocp.path_rows, ocp.terminal_rows
        s_path = violation(hv[:, rp.soft_path], prows.lb[rp.soft_path], prows.ub[rp.soft_path])
        s_term = violation(tv[:, rp.soft_terminal], trows.lb[rp.soft_terminal], trows.ub[rp.soft_terminal])
        s_term[~lay.imposed] = 0.0
        return np.concatenate([guess, s_path, s_term], axis=1)

    def _row_values(self, lay: Layout, P: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The path rows ``(H, nh)`` and terminal rows ``(H, nT)`` at the decisions ``blocks`` (as the NLP has them)."""
        ocp = self.ocp
        U, X = blocks[:, : ocp.nu], blocks[:, ocp.nu : ocp.nu + ocp.nx]
        hv, tv = lay.values(U.T, X.T, P)
        return np.array(hv).T.reshape(self.horizon, -1), np.array(tv).T.reshape(self.horizon, -1)

    def _shift(self, ws: _WarmStart, start_sample: int) -> _WarmStart | None:
        """The warm start moved to ``start_sample`` (the plan shifted, its tail extended by the last control)."""
        ocp, H, N = self.ocp, self.horizon, self.ocp.N
        if ws.horizon != H or ws.w.shape != (H, self._nb):
            return None
        d = int(start_sample) - ws.start_sample
        if not ocp.parameter_trajectory:  # starts are phase samples: the shift wraps around the phase
            d %= N
        if d == 0:
            return ws
        if not 0 < d < H:
            return None
        w = ws.w.copy()
        lam_x = None if ws.lam_x is None else ws.lam_x.copy()
        lam_g = None if ws.lam_g is None else ws.lam_g.copy()
        nu, table = ocp.nu, self.parameter_values
        xs = slice(nu, nu + ocp.nx)  # the state in a block (the slacks of the new last block are the old last's)
        s = ws.start_sample
        for _ in range(d):
            ends = ocp.horizon_layout(s, H).ends_on_phase_end
            w[:-1] = w[1:]
            u_last = w[-1, :nu].copy()
            x_prev = w[-1, xs].copy()
            if ends and H > 1:
                x_prev = np.array(ocp.reset(x_prev, table[ocp.end_row])).reshape(-1)
                w[-2, xs] = x_prev
            w[-1, :nu] = u_last
            last_row = ocp.horizon_layout(s + 1, H).stage_row[-1]  # the new last step's parameter row
            w[-1, xs] = np.array(ocp.step(x_prev, u_last, table[last_row])).reshape(-1)
            if lam_x is not None:
                lam_x[:-1] = lam_x[1:]
            if lam_g is not None:
                lam_g[:-1] = lam_g[1:]
            s = ocp.phase_sample(s + 1)
        return _WarmStart(int(start_sample), H, w, lam_x, lam_g)

    # ------------------------------------------------------------------ solve
    def _attempt(self, x0: np.ndarray, start_sample: int, warm_start: Any) -> _Attempt:
        """The hard NLP from ``x0`` at plan start ``start_sample``, started from the shifted warm start or cold."""
        H = self.horizon
        lay = self._layout(start_sample)
        P = self._parameters(x0, start_sample)
        ws = None
        if self.options.warm_start and isinstance(warm_start, _WarmStart):
            ws = self._shift(warm_start, start_sample)

        args: dict[str, Any] = {"p": P, "lbx": lay.lbx, "ubx": lay.ubx, "lbg": lay.lbg, "ubg": lay.ubg}
        kind = "cold"
        if ws is not None:
            args["x0"] = ws.w.reshape(-1)
            if ws.lam_x is not None and ws.lam_g is not None:
                args["lam_x0"] = ws.lam_x.reshape(-1)
                args["lam_g0"] = ws.lam_g.reshape(-1)
                kind = "warm"
        else:
            args["x0"] = self._cold_start(lay, P, x0, start_sample).reshape(-1)
        res, ret, iters, t_ipopt = self._call(self._solver(lay, kind), args)
        stats = solver_stats(iters, ret, t_ipopt, warm_started=ws is not None, dual_warm_started=kind == "warm")
        w = lam_x = lam_g = None
        if res is not None:
            w = res["x"].reshape(H, self._nb)
            lam_x = res["lam_x"].reshape(H, self._nb)
            lam_g = res["lam_g"].reshape(H, -1)  # one constraint block per step
        return _Attempt(lay, P, ws, ret, iters, t_ipopt, stats, w, lam_x, lam_g)

    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        start_sample = self.ocp.plan_start(start_sample)
        return self._conclude(x0, start_sample, self._attempt(x0, start_sample, warm_start), t0)

    def _conclude(self, x0: np.ndarray, start_sample: int, att: _Attempt, t0: float) -> Solution:
        """The Solution of an attempt: judged (plan simulated, priced, rows checked), else the soft problem's."""
        lay, P, ws, ret, iters, t_ipopt = att.lay, att.P, att.ws, att.ret, att.iters, att.t_ipopt
        stats, w, lam_x, lam_g = att.stats, att.w, att.lam_x, att.lam_g
        status = ipopt_status(ret)
        base = dict(stats)
        verdict = self._judge(lay, P, w, status, stats)
        if verdict[1] is None or not self.soft_fallback or lay.soft is None or ret in NO_SOFTEN:
            return self._pack(x0, start_sample, w, lam_x, lam_g, verdict, stats, t0)
        # No usable hard answer (its final status, after the plan's own constraint check): the soft problem.
        guess = ws.w if ws is not None else w
        w_soft, ret_soft, it_soft, t_soft = self._solve_soft(lay, lay.soft, P, x0, guess, start_sample)
        base.update(
            iterations=iters + it_soft,
            solver_status=ret_soft,
            solver_time=t_ipopt + t_soft,
            hard_status=ret,
            hard_result=verdict[0].value,
            hard_iterations=iters,
            soft_status=ret_soft,
            soft_iterations=it_soft,
        )
        status = Status.SOFT_FALLBACK if ipopt_status(ret_soft).success else ipopt_status(ret_soft)
        return self._finish(x0, start_sample, lay, P, w_soft, None, None, status, base, t0)

    def control_plan(self, x: np.ndarray, k: int, warm_start: Any = None) -> Any:
        """The controller's hot path: IPOPT's controls where it succeeded on a problem without rows to check.

        With no hard path or terminal rows there is nothing for :meth:`plan`'s judgement to find in a
        finite answer of a successful solve, so the controls are taken as they are (clipped into the
        box, as the plan's are); the plan's states, cost and defect are not computed. Any other case
        (rows to check, a failed or non-finite solve) goes the whole way of :meth:`plan`, from this
        same attempt.
        """
        ocp = self.ocp
        if ocp.nh or ocp.terminal_rows.n:
            return super().control_plan(x, k, warm_start)
        t0 = time.perf_counter()
        start = ocp.plan_start(k)
        att = self._attempt(x, start, warm_start)
        status = ipopt_status(att.ret)
        w = att.w
        if status.success and w is not None and all(map(math.isfinite, w.ravel().tolist())):
            U = np.clip(w[:, : ocp.nu], ocp.u_lb, ocp.u_ub)
            att.stats["violation"] = 0.0
            return U, status, att.stats, _WarmStart(start, self.horizon, w, att.lam_x, att.lam_g)
        return ControlPlan.of(check_finite(self._conclude(x, start, att, t0), self, x))

    def solve_soft(self, x0: Any, start_sample: int = 0) -> Solution:
        """Solve the softened problem directly (every finite side of every hard row under the L1 exact penalty).

        What :meth:`solve` falls back to when the hard solve gives no usable answer; from a start
        where the hard problem is feasible (and ``soft_penalty`` exceeds its multipliers) the
        two plans coincide and the reported violation is zero.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
        start_sample : int

        Returns
        -------
        Solution
            Status :attr:`Status.SOFT_FALLBACK` when IPOPT converged; the violation in ``stats``.

        Raises
        ------
        SolverOptionError
            If the problem has no hard constraint row with a finite bound (nothing to soften).
        """
        t0 = time.perf_counter()
        x0 = self.ocp.check_state(x0)
        start_sample = self.ocp.plan_start(start_sample)
        lay = self._layout(start_sample)
        if lay.soft is None:
            raise SolverOptionError(
                f"ipopt-ms: {self.ocp.name!r} has no hard path or terminal constraint row with a finite bound, so "
                "there is nothing to soften (declared soft rows are priced in solve() already); use solve()."
            )
        P = self._parameters(x0, start_sample)
        w, ret, iters, t_ipopt = self._solve_soft(lay, lay.soft, P, x0, None, start_sample)
        status = Status.SOFT_FALLBACK if ipopt_status(ret).success else ipopt_status(ret)
        stats = solver_stats(iters, ret, t_ipopt, soft_status=ret)
        return self._finish(x0, start_sample, lay, P, w, None, None, status, stats, t0)

    @staticmethod
    def _call(solver: BufferedFunction, args: dict[str, Any]) -> tuple[dict[str, Any] | None, str, int, float]:
        """Run one ``nlpsol``; return its result (``None`` on an exception), IPOPT status, iterations, wall time."""
        t = time.perf_counter()
        try:
            res = solver.call(**args)
        except RuntimeError:  # an evaluation error inside IPOPT (e.g. NaN in a user function)
            return None, "NonIpopt_Exception_Thrown", 0, time.perf_counter() - t
        t = time.perf_counter() - t
        st = solver.stats()
        return res, str(st.get("return_status", "")), int(st.get("iter_count", 0)), t

    def _finish(
        self,
        x0: np.ndarray,
        start_sample: int,
        lay: Layout,
        P: np.ndarray,
        w: np.ndarray | None,
        lam_x: np.ndarray | None,
        lam_g: np.ndarray | None,
        status: Status,
        stats: dict[str, Any],
        t0: float,
    ) -> Solution:
        """Simulate and price the plan's controls, check the hard constraints, pack the Solution (or the safe plan)."""
        return self._pack(x0, start_sample, w, lam_x, lam_g, self._judge(lay, P, w, status, stats), stats, t0)

    def _judge(
        self, lay: Layout, P: np.ndarray, w: np.ndarray | None, status: Status, stats: dict[str, Any]
    ) -> tuple[Status, str | None, Any, Any, float]:
        """The final status of an IPOPT answer, and why it is not usable (``None`` if it is), with its plan.

        Simulates and prices the controls (the soft rows' prices included) and checks the hard
        rows where the horizon rule imposes them (filling ``stats``), but builds no safe plan: a
        caller that goes on to the soft problem needs none. Returns ``(status, why, X, U, cost)``;
        ``X``, ``U``, ``cost`` are ``None``/NaN when not usable.
        """
        ocp, H, rp = self.ocp, self.horizon, self._rows
        if w is None or not np.isfinite(w).all():
            status = Status.NUMERICAL_ERROR if status.success else status
            return status, f"IPOPT gave no finite iterate ({stats['solver_status']})", None, None, np.nan
        U = np.clip(w[:, : ocp.nu], ocp.u_lb, ocp.u_ub)
        Xp, cost, hv, tv = lay.plan(U.T, P)
        X = np.array(Xp).T
        stats["violation"] = 0.0
        stats["defect"] = float(np.abs(X[1:] - w[:, ocp.nu : ocp.nu + ocp.nx]).max())
        if ocp.nh or ocp.terminal_rows.n:
            prows, trows = ocp.path_rows, ocp.terminal_rows
            path = violation(np.array(hv).T.reshape(H, ocp.nh), prows.lb, prows.ub)
            term = violation(np.array(tv).T.reshape(H, trows.n), trows.lb, trows.ub)
            term[~lay.imposed] = 0.0
            hard = (path[:, rp.hard_path], term[:, rp.hard_terminal])
            viol_all = np.concatenate(hard, axis=1) if rp.extended else path
            viol = viol_all.max(axis=1, initial=0.0)
            stats["violation"] = float(viol.max(initial=0.0))
            stats["violation_per_sample"] = viol
            if rp.n_slacks:  # the declared soft rows: their prices are part of the plan's cost
                stats["soft_violation"] = float(
                    max(path[:, rp.soft_path].max(initial=0.0), term[:, rp.soft_terminal].max(initial=0.0))
                )
                cost = float(cost) + float(soft_penalty_of(path, prows).sum() + soft_penalty_of(term, trows).sum())
            if status is Status.SOFT_FALLBACK:
                stats["violation_sum"] = float(viol_all.sum())
                stats["violated_samples"] = int(np.count_nonzero(viol > self._viol_tol))
            elif status.success and stats["violation"] > self._viol_tol:
                # IPOPT converged (perhaps only to its acceptable level) but the plan breaks a hard constraint.
                kind = "constraint row" if rp.extended else "path constraint"
                why = (
                    f"IPOPT reported {stats['solver_status']} but the plan breaks a hard {kind} by "
                    f"{stats['violation']:.3g}"
                )
                return Status.NUMERICAL_ERROR, why, None, None, np.nan
        if not status.success:
            return status, f"IPOPT stopped without a usable answer ({stats['solver_status']})", None, None, np.nan
        return status, None, X, U, float(cost)

    def _pack(
        self,
        x0: np.ndarray,
        start_sample: int,
        w: np.ndarray | None,
        lam_x: np.ndarray | None,
        lam_g: np.ndarray | None,
        verdict: tuple[Status, str | None, Any, Any, float],
        stats: dict[str, Any],
        t0: float,
    ) -> Solution:
        """The Solution of a judged answer: its plan with a warm start, or the safe plan where it is not usable."""
        status, why, X, U, cost = verdict
        if why is not None:
            return self._failed(x0, start_sample, status, why, stats, t0)
        warm = _WarmStart(start_sample, self.horizon, w.copy(), lam_x, lam_g)
        return Solution(X, U, cost, status, time.perf_counter() - t0, stats, warm, start_sample)

    def _failed(
        self, x0: np.ndarray, start_sample: int, status: Status, why: str, stats: dict[str, Any], t0: float
    ) -> Solution:
        """The safe plan, with the failed attempt's solver figures (not those of its iterate)."""
        kept = {k: v for k, v in stats.items() if k not in _ITERATE_STATS}
        sol = safe_solution(self, x0, start_sample, status, why, kept, t0)
        if self._rows.n_slacks:  # the safe plan's own violation of the soft rows
            _, soft = plan_violations(self.ocp, sol.x, sol.u, start_sample, self.parameter_values)
            sol.stats["soft_violation"] = soft
        return sol

    def _solve_soft(
        self, lay: Layout, soft: SoftLayout, P: np.ndarray, x0: np.ndarray, guess: np.ndarray | None, start_sample: int
    ) -> tuple[np.ndarray | None, str, int, float]:
        """Solve ``soft``, the softened problem of ``lay``.

        Returns the plan in the hard layout's blocks (``None`` on an exception), IPOPT's status,
        its iterations and wall time.
        """
        ocp, H, rp = self.ocp, self.horizon, self._rows
        if guess is None or not np.isfinite(guess).all():
            guess = self._cold_start(lay, P, x0, start_sample)
        # Slacks start at the guess's violation plus a margin, so that IPOPT starts inside the softened rows.
        if rp.extended:
            hv, tv = self._row_values(lay, P, guess)
            prows, trows, hp, ht = ocp.path_rows, ocp.terminal_rows, rp.hard_path, rp.hard_terminal
            s_term = violation(tv[:, ht], trows.lb[ht], trows.ub[ht]) + 1e-3
            s_term[~lay.imposed] = 0.0  # no terminal row there: the slack is fixed at 0
            s0 = np.concatenate([violation(hv[:, hp], prows.lb[hp], prows.ub[hp]) + 1e-3, s_term], axis=1)
        else:
            Xg = guess[:, ocp.nu :]
            rows = P[ocp.nx :].reshape(H + 2, ocp.np) if ocp.np else np.zeros((H + 2, 0))
            no_u = np.zeros(ocp.nu)  # the rows of the states alone do not read u
            hv = np.array(
                [
                    np.array(ocp.path_constraints(Xg[j], no_u, rows[j + 1] if j + 1 < H else rows[H + 1])).reshape(-1)
                    for j in range(H)
                ]
            ).reshape(H, ocp.nh)
            s0 = np.maximum(np.maximum(ocp.h_lb - hv, hv - ocp.h_ub), 0.0) + 1e-3
        w0 = np.concatenate([guess, np.where(np.isfinite(s0), s0, 1e-3)], axis=1).reshape(-1)
        args = {"x0": w0, "p": P, "lbx": soft.lbx, "ubx": soft.ubx, "lbg": soft.lbg, "ubg": soft.ubg}
        res, ret, iters, t = self._call(self._soft_solver(soft), args)
        if res is None:
            return None, ret, iters, t
        w = res["x"].reshape(H, self._nb + rp.n_fallback)
        return w[:, : self._nb].copy(), ret, iters, t

    # ------------------------------------------------------------------ closed loop
    @property
    def history_free(self) -> bool:
        """True: every ``nlpsol`` call starts from the point and multipliers it is given (IPOPT keeps nothing).

        Checked bit for bit in ``tests/test_bench.py`` (a solver that ran other closed loops first).
        """
        return True

    def controller(self, **removed: Any) -> RecedingHorizonController:
        """Receding-horizon feedback: re-solve from the measured state at every call, apply the first control.

        Warm starts follow the solver's option ``warm_start`` (the shifted previous plan, primal
        and dual; ``make_solver("ipopt-ms", ocp, warm_start=False)`` starts IPOPT cold at every call).

        Returns
        -------
        RecedingHorizonController
        """
        if removed:
            name = next(iter(removed))
            hint = (
                " warm_start is an option of the solver now: make_solver('ipopt-ms', ocp, warm_start=False)."
                if name == "warm_start"
                else ""
            )
            raise SolverOptionError(f"ipopt-ms: controller() takes no argument {name!r}.{hint}")
        return RecedingHorizonController(self)
