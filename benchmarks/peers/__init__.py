"""Peer toolboxes, each written as its own documentation teaches, wrapped as ``ocp_toolbox`` controllers.

One module per peer (``do_mpc_peer``, ``rockit_peer``, ``python_control_peer``, ``tinympc_peer``,
``casadi_opti``); each names the documentation its formulation follows (``DOCS``), how to install
the peer (``INSTALL``), whether it solves the problem to optimality (``EXACT``), which problems it
cannot express and why (``cannot_express``, where there are any), and its controller class
(``CONTROLLER``, or a ``build`` of its ``VARIANTS``). The peer itself
is imported only when a controller is built, so a missing peer costs nothing but a skip line
(:func:`installed`). ``benchmarks/bench_peers.py`` runs them; :mod:`peers.problems` holds the problems.
"""

from __future__ import annotations

import importlib
from importlib import metadata
from types import ModuleType
from typing import Any

import ocp_toolbox as ot

__all__ = ["PEER_MODULES", "peer_module", "installed", "variants", "how", "cannot_express", "build"]

#: Command-line name -> module of this package, in the order of the report.
PEER_MODULES: dict[str, str] = {
    "do-mpc": "do_mpc_peer",
    "rockit": "rockit_peer",
    "python-control": "python_control_peer",
    "tinympc": "tinympc_peer",
    "casadi-opti": "casadi_opti",
}


def peer_module(name: str) -> ModuleType:
    """The adapter module of a peer (it does not import the peer itself).

    Parameters
    ----------
    name : str
        A key of :data:`PEER_MODULES`.

    Returns
    -------
    module
    """
    return importlib.import_module(f"{__name__}.{PEER_MODULES[name]}")


def installed(module: ModuleType) -> tuple[bool, str | None]:
    """Whether the peer of an adapter module imports here, and its installed version.

    Parameters
    ----------
    module : module
        From :func:`peer_module`.

    Returns
    -------
    ok : bool
        The peer's package imports.
    version : str or None
        Its distribution's version (None where it does not import).
    """
    try:
        importlib.import_module(module.IMPORT)
    except ImportError:
        return False, None
    try:
        return True, metadata.version(module.DIST)
    except metadata.PackageNotFoundError:
        return True, "unknown"


def variants(module: ModuleType) -> list[str]:
    """The row labels a peer contributes (its ``VARIANTS``, else its name alone)."""
    return list(getattr(module, "VARIANTS", {module.NAME: {}}))


def how(module: ModuleType, label: str) -> str:
    """The formulation of one variant, in the report's words."""
    table = getattr(module, "VARIANTS", None)
    return table[label][1] if table else module.HOW


def cannot_express(module: ModuleType, ocp: ot.OCP) -> str | None:
    """Why a peer cannot take ``ocp`` (its module's ``cannot_express``), or None when it can."""
    check = getattr(module, "cannot_express", None)
    return None if check is None else check(ocp)


def build(module: ModuleType, ocp: ot.OCP, horizon: int, label: str) -> Any:
    """The controller of one variant of a peer on ``ocp`` with ``horizon`` steps."""
    if hasattr(module, "VARIANTS"):
        return module.build(ocp, horizon, label)
    return module.CONTROLLER(ocp, horizon)
