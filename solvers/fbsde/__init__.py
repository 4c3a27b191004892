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
per-sample affine skip on the normalised state beside the LSTM head (``head="lstm"`` is the
paper-literal head). For a linear-quadratic problem the optimal ``Vx_k`` is affine in
``x_k`` (the Riccati gain), which an LSTM with tanh gates represents poorly.

Default start ``skip_init="auto"``: where the problem is exactly linear-quadratic (affine
dynamics and reset, quadratic costs, constant ``G``; the LIPM) the skip starts at the
Riccati feedback of the unconstrained one-phase problem (:mod:`ocp_toolbox.riccati`), so
training begins at the clipped LQ policy and the LSTM learns the corrections where the box
or the state constraint binds; elsewhere (the pendulum) it starts at zero
(``skip_init="zero"`` forces that). Measured on the CoP box +-0.075 (seed 0, 600
iterations, ``python benchmarks/bench_fbsde.py``): from a zero start the closed-loop noisy
cost was 1.52x that of ``osqp-mpc`` at horizon 60, because the learned near-nominal
feedback gains stayed weak (the one-phase map from spread starts was within 0.1% of the
optimum, but the small, noise-driven deviations are a small part of ``E[J]``); from the
Riccati start it is at the MPC's cost. Larger skip scales (``skip_scale``) also
strengthened the gains (ratio 1.13 at scale 30) but made training unstable where the box
saturates (one-phase cost 1.54x the optimum at scale 30 with ``near_fraction=0.8``).
Half of every batch (``near_fraction=0.5``) starts near the nominal state (offsets scaled by 0.2).

After the policy phase a value fit (``value_fit_iterations``) freezes the policy and
regresses ``V(x0)`` on ``J - sum_k Vx_k^T s Sigma dW_k`` (minimising ``E|y_N - g(x_N)|^2``
over ``V`` alone, i.e. ``V(x0) = E[J | x0]``), with the output re-scaled to the targets and
the last layer and the value network's quadratic skip (``z0^T Q z0 + q^T z0``) finished by
least squares. On the unconstrained problem the largest ``V(x0)`` error against the Riccati
value (noise term included, 32 starts) was 2.8% with the two tanh layers alone (4x the
samples did not help: the fit, not the noise, limited it) and 1.1% with the quadratic skip.

Controller paths (``fb.controller(backend=...)``): for one state, the policy step written
as a CasADi ``Function`` (``fb.policy_function()``, usable inside other CasADi graphs and
for code generation) compiled to C once and called through ``ctypes``
(:mod:`solvers.fbsde.export`), or a fused numpy evaluation where no C compiler is found;
for batches, a fused torch evaluation (float64, or float32 with ``batch_dtype``). Every path
gives the numbers of the network as trained to float64 rounding (float32: about 1e-6).

Files, one job each (the dependencies go one way: the solver makes policies and
controllers; a controller needs only its policy):

``options.py``
    :class:`FBSDEOptions`, every option typed and documented.
``solver.py``
    :class:`FBSDESolver`: options, checkpoint loading and saving, training, plans.
``training.py``
    One training run (network start, policy phase, value fit); ``learner.py`` the
    algorithms it runs (rollouts, losses, calibration, the value fit); ``model.py`` the OCP
    in torch; ``network.py`` the network.
``policy.py``
    :class:`TrainedPolicy`: the weights as a policy, with its evaluation paths
    (``fused.py``: numpy and torch; ``export.py``: CasADi and C).
``controller.py``
    :class:`FBSDEController`: stateful feedback over a :class:`TrainedPolicy`.
``checkpoint.py`` / ``pretrained.py``
    The checkpoint file format / the shipped checkpoints and their lookup.
``cli.py``
    ``ocp-toolbox train fbsde`` (``python -m solvers.fbsde``).

>>> import ocp_toolbox as ot
>>> from problems import lipm
>>> fb = ot.make_solver("fbsde", lipm.walking_ocp(), pretrained=True)
>>> ctrl = fb.controller()
"""

from .checkpoint import read_checkpoint, read_meta, save_checkpoint
from .cli import SCENARIOS, train_cli
from .controller import FBSDEController
from .fused import NumpyPolicy
from .model import TorchProblem, check_fbsde_problem
from .network import FBSDENetwork
from .options import DEFAULT_OPTIONS, FBSDEOptions
from .policy import TrainedPolicy
from .pretrained import CHECKPOINT_DIR, find_pretrained, shipped_checkpoints
from .solver import FBSDESolver

__all__ = [
    "FBSDESolver",
    "FBSDEOptions",
    "FBSDEController",
    "FBSDENetwork",
    "NumpyPolicy",
    "TrainedPolicy",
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
