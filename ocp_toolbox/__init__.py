"""ocp_toolbox: write an optimal-control problem once in CasADi, solve it with any backend by name.

>>> import ocp_toolbox as ot
>>> from problems import lipm
>>> ocp = lipm.walking_ocp()
>>> solver = ot.make_solver("lqr", ocp)
>>> sol = solver.solve(ocp.initial_state)
"""

import logging

from . import errors
from .contract import registry
from .contract.capabilities import Capabilities
from .contract.controllers import (
    ConstantController,
    Controller,
    ControlPlan,
    RecedingHorizonController,
)
from .contract.options import SolverOptions
from .contract.pipeline import Attempt, PipelineSolver, PricedPlan, WarmStart
from .contract.registry import *  # noqa: F403 - its functions are the toolbox's front door
from .contract.solution import Solution, safe_control
from .contract.solver import Solver
from .contract.status import Status
from .errors import *  # noqa: F403 - every typed error, under OCPToolboxError
from .harness.evaluation import evaluate, rollout_costs
from .harness.simulation import Trajectory, draw_noise, simulate
from .harness.viability import Viability, viability
from .model.layout import HorizonLayout
from .model.problem import OCP
from .model.structure import AffineModel, QuadraticCost

__version__ = "0.1.0"

# Quiet unless the application configures logging: backends log builds and fallbacks under "ocp_toolbox".
logging.getLogger(__name__).addHandler(logging.NullHandler())

#: Names of the torch bridge, imported on first use (see ``__getattr__``).
_TORCH_NAMES = ("to_torch", "TorchFunction")


def __getattr__(name: str):
    # torch and matplotlib are imported only when used: importing torch eagerly puts ~170k objects
    # under the garbage collector, whose full passes then land inside timed control calls.
    if name in _TORCH_NAMES:
        from .model import torch_bridge

        return getattr(torch_bridge, name)
    if name == "plotting":  # ``from ocp_toolbox import plotting``
        from .harness import plotting

        return plotting
    raise AttributeError(f"module 'ocp_toolbox' has no attribute {name!r}")


__all__ = [
    "OCP",
    "AffineModel",
    "HorizonLayout",
    "QuadraticCost",
    "Status",
    "Solution",
    "Solver",
    "PipelineSolver",
    "Attempt",
    "PricedPlan",
    "WarmStart",
    "SolverOptions",
    "Controller",
    "ControlPlan",
    "Capabilities",
    "RecedingHorizonController",
    "safe_control",
    *registry.__all__,
    *_TORCH_NAMES,
    "simulate",
    "evaluate",
    "rollout_costs",
    "Trajectory",
    "draw_noise",
    "viability",
    "Viability",
    "ConstantController",
    *errors.__all__,
    "__version__",
]
