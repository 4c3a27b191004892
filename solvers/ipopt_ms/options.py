"""Options of ``ipopt-ms``: the backend's own (:class:`IpoptOptions`) and IPOPT's (``solver_options``), checked.

IPOPT's options are checked when the solver is built, on a one-variable problem, so that a
misspelt name or a bad value is a :class:`~ocp_toolbox.errors.SolverOptionError` naming the
culprit rather than an ``Invalid_Option`` status at the first solve.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca

from ocp_toolbox.contract.options import doc
from ocp_toolbox.contract.shooting_options import ShootingOptions
from ocp_toolbox.errors import SolverOptionError

__all__ = [
    "IpoptOptions",
    "IPOPT_DEFAULTS",
    "IPOPT_WARM",
    "IPOPT_LQ",
    "casadi_options",
    "check_ipopt_options",
    "is_ipopt_option",
    "unknown_keyword_message",
]

#: IPOPT options set by default (``solver_options`` override them).
IPOPT_DEFAULTS: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",
    "max_iter": 500,
}
#: Added when IPOPT is started from a previous plan and its multipliers.
IPOPT_WARM: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-8,
    "warm_start_bound_frac": 1e-8,
    "warm_start_slack_bound_push": 1e-8,
    "warm_start_slack_bound_frac": 1e-8,
    "warm_start_mult_bound_push": 1e-8,
    "mu_init": 1e-5,
    "mu_strategy": "adaptive",
}
#: Added for linear-quadratic problems: constant derivatives, and MUMPS without its scaling passes.
IPOPT_LQ: dict[str, Any] = {
    "hessian_constant": "yes",
    "jac_c_constant": "yes",
    "jac_d_constant": "yes",
    "mumps_permuting_scaling": 0,
    "mumps_scaling": 0,
}
# A few common IPOPT option names, only for "did you mean" hints in error messages.
_COMMON_IPOPT = (
    "tol",
    "acceptable_tol",
    "acceptable_iter",
    "max_iter",
    "max_wall_time",
    "max_cpu_time",
    "print_level",
    "linear_solver",
    "mu_init",
    "mu_strategy",
    "mehrotra_algorithm",
    "hessian_constant",
    "hessian_approximation",
    "jac_c_constant",
    "jac_d_constant",
    "warm_start_init_point",
    "bound_relax_factor",
    "constr_viol_tol",
    "nlp_scaling_method",
    "sb",
)
_IPOPT_DOCS = "https://coin-or.github.io/Ipopt/OPTIONS.html"


@dataclass(frozen=True)
class IpoptOptions(ShootingOptions):
    """Options of ``ipopt-ms`` (see :class:`~solvers.ipopt_ms.IpoptMultipleShooting`)."""

    warm_start: bool = doc(
        True,
        "Start each solve from the given warm start (the controller's previous plan shifted by one sample, with "
        "its multipliers and IPOPT's warm-start options); False starts IPOPT cold every time.",
    )
    solver_options: Mapping[str, Any] | None = doc(
        None,
        "IPOPT's options, e.g. {'tol': 1e-10, 'max_iter': 100} (a leading 'ipopt.' is dropped); quiet by default "
        "(print_level 0). Checked when the solver is built; they apply to the hard, warm and soft solves.",
    )
    soft_fallback: bool = doc(
        True,
        "Re-solve with the hard path and terminal rows softened (L1 exact penalty on slacks) whenever the hard "
        "solve gives no usable answer (infeasible, iteration or time limit, restoration failure, numerical error; "
        "not after User_Requested_Stop); the answer is flagged SOFT_FALLBACK. Declared soft rows are priced in "
        "every solve, not by this.",
    )
    soft_max_iter: int | None = doc(
        None,
        "IPOPT's max_iter for the soft solve, so that a small max_iter on the hard solve does not starve the "
        "fallback; None: the larger of 500 and the hard solve's max_iter.",
    )
    linear_quadratic: Literal["auto"] | bool = doc(
        "auto",
        "Tell IPOPT that its Hessian and constraint Jacobians are constant (and switch off MUMPS's scaling "
        "passes); 'auto' checks it on the NLP with CasADi.",
    )


def casadi_options(ipopt: Mapping[str, Any]) -> dict[str, Any]:
    """CasADi ``nlpsol`` options around IPOPT's: quiet, and failures returned as a status, not raised."""
    return {"ipopt": dict(ipopt), "print_time": False, "error_on_fail": False}


def _probe(ipopt: Mapping[str, Any]) -> tuple[str, str] | None:
    """Build and run IPOPT on a one-variable problem; ``None`` if fine, else ``(kind, message)``."""
    z = ca.SX.sym("z")
    opts = casadi_options({**ipopt, "print_level": 0, "sb": "yes"})
    try:
        probe = ca.nlpsol("ipopt_ms_probe", "ipopt", {"x": z, "f": (z - 1) ** 2}, opts)
    except RuntimeError as exc:
        msg = str(exc)
        if "No such IPOPT option" in msg:
            return "unknown", msg.split("No such IPOPT option:")[-1].strip().split()[0]
        # Drop CasADi's source location ("…/ipopt_interface.cpp:343: ") from the last line.
        return "value", re.sub(r"^.*?\.(?:cpp|hpp):\d+:\s*", "", msg.strip().splitlines()[-1])
    probe(x0=0.0)
    if probe.stats().get("return_status", "") == "Invalid_Option":
        return "value", "IPOPT answered Invalid_Option"
    return None


def is_ipopt_option(name: str, value: Any) -> bool:
    """Whether IPOPT knows an option ``name`` (whatever it thinks of ``value``)."""
    failure = _probe({name: value})
    return failure is None or failure[0] != "unknown"


def unknown_keyword_message(who: str, key: str, value: Any) -> str:
    """The message for a keyword that is not an option of the backend, saying where IPOPT's options go."""
    own = IpoptOptions.names()
    name = key[6:] if key.startswith("ipopt.") else key
    if key == "ipopt_options":
        return (
            f"{who}: ipopt_options is now solver_options (the same name in every backend): give "
            f"solver_options={value!r}."
        )
    if is_ipopt_option(name, value):
        return (
            f"{who} has no option {key!r}: IPOPT options go in solver_options={{...}}, e.g. "
            f"solver_options={{{name!r}: {value!r}}}."
        )
    close = difflib.get_close_matches(name, own + _COMMON_IPOPT, n=1)
    if close and close[0] not in own:
        hint = f" Did you mean the IPOPT option {close[0]!r}? IPOPT options go in solver_options={{{close[0]!r}: ...}}."
    elif close:
        hint = f" Did you mean {close[0]!r}?"
    else:
        hint = ""
    return (
        f"{who} has no option {key!r}.{hint} Its options are: {', '.join(own)}; IPOPT's own options go in "
        f"solver_options={{...}} (see {_IPOPT_DOCS})."
    )


def check_ipopt_options(who: str, ipopt: Mapping[str, Any], user: Mapping[str, Any]) -> None:
    """Check IPOPT options ``ipopt`` (defaults and the user's ``user``) and raise naming the culprit.

    Raises
    ------
    SolverOptionError
        For an unknown IPOPT option (with the closest name), a rejected value (naming the option) or a
        rejected combination.
    """
    if str(ipopt.get("linear_solver", "mumps")).lower() == "pardiso":
        raise SolverOptionError(
            f"{who}: linear_solver='pardiso' makes IPOPT load an external Pardiso library and crashes the "
            "process where it is missing; use 'mumps' (default, fastest here) or 'spral' (both ship with CasADi), "
            "or an HSL solver such as 'ma27' if libhsl is installed."
        )
    failure = _probe(ipopt)
    if failure is None:
        return
    kind, detail = failure
    if kind == "unknown":
        own = IpoptOptions.names()
        if detail in own:
            raise SolverOptionError(
                f"{who}: {detail!r} is an option of {who} itself, not of IPOPT: give {detail}=... as a keyword, "
                "outside solver_options."
            )
        close = difflib.get_close_matches(detail, _COMMON_IPOPT, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise SolverOptionError(
            f"{who}: IPOPT has no option {detail!r} (in solver_options).{hint} See {_IPOPT_DOCS} for its option "
            f"list; the backend's own options ({', '.join(own)}) are keywords of their own."
        )
    # Find the option to blame: the first user option that fails on its own.
    base = {k: v for k, v in ipopt.items() if k not in user}
    for name, value in user.items():
        if _probe({**base, name: value}) is not None:
            extra = ""
            if name == "linear_solver":
                extra = " This CasADi build ships 'mumps' (default) and 'spral'; HSL solvers need libhsl."
            raise SolverOptionError(
                f"{who}: IPOPT rejected the value {value!r} of option {name!r} ({detail}).{extra} "
                "Give a number for a numeric option, one of the listed words for a string option, within "
                f"the documented range ({_IPOPT_DOCS})."
            )
    raise SolverOptionError(
        f"{who}: IPOPT rejected the combination of options {dict(user)!r} ({detail}); "
        "drop them one at a time to find the conflict."
    )
