"""Registry: solver backends and problems by name, plugged in through entry points.

Backends come from the ``ocp_toolbox.solvers`` entry points, problems from the
``ocp_toolbox.problems`` entry points (both declared in the ``pyproject.toml`` of whatever
distribution provides them, loaded by :mod:`ocp_toolbox.contract.plugins`), or are registered in
process with :func:`register_solver` / :func:`register_problem`. Wherever a problem name is
accepted, a ``module:function`` reference to a factory works too. The entry-point group names are
``ENTRY_POINT_GROUP`` and ``PROBLEM_GROUP``; the functions of ``__all__`` are re-exported as ``ocp_toolbox.*``.
"""

from __future__ import annotations

import difflib
import inspect
from collections.abc import Callable
from typing import Any

from ..errors import (
    ProblemDefinitionError,
    SolverOptionError,
    UnknownProblemError,
    UnknownSolverError,
    UnsupportedProblemError,
)
from ..model.problem import OCP
from . import plugins
from .solver import Solver

__all__ = [
    "make_solver",
    "available_solvers",
    "refused_solvers",
    "declared_solvers",
    "register_solver",
    "unregister_solver",
    "solver_class",
    "make_problem",
    "available_problems",
    "register_problem",
    "problem_factory",
]

ENTRY_POINT_GROUP = plugins.SOLVERS
PROBLEM_GROUP = plugins.PROBLEMS

_registered: dict[str, type[Solver]] = {}
_registered_problems: dict[str, Callable[..., OCP]] = {}


# ------------------------------------------------------------------------------------------ solvers
def register_solver(cls: type[Solver], name: str | None = None) -> type[Solver]:
    """Register a :class:`Solver` subclass under ``name`` (default ``cls.name``); usable as a decorator."""
    if not (isinstance(cls, type) and issubclass(cls, Solver)):
        raise TypeError(f"register_solver expects a Solver subclass; got {cls!r}.")
    _registered[name or cls.name] = cls
    return cls


def unregister_solver(name: str) -> None:
    """Forget a backend registered in this process by :func:`register_solver` (entry-point backends stay)."""
    _registered.pop(name, None)


def _targets() -> dict[str, str | type[Solver]]:
    """Every backend declared here: name -> entry-point reference, or the class registered in process."""
    targets: dict[str, str | type[Solver]] = dict(plugins.registered(ENTRY_POINT_GROUP))
    targets.update(_registered)
    return targets


def _load(target: str | type[Solver]) -> type[Solver] | None:
    """The class behind ``target``; ``None`` when its module is not installed (an uninstalled plug-in)."""
    if not isinstance(target, str):
        return target
    return plugins.load_reference(target, missing_ok=True)


def declared_solvers() -> dict[str, type[Solver] | Exception]:
    """Every backend declared here (entry points and in-process registrations), by name, sorted.

    Returns
    -------
    dict
        Name -> its :class:`Solver` subclass, or the exception its plug-in raised on loading (a
        broken plug-in is reported, not fatal). Plug-ins whose module is not installed are left out.
    """
    found: dict[str, type[Solver] | Exception] = {}
    for name, target in sorted(_targets().items()):
        try:
            cls = _load(target)
        except Exception as exc:  # a broken plug-in must not hide the others
            found[name] = exc
            continue
        if cls is not None:
            found[name] = cls
    return found


def solver_class(name: str) -> type[Solver]:
    """The :class:`Solver` subclass registered under ``name``.

    Raises
    ------
    UnknownSolverError
        If no backend has that name, or its optional dependency is missing; the message
        lists the names there are and suggests the closest.
    """
    targets = _targets()
    cls = _load(targets[name]) if name in targets else None
    if cls is None:
        names = available_solvers()
        close = difflib.get_close_matches(str(name), names, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise UnknownSolverError(f"no solver named {name!r}.{hint} Available solvers: {', '.join(names)}.")
    if not cls.is_available():
        missing = ", ".join(cls.requires)
        raise UnknownSolverError(
            f"solver {name!r} needs the optional dependency {missing}, which is not installed; "
            f"install it, e.g. pip install 'ocp-toolbox[{missing}]'."
        )
    return cls


def _installed() -> dict[str, type[Solver]]:
    return {n: c for n, c in declared_solvers().items() if isinstance(c, type) and c.is_available()}


def available_solvers(ocp: OCP | None = None) -> list[str]:
    """Names of the backends that can be used here (their optional dependencies installed), sorted.

    Parameters
    ----------
    ocp : OCP, optional
        Only the backends that take this problem, by their declared capabilities (no solver is
        built); :func:`refused_solvers` says why the others do not.

    Returns
    -------
    list of str
    """
    installed = _installed()
    if ocp is None:
        return sorted(installed)
    return sorted(n for n, cls in installed.items() if cls.capabilities.refusal(n, ocp.features) is None)


def refused_solvers(ocp: OCP) -> dict[str, str]:
    """The installed backends that do not take ``ocp``, each with the reason (from its declared capabilities).

    Together with :func:`available_solvers` ``(ocp)`` it covers every installed backend.
    """
    refused = {}
    for name, cls in sorted(_installed().items()):
        reason = cls.capabilities.refusal(name, ocp.features)
        if reason is not None:
            refused[name] = reason
    return refused


def make_solver(name: str, ocp: OCP, **options: Any) -> Solver:
    """Build the backend ``name`` for ``ocp``.

    Parameters
    ----------
    name : str
        A name from :func:`available_solvers`, e.g. ``"osqp-mpc"``.
    ocp : OCP
        The problem.
    **options
        Backend options (``horizon=...`` and the backend's own); unknown ones are refused.

    Returns
    -------
    Solver

    Raises
    ------
    UnknownSolverError
        For an unknown name or a backend whose optional dependency is missing.
    UnsupportedProblemError
        If the backend's capabilities refuse the problem: the message says why and lists the
        backends that take it.
    SolverOptionError
        For an unknown option or a bad value.
    """
    cls = solver_class(name)
    if isinstance(ocp, OCP):
        reason = cls.capabilities.refusal(name, ocp.features)
        if reason is not None:
            takers = available_solvers(ocp)
            where = f"backends that take {ocp.name!r}: {', '.join(takers)}" if takers else "no backend here takes it"
            missing = cls.capabilities.missing(ocp.features)
            raise UnsupportedProblemError(
                f"{reason} {where[0].upper()}{where[1:]}.",
                feature=missing[0],
                detail=ocp.features.details.get(missing[0]),
            )
    try:
        return cls(ocp, **options)
    except TypeError as exc:
        # Only a wrong keyword at the backend's signature is the caller's option error; other
        # TypeErrors are bugs and propagate unchanged.
        if "unexpected keyword argument" not in str(exc):
            raise
        raise SolverOptionError(f"{name}: {exc}; see help(ot.solver_class({name!r})) for its options.") from exc


# ----------------------------------------------------------------------------------------- problems
def register_problem(factory: Callable[..., OCP], name: str | None = None) -> Callable[..., OCP]:
    """Register a problem factory (a callable returning an :class:`OCP`) under ``name`` (default its ``__name__``).

    Usable as a decorator; a distribution declares its problems as ``ocp_toolbox.problems`` entry points instead.
    """
    if not callable(factory):
        raise TypeError(f"register_problem expects a callable returning an OCP; got {factory!r}.")
    _registered_problems[name or factory.__name__] = factory
    return factory


def _problem_targets() -> dict[str, str | Callable[..., OCP]]:
    targets: dict[str, str | Callable[..., OCP]] = dict(plugins.registered(PROBLEM_GROUP))
    targets.update(_registered_problems)
    return targets


def available_problems() -> list[str]:
    """Names of the registered problems whose factories load here, sorted."""
    names = []
    for name, target in _problem_targets().items():
        try:
            factory = target if callable(target) else plugins.load_reference(target, missing_ok=True)
        except Exception:  # a broken plug-in must not hide the others
            continue
        if callable(factory):
            names.append(name)
    return sorted(names)


def problem_factory(name: str) -> Callable[..., OCP]:
    """The factory registered as ``name``, or the one a ``module:function`` reference names.

    Raises
    ------
    UnknownProblemError
        For an unknown name (listing the names there are and suggesting the closest) or a
        reference that cannot be loaded.
    """
    if name in _registered_problems:
        factory = _registered_problems[name]
    elif name in plugins.registered(PROBLEM_GROUP) or plugins.is_reference(name):
        factory = plugins.find(PROBLEM_GROUP, name, "problem", UnknownProblemError)
    else:
        raise UnknownProblemError(plugins.unknown_name("problem", name, available_problems(), "'module:function'"))
    if not callable(factory):
        raise UnknownProblemError(
            f"problem {name!r} names {type(factory).__name__} {factory!r}, not a factory; "
            "use 'module:function' of a function returning an ocp_toolbox.OCP."
        )
    return factory


def _check_keywords(name: str, factory: Callable[..., OCP], keywords: dict[str, Any]) -> None:
    try:
        parameters = inspect.signature(factory).parameters
    except (TypeError, ValueError):  # no signature to check against: the call itself will tell
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return
    allowed = [k for k, p in parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    unknown = [k for k in keywords if k not in allowed]
    if unknown:
        close = difflib.get_close_matches(unknown[0], allowed, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ProblemDefinitionError(
            f"problem {name!r} has no keyword(s) {', '.join(map(repr, unknown))}.{hint} Its factory "
            f"{getattr(factory, '__module__', '?')}.{getattr(factory, '__qualname__', '?')} takes: "
            f"{', '.join(allowed) or 'no keywords'}."
        )


def make_problem(name: str, **keywords: Any) -> OCP:
    """Build the problem ``name`` (see :func:`available_problems`) with its factory's keywords.

    Parameters
    ----------
    name : str
        A registered problem name, or ``module:function`` of a factory returning an OCP.
    **keywords
        The factory's keywords (``help(ot.problem_factory(name))`` lists them).

    Returns
    -------
    OCP

    Raises
    ------
    UnknownProblemError
        For an unknown name or a reference that cannot be loaded.
    ProblemDefinitionError
        For a keyword the factory does not take (naming those it does), or a factory that
        returns something other than an OCP.
    """
    factory = problem_factory(name)
    _check_keywords(name, factory, keywords)
    ocp = factory(**keywords)
    if not isinstance(ocp, OCP):
        raise ProblemDefinitionError(
            f"problem {name!r} returned {type(ocp).__name__}, not an ocp_toolbox.OCP; its factory must return one."
        )
    return ocp
