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

Default architecture ``head="affine"``: ``Vx_k = W h_k + c + s (A_k z_k + b_k)``, a
per-sample affine skip on the normalised state beside the LSTM head (``A_k``, ``b_k``
start at zero; ``head="lstm"`` is the paper-literal head). For a linear-quadratic problem
the optimal ``Vx_k`` is affine in ``x_k`` (the Riccati gain), which an LSTM with tanh gates
represents poorly: on the unconstrained LIPM the LSTM-only policy's expected noisy cost
exceeded the Riccati value by about 0.05 per phase (noise cost 0.21 against 0.164, weak
feedback), which is also the size of the closed-loop gap against MPC. With the skip at the
scale of the terminal-cost gradient (``skip_scale="auto"``) the learned policy's expected
cost is within 0.3-1.4% of the Riccati value at every tested start. With the CoP box
that scaling destabilises training (box 0.075: mean one-phase cost 6.7x the optimum), so
the default scale is 1 (``skip_scale=1``) and ``"auto"`` is used for the unconstrained
scenario (and the box-0.15 ``v_min`` one, where it holds the constraint). Half of every
batch (``near_fraction=0.5``) starts near the nominal state (offsets scaled by 0.2), which
brought the box-0.075 one-phase cost from 1.049x to 1.001x the optimum.

After the policy phase a value fit (``value_fit_iterations``) freezes the policy and
regresses ``V(x0)`` on ``J - sum_k Vx_k^T s Sigma dW_k`` (minimising ``E|y_N - g(x_N)|^2``
over ``V`` alone, i.e. ``V(x0) = E[J | x0]``), with the output re-scaled to the targets and
the last layer finished by least squares: on the unconstrained problem this took the
largest ``V(x0)`` error against the Riccati value (noise term included) from 54% to about 2%.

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
