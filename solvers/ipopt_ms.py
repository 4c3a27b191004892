"""Backend ``ipopt-ms``: CasADi/IPOPT multiple shooting, open loop and receding horizon.

The general nonlinear backend and the exact optimum the others are measured against.
Over a horizon of ``H`` samples the decisions are the controls ``u_0..u_{H-1}`` and the
states ``x_1..x_H`` (``x_0`` is data); the OCP's discrete step links them as equality
constraints, the reset map is applied where a phase ends inside the horizon, the terminal
cost is charged at every phase end and at the horizon's end, the control box is a
variable bound and the path constraints ``h(x, p)`` are hard inequality rows on
``x_1..x_H``.

Each NLP is a CasADi ``nlpsol`` built once per *layout* (where the phase ends fall inside
the horizon, which depends on the start sample's offset in its phase) with the start state
and the time-varying parameters as NLP parameters: a re-solve only passes numbers. Layouts
are built lazily and cached (:meth:`IpoptMultipleShooting.prepare` builds them all up front).

When the problem is linear-quadratic (affine dynamics and reset, quadratic costs, affine
path constraints: checked on the NLP with CasADi) IPOPT is told that its Hessian and
constraint Jacobians are constant, so it evaluates them once per solve.

When the hard solve ends without a usable answer (infeasible from the current state, but
also an iteration or time limit, a failed restoration, numerical trouble: anything except
a user interrupt), the path constraints are softened by non-negative slacks under an
exact (L1) penalty and the problem re-solved with its own iteration budget; the answer
carries :attr:`ocp_toolbox.Status.SOFT_FALLBACK` and the size of the violation in
``stats``, so a closed loop keeps running and the caller can see what happened.

The NLP follows the horizon rule of :class:`ocp_toolbox.HorizonLayout` (walked with
:meth:`~ocp_toolbox.HorizonLayout.walk`, linking each step to its decision variable); on a
time-invariant OCP there is one layout. The parameter table enters only the NLP's parameter
vector, so :meth:`IpoptMultipleShooting.set_parameter_values` compiles nothing: it changes the
numbers passed at the next solve (and the cold-start targets, from one parameterised NLP).
"""

from __future__ import annotations

import difflib
import re
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.problem import OCP, HorizonLayout
from ocp_toolbox.solver import RecedingHorizonController, Solution, Solver, safe_control
from ocp_toolbox.status import Status

__all__ = ["IpoptMultipleShooting", "IpoptController", "IPOPT_STATUS", "ipopt_status"]

#: IPOPT's return status (as CasADi reports it) -> the toolbox's status.
IPOPT_STATUS: dict[str, Status] = {
    "Solve_Succeeded": Status.SOLVED,
    "Solved_To_Acceptable_Level": Status.SOLVED_INACCURATE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Search_Direction_Becomes_Too_Small": Status.NUMERICAL_ERROR,
    "Diverging_Iterates": Status.NUMERICAL_ERROR,
    "User_Requested_Stop": Status.NOT_SOLVED,
    "Feasible_Point_Found": Status.NOT_SOLVED,
    "Maximum_Iterations_Exceeded": Status.ITERATION_LIMIT,
    "Restoration_Failed": Status.NUMERICAL_ERROR,
    "Error_In_Step_Computation": Status.NUMERICAL_ERROR,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
    "Not_Enough_Degrees_Of_Freedom": Status.NUMERICAL_ERROR,
    "Invalid_Problem_Definition": Status.NUMERICAL_ERROR,
    "Invalid_Option": Status.NOT_SOLVED,
    "Invalid_Number_Detected": Status.NUMERICAL_ERROR,
    "Unrecoverable_Exception": Status.NUMERICAL_ERROR,
    "NonIpopt_Exception_Thrown": Status.NUMERICAL_ERROR,
    "Insufficient_Memory": Status.NUMERICAL_ERROR,
    "Internal_Error": Status.NUMERICAL_ERROR,
}

# The one IPOPT outcome without a usable answer after which the soft problem is *not* tried: the user
# stopped the solve. Every other failure (infeasibility, iteration or time limits, a failed restoration,
# numerical trouble) leaves the closed loop without a plan, which the soft problem may still give.
_NO_SOFTEN = frozenset({"User_Requested_Stop"})

# The soft solve's iteration limit when soft_max_iter is None: at least this, and at least the hard one's.
_SOFT_MAX_ITER = 500

# The backend's own options (everything else is passed to IPOPT).
_OWN_OPTIONS: dict[str, Any] = {
    "soft_fallback": True,
    "soft_penalty": 1e3,
    "soft_max_iter": None,
    "linear_quadratic": "auto",
    "initial_guess": "terminal",
}

# Options of IPOPT set by default (the user's override them).
_IPOPT_DEFAULTS: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",
    "max_iter": 500,
}
# Added when IPOPT is started from a previous plan and its multipliers.
_IPOPT_WARM: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-8,
    "warm_start_bound_frac": 1e-8,
    "warm_start_slack_bound_push": 1e-8,
    "warm_start_slack_bound_frac": 1e-8,
    "warm_start_mult_bound_push": 1e-8,
    "mu_init": 1e-5,
    "mu_strategy": "adaptive",
}
# Added for linear-quadratic problems: constant derivatives, and MUMPS without its scaling passes.
_IPOPT_LQ: dict[str, Any] = {
    "hessian_constant": "yes",
    "jac_c_constant": "yes",
    "jac_d_constant": "yes",
    "mumps_permuting_scaling": 0,
    "mumps_scaling": 0,
}
# A few common IPOPT option names, only for "did you mean" hints in error messages.
_COMMON_IPOPT = (
    "tol",
    "acceptable_tol",
    "acceptable_iter",
    "max_iter",
    "max_wall_time",
    "max_cpu_time",
    "print_level",
    "linear_solver",
    "mu_init",
    "mu_strategy",
    "mehrotra_algorithm",
    "hessian_constant",
    "hessian_approximation",
    "jac_c_constant",
    "jac_d_constant",
    "warm_start_init_point",
    "bound_relax_factor",
    "constr_viol_tol",
    "nlp_scaling_method",
    "sb",
)


def ipopt_status(return_status: str) -> Status:
    """The toolbox status of an IPOPT return status (unknown strings map to ``NOT_SOLVED``)."""
    return IPOPT_STATUS.get(str(return_status), Status.NOT_SOLVED)


@dataclass
class _WarmStart:
    """What a later solve starts from: the plan (hard layout) and, if known, its multipliers."""

    start_sample: int
    horizon: int
    w: np.ndarray  # (H, nu + nx) blocks [u_j, x_{j+1}]
    lam_x: np.ndarray | None  # (H, nu + nx)
    lam_g: np.ndarray | None  # (H, nx + nh)


@dataclass
class _Layout:
    """One compiled NLP (hard, and soft on demand) for one arrangement of phase ends in the horizon."""

    key: tuple[int, ...]
    nlp: dict[str, ca.SX]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    plan: ca.Function  # (U, P) -> (X, cost, h on x_1..x_H); P starts with x0
    linear_quadratic: bool
    solvers: dict[str, ca.Function]
    soft: _SoftLayout | None = None


@dataclass
class _SoftLayout:
    nlp: dict[str, ca.SX]
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    solver: ca.Function | None = None


class IpoptMultipleShooting(Solver):
    """Multiple shooting with IPOPT over a horizon that may cross phase resets.

    Parameters
    ----------
    ocp : OCP
        Any problem of the toolbox (nonlinear dynamics, costs, reset and path constraints allowed).
    horizon : int, optional
        Horizon in samples; default :attr:`OCP.default_horizon` (one phase).
    soft_fallback : bool
        Re-solve with the path constraints softened (L1 exact penalty on slacks) whenever the
        hard solve gives no usable answer (infeasible, iteration or time limit, restoration
        failure, numerical error; not after ``User_Requested_Stop``); the answer is flagged
        :attr:`Status.SOFT_FALLBACK`. Default ``True``.
    soft_max_iter : int, optional
        IPOPT's ``max_iter`` for the soft solve, so that a small ``max_iter`` on the hard solve
        does not also starve the fallback. Default ``None``: the larger of 500 and the hard
        solve's ``max_iter``. Every other IPOPT option applies to both solves.
    soft_penalty : float
        Weight of the L1 penalty on the slack of each path constraint at each sample. It must
        exceed the multipliers of the hard problem for the penalty to be exact (the soft
        optimum equals the hard one whenever the hard problem is feasible). Default ``1e3``.
    initial_guess : {"terminal", "hold"} or callable
        Cold-start guess. ``"terminal"`` (default): states interpolated linearly from ``x0`` to
        the minimiser of the terminal cost (searched from the origin; ``x0`` held if there is
        none), controls at the safe control (zero projected onto the box). Holding ``x0`` would
        start a swing-up at a stationary point of the NLP. ``"hold"``: ``x0`` at every sample.
        A callable ``f(x0, start_sample) -> (X, U)`` with ``X`` ``(H, nx)`` (states
        ``x_1..x_H``) and ``U`` ``(H, nu)`` gives its own guess.
    linear_quadratic : {"auto", True, False}
        Tell IPOPT that its Hessian and constraint Jacobians are constant (``hessian_constant``,
        ``jac_c_constant``, ``jac_d_constant``) and switch off MUMPS's scaling passes.
        ``"auto"`` (default) checks it on the NLP with CasADi.
    ipopt_options : dict, optional
        IPOPT options, e.g. ``{"tol": 1e-10, "max_iter": 100}``; the same may be given as
        keywords. Quiet by default (``print_level 0``). Unknown names or invalid values
        raise :class:`ocp_toolbox.SolverOptionError`.
    **options
        Further IPOPT options (a leading ``"ipopt."`` is accepted and dropped).

    Notes
    -----
    A solve given a warm start with multipliers (the controller's shifted plan) runs a second
    ``nlpsol`` of the same NLP with IPOPT's warm-start options (``warm_start_init_point yes``,
    bound pushes of 1e-8, ``mu_init 1e-5``, adaptive barrier); options given by the user apply
    to both. IPOPT options cannot be changed after construction: build another solver.

    ``sol.x`` and ``sol.cost`` are those of the returned controls simulated on the OCP's
    discrete model (exactly :meth:`OCP.plan_cost`); ``stats["defect"]`` is the largest gap
    between that simulation and IPOPT's own state iterate (the dynamics residual).
    """

    name = "ipopt-ms"
    description = "CasADi/IPOPT multiple shooting, open loop and receding horizon (nonlinear, hard constraints)"

    def __init__(
        self,
        ocp: OCP,
        horizon: int | None = None,
        *,
        ipopt_options: dict[str, Any] | None = None,
        **options: Any,
    ) -> None:
        super().__init__(ocp, horizon)
        own = {k: options.pop(k) for k in list(options) if k in _OWN_OPTIONS}
        opts = dict(_OWN_OPTIONS)
        opts.update(own)
        self.soft_fallback = bool(opts["soft_fallback"])
        soft_iter = opts["soft_max_iter"]
        if soft_iter is not None and (
            isinstance(soft_iter, bool) or not isinstance(soft_iter, (int, np.integer)) or soft_iter < 1
        ):
            raise SolverOptionError(f"ipopt-ms: soft_max_iter must be a positive integer or None; got {soft_iter!r}.")
        try:
            self.soft_penalty = float(opts["soft_penalty"])
        except (TypeError, ValueError) as exc:
            raise SolverOptionError(
                f"ipopt-ms: soft_penalty must be a positive number; got {opts['soft_penalty']!r}."
            ) from exc
        if not (np.isfinite(self.soft_penalty) and self.soft_penalty > 0):
            raise SolverOptionError(f"ipopt-ms: soft_penalty must be a positive number; got {opts['soft_penalty']!r}.")
        guess = opts["initial_guess"]
        if not (callable(guess) or guess in ("terminal", "hold")):
            raise SolverOptionError(
                f"ipopt-ms: initial_guess must be 'terminal', 'hold' or a callable (x0, start_sample) -> (X, U); "
                f"got {guess!r}."
            )
        self.initial_guess = guess
        self._targets: dict[int, np.ndarray | None] = {}
        self._target_solver: tuple[ca.Function | None] | None = None
        if opts["linear_quadratic"] not in ("auto", True, False):
            raise SolverOptionError(
                f"ipopt-ms: linear_quadratic must be 'auto', True or False; got {opts['linear_quadratic']!r}."
            )

        user: dict[str, Any] = {}
        if ipopt_options is not None:
            if not isinstance(ipopt_options, dict):
                raise SolverOptionError(
                    f"ipopt-ms: ipopt_options must be a dict of IPOPT options; got {type(ipopt_options).__name__}."
                )
            user.update(ipopt_options)
        user.update(options)
        self.user_ipopt_options = {(k[6:] if str(k).startswith("ipopt.") else str(k)): v for k, v in user.items()}

        ocp = self.ocp
        self._nb = ocp.nu + ocp.nx  # variables per block [u_j, x_{j+1}]
        self._ngb = ocp.nx + ocp.nh  # constraint rows per block [dynamics; path]
        self._layouts: dict[tuple[int, ...], _Layout] = {}
        self._by_start: dict[int, _Layout] = {}
        self._ends: dict[int, bool] = {}
        self._params: dict[int, np.ndarray] = {}
        self._guess_u = safe_control(ocp)
        finite = np.concatenate([ocp.h_lb[np.isfinite(ocp.h_lb)], ocp.h_ub[np.isfinite(ocp.h_ub)]])
        # A returned plan may break a hard path constraint by at most this (IPOPT relaxes bounds by ~1e-8).
        self._viol_tol = 1e-6 * (1.0 + float(np.abs(finite).max(initial=0.0)))

        # Build the layout of sample 0 now: structure detection, option checks, first errors early.
        first = self._layout_expressions(0)
        if opts["linear_quadratic"] == "auto":
            self.linear_quadratic = self._is_linear_quadratic(first["nlp"])
        else:
            self.linear_quadratic = bool(opts["linear_quadratic"])
        base = dict(_IPOPT_DEFAULTS)
        if self.linear_quadratic:
            base.update(_IPOPT_LQ)
        self.ipopt_options_cold = {**base, **self.user_ipopt_options}
        self.ipopt_options_warm = {**base, **_IPOPT_WARM, **self.user_ipopt_options}
        self._check_ipopt_options(self.ipopt_options_warm)
        self._check_ipopt_options(self.ipopt_options_cold)
        if soft_iter is None:
            hard_iter = self.ipopt_options_cold["max_iter"]
            soft_iter = max(_SOFT_MAX_ITER, int(hard_iter)) if isinstance(hard_iter, (int, np.integer)) else None
        self.soft_max_iter = _SOFT_MAX_ITER if soft_iter is None else int(soft_iter)
        self.ipopt_options_soft = {**self.ipopt_options_cold, "max_iter": self.soft_max_iter}
        self._add_layout(0, first)

    # ------------------------------------------------------------------ options
    @staticmethod
    def _casadi_options(ipopt: dict[str, Any]) -> dict[str, Any]:
        return {"ipopt": dict(ipopt), "print_time": False, "error_on_fail": False}

    def _probe(self, ipopt: dict[str, Any]) -> tuple[str, str] | None:
        """Build and run IPOPT on a one-variable problem; ``None`` if fine, else ``(kind, message)``."""
        z = ca.SX.sym("z")
        opts = self._casadi_options({**ipopt, "print_level": 0, "sb": "yes"})
        try:
            probe = ca.nlpsol("ipopt_ms_probe", "ipopt", {"x": z, "f": (z - 1) ** 2}, opts)
        except RuntimeError as exc:
            msg = str(exc)
            if "No such IPOPT option" in msg:
                return "unknown", msg.split("No such IPOPT option:")[-1].strip().split()[0]
            # Drop CasADi's source location ("…/ipopt_interface.cpp:343: ") from the last line.
            return "value", re.sub(r"^.*?\.(?:cpp|hpp):\d+:\s*", "", msg.strip().splitlines()[-1])
        probe(x0=0.0)
        if probe.stats().get("return_status", "") == "Invalid_Option":
            return "value", "IPOPT answered Invalid_Option"
        return None

    def _check_ipopt_options(self, ipopt: dict[str, Any]) -> None:
        """Check the options on a one-variable problem and raise :class:`SolverOptionError` naming the culprit."""
        if str(ipopt.get("linear_solver", "mumps")).lower() == "pardiso":
            raise SolverOptionError(
                "ipopt-ms: linear_solver='pardiso' makes IPOPT load an external Pardiso library and crashes the "
                "process where it is missing; use 'mumps' (default, fastest here) or 'spral' (both ship with CasADi), "
                "or an HSL solver such as 'ma27' if libhsl is installed."
            )
        failure = self._probe(ipopt)
        if failure is None:
            return
        kind, detail = failure
        if kind == "unknown":
            close = difflib.get_close_matches(detail, _COMMON_IPOPT + tuple(_OWN_OPTIONS), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise SolverOptionError(
                f"ipopt-ms: IPOPT has no option {detail!r}.{hint} The backend's own options are "
                f"{', '.join(sorted(_OWN_OPTIONS))}; every other keyword goes to IPOPT "
                "(see https://coin-or.github.io/Ipopt/OPTIONS.html for its option list)."
            )
        # Find the option to blame: the first user option that fails on its own.
        base = {k: v for k, v in ipopt.items() if k not in self.user_ipopt_options}
        for name, value in self.user_ipopt_options.items():
            if self._probe({**base, name: value}) is not None:
                extra = ""
                if name == "linear_solver":
                    extra = " This CasADi build ships 'mumps' (default) and 'spral'; HSL solvers need libhsl."
                raise SolverOptionError(
                    f"ipopt-ms: IPOPT rejected the value {value!r} of option {name!r} ({detail}).{extra} "
                    "Give a number for a numeric option, one of the listed words for a string option, within "
                    "the documented range (https://coin-or.github.io/Ipopt/OPTIONS.html)."
                )
        raise SolverOptionError(
            f"ipopt-ms: IPOPT rejected the combination of options {self.user_ipopt_options!r} ({detail}); "
            "drop them one at a time to find the conflict."
        )

    # ------------------------------------------------------------------ NLP construction
    @staticmethod
    def _layout_key(layout: HorizonLayout) -> tuple[Any, ...]:
        return layout.key

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Only numbers change: the NLPs take the table through their parameter vector."""
        self._params.clear()
        self._targets.clear()

    def _layout_expressions(self, start_sample: int) -> dict[str, Any]:
        """Symbolic multiple-shooting NLP (hard constraints) for the layout of ``start_sample``.

        The NLP parameter is ``P = [x0; p(stage rows); p(end_row); p(final state's row)]``
        (see :meth:`_parameters`): stage costs take their step's column, the terminal costs at
        phase ends ``p_end``, the path constraints and terminal cost of the final state ``p_final``.
        """
        ocp, H = self.ocp, self.horizon
        nx, nu, npar = ocp.nx, ocp.nu, ocp.np
        layout = ocp.horizon_layout(start_sample, H)
        x0 = ca.SX.sym("x0", nx)
        Pst = ca.SX.sym("p_stage", npar, H)
        pN = ca.SX.sym("p_end", npar)
        pfin = ca.SX.sym("p_final", npar)
        P = ca.vertcat(x0, ca.vec(Pst), pN, pfin)
        U = ca.SX.sym("u", nu, H)
        X = ca.SX.sym("x", nx, H)  # x_1..x_H
        w = ca.vec(ca.vertcat(U, X))  # blocks [u_j; x_{j+1}]

        def state_parameter(j: int) -> ca.SX:
            """Parameters of the state x_j (j = 1..H)."""
            return Pst[:, j] if j < H else pfin

        def stage(j: int, x: ca.SX, u: ca.SX, row: int) -> ca.SX:
            return ocp.stage_cost(x, u, Pst[:, j])

        def terminal(j: int, x: ca.SX, row: int) -> ca.SX:
            return ocp.terminal_cost(x, pN if j < H else pfin)

        dyn, path, g_blocks = [], [], []

        def link(j: int, y: ca.SX) -> ca.SX:
            # Multiple shooting: the walk goes on from the decision variable; the defect is a constraint.
            d = y - X[:, j]
            h = ocp.path_constraints(X[:, j], state_parameter(j + 1))
            dyn.append(d)
            path.append(h)
            g_blocks.append(ca.vertcat(d, h))
            return X[:, j]

        _, f = layout.walk(x0, lambda j, x: U[:, j], ocp.step, ocp.reset, stage, terminal, link=link, zero=ca.SX(0))
        g = ca.vertcat(*g_blocks)
        lbx = np.tile(np.concatenate([ocp.u_lb, np.full(nx, -np.inf)]), H)
        ubx = np.tile(np.concatenate([ocp.u_ub, np.full(nx, np.inf)]), H)
        lbg = np.tile(np.concatenate([np.zeros(nx), ocp.h_lb]), H)
        ubg = np.tile(np.concatenate([np.zeros(nx), ocp.h_ub]), H)

        # The plan's own simulation and cost, exactly as OCP.plan_cost computes them (the same walk, single shooting).
        Us = ca.SX.sym("U", nu, H)

        xs, cost = layout.walk(x0, lambda j, x: Us[:, j], ocp.step, ocp.reset, stage, terminal, zero=ca.SX(0))
        hs = [ocp.path_constraints(xs[j + 1], state_parameter(j + 1)) for j in range(H)]
        plan = ca.Function("plan", [Us, P], [ca.horzcat(*xs), cost, ca.horzcat(*hs)])
        return {
            "layout": layout,
            "key": self._layout_key(layout),
            "nlp": {"x": w, "p": P, "f": f, "g": g},
            "X": X,
            "U": U,
            "P": P,
            "x0": x0,
            "path": path,
            "dyn": dyn,
            "f": f,
            "bounds": (lbx, ubx, lbg, ubg),
            "plan": plan,
        }

    def _is_linear_quadratic(self, nlp: dict[str, ca.SX]) -> bool:
        """Whether the Lagrangian's Hessian and the constraint Jacobian are constant in the decisions."""
        w, g, f = nlp["x"], nlp["g"], nlp["f"]
        lam = ca.SX.sym("lam", g.size1())
        hess = ca.hessian(f + ca.dot(lam, g), w)[0]
        jac = ca.jacobian(g, w)
        return not ca.depends_on(hess, ca.vertcat(w, lam)) and not ca.depends_on(jac, w)

    def _add_layout(self, start_sample: int, expr: dict[str, Any] | None = None) -> _Layout:
        if expr is None:
            expr = self._layout_expressions(start_sample)
        lbx, ubx, lbg, ubg = expr["bounds"]
        lay = _Layout(
            key=expr["key"],
            nlp=expr["nlp"],
            lbx=lbx,
            ubx=ubx,
            lbg=lbg,
            ubg=ubg,
            plan=expr["plan"],
            linear_quadratic=self.linear_quadratic,
            solvers={},
        )
        lay.soft = self._soft_nlp(expr)
        self._layouts[lay.key] = lay
        return lay

    def _soft_nlp(self, expr: dict[str, Any]) -> _SoftLayout | None:
        """The NLP with each finite side of each path constraint relaxed by a non-negative slack (L1 penalty)."""
        ocp, H = self.ocp, self.horizon
        nh = ocp.nh
        if nh == 0:
            return None
        lo = np.flatnonzero(np.isfinite(ocp.h_lb))
        hi = np.flatnonzero(np.isfinite(ocp.h_ub))
        if lo.size + hi.size == 0:
            return None
        nx = ocp.nx
        S = ca.SX.sym("s", nh, H)
        U, X = expr["U"], expr["X"]
        w = ca.vec(ca.vertcat(U, X, S))
        blocks = []
        for j in range(H):
            h = expr["path"][j]
            rows = [expr["dyn"][j]]
            rows += [h[int(i)] + S[int(i), j] for i in lo]
            rows += [h[int(i)] - S[int(i), j] for i in hi]
            blocks.append(ca.vertcat(*rows))
        f = expr["f"] + self.soft_penalty * ca.sum1(ca.vec(S))
        nsr = lo.size + hi.size
        lbg_b = np.concatenate([np.zeros(nx), ocp.h_lb[lo], np.full(hi.size, -np.inf)])
        ubg_b = np.concatenate([np.zeros(nx), np.full(lo.size, np.inf), ocp.h_ub[hi]])
        assert lbg_b.size == nx + nsr
        lbx = np.tile(np.concatenate([ocp.u_lb, np.full(nx, -np.inf), np.zeros(nh)]), H)
        ubx = np.tile(np.concatenate([ocp.u_ub, np.full(nx, np.inf), np.full(nh, np.inf)]), H)
        nlp = {"x": w, "p": expr["P"], "f": f, "g": ca.vertcat(*blocks)}
        return _SoftLayout(nlp, lbx, ubx, np.tile(lbg_b, H), np.tile(ubg_b, H))

    def _layout(self, start_sample: int) -> _Layout:
        lay = self._by_start.get(start_sample)
        if lay is None:
            layout = self.ocp.horizon_layout(start_sample, self.horizon)
            lay = self._layouts.get(self._layout_key(layout))
            if lay is None:
                lay = self._add_layout(start_sample)
            self._by_start[start_sample] = lay
            self._ends[start_sample] = layout.ends_on_phase_end
        return lay

    def _solver(self, lay: _Layout, kind: str) -> ca.Function:
        fn = lay.solvers.get(kind)
        if fn is None:
            ipopt = self.ipopt_options_warm if kind == "warm" else self.ipopt_options_cold
            fn = ca.nlpsol(f"ipopt_ms_{kind}", "ipopt", lay.nlp, self._casadi_options(ipopt))
            self.build_count += 1
            lay.solvers[kind] = fn
        return fn

    def _soft_solver(self, soft: _SoftLayout) -> ca.Function:
        if soft.solver is None:
            soft.solver = ca.nlpsol("ipopt_ms_soft", "ipopt", soft.nlp, self._casadi_options(self.ipopt_options_soft))
            self.build_count += 1
        return soft.solver

    def prepare(self) -> int:
        """Build the NLPs of every start offset (and their warm-start variants, and cold-start targets) up front.

        Returns
        -------
        int
            How many distinct layouts there are.
        """
        for i in range(self.ocp.n_offsets):
            lay = self._layout(i)
            self._solver(lay, "cold")
            self._solver(lay, "warm")
            if self.initial_guess == "terminal":
                self._terminal_target(self.ocp.horizon_layout(i, self.horizon).final_sample)
        return len(self._layouts)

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
                fn = ca.nlpsol("ipopt_ms_target", "ipopt", nlp, self._casadi_options(dict(_IPOPT_DEFAULTS)))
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
            try:
                Xg, Ug = self.initial_guess(x0, start_sample)
                Xg = np.asarray(Xg, dtype=float).reshape(H, ocp.nx)
                Ug = np.asarray(Ug, dtype=float).reshape(H, ocp.nu)
            except (TypeError, ValueError) as exc:
                raise SolverOptionError(
                    f"ipopt-ms: initial_guess must return (X, U) of shapes ({H}, {ocp.nx}) and ({H}, {ocp.nu}): {exc}"
                ) from exc
            X, U = Xg, np.clip(Ug, ocp.u_lb, ocp.u_ub)
        elif self.initial_guess == "terminal":
            target = self._terminal_target(ocp.horizon_layout(start_sample, H).final_sample)
            if target is not None:
                s = (np.arange(1, H + 1) / H)[:, None]
                X = (1.0 - s) * x0 + s * target
        return np.concatenate([U, X], axis=1).reshape(-1)

    def _shift(self, ws: _WarmStart, start_sample: int) -> _WarmStart | None:
        """The warm start moved to ``start_sample`` (the plan shifted, its tail extended by the last control)."""
        ocp, H, N = self.ocp, self.horizon, self.ocp.N
        if ws.horizon != H or ws.w.shape != (H, self._nb):
            return None
        d = (int(start_sample) - ws.start_sample) % N
        if d == 0:
            return ws
        if d >= H:
            return None
        w = ws.w.copy()
        lam_x = None if ws.lam_x is None else ws.lam_x.copy()
        lam_g = None if ws.lam_g is None else ws.lam_g.copy()
        nu = ocp.nu
        s = ws.start_sample
        for _ in range(d):
            self._layout(s)
            ends = self._ends[s]
            w[:-1] = w[1:]
            u_last = w[-1, :nu].copy()
            x_prev = w[-1, nu:].copy()
            if ends and H > 1:
                x_prev = np.array(ocp.reset(x_prev)).reshape(-1)
                w[-2, nu:] = x_prev
            w[-1, :nu] = u_last
            w[-1, nu:] = np.array(ocp.step(x_prev, u_last)).reshape(-1)
            if lam_x is not None:
                lam_x[:-1] = lam_x[1:]
            if lam_g is not None:
                lam_g[:-1] = lam_g[1:]
            s = (s + 1) % N
        return _WarmStart(int(start_sample), H, w, lam_x, lam_g)

    # ------------------------------------------------------------------ solve
    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        t0 = time.perf_counter()
        H = self.horizon
        start_sample = int(start_sample) % self.ocp.N
        lay = self._layout(start_sample)
        P = self._parameters(x0, start_sample)
        ws = self._shift(warm_start, start_sample) if isinstance(warm_start, _WarmStart) else None

        args: dict[str, Any] = {"p": P, "lbx": lay.lbx, "ubx": lay.ubx, "lbg": lay.lbg, "ubg": lay.ubg}
        kind = "cold"
        if ws is not None:
            args["x0"] = ws.w.reshape(-1)
            if ws.lam_x is not None and ws.lam_g is not None:
                args["lam_x0"] = ws.lam_x.reshape(-1)
                args["lam_g0"] = ws.lam_g.reshape(-1)
                kind = "warm"
        else:
            args["x0"] = self._initial_guess(x0, start_sample)
        res, ret, iters, t_ipopt = self._call(self._solver(lay, kind), args)
        status = ipopt_status(ret)
        stats: dict[str, Any] = {
            "iterations": iters,
            "ipopt_status": ret,
            "ipopt_time": t_ipopt,
            "warm_started": ws is not None,
            "dual_warm_started": kind == "warm",
        }
        w = lam_x = lam_g = None
        if res is not None:
            w = np.array(res["x"]).reshape(H, self._nb)
            lam_x = np.array(res["lam_x"]).reshape(H, self._nb)
            lam_g = np.array(res["lam_g"]).reshape(H, self._ngb)

        base = dict(stats)
        hard = self._finish(x0, start_sample, lay, P, w, lam_x, lam_g, status, stats, t0)
        if hard.success or not self.soft_fallback or lay.soft is None or ret in _NO_SOFTEN:
            return hard
        # No usable hard answer (its final status, after the plan's own constraint check): the soft problem.
        guess = ws.w if ws is not None else w
        w_soft, ret_soft, it_soft, t_soft = self._solve_soft(lay, P, x0, guess, start_sample)
        base.update(
            hard_status=ret,
            hard_result=hard.status.value,
            hard_iterations=iters,
            soft_status=ret_soft,
            soft_iterations=it_soft,
            iterations=iters + it_soft,
            ipopt_time=t_ipopt + t_soft,
        )
        status = Status.SOFT_FALLBACK if ipopt_status(ret_soft).success else ipopt_status(ret_soft)
        return self._finish(x0, start_sample, lay, P, w_soft, None, None, status, base, t0)

    def solve_soft(self, x0: Any, start_sample: int = 0) -> Solution:
        """Solve the softened problem directly (path constraints under the L1 exact penalty).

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
        """
        t0 = time.perf_counter()
        x0 = self.ocp.check_state(x0)
        start_sample = int(start_sample) % self.ocp.N
        lay = self._layout(start_sample)
        if lay.soft is None:
            raise SolverOptionError(
                f"ipopt-ms: {self.ocp.name!r} has no path constraint with a finite bound, so there is nothing to "
                "soften; use solve()."
            )
        P = self._parameters(x0, start_sample)
        w, ret, iters, t_ipopt = self._solve_soft(lay, P, x0, None, start_sample)
        status = Status.SOFT_FALLBACK if ipopt_status(ret).success else ipopt_status(ret)
        stats = {"iterations": iters, "ipopt_status": ret, "soft_status": ret, "ipopt_time": t_ipopt}
        return self._finish(x0, start_sample, lay, P, w, None, None, status, stats, t0)

    @staticmethod
    def _call(solver: ca.Function, args: dict[str, Any]) -> tuple[dict[str, Any] | None, str, int, float]:
        """Run one ``nlpsol``; return its result (``None`` on an exception), IPOPT status, iterations, wall time."""
        t = time.perf_counter()
        try:
            res = solver(**args)
        except RuntimeError:  # an evaluation error inside IPOPT (e.g. NaN in a user function)
            return None, "NonIpopt_Exception_Thrown", 0, time.perf_counter() - t
        t = time.perf_counter() - t
        st = solver.stats()
        return res, str(st.get("return_status", "")), int(st.get("iter_count", 0)), t

    def _finish(
        self,
        x0: np.ndarray,
        start_sample: int,
        lay: _Layout,
        P: np.ndarray,
        w: np.ndarray | None,
        lam_x: np.ndarray | None,
        lam_g: np.ndarray | None,
        status: Status,
        stats: dict[str, Any],
        t0: float,
    ) -> Solution:
        """Simulate and price the plan's controls, check the hard constraints, pack the Solution."""
        ocp, H = self.ocp, self.horizon
        stats["violation"] = 0.0
        if w is None or not np.isfinite(w).all():
            status = Status.NUMERICAL_ERROR if status.success else status
            X = np.full((H + 1, ocp.nx), np.nan)
            X[0] = x0
            U = np.full((H, ocp.nu), np.nan)
            stats["violation"] = np.nan
            return Solution(X, U, np.nan, status, time.perf_counter() - t0, stats, None, start_sample)
        U = np.clip(w[:, : ocp.nu], ocp.u_lb, ocp.u_ub)
        Xp, cost, hv = lay.plan(U.T, P)
        X = np.array(Xp).T
        stats["defect"] = float(np.abs(X[1:] - w[:, ocp.nu :]).max())
        if ocp.nh:
            hv = np.array(hv).T.reshape(H, ocp.nh)
            viol_all = np.maximum(np.maximum(ocp.h_lb - hv, hv - ocp.h_ub), 0.0)
            viol = viol_all.max(axis=1)
            stats["violation"] = float(viol.max())
            stats["violation_per_sample"] = viol
            if status is Status.SOFT_FALLBACK:
                stats["violation_sum"] = float(viol_all.sum())
                stats["violated_samples"] = int(np.count_nonzero(viol > self._viol_tol))
            elif status.success and stats["violation"] > self._viol_tol:
                # IPOPT converged (perhaps only to its acceptable level) but the plan breaks a hard constraint.
                status = Status.NUMERICAL_ERROR
        warm = _WarmStart(start_sample, H, w.copy(), lam_x, lam_g)
        return Solution(X, U, float(cost), status, time.perf_counter() - t0, stats, warm, start_sample)

    def _solve_soft(
        self, lay: _Layout, P: np.ndarray, x0: np.ndarray, guess: np.ndarray | None, start_sample: int
    ) -> tuple[np.ndarray | None, str, int, float]:
        """Solve the softened problem; return the plan in the hard layout, IPOPT status, iterations, wall time."""
        ocp, H = self.ocp, self.horizon
        soft = lay.soft
        assert soft is not None
        if guess is None or not np.isfinite(guess).all():
            guess = self._initial_guess(x0, start_sample).reshape(H, self._nb)
        # Slacks start at the guess's violation plus a margin, so that IPOPT starts inside the softened rows.
        Xg = guess[:, ocp.nu :]
        rows = P[ocp.nx :].reshape(H + 2, ocp.np) if ocp.np else np.zeros((H + 2, 0))
        hv = np.array(
            [
                np.array(ocp.path_constraints(Xg[j], rows[j + 1] if j + 1 < H else rows[H + 1])).reshape(-1)
                for j in range(H)
            ]
        ).reshape(H, ocp.nh)
        s0 = np.maximum(np.maximum(ocp.h_lb - hv, hv - ocp.h_ub), 0.0) + 1e-3
        w0 = np.concatenate([guess, np.where(np.isfinite(s0), s0, 1e-3)], axis=1).reshape(-1)
        args = {"x0": w0, "p": P, "lbx": soft.lbx, "ubx": soft.ubx, "lbg": soft.lbg, "ubg": soft.ubg}
        res, ret, iters, t = self._call(self._soft_solver(soft), args)
        if res is None:
            return None, ret, iters, t
        w = np.array(res["x"]).reshape(H, self._nb + ocp.nh)
        return w[:, : self._nb].copy(), ret, iters, t

    # ------------------------------------------------------------------ closed loop
    def controller(self, warm_start: bool = True) -> IpoptController:
        """Receding-horizon feedback: re-solve from the measured state at every call, apply the first control.

        Parameters
        ----------
        warm_start : bool
            Start each solve from the previous plan shifted by one sample, primal and dual
            (default). ``False`` starts IPOPT cold at every call.

        Returns
        -------
        IpoptController
        """
        return IpoptController(self, warm_start=warm_start)


class IpoptController(RecedingHorizonController):
    """Receding-horizon controller of :class:`IpoptMultipleShooting`.

    At global sample ``k`` it plans from phase sample ``k % N`` (so it knows where each
    phase ends inside the horizon), applies the first control and keeps the plan, shifted
    by one sample with its multipliers, as the next call's warm start. A failed solve falls
    back as :class:`ocp_toolbox.RecedingHorizonController` does (the last good plan's next
    control, else the safe control) and reports ``Status.SAFE_FALLBACK``; a softened solve
    is applied and reported as ``Status.SOFT_FALLBACK``.

    Parameters
    ----------
    solver : IpoptMultipleShooting
    warm_start : bool
        Warm start from the shifted previous plan (default ``True``).
    """

    def __init__(self, solver: IpoptMultipleShooting, warm_start: bool = True) -> None:
        self.warm_start = bool(warm_start)
        super().__init__(solver)

    def __call__(self, x: Any, k: int) -> np.ndarray:
        out = super().__call__(x, k)
        if not self.warm_start:
            self._warm.clear()
        return out
