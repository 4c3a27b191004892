"""The LIPM's training scenarios of the ``fbsde`` backend (``ocp-toolbox train fbsde --scenario NAME``).

Registered as the ``lipm`` provider of the ``ocp_toolbox.scenarios`` entry points. Each
scenario names the problem's keywords and the backend's options beyond its defaults; the
shipped checkpoints in ``solvers/fbsde/checkpoints`` were trained from them (its
``index.json`` records each command, e.g. ``python -m solvers.fbsde --scenario lipm-box0.075 --ship``).
"""

from __future__ import annotations

from typing import Any

from ocp_toolbox.contract.plugins import Scenario

__all__ = ["SCENARIOS"]


def _fbsde(
    problem_options: dict[str, Any], solver_options: dict[str, Any] | None = None, default: bool = True
) -> Scenario:
    return Scenario("fbsde", "lipm", problem_options, solver_options or {}, default)


#: name -> scenario. The constraint margins keep the trained policy inside ``v >= v_min`` under the paper's
#: noise; the last two are ablations (the paper's loss, a zero skip start), not default checkpoints.
SCENARIOS: dict[str, Scenario] = {
    "lipm-box0.075": _fbsde({}),
    "lipm-box0.15": _fbsde({"cop_limit": 0.15}),
    "lipm-box0.075-vmin1": _fbsde({"v_min": 1.0}, {"constraint_margin": 0.03}),
    "lipm-box0.15-vmin1": _fbsde({"cop_limit": 0.15, "v_min": 1.0}, {"constraint_margin": 0.07}),
    "lipm-unconstrained": _fbsde({"cop_limit": float("inf")}),
    "lipm-box0.075-paperloss": _fbsde({}, {"loss": "paper"}, default=False),
    "lipm-box0.075-zeroinit": _fbsde({}, {"skip_init": "zero"}, default=False),
}
