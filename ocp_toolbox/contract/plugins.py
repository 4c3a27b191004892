"""The one loader of the toolbox: everything found by name comes through here.

The core knows no backend and no problem. Solvers, problems, benchmark configs, paper
reproductions and training scenarios are *plug-ins*: a distribution declares them as entry
points (``[project.entry-points."ocp_toolbox.problems"]`` etc. in its ``pyproject.toml``),
and the toolbox looks them up by name in the group. Wherever a name is accepted, a
reference works too:

- ``"package.module:attr"`` names an attribute (a function, a class, a table; dotted
  attributes are followed);
- ``"package:file.ext"`` names a data file shipped inside ``package`` (package data), e.g. a
  TOML config; it loads as an :class:`importlib.resources.abc.Traversable`.

Groups: :data:`SOLVERS`, :data:`PROBLEMS`, :data:`CONFIGS`, :data:`REPRODUCTIONS`, :data:`SCENARIOS`.
"""

from __future__ import annotations

import difflib
import importlib
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from importlib.metadata import entry_points
from typing import Any

from ..errors import ConfigError, OCPToolboxError

__all__ = [
    "SOLVERS",
    "PROBLEMS",
    "CONFIGS",
    "REPRODUCTIONS",
    "SCENARIOS",
    "Scenario",
    "is_reference",
    "registered",
    "names",
    "load_reference",
    "find",
    "read_text",
    "unknown_name",
    "scenarios",
]

SOLVERS = "ocp_toolbox.solvers"  #: backends: name -> Solver subclass
PROBLEMS = "ocp_toolbox.problems"  #: problems: name -> factory returning an OCP
CONFIGS = "ocp_toolbox.configs"  #: benchmark configs: name -> TOML package data file (``default``: the bench's)
REPRODUCTIONS = "ocp_toolbox.reproductions"  #: paper reproductions: name -> ``reproduce(out, ...)`` function
SCENARIOS = "ocp_toolbox.scenarios"  #: training scenarios: provider -> mapping of name -> :class:`Scenario`

# ``module:attr`` with dotted Python names on both sides; the attribute may also be a file name.
_REFERENCE = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[\w.-]+$")


def is_reference(text: Any) -> bool:
    """Whether ``text`` has the shape of a ``module:attr`` (or ``package:file.ext``) reference."""
    return isinstance(text, str) and bool(_REFERENCE.match(text.strip()))


def registered(group: str) -> dict[str, str]:
    """Entry points of ``group`` as ``name -> reference`` (read afresh: plug-ins may be installed meanwhile)."""
    return {ep.name: ep.value for ep in entry_points(group=group)}


def names(group: str) -> list[str]:
    """Sorted names declared in ``group`` (whether or not they load)."""
    return sorted(registered(group))


def _data_file(module: Any, attr: str) -> Any | None:
    """The package data file ``attr`` beside ``module``, or None."""
    package = module.__name__ if hasattr(module, "__path__") else module.__package__
    if not package or "." not in attr:  # a data file has an extension; a bare word is an attribute
        return None
    try:
        candidate = resources.files(package).joinpath(attr)
    except (ModuleNotFoundError, TypeError):
        return None
    return candidate if candidate.is_file() else None


def load_reference(reference: str, missing_ok: bool = False) -> Any:
    """The object (or package data file) a ``module:attr`` reference names.

    Parameters
    ----------
    reference : str
        ``"package.module:attr"`` (dotted attributes followed) or ``"package:file.ext"``.
    missing_ok : bool
        Return ``None`` when the module itself is not installed (an uninstalled plug-in),
        instead of raising. Import errors *inside* the module always propagate.

    Returns
    -------
    object
        The attribute, or a :class:`importlib.resources.abc.Traversable` for a data file.

    Raises
    ------
    ConfigError
        If ``reference`` is not of the form ``module:attr``.
    ModuleNotFoundError, AttributeError
        If the module or attribute does not exist (see ``missing_ok``).
    """
    if not is_reference(reference):
        raise ConfigError(f"{reference!r} is not a reference; use 'package.module:function' or 'package:file.toml'.")
    module_name, _, attr = reference.strip().partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        # Only the named module (or a package above it) missing means "not installed here".
        if missing_ok and exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            return None
        raise
    data = _data_file(module, attr)
    if data is not None:
        return data
    obj = module
    for part in attr.split("."):
        obj = getattr(obj, part)
    return obj


def unknown_name(what: str, name: Any, available: list[str], reference_hint: str | None = None) -> str:
    """The message for an unknown ``name``: the closest match, then every name there is (and the reference form)."""
    close = difflib.get_close_matches(str(name), available, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    listing = ", ".join(available) or "none"
    tail = f"; or give {reference_hint}" if reference_hint else ""
    return f"no {what} named {name!r}.{hint} Available {what}s: {listing}{tail}."


def find(group: str, name: str, what: str, error: type[OCPToolboxError] = ConfigError) -> Any:
    """What ``name`` stands for: the entry point of that name in ``group``, else ``name`` as a reference.

    Parameters
    ----------
    group : str
        An entry-point group, e.g. :data:`PROBLEMS`.
    name : str
        A registered name, or a ``module:attr`` / ``package:file.ext`` reference.
    what : str
        What the group holds, for messages (``"problem"``, ``"config"``, ...).
    error : subclass of OCPToolboxError
        Raised, with the available names and the closest one, for an unknown name or a
        reference that cannot be loaded.
    """
    targets = registered(group)
    reference = targets.get(name, name if is_reference(name) else None)
    if reference is None:
        raise error(unknown_name(what, name, sorted(targets), "'package.module:attr'"))
    try:
        return load_reference(reference)
    except (ImportError, AttributeError) as exc:
        where = "" if reference == name else f" ({reference})"
        raise error(
            f"{what} {name!r}{where} cannot be loaded: {type(exc).__name__}: {exc}; check that the module is "
            "installed and names that attribute, e.g. 'package.module:function'."
        ) from exc


def read_text(obj: Any) -> str:
    """Text of a loaded data file (a Traversable or path), or ``obj`` itself when it already is text."""
    if isinstance(obj, str):
        return obj
    if hasattr(obj, "read_text"):
        return obj.read_text(encoding="utf-8")
    raise ConfigError(f"expected a data file or text; got {type(obj).__name__}.")


@dataclass(frozen=True)
class Scenario:
    """A named training scenario, registered by a problem package (group :data:`SCENARIOS`).

    Attributes
    ----------
    solver : str
        The backend it trains (its registry name).
    problem : str
        A registered problem name (or ``module:function``).
    problem_options : dict
        Keywords of the problem factory.
    solver_options : dict
        Options of the backend beyond its defaults.
    default : bool
        The checkpoint trained from it is the default one for its problem (not an ablation).
    """

    solver: str
    problem: str
    problem_options: Mapping[str, Any] = field(default_factory=dict)
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    default: bool = True


def scenarios(solver: str | None = None) -> dict[str, Scenario]:
    """Every registered training scenario (of ``solver`` only, if given), by name, in registration order.

    Each entry point of :data:`SCENARIOS` names a mapping of scenario name -> :class:`Scenario`;
    a provider that is not installed is skipped.

    Raises
    ------
    ConfigError
        If a provider is not such a mapping, or two providers register the same name.
    """
    found: dict[str, Scenario] = {}
    for provider, reference in sorted(registered(SCENARIOS).items()):
        table = load_reference(reference, missing_ok=True)
        if table is None:
            continue
        if not isinstance(table, Mapping) or not all(isinstance(s, Scenario) for s in table.values()):
            raise ConfigError(
                f"scenario provider {provider!r} ({reference}) must be a mapping of name -> "
                "ocp_toolbox.contract.plugins.Scenario."
            )
        for key, scenario in table.items():
            if key in found:
                raise ConfigError(f"scenario {key!r} is registered twice (again by {provider!r}); rename one.")
            if solver is None or scenario.solver == solver:
                found[key] = scenario
    return found
