"""Backend ``fbsde``: the deep FBSDE learner of the seed paper (Dai et al., arXiv 2107.07931).

A feedback policy over one phase of the OCP: an LSTM over the phase's samples gives the
value gradient ``Vx_k``, and the control is the box-saturated Hamiltonian minimiser
``u_k = clip(-1/2 R^{-1} G(x_k)^T Vx_k, lb, ub)`` (the OCP's running cost is
``q + u^T R u``, without a 1/2). ``V(x0)`` and the LSTM's initial hidden state are functions
of the sampled initial state. Training simulates the forward SDE on the OCP's discrete model
and the importance-sampled value process (:mod:`solvers.fbsde.rollout` writes both out), with
state constraints as an adaptively weighted penalty on the running cost. What it takes, its
options, the defaults and the measurements behind them: ``docs/backends/fbsde.rst``.

Modules, one job each (the dependencies go one way: the solver makes policies and
controllers; a controller needs only its policy):

``options.py``
    :class:`FBSDEOptions`, every option typed and documented.
``solver.py``
    :class:`FBSDESolver`: options, checkpoint loading and saving, training, plans.
``training.py``
    One training run: the network's start (``skip_init``), the policy phase, the value fit.
``rollout.py`` / ``calibration.py`` / ``learner.py``
    The forward and value processes and the training starts / the network's start (normalisation,
    skip, box homotopy) / the training loop (losses, schedule, penalty) and the value fit.
``reference.py``
    The reference solver (``reference_solver``) and its plan from the nominal start.
``report.py``
    The report that ends every training: the policy against the reference, on held-out starts.
``model.py`` / ``network.py``
    The OCP in torch (and which problems the learner takes) / the network.
``policy.py``
    :class:`TrainedPolicy`: the weights as a policy, with its evaluation paths
    (``fused.py``: numpy and torch; ``export.py``: CasADi and C; ``onnx_export.py``: ONNX).
``controller.py``
    :class:`FBSDEController`: stateful feedback over a :class:`TrainedPolicy`.
``stationary.py`` / ``stationary_policy.py``
    The stationary policy of a time-invariant problem: :class:`StationaryNetwork` (an MLP, no
    phase clock), its problem and start / :class:`StationaryPolicy` and :class:`StationaryController`.
``checkpoint.py`` / ``pretrained.py``
    The checkpoint file format / the shipped checkpoints, their index and their lookup.
``cli.py``
    ``ocp-toolbox train fbsde``: the backend's training arguments and one training
    (:class:`~solvers.fbsde.cli.FBSDETraining`, reached through
    :meth:`FBSDESolver.training_command`); the lab runs the ``--seeds`` sweep, serially or on Dask.

>>> import ocp_toolbox as ot
>>> from problems import lipm
>>> fb = ot.make_solver("fbsde", lipm.walking_ocp(), pretrained=True)
>>> ctrl = fb.controller()
"""

from .checkpoint import read_checkpoint, read_meta, save_checkpoint
from .cli import SCENARIOS, train_cli
from .controller import FBSDEController
from .fused import NumpyPolicy
from .model import TorchProblem
from .network import FBSDENetwork
from .options import DEFAULT_OPTIONS, FBSDEOptions
from .policy import TrainedPolicy
from .pretrained import CHECKPOINT_DIR, find_pretrained, shipped_checkpoints
from .solver import FBSDESolver
from .stationary import StationaryNetwork
from .stationary_policy import StationaryController, StationaryPolicy

__all__ = [
    "FBSDESolver",
    "FBSDEOptions",
    "FBSDEController",
    "FBSDENetwork",
    "NumpyPolicy",
    "TrainedPolicy",
    "StationaryNetwork",
    "StationaryPolicy",
    "StationaryController",
    "TorchProblem",
    "DEFAULT_OPTIONS",
    "CHECKPOINT_DIR",
    "SCENARIOS",
    "train_cli",
    "find_pretrained",
    "shipped_checkpoints",
    "save_checkpoint",
    "read_checkpoint",
    "read_meta",
]
