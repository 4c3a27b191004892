"""The options every multiple-shooting NLP backend takes, and how the plugin's own are named.

:class:`ShootingOptions` is the options class :class:`~ocp_toolbox.contract.shooting.MultipleShootingSolver`
reads (a backend derives its own from it and documents ``solver_options``); :func:`plugin_options`
names the plugin's options as CasADi takes them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

from ..errors import SolverOptionError
from .options import SolverOptions, doc

__all__ = ["SOFT_MAX_ITER", "ShootingOptions", "plugin_options"]


@dataclass(frozen=True)
class ShootingOptions(SolverOptions):
    """Options every multiple-shooting NLP backend takes (a backend adds its own and documents ``solver_options``)."""

    soft_fallback: bool = doc(
        True,
        "Re-solve with the hard path and terminal rows softened (L1 exact penalty on slacks) whenever the hard "
        "solve gives no usable answer (infeasible, iteration or time limit, restoration failure, numerical error; "
        "not after a user's stop); the answer is flagged SOFT_FALLBACK. Declared soft rows are priced in every "
        "solve, not by this.",
    )
    soft_penalty: float = doc(
        1e3,
        "Weight of the L1 penalty on the slack of each hard row at each place it is imposed; it must exceed the hard "
        "problem's multipliers for the penalty to be exact.",
    )
    soft_max_iter: int | None = doc(
        None,
        "The NLP solver's iteration limit for the soft solve, so that a small limit on the hard solve does not "
        "starve the fallback; None: the larger of 500 and the hard solve's.",
    )
    initial_guess: Literal["terminal", "hold"] | Callable[..., Any] = doc(
        "terminal",
        "Cold-start guess: 'terminal' (states interpolated from x0 to the minimiser of the terminal cost, "
        "controls at the safe control), 'hold' (x0 at every sample), or a callable f(x0, start_sample) -> (X, U) "
        "with X (H, nx) the states x_1..x_H and U (H, nu).",
    )

    def validate(self, who: str) -> None:
        """A positive finite penalty, a positive soft iteration limit, option names of the NLP solver as strings."""
        if not (math.isfinite(self.soft_penalty) and self.soft_penalty > 0):
            raise SolverOptionError(f"{who}: soft_penalty must be a positive number; got {self.soft_penalty!r}.")
        if self.soft_max_iter is not None and self.soft_max_iter < 1:
            raise SolverOptionError(
                f"{who}: soft_max_iter must be a positive integer or None; got {self.soft_max_iter!r}."
            )
        for key in self.solver_options or {}:
            if not isinstance(key, str):
                raise SolverOptionError(f"{who}: solver_options must map option names (strings); got {key!r}.")


def plugin_options(given: Mapping[str, Any] | None, plugin: str) -> dict[str, Any]:
    """``solver_options`` as the plugin's option names (a leading ``"<plugin>."``, as CasADi writes them, dropped)."""
    prefix = f"{plugin}."
    return {(k[len(prefix) :] if k.startswith(prefix) else k): v for k, v in (given or {}).items()}


#: The soft solve's iteration limit when ``soft_max_iter`` is None: at least this, and at least the hard one's.
SOFT_MAX_ITER = 500
