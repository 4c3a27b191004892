"""ocp_toolbox: write an optimal-control problem once in CasADi, solve it with any backend by name.

>>> import ocp_toolbox as ot
>>> from problems import lipm
>>> ocp = lipm.walking_ocp()
>>> solver = ot.make_solver("lqr", ocp)
>>> sol = solver.solve(ocp.initial_state)
"""

import logging

from .contract.capabilities import Capabilities
from .contract.controllers import (
    ConstantController,
    Controller,
    ControlPlan,
    RecedingHorizonController,
)
from .contract.options import SolverOptions
from .contract.registry import (
    available_problems,
    available_solvers,
    declared_solvers,
    make_problem,
    make_solver,
    problem_factory,
    refused_solvers,
    register_problem,
    register_solver,
    solver_class,
)
from .contract.solution import Solution, safe_control
from .contract.solver import Solver
from .contract.status import Status
from .errors import (
    BridgeError,
    CheckpointError,
    ConfigError,
    InvalidInputError,
    OCPToolboxError,
    ProblemDefinitionError,
    SolverOptionError,
    TrainingWarning,
    UnknownProblemError,
    UnknownSolverError,
    UnsupportedProblemError,
)
from .harness.evaluation import evaluate, rollout_costs
from .harness.simulation import Trajectory, draw_noise, simulate
from .model.layout import HorizonLayout
from .model.problem import OCP
from .model.structure import AffineModel, QuadraticCost

__version__ = "0.1.0"

# Quiet unless the application configures logging: backends log builds and fallbacks under "ocp_toolbox".
logging.getLogger(__name__).addHandler(logging.NullHandler())


def __getattr__(name: str):
    # torch and matplotlib are imported only when used: importing torch eagerly puts ~170k objects
    # under the garbage collector, whose full passes then land inside timed control calls.
    if name in ("to_torch", "TorchFunction"):
        from .model import torch_bridge

        return getattr(torch_bridge, name)
    if name == "plotting":  # ``from ocp_toolbox import plotting``
        from .harness import plotting

        return plotting
    raise AttributeError(f"module 'ocp_toolbox' has no attribute {name!r}")


__all__ = [
    "OCP",
    "TrainingWarning",
    "AffineModel",
    "HorizonLayout",
    "QuadraticCost",
    "Status",
    "Solution",
    "Solver",
    "SolverOptions",
    "Controller",
    "ControlPlan",
    "Capabilities",
    "RecedingHorizonController",
    "safe_control",
    "make_solver",
    "available_solvers",
    "refused_solvers",
    "declared_solvers",
    "register_solver",
    "solver_class",
    "make_problem",
    "available_problems",
    "register_problem",
    "problem_factory",
    "to_torch",
    "simulate",
    "evaluate",
    "rollout_costs",
    "Trajectory",
    "draw_noise",
    "ConstantController",
    "TorchFunction",
    "OCPToolboxError",
    "ProblemDefinitionError",
    "UnknownSolverError",
    "UnknownProblemError",
    "UnsupportedProblemError",
    "SolverOptionError",
    "InvalidInputError",
    "CheckpointError",
    "ConfigError",
    "BridgeError",
    "__version__",
]
