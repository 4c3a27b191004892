"""Typed backend options: one dataclass per backend over a shared base.

Every backend declares its options as a frozen dataclass that subclasses
:class:`SolverOptions`, with a documentation string per field in its metadata
(``field(default=..., metadata={"doc": "..."})``). The base holds what every backend means
the same way, under one name each:

- ``horizon``: planning horizon in samples (``None``: the OCP's default horizon);
- ``warm_start``: start each solve from the previous one where the backend can;
- ``solver_options``: the underlying solver's own options, passed through as they are
  (IPOPT's for ``ipopt-ms``, the QP solver's for ``osqp-mpc``, ``Problem.solve`` keywords
  for ``cvxpy-mpc``).

A backend that has no use for a base field lists it in ``unsupported`` with the reason; a
value other than the default is then refused with that reason instead of being ignored.
:meth:`SolverOptions.from_kwargs` checks names (with a "did you mean"), types and values and
raises :class:`~ocp_toolbox.errors.SolverOptionError` saying what to give instead;
:meth:`SolverOptions.describe` lists the fields for documentation pages.
"""

from __future__ import annotations

import dataclasses
import difflib
import numbers
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, TypeVar

from ..errors import SolverOptionError

__all__ = ["SolverOptions", "OptionInfo", "doc"]

T = TypeVar("T", bound="SolverOptions")


def doc(default: Any, text: str) -> Any:
    """A dataclass field with a default and its documentation (``metadata["doc"]``).

    Mutable defaults (dicts, lists) are copied per instance.
    """
    if isinstance(default, (dict, list, set)):
        return field(default_factory=lambda: type(default)(default), metadata={"doc": text})
    return field(default=default, metadata={"doc": text})


@dataclass(frozen=True)
class OptionInfo:
    """One option as documentation shows it."""

    name: str
    type: str
    default: Any
    doc: str


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "None"
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _matches(value: Any, tp: Any) -> bool:
    """Whether ``value`` fits the annotation ``tp`` (the simple types options use)."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return True
    if origin is Literal:
        return any(value == a and type(value) is type(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if tp is float:  # an integer is a fine float
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if origin in (Mapping, dict) or tp in (Mapping, dict):
        return isinstance(value, Mapping)
    if origin in (tuple, list) or tp in (tuple, list):
        return isinstance(value, (tuple, list))
    return isinstance(value, origin or tp)


def _coerce(value: Any, tp: Any) -> Any:
    """Plain Python numbers for numeric options (``2`` for a float option becomes ``2.0``; numpy ints become int)."""
    args = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else (tp,)
    if isinstance(value, bool) or value is None:
        return value
    if int in args and isinstance(value, numbers.Integral):
        return int(value)
    if float in args and isinstance(value, numbers.Real):
        return float(value)
    return value


@dataclass(frozen=True)
class SolverOptions:
    """Options every backend takes (see the module docstring); backends subclass it with their own fields."""

    horizon: int | None = doc(None, "Planning horizon in samples; None: the OCP's default horizon (one phase).")
    warm_start: bool = doc(True, "Start each solve from the previous solution (primal and, where kept, dual).")
    solver_options: Mapping[str, Any] | None = doc(
        None, "The underlying solver's own options, passed through unchanged (a dict of its keywords)."
    )

    #: Base fields this backend has no use for, with the reason (a non-default value is refused).
    unsupported: ClassVar[dict[str, str]] = {}

    @classmethod
    def from_kwargs(cls: type[T], who: str, given: Mapping[str, Any], base: T | None = None) -> T:
        """Build the options from keywords, checking names, types and values.

        Parameters
        ----------
        who : str
            The backend's name, for messages.
        given : mapping
            The keywords the user passed.
        base : SolverOptions, optional
            Options to start from (e.g. those of a loaded checkpoint) instead of the defaults.

        Raises
        ------
        SolverOptionError
            For an unknown name (with the closest known one and the full list), a value of the
            wrong type, a value :meth:`validate` refuses, or a base option this backend does not use.
        """
        names = [f.name for f in dataclasses.fields(cls)]
        for key in given:
            if key not in names:
                close = difflib.get_close_matches(str(key), names, n=1)
                hint = f" Did you mean {close[0]!r}?" if close else ""
                raise SolverOptionError(f"{who} has no option {key!r}.{hint} Its options are: {', '.join(names)}.")
        hints = typing.get_type_hints(cls)
        for key, value in given.items():
            if not _matches(value, hints[key]):
                raise SolverOptionError(
                    f"{who}: option {key!r} must be {_type_name(hints[key])}; got {value!r} ({type(value).__name__})."
                )
        given = {key: _coerce(value, hints[key]) for key, value in given.items()}
        defaults = cls() if base is None else base
        for key, reason in cls.unsupported.items():
            if key in given and given[key] != getattr(cls(), key):
                raise SolverOptionError(f"{who} does not use option {key!r}: {reason}")
        opts = dataclasses.replace(defaults, **dict(given))
        if opts.horizon is not None and opts.horizon < 1:
            raise SolverOptionError(f"{who}: horizon must be a positive number of samples; got {opts.horizon!r}.")
        opts.validate(who)
        return opts

    def validate(self, who: str) -> None:  # noqa: B027 - backends override when they have ranges to check
        """Check values beyond their types; raise :class:`SolverOptionError` saying what to give instead."""

    def replace(self: T, **changes: Any) -> T:
        """A copy with ``changes`` applied (and checked as by :meth:`from_kwargs`)."""
        return type(self).from_kwargs(type(self).__name__, changes, base=self)

    def as_dict(self) -> dict[str, Any]:
        """The options as a plain dict (e.g. for a checkpoint header or a report)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The option keywords, in :meth:`describe` order (grouped options list their fields flat)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def describe(cls) -> list[OptionInfo]:
        """Every option with its type, default and documentation, base fields first."""
        hints = typing.get_type_hints(cls)
        rows = []
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:  # pragma: no cover - every option has a default
                default = None
            text = f.metadata.get("doc", "")
            if f.name in cls.unsupported:
                text = f"Not used: {cls.unsupported[f.name]}"
            rows.append(OptionInfo(f.name, _type_name(hints[f.name]), default, text))
        return rows
