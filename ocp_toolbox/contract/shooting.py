"""Multiple shooting through a CasADi ``nlpsol``: the plan pipeline's attempt, shared by the NLP backends.

:class:`MultipleShootingSolver` poses the OCP over a horizon as the multiple-shooting NLP of
:mod:`ocp_toolbox.model.shooting` (one NLP per layout of the phase ends, the start state and
the parameter table as NLP parameters), solves it with one CasADi ``nlpsol`` plugin, and answers
the plan pipeline (:mod:`ocp_toolbox.contract.pipeline`): the hard NLP, warm started from the
shifted previous plan (:mod:`ocp_toolbox.contract.shooting_starts`), the softened NLP after it
(every finite side of every hard row relaxed by a slack under an L1 exact penalty), the plan
priced by the layout's own function. The NLP's blocks are stage-wise (``[u_j, x_{j+1}, s_j]``
with the constraint block of step ``j`` beside them), so a structure-exploiting plugin detects
the stages from the sparsity.

A backend names its plugin and says what is its own: the ``nlpsol`` options per kind of solve
(:meth:`MultipleShootingSolver.nlpsol_options`), the map of the plugin's return status
(:meth:`MultipleShootingSolver.status_of`), and its option checks
(:meth:`MultipleShootingSolver.configure`, called once with the first layout's NLP).
"""

from __future__ import annotations

import abc
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import casadi as ca
import numpy as np

from ..errors import SolverOptionError
from ..model.buffered import BufferedFunction
from ..model.constraints import violation
from ..model.pricing import soft_penalty_of
from ..model.problem import OCP
from ..model.shooting import Layout, SoftLayout, build_layout, layout_expressions, row_plan
from .options import SolverOptions
from .pipeline import Attempt, AttemptKind, PipelineSolver, PricedPlan
from .shooting_options import ShootingOptions
from .shooting_starts import NLPWarmStart, StartPoints
from .solution import Solution, check_finite
from .status import Status

__all__ = ["CompiledNLP", "MultipleShootingSolver", "NLPKind"]

#: The ``nlpsol`` instances of a layout: from a cold start, from a warm start with multipliers, the softened NLP.
NLPKind = Literal["cold", "warm", "soft"]


@dataclass
class CompiledNLP:
    """One ``nlpsol`` instance, the orders in which it takes the decisions and rows (``None``: as built), its bounds.

    ``bounds`` are ``(lbx, ubx, lbg, ubg)`` in the instance's own order.
    """

    fn: BufferedFunction
    columns: np.ndarray | None
    rows: np.ndarray | None
    bounds: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class _Context:
    """An attempt's NLP: its layout and parameters, the shifted warm start it started from, its iterate."""

    lay: Layout
    P: np.ndarray
    ws: NLPWarmStart | None
    w: np.ndarray | None
    soft: bool = False


class MultipleShootingSolver(PipelineSolver):
    """Multiple shooting over a horizon that may cross phase resets, solved by one CasADi ``nlpsol`` plugin.

    A backend subclasses it, names its :attr:`plugin`, and implements :meth:`configure` (its
    plugin options from the solver's options, checked), :meth:`nlpsol_options` and
    :meth:`status_of`. The rest is here, once: the NLP of each layout (where the phase ends fall
    in the horizon; :mod:`ocp_toolbox.model.shooting`), compiled on first use or all at once by
    :meth:`prepare` (each compilation logged at INFO on the backend's logger with its time), the
    cold and warm starts (:mod:`ocp_toolbox.contract.shooting_starts`), the softened NLP, and the
    pipeline's attempt and pricing.

    Constraint rows are imposed where the horizon rule of :class:`ocp_toolbox.HorizonLayout`
    imposes them: the path rows of the states alone on ``x_1..x_H``, the mixed rows on
    ``(x_j, u_j)``, the terminal rows on the state reached at each phase end (before the reset)
    and on ``x_H`` where the terminal cost is charged, each with its parameter row. A declared soft
    row is relaxed by a slack ``s >= 0`` per place, priced ``l1 s + l2 s**2`` in the objective of
    every solve.

    ``sol.x`` and ``sol.cost`` are those of the returned controls simulated on the OCP's discrete
    model (exactly :meth:`OCP.plan_cost`, the prices of the soft rows included). ``stats``: the
    shared keys (``iterations`` and ``solver_time`` summed over the hard and soft solves,
    ``solver_status`` the plugin's return status of the last one, ``violation`` the largest
    violation of a hard row), ``warm_started``, ``dual_warm_started``, ``defect`` (the largest gap
    between that simulation and the solver's own state iterate), ``violation_per_sample`` (of the
    hard rows imposed at each step); on a problem with soft rows ``soft_violation``; after a soft
    re-solve also the pipeline's ``hard_status``, ``hard_solver_status``, ``hard_iterations``,
    ``soft_solver_status``, ``soft_iterations``, and ``violation_sum`` and ``violated_samples``.
    """

    #: CasADi's ``nlpsol`` plugin ("ipopt", "fatrop", ...).
    plugin: ClassVar[str]
    #: The plugin's name in messages ("IPOPT", "fatrop").
    solver_label: ClassVar[str]
    #: The raw status recorded where the call raised (an evaluation error inside the solver).
    exception_status: ClassVar[str] = "exception"
    #: Raw statuses without a usable answer after which the softened problem is *not* tried (a user's stop).
    no_soften: ClassVar[frozenset[str]] = frozenset()
    WarmStart = NLPWarmStart
    # The plugin's variable bounds hold the box up to its relaxation (~1e-8): its controls are clipped, never refused.
    box_tolerance = math.inf
    options: ShootingOptions

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        super().__init__(ocp, horizon, **options)
        opts = self.options
        self.soft_fallback = opts.soft_fallback
        self.soft_penalty = float(opts.soft_penalty)
        self.initial_guess = opts.initial_guess

        ocp = self.ocp
        self._rows = row_plan(ocp)
        self._nb = ocp.nu + ocp.nx + self._rows.n_slacks  # variables per block [u_j, x_{j+1}, s_j]
        self.starts = StartPoints(ocp, self.horizon, self.initial_guess, self._rows, (self.name, self._built))
        self._layouts: dict[tuple[int, ...], Layout] = {}
        self._by_start: dict[int, Layout] = {}
        self._params: dict[int, np.ndarray] = {}
        self._preparing = False
        bounds = np.concatenate([ocp.h_lb, ocp.h_ub, ocp.terminal_rows.lb, ocp.terminal_rows.ub])
        # A returned plan may break a hard row by at most this (interior-point solvers relax bounds by ~1e-8).
        self.row_tolerance = 1e-6 * (1.0 + float(np.abs(bounds[np.isfinite(bounds)]).max(initial=0.0)))

        # Build the layout of sample 0 now: structure detection, option checks, first errors early.
        t0 = time.perf_counter()
        first = layout_expressions(ocp, self.horizon, 0)
        self.configure(first["nlp"])
        self._add_layout(0, first, t0)

    # ------------------------------------------------------------------ what a backend says
    @abc.abstractmethod
    def configure(self, nlp: dict[str, Any]) -> None:
        """Set up (and check) the plugin's options from the solver's, given the first layout's NLP expressions.

        Called once by the constructor, before any ``nlpsol`` is built; sets :attr:`soft_max_iter`.
        """

    @abc.abstractmethod
    def nlpsol_options(self, kind: NLPKind, lbg: np.ndarray, ubg: np.ndarray) -> dict[str, Any]:
        """CasADi's ``nlpsol`` options for one instance of ``kind`` whose constraint rows have bounds ``lbg, ubg``."""

    @abc.abstractmethod
    def status_of(self, raw_status: str, iterations: int, soft: bool) -> Status:
        """The toolbox status of the plugin's return status after ``iterations`` iterations (of the soft solve)."""

    def plugin_order(self, nlp: dict[str, Any], kind: NLPKind) -> tuple[np.ndarray, np.ndarray] | None:
        """The orders in which the plugin takes the NLP's decisions and rows (default ``None``: as built).

        A structure-exploiting plugin may need each stage's variables together and its rows after
        its gap-closing rows; bounds, guesses, multipliers and answers are permuted with them, so
        nothing outside the ``nlpsol`` call sees it. Returns ``(columns, rows)``, index arrays.
        """
        return None

    def misplaced_option_message(self, key: str, value: Any) -> str:
        """The message for a keyword that is not an option of the backend (default: the options' list).

        A backend says here where the NLP solver's own options go (``solver_options={...}``).
        """
        names = ", ".join(self.Options.names())
        return f"{self.name} has no option {key!r}. Its options are: {names}."

    def _parse_options(self, given: dict[str, Any]) -> SolverOptions:
        # A keyword that is one of the NLP solver's own options is refused with where it goes (solver_options={...}).
        own = set(self.Options.names())
        for key, value in given.items():
            if key not in own:
                raise SolverOptionError(self.misplaced_option_message(str(key), value))
        return super()._parse_options(given)

    def _built(self) -> None:
        self.build_count += 1

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Only numbers change: the NLPs take the table through their parameter vector."""
        self._params.clear()
        self.starts.set_table(table)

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

    def _solver(self, lay: Layout, kind: NLPKind) -> CompiledNLP:
        compiled = lay.solvers.get(kind)
        if compiled is None:
            t0 = time.perf_counter()
            sibling = next(iter(lay.solvers.values()), None)  # the cold and warm instances share one NLP, one order
            order = None if sibling is None else (sibling.columns, sibling.rows)
            compiled = self._compile(lay.nlp, (lay.lbx, lay.ubx, lay.lbg, lay.ubg), kind, order)
            lay.solvers[kind] = compiled
            self._log_build(f"the {kind}-start nlpsol of a layout ({len(self._layouts)} layouts so far)", t0)
        return compiled

    def _soft_solver(self, soft: SoftLayout) -> CompiledNLP:
        if soft.solver is None:
            t0 = time.perf_counter()
            soft.solver = self._compile(soft.nlp, (soft.lbx, soft.ubx, soft.lbg, soft.ubg), "soft")
            self._log_build("the softened nlpsol of a layout", t0)
        return soft.solver

    def _compile(
        self,
        nlp: dict[str, Any],
        bounds: tuple[np.ndarray, ...],
        kind: NLPKind,
        order: tuple[np.ndarray | None, np.ndarray | None] | None = None,
    ) -> CompiledNLP:
        """One ``nlpsol`` of ``nlp`` (bounds ``lbx, ubx, lbg, ubg``), decisions and rows in the plugin's order.

        ``order``: the permutation already found for this NLP (``(None, None)``: as built); else
        :meth:`plugin_order` finds it.
        """
        lbx, ubx, lbg, ubg = bounds
        cols, rows = order if order is not None else (self.plugin_order(nlp, kind) or (None, None))
        if cols is not None and rows is not None:
            nlp = {**nlp, "x": nlp["x"][cols.tolist()], "g": nlp["g"][rows.tolist()]}
            lbx, ubx, lbg, ubg = lbx[cols], ubx[cols], lbg[rows], ubg[rows]
        options = self.nlpsol_options(kind, lbg, ubg)
        fn = BufferedFunction(ca.nlpsol(f"{self.plugin}_ms_{kind}", self.plugin, nlp, options))
        self._built()
        return CompiledNLP(fn, cols, rows, (lbx, ubx, lbg, ubg))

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
                    self.starts.terminal_target(self.ocp.horizon_layout(i, self.horizon).final_sample)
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

    # ------------------------------------------------------------------ the pipeline's attempt
    def attempt(
        self,
        kind: AttemptKind,
        x0: np.ndarray,
        start: int,
        guess: Any,
        hard: Attempt | None = None,
        sample: int | None = None,
    ) -> Attempt:
        """The hard NLP from ``x0`` (started from the shifted warm start, or cold), or the softened one after it."""
        if hard is not None:
            return self._soft_attempt(x0, start, hard.context)
        H = self.horizon
        lay = self._layout(start)
        P = self._parameters(x0, start)
        ws = self.starts.shift(guess, start) if guess is not None else None
        args: dict[str, Any] = {"p": P}
        kind_of_start: NLPKind = "cold"
        if ws is not None:
            args["x0"] = ws.w.reshape(-1)
            if ws.lam_x is not None and ws.lam_g is not None:
                args["lam_x0"] = ws.lam_x.reshape(-1)
                args["lam_g0"] = ws.lam_g.reshape(-1)
                kind_of_start = "warm"
        else:
            args["x0"] = self.starts.cold_start(lay, P, x0, start).reshape(-1)
        res, ret, iters, seconds = self._call(self._solver(lay, kind_of_start), args)
        stats = {"warm_started": ws is not None, "dual_warm_started": kind_of_start == "warm"}
        warm = w = None
        if res is not None:
            w = res["x"].reshape(H, self._nb)
            warm = NLPWarmStart(start, H, w, res["lam_x"].reshape(H, self._nb), res["lam_g"].reshape(H, -1))
        return self._answer(w, ret, iters, seconds, warm, stats, _Context(lay, P, ws, w))

    def _answer(
        self,
        w: np.ndarray | None,
        ret: str,
        iters: int,
        seconds: float,
        warm: NLPWarmStart | None,
        stats: dict[str, Any],
        context: _Context,
    ) -> Attempt:
        """The plugin's answer as an :class:`Attempt`: its controls only where the whole iterate is finite."""
        status = self.status_of(ret, iters, context.soft)
        finite = w is not None and all(map(math.isfinite, w.ravel().tolist()))
        note = f"{self.solver_label} stopped without a usable answer ({ret})"
        if not finite:
            note = f"{self.solver_label} gave no finite iterate ({ret})"
            status = Status.NUMERICAL_ERROR if status.success else status
        U = w[:, : self.ocp.nu] if finite else None
        return Attempt(U, status, ret, iters, seconds, warm, stats, note, ret not in self.no_soften, context=context)

    def has_soft_problem(self, hard: Attempt) -> bool:
        return bool(self.soft_fallback) and hard.context.lay.soft is not None

    def _soft_attempt(self, x0: np.ndarray, start: int, hard: _Context) -> Attempt:
        """The softened NLP of the hard attempt's layout, from the warm start it had (or its own iterate)."""
        lay, P = hard.lay, hard.P
        guess = hard.ws.w if hard.ws is not None else hard.w
        w, ret, iters, t = self._solve_soft(lay, lay.soft, P, x0, guess, start)
        warm = None if w is None else NLPWarmStart(start, self.horizon, w.copy(), None, None)
        return self._answer(w, ret, iters, t, warm, {}, _Context(lay, P, None, w, soft=True))

    def price(self, x0: np.ndarray, start: int, U: np.ndarray, attempt: Attempt) -> PricedPlan:
        """The controls simulated and priced by the layout's own function (the soft rows' prices included).

        ``stats``: ``defect`` (the largest gap to the solver's state iterate) and, with rows,
        ``violation_per_sample``; for a soft answer also ``violation_sum`` and ``violated_samples``.
        """
        ocp, H, rp = self.ocp, self.horizon, self._rows
        ctx: _Context = attempt.context
        Xp, cost, hv, tv = ctx.lay.plan(U.T, ctx.P)
        X = np.array(Xp).T
        stats: dict[str, Any] = {"defect": float(np.abs(X[1:] - ctx.w[:, ocp.nu : ocp.nu + ocp.nx]).max())}
        worst = soft_worst = 0.0
        if ocp.nh or ocp.terminal_rows.n:
            prows, trows = ocp.path_rows, ocp.terminal_rows
            path = violation(np.array(hv).T.reshape(H, ocp.nh), prows.lb, prows.ub)
            term = violation(np.array(tv).T.reshape(H, trows.n), trows.lb, trows.ub)
            term[~ctx.lay.imposed] = 0.0
            hard = (path[:, rp.hard_path], term[:, rp.hard_terminal])
            viol_all = np.concatenate(hard, axis=1) if rp.extended else path
            viol = viol_all.max(axis=1, initial=0.0)
            worst = float(viol.max(initial=0.0))
            stats["violation_per_sample"] = viol
            if rp.n_slacks:  # the declared soft rows: their prices are part of the plan's cost
                soft_worst = float(
                    max(path[:, rp.soft_path].max(initial=0.0), term[:, rp.soft_terminal].max(initial=0.0))
                )
                cost = float(cost) + float(soft_penalty_of(path, prows).sum() + soft_penalty_of(term, trows).sum())
            if ctx.soft:
                stats["violation_sum"] = float(viol_all.sum())
                stats["violated_samples"] = int(np.count_nonzero(viol > self.row_tolerance))
        return PricedPlan(X, float(cost), worst, soft_worst, stats)

    def solve_soft(self, x0: Any, start_sample: int = 0) -> Solution:
        """Solve the softened problem directly (every finite side of every hard row under the L1 exact penalty).

        What :meth:`solve` falls back to when the hard solve gives no usable answer; from a start
        where the hard problem is feasible (and ``soft_penalty`` exceeds its multipliers) the
        two plans coincide and the reported violation is zero (then the status is
        ``SOLVED_INACCURATE``, as for any soft answer that meets the hard rows).

        Parameters
        ----------
        x0 : array_like, shape (nx,)
        start_sample : int

        Returns
        -------
        Solution
            Status :attr:`Status.SOFT_FALLBACK` when the solver converged to a plan that relaxes a row;
            the violation in ``stats``.

        Raises
        ------
        SolverOptionError
            If the problem has no hard constraint row with a finite bound (nothing to soften).
        """
        x0 = self.ocp.check_state(x0)
        start_sample = self.ocp.plan_start(start_sample)
        lay = self._layout(start_sample)
        if lay.soft is None:
            raise SolverOptionError(
                f"{self.name}: {self.ocp.name!r} has no hard path or terminal constraint row with a finite bound, so "
                "there is nothing to soften (declared soft rows are priced in solve() already); use solve()."
            )
        context = _Context(lay, self._parameters(x0, start_sample), None, None)
        hard = Attempt(None, Status.NOT_SOLVED, context=context)
        return check_finite(self.solve_softened(x0, start_sample, hard), self, x0)

    def _call(self, nlp: CompiledNLP, args: dict[str, Any]) -> tuple[dict[str, Any] | None, str, int, float]:
        """Run one ``nlpsol`` from ``args`` (``x0``, ``p``, maybe ``lam_x0``, ``lam_g0``; its bounds added, all in the
        plugin's order and back); its result (``None`` on an exception), raw status, iterations and wall time."""
        cols, rows = nlp.columns, nlp.rows
        args["lbx"], args["ubx"], args["lbg"], args["ubg"] = nlp.bounds
        if cols is not None:
            for key, order in (("x0", cols), ("lam_x0", cols), ("lam_g0", rows)):
                if key in args:
                    args[key] = np.asarray(args[key])[order]
        t = time.perf_counter()
        try:
            res = nlp.fn.call(**args)
        except RuntimeError:  # an evaluation error inside the solver (e.g. NaN in a user function)
            return None, self.exception_status, 0, time.perf_counter() - t
        t = time.perf_counter() - t
        if cols is not None:
            for key, order in (("x", cols), ("lam_x", cols), ("lam_g", rows)):
                back = np.empty_like(res[key])
                back[order] = res[key]
                res[key] = back
        st = nlp.fn.stats()
        return res, str(st.get("return_status", "")), int(st.get("iter_count", 0)), t

    def _solve_soft(
        self, lay: Layout, soft: SoftLayout, P: np.ndarray, x0: np.ndarray, guess: np.ndarray | None, start_sample: int
    ) -> tuple[np.ndarray | None, str, int, float]:
        """Solve ``soft``, the softened problem of ``lay``.

        Returns the plan in the hard layout's blocks (``None`` on an exception), the raw status,
        its iterations and wall time.
        """
        ocp, H, rp = self.ocp, self.horizon, self._rows
        if guess is None or not np.isfinite(guess).all():
            guess = self.starts.cold_start(lay, P, x0, start_sample)
        # Slacks start at the guess's violation plus a margin, so that the solver starts inside the softened rows.
        if rp.extended:
            hv, tv = self.starts.row_values(lay, P, guess)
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
        args = {"x0": w0, "p": P}
        res, ret, iters, t = self._call(self._soft_solver(soft), args)
        if res is None:
            return None, ret, iters, t
        w = res["x"].reshape(H, self._nb + rp.n_fallback)
        return w[:, : self._nb].copy(), ret, iters, t
