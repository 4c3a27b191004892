"""Solver registry: backends by name, built in or plugged in through the ``ocp_toolbox.solvers`` entry points."""

from __future__ import annotations

import difflib
import importlib
from importlib.metadata import entry_points
from typing import Any

from .errors import SolverOptionError, UnknownSolverError
from .problem import OCP
from .solver import Solver

__all__ = ["make_solver", "available_solvers", "register_solver", "solver_class", "ENTRY_POINT_GROUP"]

ENTRY_POINT_GROUP = "ocp_toolbox.solvers"

# The backends shipped with the toolbox; also declared as entry points in pyproject.toml.
# Listed here too so that a source checkout without an installed distribution works.
_BUILTIN = {
    "lqr": "solvers.lqr:LQRSolver",
    "ipopt-ms": "solvers.ipopt_ms:IpoptMultipleShooting",
    "osqp-mpc": "solvers.osqp_mpc:CondensedMPC",
    "cvxpy-mpc": "solvers.cvxpy_mpc:CvxpyMPC",
    "fbsde": "solvers.fbsde:FBSDESolver",
}
_registered: dict[str, type[Solver]] = {}


def register_solver(cls: type[Solver], name: str | None = None) -> type[Solver]:
    """Register a :class:`Solver` subclass under ``name`` (default ``cls.name``); usable as a decorator."""
    if not (isinstance(cls, type) and issubclass(cls, Solver)):
        raise TypeError(f"register_solver expects a Solver subclass; got {cls!r}.")
    _registered[name or cls.name] = cls
    return cls


def _targets() -> dict[str, str | type[Solver]]:
    targets: dict[str, str | type[Solver]] = dict(_BUILTIN)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        targets.setdefault(ep.name, ep.value)
    targets.update(_registered)
    return targets


def _load(name: str, target: str | type[Solver]) -> type[Solver] | None:
    if not isinstance(target, str):
        return target
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        # The backend module itself is not there yet (or a plug-in was uninstalled): not available.
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            return None
        raise
    return getattr(module, attr)


def solver_class(name: str) -> type[Solver]:
    """The :class:`Solver` subclass registered under ``name``.

    Raises
    ------
    UnknownSolverError
        If no backend has that name, or its optional dependency is missing; the message
        lists the names there are and suggests the closest.
    """
    targets = _targets()
    cls = _load(name, targets[name]) if name in targets else None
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


def available_solvers() -> list[str]:
    """Names of the backends that can be used here (their optional dependencies installed), sorted."""
    names = []
    for name, target in _targets().items():
        try:
            cls = _load(name, target)
        except Exception:  # a broken plug-in must not hide the others
            continue
        if cls is not None and cls.is_available():
            names.append(name)
    return sorted(names)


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
    """
    cls = solver_class(name)
    try:
        return cls(ocp, **options)
    except TypeError as exc:
        # Only a wrong keyword at the backend's signature is the caller's option error; other
        # TypeErrors are bugs and propagate unchanged.
        if "unexpected keyword argument" not in str(exc):
            raise
        raise SolverOptionError(f"{name}: {exc}; see help(ot.solver_class({name!r})) for its options.") from exc
