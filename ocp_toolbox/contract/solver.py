"""The :class:`Solver` base class: the small surface every backend offers.

A backend subclasses :class:`Solver`, gives it a ``name``, an ``Options`` dataclass (over
:class:`~ocp_toolbox.contract.options.SolverOptions`) and its ``capabilities`` (what problems it
takes, as data: :class:`~ocp_toolbox.contract.capabilities.Capabilities`), and implements the
single-state solve ``_solve_one``. Optional hooks: ``_apply_parameter_values`` (follow a new
parameter table at run time), ``_prepare`` (set up now what later calls need), and
:meth:`Solver.control_plan` (a leaner plan for the receding-horizon controller's hot path).

What every backend promises (checked for each registered one by ``tests/test_contract.py``):

- options are typed and documented (``type(solver).Options.describe()``), unknown ones refused
  with :class:`~ocp_toolbox.errors.SolverOptionError`;
- a problem it cannot take is refused at construction with
  :class:`~ocp_toolbox.errors.UnsupportedProblemError` saying why, and exactly the problems its
  capabilities refuse (so ``ot.available_solvers(ocp)`` needs no solver built);
- :meth:`Solver.solve` returns a :class:`~ocp_toolbox.contract.solution.Solution` whose ``stats``
  hold the keys of :data:`~ocp_toolbox.contract.solution.STATS_KEYS`; a success status comes with
  a finite plan and cost; a failed solve returns the safe plan with a non-success status and
  ``stats["note"]``;
- :meth:`Solver.prepare` sets up everything later calls need and returns the seconds spent;
- its controller answers ``(nx,)`` with ``(nu,)`` and ``(B, nx)`` with ``(B, nu)``, one status per
  row in ``last_status``, and never a NaN.

Logging goes to ``logging.getLogger("ocp_toolbox")`` and its children (quiet unless the
application configures logging): backends log at INFO what they build and how long it took
(:meth:`Solver.prepare` once for all), controllers log the fallbacks they take.
"""

from __future__ import annotations

import abc
import importlib.util
import logging
import numbers
import time
from collections.abc import Iterable
from typing import Any, ClassVar

import numpy as np

from ..errors import SolverOptionError, UnsupportedProblemError
from ..model.problem import OCP
from ..model.timing import in_samples, whole_samples
from .capabilities import Capabilities
from .controllers import Controller, ControlPlan, RecedingHorizonController
from .options import SolverOptions
from .solution import Solution, check_finite

__all__ = ["Solver"]


def _in_seconds(value: Any) -> bool:
    """Whether a horizon was given as a real number that is not an int (seconds, where samples are asked)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (numbers.Integral, bool))


class Solver(abc.ABC):
    """Base class of every backend.

    Subclasses set :attr:`name`, :attr:`Options` and :attr:`capabilities`, may set
    :attr:`requires` (importable module names of optional dependencies), and implement
    :meth:`_solve_one`. Backends read their options from :attr:`options` and the parameter
    table from :attr:`parameter_values` (not from the OCP); those that can change the table
    without a rebuild override :meth:`_apply_parameter_values`, those that compile something
    per phase offset override :meth:`_prepare`, those with a leaner closed-loop path than a full
    :meth:`plan` override :meth:`control_plan`.

    Parameters
    ----------
    ocp : OCP
        The problem.
    horizon : int, optional
        Planning horizon in samples (the option ``horizon``); default
        :attr:`OCP.default_horizon` (one phase, or the ``horizon`` of a time-invariant OCP).
    **options
        The backend's options: the fields of its :attr:`Options` (see
        ``type(solver).Options.describe()``).

    Raises
    ------
    UnsupportedProblemError
        If the backend cannot take ``ocp`` (the message says why and what can).
    SolverOptionError
        For an unknown option or a bad value (the message says what to give instead).

    Attributes
    ----------
    options : SolverOptions
        The options in effect (an instance of :attr:`Options`).
    horizon : int
        The planning horizon in samples.
    parameter_values : ndarray
        The parameter table in effect (the OCP's own until :meth:`set_parameter_values`).
    parameter_version : int
        How many times the table was changed (controllers compare it to refresh what they precomputed).
    build_count : int
        How many problem objects the backend has compiled (QP solver set-ups for ``osqp-mpc``,
        ``nlpsol`` instances for ``ipopt-ms``, cvxpy problems for ``cvxpy-mpc``; ``0`` for
        backends that compile none). :meth:`set_parameter_values` compiles nothing, except where
        the new table changes a problem's structure (a path Jacobian that depends on the
        parameters), which the backend's notes say.
    """

    name: ClassVar[str] = "solver"
    requires: ClassVar[tuple[str, ...]] = ()
    description: ClassVar[str] = ""
    #: The backend's options dataclass (its fields are the keywords the constructor takes).
    Options: ClassVar[type[SolverOptions]] = SolverOptions
    #: Constructor keywords beyond the options (e.g. a checkpoint to load), each with what it means.
    extra_keywords: ClassVar[dict[str, str]] = {}
    #: What problems the backend takes (checked by :meth:`check_problem`, read by ``ot.available_solvers(ocp)``).
    capabilities: ClassVar[Capabilities] = Capabilities()
    #: Where the backend and its controllers log (a child of the ``ocp_toolbox`` logger).
    logger: ClassVar[logging.Logger] = logging.getLogger("ocp_toolbox")

    def __init__(self, ocp: OCP, horizon: int | None = None, **options: Any) -> None:
        if not isinstance(ocp, OCP):
            raise SolverOptionError(
                f"{self.name} takes an ocp_toolbox.OCP as its problem; got {type(ocp).__name__}. "
                "Build one with e.g. problems.lipm.walking_ocp()."
            )
        self.check_problem(ocp)
        self.ocp = ocp
        self.parameter_values: np.ndarray = ocp.parameter_values
        self.parameter_version = 0
        self.build_count = 0
        given = dict(options)
        if horizon is not None:
            given["horizon"] = horizon
        if _in_seconds(given.get("horizon")):
            value = given["horizon"]
            n = whole_samples(value, ocp.dt)
            fix = f"pass horizon={n}" if n is not None else "pass a whole number of samples"
            raise SolverOptionError(
                f"{self.name}: a solver's horizon counts samples (an int); horizon={value!r} reads as seconds: "
                f"{in_samples(value, ocp.dt)}; {fix}. (Time is in seconds where a name says time: "
                "OCP(horizon=...), simulate(duration=...).)"
            )
        self.options = self._parse_options(given)
        horizon = getattr(self.options, "horizon", None)
        self.horizon = int(ocp.default_horizon if horizon is None else horizon)

    def _parse_options(self, given: dict[str, Any]) -> SolverOptions:
        """Hook: build :attr:`options` from the constructor's keywords (default :meth:`SolverOptions.from_kwargs`).

        A backend overrides it to start from other defaults (e.g. a checkpoint's options) or
        to give a more specific message for some unknown names.
        """
        return type(self).Options.from_kwargs(self.name, given)

    @classmethod
    def keywords(cls) -> tuple[frozenset[str], dict[str, str]]:
        """The keywords ``make_solver`` takes for this backend, and the base options it refuses (with the reason).

        Read from the declarations (:meth:`SolverOptions.names` of :attr:`Options` and
        :attr:`extra_keywords`), never from a signature, so configs can be checked without building
        a solver.

        Returns
        -------
        accepted : frozenset of str
        refused : dict
            Base option name -> why this backend does not use it.
        """
        refused = dict(cls.Options.unsupported)
        names = set(cls.Options.names()) | set(cls.extra_keywords)
        return frozenset(names - set(refused)), refused

    @classmethod
    def is_available(cls) -> bool:
        """Whether the optional dependencies of this backend are installed."""
        return all(importlib.util.find_spec(mod) is not None for mod in cls.requires)

    @classmethod
    def check_problem(cls, ocp: OCP) -> None:
        """Raise :class:`UnsupportedProblemError` if this backend cannot take ``ocp``.

        The answer is the backend's :attr:`capabilities` checked against ``ocp.features``; no
        backend refuses a problem any other way, so the declarations tell which backends take
        a problem without building any.
        """
        reason = cls.capabilities.refusal(cls.name, ocp.features)
        if reason is not None:
            missing = cls.capabilities.missing(ocp.features)
            raise UnsupportedProblemError(reason, feature=missing[0], detail=ocp.features.details.get(missing[0]))

    @abc.abstractmethod
    def _solve_one(self, x0: np.ndarray, start_sample: int, warm_start: Any = None) -> Solution:
        """Plan from one validated start state at ``start_sample`` (already :meth:`OCP.plan_start` of it).

        Return a :class:`Solution` with the shared stats (:func:`solver_stats`); on failure the
        safe plan (:func:`safe_solution`).
        """

    def prepare(self, offsets: Iterable[int] | None = None) -> float:
        """Set up now everything later calls need, so that no solve or controller call pays for set-up.

        Backends that compile per phase offset (NLPs, QP solver workspaces, cvxpy problems,
        Riccati passes) build those of ``offsets`` here; otherwise they build them on first use,
        inside a (timed) call. The time spent is logged at INFO on :attr:`logger`.

        Parameters
        ----------
        offsets : iterable of int, optional
            Phase offsets to prepare (default all, ``0..N-1``; one for a time-invariant problem).

        Returns
        -------
        float
            Wall time spent, in seconds.
        """
        t0 = time.perf_counter()
        which = range(self.ocp.n_offsets) if offsets is None else [self.ocp.horizon_offset(i) for i in offsets]
        what = self._prepare(list(which))
        elapsed = time.perf_counter() - t0
        if what:
            self.logger.info("%s: prepared %s of %r in %.3f s", self.name, what, self.ocp.name, elapsed)
        return elapsed

    def _prepare(self, offsets: list[int]) -> str:
        """Hook of :meth:`prepare`: set up what the phase ``offsets`` need; return what was set up, in words.

        The words complete "prepared ... of 'problem' in 0.1 s" (e.g. ``"35 phase offsets"``);
        ``""`` when there is nothing to set up (then nothing is logged).
        """
        return ""

    # ------------------------------------------------------------------ parameters at run time
    def set_parameter_values(self, table: Any) -> None:
        """Change the parameter table (e.g. the reference) of later solves and of this solver's controllers.

        The shapes are those of ``OCP(parameter_values=...)`` (see
        :meth:`OCP.check_parameter_values`). Nothing is rebuilt: backends that support it
        (``lqr``, ``ipopt-ms``, ``osqp-mpc``, ``cvxpy-mpc``) only update the parameter
        vectors of their compiled problems (``lqr`` recomputes its Riccati gains), and the
        answers are those of a solver built on ``OCP(..., parameter_values=table)``.
        Controllers made earlier follow the new table from their next call. The OCP itself
        is not changed (its :meth:`~OCP.fingerprint` still names its own table), and
        :meth:`OCP.plan_cost` and :func:`ocp_toolbox.evaluate` price with the OCP's table
        unless given this one.

        Raises
        ------
        InvalidInputError
            If the table has the wrong shape or non-finite entries.
        UnsupportedProblemError
            If the backend cannot change its table at run time (saying what to do instead).
        """
        new = self.ocp.check_parameter_values(table)
        old = self.parameter_values
        self.parameter_values = new
        try:
            self._apply_parameter_values(new)
        except BaseException:
            self.parameter_values = old
            raise
        self.parameter_version += 1

    def _apply_parameter_values(self, table: np.ndarray) -> None:
        """Hook: bring what the backend precomputed from the parameters up to date with ``table``.

        Called by :meth:`set_parameter_values` after validation, with :attr:`parameter_values`
        already set to ``table``. The default refuses, so a backend that does not override it
        never answers with a stale reference.
        """
        raise UnsupportedProblemError(
            f"{self.name} cannot change its parameter table at run time; build a new solver on "
            "OCP(..., parameter_values=table) instead."
        )

    @property
    def parameters_changed(self) -> bool:
        """Whether the table in effect differs from the OCP's own (then ``ocp.fingerprint()`` does not describe it)."""
        own = self.ocp.parameter_values
        return self.parameter_values is not own and not np.array_equal(self.parameter_values, own)

    def plan(self, x: Any, start_sample: int = 0, warm_start: Any = None) -> Solution:
        """Plan from one start state: what a receding-horizon controller calls at every sample.

        :meth:`solve` without the batch handling: ``x`` must be one state ``(nx,)``.

        Parameters
        ----------
        x : array_like, shape (nx,)
        start_sample : int
            Sample index of ``x``: a global index is fine, only :meth:`OCP.plan_start` of it counts.
        warm_start : object, optional
            ``warm_start`` of an earlier :class:`Solution` (ignored when the option ``warm_start`` is off).

        Returns
        -------
        Solution
            Passed through :func:`check_finite`.

        Raises
        ------
        InvalidInputError
            If ``x`` is not one finite state (use :meth:`solve` for a batch).
        """
        x = self.ocp.check_state(x)
        return self._stamped(check_finite(self._solve_one(x, self.ocp.plan_start(start_sample), warm_start), self, x))

    def _stamped(self, sol: Solution) -> Solution:
        """``sol`` with the parameter table it was planned and priced with (every backend's, in one place)."""
        sol.parameter_values = self.parameter_values
        return sol

    def solve(self, x0: Any, start_sample: int = 0, warm_start: Any = None) -> Solution:
        """Plan open loop over the horizon from ``x0`` at phase sample ``start_sample``.

        Parameters
        ----------
        x0 : array_like, shape (nx,) or (B, nx)
        start_sample : int
            Phase sample index of ``x0`` (0 = phase start); irrelevant for a time-invariant OCP.
        warm_start : object, optional
            ``warm_start`` of an earlier :class:`Solution` (single start states only).

        Returns
        -------
        Solution
            A success status always comes with a finite plan and cost (see :func:`check_finite`);
            a failure with the safe plan.
        """
        x0 = self.ocp.check_state(x0, batch=True)
        sample = self.ocp.plan_start(start_sample)
        if x0.ndim == 1:
            return self._stamped(check_finite(self._solve_one(x0, sample, warm_start), self, x0))
        t0 = time.perf_counter()
        sols = [check_finite(self._solve_one(row, sample), self, row) for row in x0]
        return self._stamped(
            Solution(
                x=np.stack([s.x for s in sols]),
                u=np.stack([s.u for s in sols]),
                cost=np.array([s.cost for s in sols]),
                status=tuple(s.status for s in sols),
                solve_time=time.perf_counter() - t0,
                stats={"per_start": [s.stats for s in sols]},
                start_sample=sample,
            )
        )

    def control_plan(self, x: np.ndarray, k: int, warm_start: Any = None) -> ControlPlan:
        """Plan from one finite state at global sample ``k``: what the receding-horizon controller calls.

        The default is :meth:`plan` (a full solution: states, cost, checks); a backend with a
        leaner path to the controls (no plan states, no pricing) overrides it. Either way the
        controls are those :meth:`solve` would plan from ``x``, and they are given only when the
        plan is usable (a success status, finite numbers; ``None`` otherwise), which the
        controller relies on.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            A finite state (the controller checks its input).
        k : int
            Global sample index of ``x``.
        warm_start : object, optional
            The ``warm_start`` of this row's previous :class:`ControlPlan`, or ``None``.

        Returns
        -------
        ControlPlan
            Or a plain tuple in its field order.
        """
        return ControlPlan.of(self.plan(x, k, warm_start))  # check_finite: a success comes with finite numbers

    def prepare_plan(self, warm_start: Any, k: int) -> Any:
        """Do ahead what the next :meth:`control_plan` from ``warm_start`` at sample ``k`` needs no state for.

        The receding-horizon controller's :meth:`~ocp_toolbox.contract.controllers.RecedingHorizonController.prepare`
        calls it between samples; the default has nothing to prepare and returns ``warm_start`` as it is.
        A backend with a preparation phase (the real-time iteration) returns the warm start with it done.
        """
        return warm_start

    def controller(self) -> Controller:
        """Receding-horizon feedback: re-solve at every call, apply the first control."""
        return RecedingHorizonController(self)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} on {self.ocp.name!r}, horizon {self.horizon}>"
