"""Options of ``fatrop-ms``: the backend's own (:class:`FatropOptions`) and fatrop's (``solver_options``), checked.

fatrop's options are checked when the solver is built, on a two-variable problem, so that a
name CasADi's fatrop interface does not take is a :class:`~ocp_toolbox.errors.SolverOptionError`
naming it (fatrop itself would raise only at the first solve).
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.contract.options import doc
from ocp_toolbox.contract.shooting_options import ShootingOptions
from ocp_toolbox.errors import SolverOptionError

__all__ = [
    "FATROP_DEFAULTS",
    "FATROP_WARM",
    "FatropOptions",
    "casadi_options",
    "check_fatrop_options",
    "is_fatrop_option",
    "unknown_keyword_message",
]

#: fatrop options set by default (``solver_options`` override them).
FATROP_DEFAULTS: dict[str, Any] = {"print_level": 0, "max_iter": 500}
#: Added when fatrop is started from a previous plan: a small initial barrier parameter and bound push, so the
#: shifted plan is not pushed far into the interior (CasADi's fatrop interface takes no multipliers as a guess).
#: Chosen by iterations per closed-loop call (cart-pole H=50, LIPM H=60, pendulum, quadrotor, point mass; noise
#: 0.5, 4 starts): 4.6 / 10.9 / 5.6 / 4.8 / 12.5, against 5.3 / 10.8 / 9.0 / 5.4 / 16.7 with fatrop's defaults.
FATROP_WARM: dict[str, Any] = {"mu_init": 1e-6, "bound_push": 1e-9, "bound_frac": 1e-9}
#: Options CasADi 3.8's fatrop interface takes (for hints in messages; the check itself asks fatrop).
KNOWN_FATROP_OPTIONS = (
    "tol",
    "max_iter",
    "acceptable_iter",
    "mu_init",
    "bound_push",
    "bound_frac",
    "delta_w0",
    "theta_min",
    "print_level",
)


@dataclass(frozen=True)
class FatropOptions(ShootingOptions):
    """Options of ``fatrop-ms`` (see :class:`~solvers.fatrop_ms.FatropMultipleShooting`)."""

    warm_start: bool = doc(
        True,
        "Start each solve from the given warm start (the controller's previous plan shifted by one sample) with "
        "fatrop's warm-start options (FATROP_WARM); False starts fatrop cold every time.",
    )
    solver_options: Mapping[str, Any] | None = doc(
        None,
        "fatrop's options, e.g. {'tol': 1e-10, 'max_iter': 100} (a leading 'fatrop.' is dropped); quiet by default "
        "(print_level 0). Checked when the solver is built; they apply to the hard, warm and soft solves.",
    )


def casadi_options(fatrop: Mapping[str, Any], equality: list[bool] | None = None) -> dict[str, Any]:
    """CasADi ``nlpsol`` options around fatrop's: stages detected from the sparsity, quiet, failures as a status.

    ``equality`` flags the constraint rows that are equalities (``lbg == ubg``): fatrop's structure
    detection needs them to tell the dynamics from the path rows.
    """
    opts: dict[str, Any] = {"fatrop": dict(fatrop), "print_time": False, "error_on_fail": False}
    if equality is not None:
        opts.update(structure_detection="auto", equality=equality)
    return opts


def _probe(fatrop: Mapping[str, Any]) -> tuple[str, str] | None:
    """Build and run fatrop on a two-variable problem; ``None`` if fine, else ``(kind, detail)``."""
    z = ca.SX.sym("z", 2)
    nlp = {"x": z, "f": (z[0] - 1) ** 2 + (z[1] - 2) ** 2, "g": z[0] + z[1]}
    try:
        probe = ca.nlpsol("fatrop_ms_probe", "fatrop", nlp, casadi_options({**fatrop, "print_level": 0}))
        probe(x0=np.zeros(2), lbg=-10.0, ubg=10.0)
    except RuntimeError as exc:
        msg = str(exc)
        found = re.search(r"Fatrop option not supported:\s*(\S+)", msg)
        if found:
            return "unknown", found.group(1)
        return "value", re.sub(r"^.*?\.(?:cpp|hpp):\d+:\s*", "", msg.strip().splitlines()[-1])
    return None


def is_fatrop_option(name: str, value: Any) -> bool:
    """Whether fatrop takes an option ``name`` (whatever it thinks of ``value``)."""
    failure = _probe({name: value})
    return failure is None or failure[0] != "unknown"


def unknown_keyword_message(who: str, key: str, value: Any) -> str:
    """The message for a keyword that is not an option of the backend, saying where fatrop's options go."""
    own = FatropOptions.names()
    name = key[7:] if key.startswith("fatrop.") else key
    if name in KNOWN_FATROP_OPTIONS or is_fatrop_option(name, value):
        return (
            f"{who} has no option {key!r}: fatrop options go in solver_options={{...}}, e.g. "
            f"solver_options={{{name!r}: {value!r}}}."
        )
    close = difflib.get_close_matches(name, own + KNOWN_FATROP_OPTIONS, n=1)
    hint = ""
    if close and close[0] not in own:
        hint = (
            f" Did you mean the fatrop option {close[0]!r}? fatrop options go in solver_options={{{close[0]!r}: ...}}."
        )
    elif close:
        hint = f" Did you mean {close[0]!r}?"
    return (
        f"{who} has no option {key!r}.{hint} Its options are: {', '.join(own)}; fatrop's own options go in "
        f"solver_options={{...}} ({', '.join(KNOWN_FATROP_OPTIONS)})."
    )


def check_fatrop_options(who: str, fatrop: Mapping[str, Any], user: Mapping[str, Any]) -> None:
    """Check fatrop options ``fatrop`` (defaults and the user's ``user``) and raise naming the culprit.

    Raises
    ------
    SolverOptionError
        For an option CasADi's fatrop interface does not take (with the closest name) or a rejected value.
    """
    failure = _probe(fatrop)
    if failure is None:
        return
    kind, detail = failure
    if kind == "unknown":
        if detail in FatropOptions.names():
            raise SolverOptionError(
                f"{who}: {detail!r} is an option of {who} itself, not of fatrop: give {detail}=... as a keyword, "
                "outside solver_options."
            )
        close = difflib.get_close_matches(detail, KNOWN_FATROP_OPTIONS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise SolverOptionError(
            f"{who}: fatrop has no option {detail!r} (in solver_options).{hint} CasADi's fatrop interface takes "
            f"{', '.join(KNOWN_FATROP_OPTIONS)}."
        )
    raise SolverOptionError(
        f"{who}: fatrop rejected the options {dict(user)!r} ({detail}); give numbers for its numeric options "
        "(tol, mu_init, bound_push, ...) and integers for max_iter and acceptable_iter."
    )
