"""How :class:`~ocp_toolbox.model.problem.OCP` reads the members of its parts, and what it keeps of its own.

An OCP is assembled from parts (:mod:`.timing`, :mod:`.dynamics`, :mod:`.costs`,
:mod:`.constraints`); :class:`PartAttribute` makes a member of a part readable on the OCP under
its public name (``ocp.step`` is ``ocp.model.step``). :data:`CORE_LAYERS` names the layers of
the core whose derived tables the OCP keeps (:meth:`~ocp_toolbox.model.problem.OCP.cached`).
"""

from __future__ import annotations

from dataclasses import dataclass
from operator import attrgetter
from typing import Any

import casadi as ca

__all__ = ["ProblemPart", "PartAttribute", "CORE_LAYERS", "TORCH_FUNCTIONS", "cache_key_error"]

#: The layers of the core whose derived tables ``OCP.cached`` keeps (the first element of a key).
CORE_LAYERS = ("layout", "lq", "model", "structure", "torch")
#: The compiled functions ``OCP.torch_function`` gives as torch callables.
TORCH_FUNCTIONS = (
    "step",
    "running_cost",
    "stage_cost",
    "terminal_cost",
    "path_constraints",
    "terminal_constraints",
    "reset",
)


@dataclass(frozen=True, eq=False)
class ProblemPart:
    """What every part of a problem knows of it: its name (for messages) and its symbols.

    Attributes
    ----------
    name : str
    x, u, p : casadi.SX
        The state, control and parameter symbols.
    """

    name: str
    x: ca.SX
    u: ca.SX
    p: ca.SX


class PartAttribute:
    """An attribute of the OCP that one of its parts holds, read through the part.

    A non-data descriptor: the first read stores the value on the instance, so every later read
    is a plain attribute read (the parts do not change after construction, and hot paths read
    ``ocp.step`` and ``ocp.nx`` on every call).

    Parameters
    ----------
    part : str
        The OCP's attribute that holds the part (``"model"``, ``"costs"``, ...).
    path : str
        The member of the part, dotted for a member of a member (``"path_rows.lb"``).
    doc : str
        What the attribute is.
    """

    def __init__(self, part: str, path: str, doc: str) -> None:
        self.part, self._get, self.__doc__ = part, attrgetter(path), doc
        self.name = path

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self._get(getattr(obj, self.part))
        return value


def cache_key_error(key: Any) -> Exception | None:
    """The error for a key ``OCP.cached`` refuses (``None`` for a key it takes).

    A key is a non-empty tuple whose first element is one of :data:`CORE_LAYERS`: the cache is
    for the problem's own derived tables; a backend keeps its compilations itself (on the solver,
    or in a :class:`ocp_toolbox.contract.workspace.ProblemCache` keyed weakly by the problem).
    """
    where = (
        "A backend keeps its compilations itself (on the solver, or in an "
        "ocp_toolbox.contract.workspace.ProblemCache keyed weakly by the problem), never on the problem."
    )
    layers = ", ".join(CORE_LAYERS)
    if not isinstance(key, tuple) or not key:
        return TypeError(
            f"OCP.cached takes a tuple key whose first element names a core layer ({layers}); got {key!r}. {where}"
        )
    if key[0] not in CORE_LAYERS:
        return ValueError(
            f"OCP.cached keeps the problem's own derived tables, under the core layers {layers}; "
            f"{key[0]!r} is none of them. {where}"
        )
    return None
