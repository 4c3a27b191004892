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

Default architecture ``head="affine"``: ``Vx_k = s (W h_k + c + A_k z_k + b_k)``, a
per-sample affine skip on the normalised state beside the LSTM head (``head="lstm"`` is the
paper-literal head). For a linear-quadratic problem the optimal ``Vx_k`` is affine in
``x_k`` (the Riccati gain), which an LSTM with tanh gates represents poorly.

Default start ``skip_init="auto"``: where the problem is exactly linear-quadratic (affine
dynamics and reset, quadratic costs, constant ``G``; the LIPM) the skip starts at the
Riccati feedback of the unconstrained one-phase problem (:mod:`ocp_toolbox.lq.riccati`);
elsewhere at the time-varying LQR about the open-loop plan of ``reference_solver``
(``ipopt-ms``) from the nominal start (:mod:`ocp_toolbox.lq.tvlqr`, ``skip_init="tvlqr"``),
which on a linear-quadratic problem is the same law (tested), and where a state-dependent
``G(x)`` is read at the plan's states. Training then begins at the clipped LQ policy and
the LSTM learns the corrections where the box or the state constraint binds
(``skip_init="zero"`` starts from nothing). Measured on the CoP box +-0.075 (seed 0, 600
iterations, ``python benchmarks/bench_fbsde.py``): from a zero start at the old learning
rate 1e-2 the closed-loop noisy cost was 1.52x that of ``osqp-mpc`` at horizon 60, because
the learned near-nominal feedback gains stayed weak (the one-phase map from spread starts
was within 0.1% of the optimum, but the small, noise-driven deviations are a small part of
``E[J]``); from the Riccati start it is at the MPC's cost.

Scaling, from the problem's own magnitudes (so that no problem's cost or control units
stall training): the head's output, LSTM part and skip, is multiplied per component by
``vx_scale`` (``skip_scale="start"``: the RMS value gradient of the start law over a pilot
rollout under it; for a zero start the value gradient whose control is the box's
half-width); the normalisation comes from that pilot; the loss is divided by the first
batch's mean cost (``loss_scale="auto"``; the squared value mismatch by its square). With
these, training is invariant to the cost's units (tested: costs x1000 give the same
controls to 1e-6). Before, a cart-pole (force box +-10 N, ``R = 0.01``) lost its LQR start
within 5 iterations (cost from 0.9 to 2991), because a step of 1e-2 on an unscaled skip
moved its force by several newtons; now it is at 1.013x the ``ipopt-ms`` reference after
5 iterations (the pendulum at 1.002x, the cart-pole swing-up at 1.0006x). Learning rate
``lr="auto"``: 1e-2 from a law start (refinement: on the
cart-pole 1e-1 gave the same closed loop, 0.9971 against 0.9968 of the reference) and 1e-1
from a zero start (LIPM, 600 iterations, closed loop against ``osqp-mpc``: 1.64 at 1e-2,
1.21 at 3e-2, 1.10 at 5e-2, 1.04 at 1e-1; ``python benchmarks/bench_fbsde_general.py``).

Every training ends with a report (:mod:`solvers.fbsde.report`, ``fb.training_report``,
kept in the checkpoint header): the policy's mean cost on 4096 held-out noisy rollouts, its
``V(x0)`` against that cost, the worst constraint violation, and its noiseless cost against
``reference_solver``'s open loop from 16 held-out starts (the training bar shows that ratio
as ``J/ref``). Over ``far_ratio`` (1.5), violating a path constraint by more than
``far_violation`` without noise, or with a loss that did not go down, training ends
with a :class:`~ocp_toolbox.TrainingWarning` (also logged) and the policy's controls report
``SOLVED_INACCURATE`` instead of ``SOLVED``. ``V(x0)`` is never negative where no sampled
cost term was (``value_floor``).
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
