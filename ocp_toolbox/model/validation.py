"""Checks of what a user writes into an OCP: symbols, expressions, numbers, bounds, labels.

Each check returns the value in the form the problem stores (a CasADi SX column, a read-only
float array) or raises :class:`~ocp_toolbox.errors.ProblemDefinitionError` saying what is wrong
and how to fix it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import casadi as ca
import numpy as np

from ..errors import InvalidInputError, ProblemDefinitionError

__all__ = [
    "as_sx",
    "symbol_vector",
    "finite_array",
    "bounds_pair",
    "labels",
    "expression",
    "disjoint_symbols",
    "parameter_table",
    "state_array",
]


def as_sx(value: Any, what: str) -> ca.SX:
    """``value`` as a CasADi SX expression (numbers are accepted; MX is refused with the fix)."""
    if isinstance(value, ca.SX):
        return value
    if isinstance(value, ca.MX):
        raise ProblemDefinitionError(
            f"{what} is a CasADi MX expression; the toolbox works on SX. "
            "Declare the symbols with casadi.SX.sym(...) instead of casadi.MX.sym(...)."
        )
    try:
        return ca.SX(ca.DM(np.asarray(value, dtype=float)))
    except Exception as exc:  # pragma: no cover - casadi's own message is appended
        raise ProblemDefinitionError(f"{what} must be a CasADi SX expression or numbers: {exc}") from exc


def symbol_vector(value: Any, what: str) -> ca.SX:
    """``value`` checked to be a column of plain CasADi symbols."""
    if not isinstance(value, ca.SX):
        raise ProblemDefinitionError(
            f"{what} must be a column of CasADi symbols, e.g. casadi.SX.sym('x', 4); got {type(value).__name__}."
        )
    if value.size2() != 1:
        raise ProblemDefinitionError(f"{what} must be a column vector (n x 1); got shape {value.shape}.")
    if not value.is_valid_input():
        raise ProblemDefinitionError(f"{what} must consist of plain symbols (casadi.SX.sym), not expressions of them.")
    return value


def finite_array(value: Any, what: str, shape: tuple[int, ...] | None = None, allow_inf: bool = False) -> np.ndarray:
    """``value`` as a float array of ``shape`` (a scalar is broadcast to a vector), without NaN (and inf)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemDefinitionError(f"{what} must be numeric; got {value!r}.") from exc
    if shape is not None:
        if arr.ndim == 0 and len(shape) == 1:
            arr = np.full(shape, float(arr))
        if arr.shape != shape:
            raise ProblemDefinitionError(f"{what} must have shape {shape}; got {arr.shape}.")
    if np.isnan(arr).any():
        raise ProblemDefinitionError(f"{what} contains NaN; give finite numbers.")
    if not allow_inf and np.isinf(arr).any():
        raise ProblemDefinitionError(f"{what} contains inf; give finite numbers.")
    return arr


def bounds_pair(bounds: Any, n: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(lb, ub)`` as read-only ``(n,)`` arrays (``None``: unbounded); ``-inf``/``inf`` mark a free side."""
    if bounds is None:
        return np.full(n, -np.inf), np.full(n, np.inf)
    try:
        lb, ub = bounds
    except (TypeError, ValueError) as exc:
        raise ProblemDefinitionError(f"{what} must be a pair (lb, ub); got {bounds!r}.") from exc
    lb = finite_array(lb, f"{what} lower bound", (n,), allow_inf=True)
    ub = finite_array(ub, f"{what} upper bound", (n,), allow_inf=True)
    bad = np.flatnonzero(lb > ub)
    if bad.size:
        i = int(bad[0])
        raise ProblemDefinitionError(
            f"{what}: lower bound {lb[i]} exceeds upper bound {ub[i]} at index {i}; swap them or fix the values."
        )
    if (lb == np.inf).any() or (ub == -np.inf).any():
        raise ProblemDefinitionError(f"{what}: a lower bound of +inf or an upper bound of -inf admits nothing.")
    lb.setflags(write=False)
    ub.setflags(write=False)
    return lb, ub


def labels(given: Sequence[str] | None, n: int, what: str, prefix: str) -> tuple[str, ...]:
    """``n`` labels (default ``prefix0..``, or empty strings without a prefix)."""
    if given is None:
        return tuple(f"{prefix}{i}" if prefix else "" for i in range(n))
    out = tuple(str(s) for s in given)
    if len(out) != n:
        raise ProblemDefinitionError(f"{what} must have {n} entries; got {len(out)}.")
    return out


def expression(
    value: Any,
    what: str,
    shape: tuple[int, int] | None,
    allowed: Mapping[str, ca.SX],
    declared: Mapping[str, ca.SX] | None = None,
) -> ca.SX:
    """``value`` as an SX expression of ``shape`` (a transposed vector is turned) in the ``allowed`` symbols only.

    Parameters
    ----------
    value : casadi.SX or numbers
    what : str
        The keyword it was given as, for messages.
    shape : tuple, optional
        Required shape; ``None`` for any.
    allowed : mapping
        Kind ("states", "controls", "parameters") -> the column of symbols it may use.
    declared : mapping, optional
        Every kind of symbol the problem declares, so that a declared symbol used where it may not
        be is named as such (not as an undeclared one).

    Raises
    ------
    ProblemDefinitionError
        On a wrong shape, a symbol outside ``allowed`` or a non-finite constant.
    """
    expr = as_sx(value, what)
    if shape is not None and expr.shape != shape:
        if shape == (1, 1):
            raise ProblemDefinitionError(f"{what} must be a scalar expression; got shape {expr.shape}.")
        if expr.shape == (shape[1], shape[0]):
            expr = expr.T
        else:
            raise ProblemDefinitionError(f"{what} must have shape {shape}; got {expr.shape}.")
    probe = ca.Function("probe", list(allowed.values()), [expr], {"allow_free": True})
    if probe.has_free():
        free = [str(s) for s in probe.free_sx()]
        kinds = ", ".join(allowed)
        for kind, symbols in (declared or {}).items():
            names = {str(symbols[i]) for i in range(symbols.size1())}
            used = [s for s in free if s in names]
            if used and kind not in allowed:
                raise ProblemDefinitionError(
                    f"{what} uses the {kind} [{', '.join(used)}], but {what} may use only {kinds}; write it "
                    f"without them{_where_instead(what, kind)}."
                )
        raise ProblemDefinitionError(
            f"{what} uses symbol(s) [{', '.join(free)}] that the problem does not declare; declare them as "
            "states, controls or parameters (OCP(states=..., controls=..., parameters=...)), or replace them by "
            "numbers."
        )
    for k in range(probe.n_instructions()):
        if probe.instruction_id(k) == ca.OP_CONST and not np.isfinite(probe.instruction_constant(k)):
            raise ProblemDefinitionError(
                f"{what} contains a non-finite constant ({probe.instruction_constant(k)}); use finite numbers."
            )
    return expr


def _where_instead(what: str, kind: str) -> str:
    """Where an expression that needs ``kind`` belongs instead (a terminal term has no control applied)."""
    if kind == "controls" and what in ("terminal_cost", "terminal_constraints"):
        return (
            " (a terminal term is evaluated on a state, where no control is applied; a constraint on the controls "
            "belongs in path_constraints, a cost on them in running_cost)"
        )
    return ""


def disjoint_symbols(groups: Mapping[str, ca.SX]) -> None:
    """Check that no symbol name is declared twice across ``groups`` (kind -> column of symbols)."""
    names: dict[str, str] = {}
    for what, vec in groups.items():
        for i in range(vec.size1()):
            key = str(vec[i])
            if key in names:
                raise ProblemDefinitionError(
                    f"symbol {key!r} appears in {names[key]} and in {what}; each symbol must be declared once "
                    "with a unique name."
                )
            names[key] = what


def parameter_table(
    value: Any, rows: int | None, n_params: int, time_invariant: bool, name: str, error: type[Exception]
) -> np.ndarray:
    """``value`` as the read-only ``(rows, n_params)`` parameter table of problem ``name``.

    A phased problem takes ``(N + 1, np)`` (``rows = N + 1``) or one ``(np,)`` row broadcast to
    every sample. A time-invariant one takes one row, ``(np,)`` or ``(1, np)``, or a trajectory
    ``(K, np)`` indexed by the global sample; ``rows=None`` accepts any ``K >= 1`` (the
    definition), a number the same shape again (a new table for a defined problem). ``error`` is
    the type raised, with what is wrong and the shape expected.
    """
    if n_params == 0:
        table = np.zeros((rows or 1, 0))
        if value is not None and np.asarray(value, dtype=float).size:
            raise error(f"{name!r} has no parameters, so its parameter table is empty; got {value!r}.")
        table.setflags(write=False)
        return table
    if value is None:
        layout = "one row, or one per sample" if time_invariant else "one row per phase sample, row N for the phase end"
        raise error(
            f"parameters has {n_params} symbols but parameter_values is missing; "
            f"give a ({rows or 1}, {n_params}) table ({layout})."
        )
    try:
        table = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise error(f"parameter_values must be numeric; got {value!r}.") from exc
    if table.ndim == 1 and table.shape == (n_params,):
        table = np.tile(table, (rows or 1, 1))
    if rows is None and table.ndim == 2 and table.shape[1] == n_params and table.shape[0] >= 1:
        rows = table.shape[0]
    if table.shape != (rows, n_params):
        if time_invariant and rows in (None, 1):
            expected = f"({n_params},) or (1, {n_params}) (one row: the problem is time-invariant)"
        elif time_invariant:
            expected = (
                f"({rows}, {n_params}) (the trajectory this problem was defined with has {rows} rows; build the OCP "
                "on a trajectory of another length to change it)"
            )
        else:
            expected = f"({rows}, {n_params}) (phase samples 0..N by parameters) or ({n_params},)"
        raise error(f"parameter_values must have shape {expected}; got {table.shape}.")
    if np.isnan(table).any():
        raise error("parameter_values contains NaN; give finite numbers.")
    if np.isinf(table).any():
        raise error("parameter_values contains inf; give finite numbers.")
    table.setflags(write=False)
    return table


def state_array(x: Any, nx: int, what: str, batch: bool, name: str, state_names: Sequence[str]) -> np.ndarray:
    """``x`` checked to be a state ``(nx,)`` (or, with ``batch``, ``(B, nx)``) of finite numbers.

    ``name`` and ``state_names`` (of the problem) are for the message.

    Raises
    ------
    InvalidInputError
        On a wrong shape or non-finite entries, saying which.
    """
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{what} must be numeric; got {type(x).__name__}.") from exc
    ok = arr.shape == (nx,) or (batch and arr.ndim == 2 and arr.shape[1] == nx and arr.shape[0] > 0)
    if not ok:
        expected = f"({nx},)" + (f" or (B, {nx})" if batch else "")
        raise InvalidInputError(
            f"{what} must have shape {expected} for {name!r} (states {', '.join(state_names)}); got {arr.shape}."
        )
    if not np.isfinite(arr).all():
        raise InvalidInputError(f"{what} contains NaN or inf; give a finite state.")
    return arr
