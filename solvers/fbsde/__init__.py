"""Backend ``fbsde``: the deep FBSDE learner of the seed paper (Dai et al., arXiv 2107.07931).

An LSTM over the samples of one phase gives the value gradient ``Vx_k``; the control is
the box-saturated Hamiltonian minimiser ``u_k = clip(-1/2 R^{-1} G(x_k)^T Vx_k, lb, ub)``
(the OCP's running cost is ``q + u^T R u``, without a 1/2). ``V(x0)`` and the LSTM's
initial hidden state are functions of the sampled initial state. Training simulates the
forward SDE on the OCP's discrete model and the importance-sampled value process, with
state constraints as an adaptively weighted penalty on the running cost.

The default loss is ``E[J] + 0.1 E|y_N - g(x_N)|^2`` (``J`` the realised rollout cost,
differentiated through the simulated dynamics; the value term trains ``V(x0)``), which
reaches the exact one-phase optimum to a fraction of a percent where the seed paper's
literal loss (``loss="paper"``) does not; see ``benchmarks/bench_fbsde.py``.

>>> import ocp_toolbox as ot
>>> from problems import lipm
>>> fb = ot.make_solver("fbsde", lipm.walking_ocp(), pretrained=True)
>>> ctrl = fb.controller()
"""

from .checkpoint import read_checkpoint, read_meta, save_checkpoint
from .cli import SCENARIOS, train_cli
from .controller import FBSDEController, NumpyPolicy
from .model import TorchProblem, check_fbsde_problem
from .network import FBSDENetwork
from .solver import CHECKPOINT_DIR, DEFAULT_OPTIONS, FBSDESolver, find_pretrained, shipped_checkpoints

__all__ = [
    "FBSDESolver",
    "FBSDEController",
    "FBSDENetwork",
    "NumpyPolicy",
    "TorchProblem",
    "DEFAULT_OPTIONS",
    "CHECKPOINT_DIR",
    "SCENARIOS",
    "train_cli",
    "find_pretrained",
    "shipped_checkpoints",
    "check_fbsde_problem",
    "save_checkpoint",
    "read_checkpoint",
    "read_meta",
]
