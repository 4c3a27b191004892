"""The problem definition: one optimal-control problem, written once in CasADi symbols.

An :class:`OCP` holds the continuous-time model and the costs as CasADi expressions,
validates them and assembles them from parts, as acados composes a model, a cost, constraints
and options: the time layout with the parameter table (:class:`~ocp_toolbox.model.timing.TimeLayout`,
``ocp.timing``), the model with its reset and noise (:class:`~ocp_toolbox.model.dynamics.Dynamics`,
``ocp.model``), the costs (:class:`~ocp_toolbox.model.costs.Costs`, ``ocp.costs``) and the
constraint rows (:class:`~ocp_toolbox.model.constraints.Constraints`, ``ocp.constraints``). Each
part compiles its CasADi ``Function`` objects and answers the structural questions about what
it holds; the OCP reads their members through (``ocp.step``, ``ocp.path_rows``, ...), asks them
the questions for a backend (``ocp.affine_dynamics(who)``, ``ocp.features``), and simulates and
prices plans by the horizon rule. Backends consume an OCP only through this interface, so one
definition serves all of them.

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

from ..errors import ProblemDefinitionError
from .constraints import Constraints, constraint_rows
from .costs import Costs, costs_part
from .dynamics import Dynamics, dynamics_part
from .identity import problem_fingerprint
from .layout import HorizonLayout
from .least_squares import LeastSquaresSplit
from .parts import TORCH_FUNCTIONS, PartAttribute, cache_key_error
from .pricing import priced_walk
from .structure import AffineModel, ProblemFeatures, QuadraticCost, problem_features
from .timing import TimeLayout, time_grid
from .validation import bounds_pair, disjoint_symbols, expression, finite_array, labels, state_array, symbol_vector

__all__ = ["OCP"]


class OCP:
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
    discretization : {"rk4", "euler", "exact", "discrete"}
        How the continuous dynamics become the discrete step, the control held over each
        sample: ``"rk4"`` (default) one classical Runge-Kutta step of ``dt`` (as rockit's
        multiple shooting and acados' ERK integrate by default); ``"euler"`` ``x + dt f``
        (first order: use it only where the model is meant to be Euler's, as the paper's
        LIPM is); ``"exact"`` the zero-order hold, for affine dynamics whose matrices do not
        depend on the parameters; ``"discrete"``: ``dynamics`` is the step itself.
    initial_state, initial_spread : array_like, optional
        Nominal start state and half-widths of the uniform box around it that starts are
        sampled from (see :meth:`sample_initial_states`).
    state_names, state_units, control_names, control_units : sequence of str, optional
        Labels for plots and reports.
    name : str
        A short name of the problem.
    """

    # The parts (see the module docstring); the OCP reads their public members through these.
    timing: TimeLayout
    model: Dynamics
    costs: Costs
    constraints: Constraints

    parameter_values = PartAttribute("timing", "parameter_values", "The read-only ``(n_rows, np)`` parameter table.")
    n_rows = PartAttribute("timing", "n_rows", "Rows of the parameter table (``N + 1`` with phases).")
    end_row = PartAttribute("timing", "end_row", "Parameter row of a phase end (``N``; else ``0``).")
    parameter_trajectory = PartAttribute(
        "timing", "parameter_trajectory", "A time-invariant problem with a table of one row per global sample."
    )
    n_offsets = PartAttribute("timing", "n_offsets", "Distinct horizon rules (see :meth:`horizon_offset`).")
    dynamics_expr = PartAttribute("model", "dynamics_expr", "The dynamics as given (``f(x, u, p)``, or ``F``).")
    discretization = PartAttribute("model", "discretization", "How the dynamics become the discrete step.")
    continuous_time = PartAttribute("model", "continuous_time", "The dynamics are continuous in time.")
    continuous_dynamics = PartAttribute("model", "continuous_dynamics", "``xdot = f(x, u, p)`` (``None`` if discrete).")
    step = PartAttribute("model", "step", "The discrete step, CasADi ``(x, u, p) -> x_next``.")
    reset_expr = PartAttribute("model", "reset_expr", "The reset map as an SX expression in ``x`` and ``p``.")
    reset = PartAttribute("model", "reset", "The reset map, CasADi ``(x, p) -> x_reset``.")
    diffusion = PartAttribute("model", "diffusion", "The read-only ``(nx, nw)`` diffusion ``Sigma``.")
    nw = PartAttribute("model", "nw", "Number of noise channels.")
    running_cost_expr = PartAttribute("costs", "running_cost_expr", "The running cost rate ``l(x, u, p)``.")
    terminal_cost_expr = PartAttribute("costs", "terminal_cost_expr", "The terminal cost ``g(x, p)``.")
    running_cost = PartAttribute("costs", "running_cost", "CasADi ``(x, u, p) -> l``.")
    stage_cost = PartAttribute("costs", "stage_cost", "CasADi ``(x, u, p) -> dt * l``.")
    terminal_cost = PartAttribute("costs", "terminal_cost", "CasADi ``(x, p) -> g``.")
    u_lb = PartAttribute("constraints", "u_lb", "Lower control bounds.")
    u_ub = PartAttribute("constraints", "u_ub", "Upper control bounds.")
    path_rows = PartAttribute("constraints", "path_rows", "Path-constraint rows (:mod:`.constraints`).")
    terminal_rows = PartAttribute("constraints", "terminal_rows", "Terminal-constraint rows.")
    path_constraints = PartAttribute("constraints", "path_constraints", "CasADi ``(x, u, p) -> h``.")
    terminal_constraints = PartAttribute("constraints", "terminal_constraints", "CasADi ``(x, p) -> h_T``.")
    path_expr = PartAttribute("constraints", "path_rows.expr", "The path constraints ``h(x, u, p)``.")
    h_lb = PartAttribute("constraints", "path_rows.lb", "Lower path-constraint bounds.")
    h_ub = PartAttribute("constraints", "path_rows.ub", "Upper path-constraint bounds.")
    nh = PartAttribute("constraints", "path_rows.n", "Number of path-constraint rows.")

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
        discretization: str = "rk4",
        initial_state: Any = None,
        initial_spread: Any = None,
        state_names: Sequence[str] | None = None,
        state_units: Sequence[str] | None = None,
        control_names: Sequence[str] | None = None,
        control_units: Sequence[str] | None = None,
        name: str = "ocp",
        horizon: float | None = None,
    ) -> None:
        # Each keyword is checked in this order, so that of two mistakes the same one is named as before.
        self.name = str(name)
        self.x = symbol_vector(states, "states")
        self.u = symbol_vector(controls, "controls")
        self.nx, self.nu = self.x.size1(), self.u.size1()
        if self.nx == 0:
            raise ProblemDefinitionError("states is empty; declare at least one state symbol.")
        self.p = symbol_vector(ca.SX.sym("p", 0) if parameters is None else parameters, "parameters")
        self.np = self.p.size1()
        x, u, p = self.x, self.u, self.p
        disjoint_symbols({"states": x, "controls": u, "parameters": p})

        grid = time_grid(dt, phase_duration, horizon)
        self.dt, self.N = grid.dt, grid.N
        #: No phases: no reset, the terminal cost only at a horizon's end, parameters by global sample.
        self.time_invariant = grid.time_invariant
        self.phase_duration: float | None = None if grid.time_invariant else grid.duration
        self.horizon_duration: float | None = grid.duration if grid.time_invariant else None

        of_x_u_p = {"states": x, "controls": u, "parameters": p}
        of_x_p = {"states": x, "parameters": p}
        f = expression(dynamics, "dynamics", (self.nx, 1), of_x_u_p)
        running = expression(running_cost, "running_cost", (1, 1), of_x_u_p)
        terminal = ca.SX(0) if terminal_cost is None else terminal_cost
        terminal = expression(terminal, "terminal_cost", (1, 1), of_x_p, of_x_u_p)
        self.timing = TimeLayout(grid, self.np, parameter_values, self.name)

        box = bounds_pair(control_bounds, self.nu, "control_bounds")
        path = constraint_rows(
            path_constraints, path_bounds, path_soft, ("path_constraints", "path_bounds", "path_soft"), of_x_u_p, u
        )
        names = ("terminal_constraints", "terminal_bounds", "terminal_soft")
        end = constraint_rows(terminal_constraints, terminal_bounds, terminal_soft, names, of_x_p, declared=of_x_u_p)
        self.model = dynamics_part(self.name, x, u, p, f, grid.dt, diffusion, discretization, reset)
        self.costs = costs_part(self.name, x, u, p, running, terminal, grid.dt)
        self.constraints = Constraints.compile(box, path, end, x, u, p)

        zeros = np.zeros(self.nx)
        self.initial_state = (
            zeros if initial_state is None else finite_array(initial_state, "initial_state", (self.nx,))
        )
        self.initial_spread = (
            zeros.copy() if initial_spread is None else finite_array(initial_spread, "initial_spread", (self.nx,))
        )
        if (self.initial_spread < 0).any():
            raise ProblemDefinitionError("initial_spread holds half-widths and must be non-negative.")
        self.state_names = labels(state_names, self.nx, "state_names", "x")
        self.state_units = labels(state_units, self.nx, "state_units", "")
        self.control_names = labels(control_names, self.nu, "control_names", "u")
        self.control_units = labels(control_units, self.nu, "control_units", "")
        self._fingerprint: str | None = None
        # What the core derives from this definition (see cached()); the OCP is not changed after this point.
        self._derived: dict[Any, Any] = {}

    # ------------------------------------------------------------------ derived tables
    def cached(self, key: tuple[Any, ...], build: Callable[[], Any]) -> Any:
        """The value the core derives from this problem under ``key``, computed by ``build()`` on first use and kept.

        The problem's own derived tables live here (linear-quadratic tables, expansions, torch
        functions, horizon layouts, structural answers); since an OCP is not changed after
        construction, nothing in it goes stale. ``key`` is a hashable tuple whose first element
        names the core layer that derives the value (:data:`~ocp_toolbox.model.parts.CORE_LAYERS`).

        Raises
        ------
        TypeError
            If ``key`` is not a tuple.
        ValueError
            If its first element names no core layer: a backend keeps its compilations itself, on
            the solver or in a :class:`ocp_toolbox.contract.workspace.ProblemCache` keyed weakly by
            the problem, never on the problem.
        """
        try:
            return self._derived[key]
        except KeyError:
            pass
        refused = cache_key_error(key)
        if refused is not None:
            raise refused
        value = self._derived[key] = build()
        return value

    def torch_function(self, name: str) -> Any:
        """One of the compiled CasADi functions as a batched torch callable (built once, cached).

        Parameters
        ----------
        name : str
            One of :data:`~ocp_toolbox.model.parts.TORCH_FUNCTIONS` (``step``, ``stage_cost``, ...).
        """
        from .torch_bridge import to_torch

        if name not in TORCH_FUNCTIONS:
            raise ProblemDefinitionError(f"no function {name!r}; use one of {', '.join(TORCH_FUNCTIONS)}.")
        return self.cached(("torch", name), lambda: to_torch(getattr(self, name)))

    # ------------------------------------------------------------------ time layout and index maps
    @property
    def default_horizon(self) -> int:
        """Horizon in samples a solver gets by default: one phase, or ``horizon / dt`` for a time-invariant problem."""
        return self.N

    def plan_start(self, k: int) -> int:
        """The start sample of a plan posed at global sample ``k`` (:meth:`TimeLayout.plan_start`)."""
        return self.timing.plan_start(k)

    def horizon_offset(self, k: int) -> int:
        """Which of the :attr:`n_offsets` horizon rules a plan from global sample ``k`` gets (see :mod:`.timing`)."""
        return self.timing.horizon_offset(k)

    def sample_row(self, k: int) -> int:
        """The parameter row global sample ``k`` reads (a phase end reads :attr:`end_row`; see :mod:`.timing`)."""
        return self.timing.sample_row(k)

    def parameter(self, sample: int) -> np.ndarray:
        """Parameter vector at a phase sample ``0..N`` (``N`` the phase end), or a time-invariant global sample."""
        return self.timing.parameter(sample)

    def horizon_layout(self, start_sample: int, horizon: int) -> HorizonLayout:
        """The horizon rule (:class:`~ocp_toolbox.model.layout.HorizonLayout`) of ``horizon`` steps from a sample."""
        H = int(horizon)
        key = ("layout", self.timing.horizon_offset(start_sample), H)
        return self.cached(key, lambda: self.timing.horizon_layout(start_sample, H))

    def check_parameter_values(self, table: Any = None) -> np.ndarray:
        """Validate a parameter table for this problem; return it as a read-only ``(n_rows, np)`` array.

        ``None`` means the OCP's own table; the shapes taken and the errors are those of
        :meth:`TimeLayout.check <ocp_toolbox.model.timing.TimeLayout.check>`.
        """
        return self.timing.check(table)

    # ------------------------------------------------------------------ structural questions (asked of the parts)
    @property
    def has_affine_dynamics(self) -> bool:
        """Whether the discrete step is affine in ``(x, u)``."""
        return self.model.has_affine_dynamics

    @property
    def has_affine_reset(self) -> bool:
        """Whether the reset map is affine in ``x``."""
        return self.model.has_affine_reset

    def is_linear(self) -> bool:
        """Whether dynamics and reset are affine (a linear(-affine) problem)."""
        return self.model.has_affine_dynamics and self.model.has_affine_reset

    def affine_dynamics(self, who: str = "this backend") -> AffineModel:
        """Matrices of the discrete step ``x+ = A x + B u + c``."""
        return self.model.affine_dynamics(who)

    def parameter_free_model_check(self, who: str = "this backend") -> None:
        """Check that neither the dynamics nor the reset use the parameters."""
        self.model.parameter_free_model_check(who)

    def linearize(self, x: Any, u: Any, p: Any = None) -> AffineModel:
        """First-order model of the discrete step around ``(x, u)``: ``x+ ~ A x + B u + c``."""
        x = self.check_state(x, "linearization state")
        u = np.asarray(u, dtype=float).reshape(self.nu)
        return self.model.linearize(x, u, self._parameter_vector(p))

    def affine_reset(self, who: str = "this backend") -> AffineModel:
        """The reset as ``x+ = S x + s``, returned as ``AffineModel(S, B=(nx, 0), s)``."""
        return self.model.affine_reset(who, self.parameter_values[0])

    def linearize_reset(self, x: Any, p: Any = None) -> AffineModel:
        """First-order model of the reset around ``x``: ``x+ ~ S x + s`` (exact for affine resets)."""
        return self.model.linearize_reset(self.check_state(x, "linearization state"), self._parameter_vector(p))

    def control_affine(self, who: str = "this backend") -> tuple[ca.Function, ca.Function]:
        """Continuous dynamics as ``xdot = f(x) + G(x) u``; returns CasADi functions ``f(x)`` and ``G(x)``."""
        return self.model.control_affine(who)

    def controls_in_noise_range(self, who: str = "this backend") -> None:
        """Check that the control channels ``G(x)`` lie in the range of the diffusion ``Sigma``."""
        self.model.controls_in_noise_range(who, [self.initial_state] + list(self.sample_initial_states(4, 0)))

    def control_cost_matrix(self, who: str = "this backend") -> np.ndarray:
        """``R`` such that the running cost is ``q(x, p) + u^T R u``, ``R`` symmetric positive definite."""
        return self.costs.control_cost_matrix(who)

    def quadratic_running_cost(self, who: str = "this backend", psd: bool = True) -> QuadraticCost:
        """The running cost *rate* as ``1/2 z^T H z + h(p)^T z + c0(p)`` with ``z = [x; u]``."""
        return self.costs.quadratic(False, who, psd)

    def quadratic_terminal_cost(self, who: str = "this backend", psd: bool = True) -> QuadraticCost:
        """The terminal cost as ``1/2 x^T H x + h(p)^T x + c0(p)``."""
        return self.costs.quadratic(True, who, psd)

    def quadratic_expansion(self, x: Any, u: Any, parameter_values: Any = None) -> tuple[QuadraticCost, QuadraticCost]:
        """Second-order Taylor expansions of running and terminal cost around ``(x, u)``, in absolute coordinates."""
        table = self.check_parameter_values(parameter_values)
        xs = self.check_state(x, "expansion state")
        return self.costs.expansion(xs, np.asarray(u, dtype=float).reshape(self.nu), table[0])

    def least_squares_costs(self) -> tuple[LeastSquaresSplit, LeastSquaresSplit]:
        """The running and terminal costs split into ``sum(residuals**2) + rest`` (read from their expressions)."""
        return self.cached(("structure", "least squares"), self.costs.least_squares)

    @property
    def features(self) -> ProblemFeatures:
        """Which structures the problem has (:class:`~.structure.ProblemFeatures`), answered once and kept."""
        return self.cached(("structure", "features"), lambda: problem_features(self))

    def _parameter_vector(self, p: Any) -> np.ndarray:
        """``p`` as an ``(np,)`` vector, the table's first row where it is ``None``."""
        return self.parameter_values[0] if p is None else np.asarray(p, dtype=float).reshape(self.np)

    # ------------------------------------------------------------------ simulation and pricing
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

        One walk of the horizon rule from phase sample ``start_sample``, priced term by term with
        ``parameter_values`` (default :attr:`parameter_values`); the arguments and results are
        those of :func:`~ocp_toolbox.model.pricing.priced_walk`. :meth:`plan_cost` is this with
        a fixed control sequence; a feedback plan (``lqr``, ``fbsde``) passes its law.
        """
        x0 = self.check_state(x0)
        table = self.check_parameter_values(parameter_values)
        return priced_walk(self, self.horizon_layout(start_sample, int(horizon)), x0, control, table, link)

    def check_state(self, x: Any, what: str = "x0", batch: bool = False) -> np.ndarray:
        """Validate a state: shape ``(nx,)`` (or ``(B, nx)`` with ``batch=True``), finite values.

        Raises
        ------
        InvalidInputError
            On a wrong shape or non-finite entries, saying which.
        """
        return state_array(x, self.nx, what, batch, self.name, self.state_names)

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
        timing = f"phase of N={self.N} samples"
        if self.time_invariant:
            timing = f"time-invariant, default horizon N={self.N} samples"
        box = ", ".join(f"{n} in [{lo:g}, {hi:g}]" for n, lo, hi in zip(self.control_names, self.u_lb, self.u_ub))
        path = ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(self.h_lb, self.h_ub)) or "none"
        noise = f"noise channels {self.nw}" if np.any(self.diffusion) else "no noise (zero diffusion)"
        return (
            f"OCP {self.name!r}: nx={self.nx} ({', '.join(self.state_names)}), nu={self.nu}, "
            f"dt={self.dt:g} s, {timing} ({self.discretization}), "
            f"controls {box}, path constraints {path}, {noise}"
        )

    def __repr__(self) -> str:
        return f"<{self.describe()}>"
