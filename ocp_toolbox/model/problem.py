"""The problem definition: one optimal-control problem, written once in CasADi symbols.

An :class:`OCP` holds the continuous-time model and the costs as CasADi expressions,
validates them, compiles them to CasADi ``Function`` objects (the discrete step, the costs,
the path constraints, the reset map between phases), simulates and prices plans by the
horizon rule, and answers the structural questions the backends ask (inherited from
:class:`~ocp_toolbox.model.structure.StructureQueries`). Backends consume an OCP only through
this interface, so one definition serves all of them.

Time comes in one of two structures:

- *phased* (``phase_duration=T``): phases of ``N = T / dt`` samples (for walking, one
  footstep). At the end of each phase the terminal cost is charged and the reset map
  ``x+ = reset(x)`` moves the state into the frame of the next phase. Time-varying
  parameters (e.g. the reference trajectory) are tabulated per sample of the phase:
  ``parameter_values[i]`` for ``i = 0..N``; the running cost at sample ``i`` uses row ``i``,
  the terminal cost at the phase end uses row ``N``.
- *time-invariant* (``phase_duration=None``, ``horizon=T``): no phases, no reset; the
  terminal cost is charged only at a horizon's end, and the parameter table is one row.
  ``N = T / dt`` is then only the default horizon (and the block :func:`ocp_toolbox.simulate`
  counts in ``n_phases``).

How a horizon is priced and simulated under either structure is stated once, in
:class:`~ocp_toolbox.model.layout.HorizonLayout` (from :meth:`OCP.horizon_layout`); every
backend reads it there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np

from ..errors import InvalidInputError, ProblemDefinitionError
from .constraints import constraint_rows
from .discretization import DISCRETIZATIONS, discrete_step
from .identity import problem_fingerprint
from .layout import HorizonLayout, horizon_layout
from .pricing import cost_terms
from .structure import StructureQueries
from .validation import (
    bounds_pair,
    disjoint_symbols,
    expression,
    finite_array,
    labels,
    parameter_table,
    symbol_vector,
)

__all__ = ["OCP"]


class OCP(StructureQueries):
    """An optimal-control problem in CasADi symbols, compiled for every backend.

    Parameters
    ----------
    states, controls : casadi.SX
        Column vectors of symbols, ``(nx, 1)`` and ``(nu, 1)``.
    dynamics : casadi.SX
        Continuous-time right-hand side ``xdot = f(x, u, p)``, ``(nx, 1)``; with
        ``discretization="discrete"`` the step itself, ``x+ = F(x, u, p)``. Parameters may reach
        the model (a mass, a wind): the step at sample ``i`` uses the parameter row of ``i``.
    dt : float
        Sample time in seconds.
    phase_duration : float or None
        Duration of one phase in seconds; must be a whole number of samples (``N`` of them).
        ``None`` makes the problem *time-invariant*: no phases, no reset, the terminal cost
        only at a horizon's end, one row of parameters; ``horizon`` is then required.
    horizon : float, optional
        Time-invariant problems only (and required there): the default planning horizon in
        seconds, a whole number of samples (``N`` of them). It is the horizon a solver gets
        when built without ``horizon=``, and the block that :func:`ocp_toolbox.simulate`
        counts in ``n_phases``. Phased problems take one phase as their default horizon and
        refuse this keyword (give the solver ``horizon=`` in samples instead).
    running_cost : casadi.SX
        Scalar cost *rate* ``l(x, u, p)``; the discrete stage cost is ``l * dt``.
    terminal_cost : casadi.SX, optional
        Scalar ``g(x, p)`` charged at every phase end (with ``p`` the row ``N``) and at a
        horizon's end; for a time-invariant problem at a horizon's end only.
    parameters : casadi.SX, optional
        Column of (time-varying) parameter symbols (e.g. the reference).
    parameter_values : array_like, optional
        Phased: ``(N + 1, np)`` table of parameter values per phase sample (one ``(np,)`` row
        is broadcast). Time-invariant: one row, ``(np,)`` (or ``(1, np)``), or a trajectory
        ``(K, np)`` whose row ``i`` is the parameter of global sample ``i`` (a reference that
        varies along the horizon; past its end the last row holds). See
        :meth:`check_parameter_values`.
    control_bounds : tuple of array_like, optional
        ``(lb, ub)`` box on the controls; ``-inf``/``inf`` for none.
    path_constraints : casadi.SX, optional
        Column ``h(x, u, p)`` with ``path_bounds[0] <= h <= path_bounds[1]`` on every sample: a row
        of the states only on every state after the start, a row that involves the controls on
        every state and the control applied from it (see :mod:`ocp_toolbox.model.constraints`).
    path_bounds : tuple of array_like, optional
        Bounds of the path constraints.
    path_soft : mapping, optional
        Row -> ``(l1, l2)``: that row of the path constraints may be violated by ``s`` at the price
        ``l1 * s + l2 * s**2`` per sample, added to the cost; the other rows are hard.
    terminal_constraints : casadi.SX, optional
        Column ``h_T(x, p)`` with ``terminal_bounds[0] <= h_T <= terminal_bounds[1]`` wherever the
        terminal cost is charged (each phase end, before the reset, and a horizon's end).
    terminal_bounds : tuple of array_like, optional
        Bounds of the terminal constraints.
    terminal_soft : mapping, optional
        Row -> ``(l1, l2)`` soft prices of terminal-constraint rows, as ``path_soft``.
    diffusion : array_like, optional
        ``(nx, nw)`` diffusion matrix ``Sigma`` of ``dx = f dt + Sigma dW``; zero if omitted.
    reset : tuple or casadi.SX, optional
        Map between phases: ``(S, s)`` for ``x+ = S x + s``, or an SX expression in ``states``
        and ``parameters`` (with the phase end's parameter row). ``None`` is the identity.
    discretization : {"euler", "rk4", "exact", "discrete"}
        How the continuous dynamics become the discrete step; ``exact`` (zero-order hold)
        needs affine dynamics whose matrices do not depend on the parameters; ``discrete``:
        ``dynamics`` is the step itself.
    initial_state, initial_spread : array_like, optional
        Nominal start state and half-widths of the uniform box around it that starts are
        sampled from (see :meth:`sample_initial_states`).
    state_names, state_units, control_names, control_units : sequence of str, optional
        Labels for plots and reports.
    name : str
        A short name of the problem.
    """

    def __init__(
        self,
        *,
        states: ca.SX,
        controls: ca.SX,
        dynamics: ca.SX,
        dt: float,
        phase_duration: float | None = None,
        running_cost: ca.SX,
        terminal_cost: ca.SX | None = None,
        parameters: ca.SX | None = None,
        parameter_values: Any = None,
        control_bounds: tuple[Any, Any] | None = None,
        path_constraints: ca.SX | None = None,
        path_bounds: tuple[Any, Any] | None = None,
        path_soft: Any = None,
        terminal_constraints: ca.SX | None = None,
        terminal_bounds: tuple[Any, Any] | None = None,
        terminal_soft: Any = None,
        diffusion: Any = None,
        reset: Any = None,
        discretization: str = "euler",
        initial_state: Any = None,
        initial_spread: Any = None,
        state_names: Sequence[str] | None = None,
        state_units: Sequence[str] | None = None,
        control_names: Sequence[str] | None = None,
        control_units: Sequence[str] | None = None,
        name: str = "ocp",
        horizon: float | None = None,
    ) -> None:
        self.name = str(name)
        self.x = symbol_vector(states, "states")
        self.u = symbol_vector(controls, "controls")
        self.nx, self.nu = self.x.size1(), self.u.size1()
        if self.nx == 0:
            raise ProblemDefinitionError("states is empty; declare at least one state symbol.")
        if parameters is None:
            parameters = ca.SX.sym("p", 0)
        self.p = symbol_vector(parameters, "parameters")
        self.np = self.p.size1()
        disjoint_symbols({"states": self.x, "controls": self.u, "parameters": self.p})

        # Time grid.
        self.dt = float(finite_array(dt, "dt"))
        if not self.dt > 0:
            raise ProblemDefinitionError(f"dt must be positive; got {dt}.")
        if phase_duration is None and horizon is None:
            raise ProblemDefinitionError(
                "give phase_duration= (seconds per phase, for a problem with phases and resets such as walking) "
                "or, for a time-invariant problem, phase_duration=None and horizon= (its default horizon in seconds)."
            )
        if phase_duration is not None and horizon is not None:
            raise ProblemDefinitionError(
                "horizon= is for time-invariant problems (phase_duration=None); a phased problem's default horizon is "
                "one phase. Drop horizon= and give the solver horizon= in samples, or set phase_duration=None."
            )
        #: No phases: no reset, the terminal cost only at a horizon's end, parameters by global sample.
        self.time_invariant = phase_duration is None
        what = "horizon" if self.time_invariant else "phase_duration"
        duration = float(finite_array(horizon if self.time_invariant else phase_duration, what))
        samples = duration / self.dt
        self.N = int(round(samples))
        if self.N < 1 or abs(samples - self.N) > 1e-9 * max(1.0, samples):
            raise ProblemDefinitionError(
                f"{what} {duration} s is not a whole number of samples of dt = {self.dt} s "
                f"({samples:.6g} samples); choose dt so that {what} / dt is an integer, "
                f"e.g. dt = {duration / max(1, round(samples)):.6g}."
            )
        self.phase_duration: float | None = None if self.time_invariant else duration
        self.horizon_duration: float | None = duration if self.time_invariant else None
        #: Rows of the parameter table (``N + 1``; a time-invariant problem's: set by the table it is given).
        self.n_rows = None if self.time_invariant else self.N + 1
        #: Parameter row of the terminal cost at a phase end (``N``; ``0`` for a time-invariant problem).
        self.end_row = 0 if self.time_invariant else self.N

        # Expressions.
        of_x_u_p = {"states": self.x, "controls": self.u, "parameters": self.p}
        of_x_p = {"states": self.x, "parameters": self.p}
        self.dynamics_expr = expression(dynamics, "dynamics", (self.nx, 1), of_x_u_p)
        self.running_cost_expr = expression(running_cost, "running_cost", (1, 1), of_x_u_p)
        terminal_cost = ca.SX(0) if terminal_cost is None else terminal_cost
        self.terminal_cost_expr = expression(terminal_cost, "terminal_cost", (1, 1), of_x_p, of_x_u_p)

        # Parameters table (a problem without parameters ignores a table given to it).
        self.parameter_values = self._table(None if self.np == 0 else parameter_values, ProblemDefinitionError)
        self.n_rows = self.parameter_values.shape[0]
        #: A time-invariant problem given more than one row: row ``i`` is the parameter of global sample ``i``
        #: (held at the last row past the end), so a horizon sees the reference coming.
        self.parameter_trajectory = self.time_invariant and self.n_rows > 1
        #: Distinct starts that fix a horizon's rule: phase samples ``0..N-1``; one for a time-invariant
        #: problem, or one per row of its parameter trajectory.
        self.n_offsets = self.n_rows if self.parameter_trajectory else (1 if self.time_invariant else self.N)

        # Bounds.
        self.u_lb, self.u_ub = bounds_pair(control_bounds, self.nu, "control_bounds")
        #: Path-constraint rows (state rows, mixed rows, soft prices): see ocp_toolbox.model.constraints.
        self.path_rows = constraint_rows(
            path_constraints, path_bounds, path_soft, ("path_constraints", "path_bounds", "path_soft"), of_x_u_p, self.u
        )
        self.path_expr, self.h_lb, self.h_ub = self.path_rows.expr, self.path_rows.lb, self.path_rows.ub
        self.nh = self.path_rows.n
        #: Terminal-constraint rows, imposed where the terminal cost is charged.
        self.terminal_rows = constraint_rows(
            terminal_constraints,
            terminal_bounds,
            terminal_soft,
            ("terminal_constraints", "terminal_bounds", "terminal_soft"),
            of_x_p,
            declared=of_x_u_p,
        )

        # Noise.
        if diffusion is None:
            diffusion = np.zeros((self.nx, 1))
        sigma = finite_array(diffusion, "diffusion")
        if sigma.ndim == 1:
            sigma = np.diag(sigma) if sigma.shape[0] == self.nx else sigma
        if sigma.ndim != 2 or sigma.shape[0] != self.nx:
            raise ProblemDefinitionError(
                f"diffusion must be an (nx, nw) = ({self.nx}, nw) matrix or a length-{self.nx} diagonal; "
                f"got shape {np.shape(diffusion)}."
            )
        self.diffusion = sigma
        self.diffusion.setflags(write=False)
        self.nw = sigma.shape[1]

        # Discretization and compiled functions.
        if discretization not in DISCRETIZATIONS:
            raise ProblemDefinitionError(
                f"unknown discretization {discretization!r}; use one of {', '.join(DISCRETIZATIONS)}."
            )
        self.discretization = discretization
        #: The dynamics are continuous in time (``discretization`` other than ``"discrete"``).
        self.continuous_time = discretization != "discrete"
        x, u, p = self.x, self.u, self.p
        #: ``xdot = f(x, u, p)`` of a continuous-time model (``None`` for a discrete one).
        self.continuous_dynamics = (
            ca.Function("f", [x, u, p], [self.dynamics_expr], ["x", "u", "p"], ["xdot"])
            if self.continuous_time
            else None
        )
        step = discrete_step(x, u, p, self.dynamics_expr, self.dt, discretization)
        self.step = ca.Function("step", [x, u, p], [step], ["x", "u", "p"], ["x_next"])
        self.running_cost = ca.Function("l", [x, u, p], [self.running_cost_expr], ["x", "u", "p"], ["l"])
        self.stage_cost = ca.Function(
            "stage_cost", [x, u, p], [self.dt * self.running_cost_expr], ["x", "u", "p"], ["cost"]
        )
        self.terminal_cost = ca.Function("g", [x, p], [self.terminal_cost_expr], ["x", "p"], ["g"])
        self.path_constraints = ca.Function("h", [x, u, p], [self.path_expr], ["x", "u", "p"], ["h"])
        self.terminal_constraints = ca.Function("h_T", [x, p], [self.terminal_rows.expr], ["x", "p"], ["h_T"])
        self.reset_expr = self._reset_expression(reset)
        self.reset = ca.Function("reset", [x, p], [self.reset_expr], ["x", "p"], ["x_reset"])

        # Initial-state distribution.
        self.initial_state = (
            np.zeros(self.nx) if initial_state is None else finite_array(initial_state, "initial_state", (self.nx,))
        )
        self.initial_spread = (
            np.zeros(self.nx) if initial_spread is None else finite_array(initial_spread, "initial_spread", (self.nx,))
        )
        if (self.initial_spread < 0).any():
            raise ProblemDefinitionError("initial_spread holds half-widths and must be non-negative.")

        self.state_names = labels(state_names, self.nx, "state_names", "x")
        self.state_units = labels(state_units, self.nx, "state_units", "")
        self.control_names = labels(control_names, self.nu, "control_names", "u")
        self.control_units = labels(control_units, self.nu, "control_units", "")
        self._fingerprint: str | None = None
        # What other layers derive from this definition (see cached()); the OCP is not changed after this point.
        self._derived: dict[Any, Any] = {}

    # ------------------------------------------------------------------ validation helpers
    def _table(self, value: Any, error: type[Exception]) -> np.ndarray:
        return parameter_table(value, self.n_rows, self.np, self.time_invariant, self.name, error)

    def check_parameter_values(self, table: Any = None) -> np.ndarray:
        """Validate a parameter table for this problem; return it as a read-only ``(n_rows, np)`` array.

        The shapes are those :class:`OCP` takes: ``(N + 1, np)`` per phase sample, or one
        ``(np,)`` row broadcast to every sample; a time-invariant problem takes a table of the
        shape it was defined with (one row, or its trajectory's ``K`` rows). ``None`` means the
        OCP's own table. A table this method
        returned before (read-only, of the full shape) comes back as the same object, so
        layers that pass a checked table down neither check nor copy it again.

        Raises
        ------
        InvalidInputError
            On a wrong shape or non-finite entries, saying which shape is expected.
        """
        if table is None:
            return self.parameter_values
        if (
            isinstance(table, np.ndarray)
            and not table.flags.writeable
            and table.dtype == np.float64
            and table.shape == (self.n_rows, self.np)
            and np.isfinite(table).all()
        ):
            return table
        return self._table(table, InvalidInputError)

    def _time_structure(self) -> str:
        if self.time_invariant:
            return f"time-invariant, default horizon N={self.N} samples"
        return f"phase of N={self.N} samples"

    def _reset_expression(self, reset: Any) -> ca.SX:
        if reset is None:
            return ca.SX(self.x)
        if isinstance(reset, tuple) and len(reset) == 2:
            S = finite_array(reset[0], "reset matrix S", None)
            s = finite_array(reset[1], "reset offset s", (self.nx,))
            if S.shape != (self.nx, self.nx):
                raise ProblemDefinitionError(f"reset matrix S must be ({self.nx}, {self.nx}); got {S.shape}.")
            return ca.mtimes(ca.DM(S), self.x) + ca.DM(s)
        if isinstance(reset, ca.SX):
            declared = {"states": self.x, "controls": self.u, "parameters": self.p}
            return expression(reset, "reset", (self.nx, 1), {"states": self.x, "parameters": self.p}, declared)
        raise ProblemDefinitionError(
            "reset must be None (identity), a pair (S, s) for x+ = S x + s, or a CasADi SX expression in the "
            "states (and parameters)."
        )

    _TORCH_FUNCTIONS = (
        "step",
        "running_cost",
        "stage_cost",
        "terminal_cost",
        "path_constraints",
        "terminal_constraints",
        "reset",
    )

    def torch_function(self, name: str) -> Any:
        """One of the compiled CasADi functions as a batched torch callable (built once, cached).

        Parameters
        ----------
        name : str
            One of the names above (``step``, ``stage_cost``, ``path_constraints``, ...).
        """
        from .torch_bridge import to_torch

        if name not in self._TORCH_FUNCTIONS:
            raise ProblemDefinitionError(f"no function {name!r}; use one of {', '.join(self._TORCH_FUNCTIONS)}.")
        return self.cached(("torch", name), lambda: to_torch(getattr(self, name)))

    def cached(self, key: Any, build: Callable[[], Any]) -> Any:
        """The value derived from this problem under ``key``, computed by ``build()`` on first use and kept.

        Layers above the problem keep what they derive from it here (linear-quadratic tables,
        expansions, torch functions, structural answers): the problem owns the cache, and since
        an OCP is not changed after construction, nothing in it goes stale. ``key`` must be
        hashable and name its layer, e.g. ``("lq", "costs", True)``.
        """
        try:
            return self._derived[key]
        except KeyError:
            value = self._derived[key] = build()
            return value

    # ------------------------------------------------------------------ time layout and evaluation
    @property
    def default_horizon(self) -> int:
        """Horizon in samples a solver gets by default: one phase, or ``horizon / dt`` for a time-invariant problem."""
        return self.N

    def phase_sample(self, k: int) -> int:
        """The start that fixes the rule of a horizon at global sample ``k``.

        ``k % N`` for a phased problem; ``0`` for a time-invariant one, or ``min(k, K - 1)`` where
        it has a parameter trajectory of ``K`` rows (the rows a horizon sees move with ``k``).
        """
        if self.parameter_trajectory:
            return min(int(k), self.n_rows - 1)
        return int(k) % self.n_offsets

    def plan_start(self, k: int) -> int:
        """The start sample a plan from global sample ``k`` is posed at (what ``Solution.start_sample`` holds).

        :meth:`phase_sample` of ``k``, except for a time-invariant problem without a parameter
        trajectory: ``k % N``, which its horizon's rule ignores but a warm start is shifted by.
        """
        if self.time_invariant and not self.parameter_trajectory:
            return int(k) % self.N
        return self.phase_sample(k)

    def parameter_row(self, sample: int) -> int:
        """Row of the parameter table used at ``sample``.

        A phased problem's phase sample ``0..N`` is its row; a time-invariant problem's global
        sample maps to ``min(sample, K - 1)`` (``0`` with one row).
        """
        return min(int(sample), self.n_rows - 1) if self.time_invariant else int(sample)

    def sample_row(self, k: int) -> int:
        """Row of the parameter table at global sample ``k`` (``k % N`` with phases; see :meth:`parameter_row`)."""
        return self.parameter_row(int(k) if self.time_invariant else int(k) % self.N)

    def horizon_layout(self, start_sample: int, horizon: int) -> HorizonLayout:
        """The horizon rule (:class:`~ocp_toolbox.model.layout.HorizonLayout`) of ``horizon`` steps from a sample."""
        H = int(horizon)
        start = self.phase_sample(start_sample)
        rows = self.n_rows if self.parameter_trajectory else 1
        return self.cached(("layout", start, H), lambda: horizon_layout(self.N, self.time_invariant, start, H, rows))

    def parameter(self, sample: int) -> np.ndarray:
        """Parameter vector at ``sample`` (a phase sample ``0..N``, ``N`` the phase end; see :meth:`parameter_row`)."""
        return self.parameter_values[self.parameter_row(sample)]

    def plan_cost(
        self, x0: Any, u: Any, start_sample: int = 0, parameter_values: Any = None
    ) -> tuple[np.ndarray, float]:
        """Simulate a control sequence on the discrete model without noise and price it, by the horizon rule.

        The cost is the running cost times ``dt`` at every step, plus the terminal cost at
        every phase end and at the horizon's end (once where the two coincide); the reset is
        applied at phase ends inside the horizon (see :class:`~ocp_toolbox.model.layout.HorizonLayout`). A
        time-invariant problem charges the terminal cost at the horizon's end only.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
        u : array_like, shape (H, nu)
        start_sample : int
            Phase sample of ``x0``.
        parameter_values : array_like, optional
            Parameter table to price with (default :attr:`parameter_values`); see
            :meth:`check_parameter_values`.

        Returns
        -------
        x : ndarray, shape (H + 1, nx)
            States; ``x[j]`` is after the reset where a phase starts at ``j``, ``x[H]`` before any reset.
        cost : float
        """
        u = np.asarray(u, dtype=float).reshape(-1, self.nu)
        return self.rollout(x0, lambda j, x: u[j], start_sample, u.shape[0], parameter_values)

    def rollout(
        self,
        x0: Any,
        control: Any,
        start_sample: int,
        horizon: int,
        parameter_values: Any = None,
        link: Any = None,
    ) -> tuple[np.ndarray, float]:
        """Simulate ``u_j = control(j, x_j)`` over ``horizon`` steps on the discrete model and price it.

        The states come from one walk of the horizon rule (:meth:`HorizonLayout.walk`), the cost
        from their terms (:func:`~ocp_toolbox.model.pricing.cost_terms`) added in the rule's order;
        :meth:`plan_cost` is this with a fixed control sequence, a feedback plan (``lqr``,
        ``fbsde``) passes its law.

        Parameters
        ----------
        x0 : array_like, shape (nx,)
        control : callable ``(j, x_j) -> u_j``
        start_sample : int
            Phase sample index of ``x0``.
        horizon : int
        parameter_values : array_like, optional
            Parameter table to price with (default :attr:`parameter_values`).
        link : callable ``(j, y) -> x_{j+1}``, optional
            Called on each state the walk goes on from (e.g. to stop a diverging plan by raising).

        Returns
        -------
        x : ndarray, shape (horizon + 1, nx)
        cost : float
        """
        x0 = self.check_state(x0)
        P = self.check_parameter_values(parameter_values)
        H = int(horizon)
        layout = self.horizon_layout(start_sample, H)
        step, reset, nu = self.step, self.reset, self.nu
        controls: list[np.ndarray] = []

        def applied(j: int, x: np.ndarray) -> np.ndarray:
            controls.append(np.asarray(control(j, x), dtype=float).reshape(nu))
            return controls[-1]

        srow, trow = layout.stage_row, layout.terminal_row
        states, _ = layout.walk(
            x0,
            control=applied,
            step=lambda j, x, uj: np.array(step(x, uj, P[srow[j]])).reshape(-1),
            reset=lambda j, x: np.array(reset(x, P[trow[j]])).reshape(-1),
            link=link,
        )
        X = np.array(states).reshape(H + 1, self.nx)
        stage, terminal = cost_terms(self, layout, X[None], np.array(controls).reshape(1, H, nu), P)
        return X, layout.total(stage[0], terminal[0])

    def check_state(self, x: Any, what: str = "x0", batch: bool = False) -> np.ndarray:
        """Validate a state: shape ``(nx,)`` (or ``(B, nx)`` with ``batch=True``), finite values.

        Raises
        ------
        InvalidInputError
            On a wrong shape or non-finite entries, saying which.
        """
        try:
            arr = np.asarray(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{what} must be numeric; got {type(x).__name__}.") from exc
        ok = arr.shape == (self.nx,) or (batch and arr.ndim == 2 and arr.shape[1] == self.nx and arr.shape[0] > 0)
        if not ok:
            expected = f"({self.nx},)" + (f" or (B, {self.nx})" if batch else "")
            raise InvalidInputError(
                f"{what} must have shape {expected} for {self.name!r} (states {', '.join(self.state_names)}); "
                f"got {arr.shape}."
            )
        if not np.isfinite(arr).all():
            raise InvalidInputError(f"{what} contains NaN or inf; give a finite state.")
        return arr

    def sample_initial_states(self, n: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """``n`` start states drawn uniformly from ``initial_state +- initial_spread``."""
        rng = np.random.default_rng(rng)
        return self.initial_state + self.initial_spread * rng.uniform(-1.0, 1.0, size=(int(n), self.nx))

    def fingerprint(self) -> str:
        """An identity of everything that defines the problem (model, costs, constraints, numbers, options).

        Two OCPs with the same fingerprint pose the same problem; checkpoints store it. It is
        the same on every CPU and for every supported numpy and CasADi version: numbers are
        rounded to a fixed relative precision and expressions are identified by their values
        and derivatives at fixed probe points, not by raw float bytes or printed forms (see
        :mod:`ocp_toolbox.model.identity`). Labels (names, units) and the initial-state
        distribution are not part of it.
        """
        if self._fingerprint is None:
            self._fingerprint = problem_fingerprint(self)
        return self._fingerprint

    def describe(self) -> str:
        """A short human-readable summary."""
        box = ", ".join(f"{n} in [{lo:g}, {hi:g}]" for n, lo, hi in zip(self.control_names, self.u_lb, self.u_ub))
        path = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(self.h_lb, self.h_ub)) or "none"
        return (
            f"OCP {self.name!r}: nx={self.nx} ({', '.join(self.state_names)}), nu={self.nu}, "
            f"dt={self.dt:g} s, {self._time_structure()} ({self.discretization}), "
            f"controls {box}, path constraints {path}, noise channels {self.nw}"
        )

    def __repr__(self) -> str:
        return f"<{self.describe()}>"
