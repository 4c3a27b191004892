"""A trained FBSDE network as a feedback policy: the weights, the control map, the box, and each evaluation path.

:class:`TrainedPolicy` is all a controller needs: it knows nothing of training, checkpoints
or the solver. The solver makes one per set of weights (:attr:`FBSDESolver.policy`) and its
controllers from it; the paths it hands out are

- :meth:`TrainedPolicy.numpy`: a fresh fused numpy evaluator (:class:`~solvers.fbsde.fused.NumpyPolicy`);
- :meth:`TrainedPolicy.compiled`: the step compiled to C (:mod:`solvers.fbsde.export`), or ``None``;
- :meth:`TrainedPolicy.torch`: the network as trained and the torch view of the problem, for batches;
- :meth:`TrainedPolicy.casadi_function`: the step as a CasADi ``Function``.

The fused numpy weights, the compiled library and the torch copies are built once per policy
(the weights they were made from; the solver makes a new policy when its weights change);
each call hands out a copy with buffers of its own.
"""

from __future__ import annotations

import copy
import math
import subprocess
from typing import Any

import numpy as np
import torch

from ocp_toolbox.contract.status import Status
from ocp_toolbox.errors import SolverOptionError
from ocp_toolbox.model.problem import OCP

from .fused import NumpyPolicy
from .model import TorchProblem, constant_control_matrix, control_map
from .network import FBSDENetwork

__all__ = ["TrainedPolicy"]


class TrainedPolicy:
    """The feedback policy of a trained network on its problem, with its evaluation paths.

    Parameters
    ----------
    network : FBSDENetwork
        The weights (float64, on the CPU); read, never changed.
    ocp : OCP
        The problem the network was trained for (phase length, control map, box).
    evaluation : {"auto", "bridge"}
        How the torch path evaluates the problem's pieces (see :class:`~solvers.fbsde.model.TorchProblem`).
    control : tuple, optional
        ``(M_fun, constant)`` of :func:`~solvers.fbsde.model.control_map` where already computed.
    status : Status
        What a finite control reports: ``SOLVED``, or ``SOLVED_INACCURATE`` for a policy its
        training report found poor.
    value_floor : float
        Lower bound of ``V(x0)`` (0 where every sampled cost term was non-negative).

    Attributes
    ----------
    M : ndarray, shape (nu, nx), or None
        The constant ``-1/2 R^{-1} G^T``; ``None`` where it depends on the state (then ``M_fun``).
    """

    def __init__(
        self,
        network: FBSDENetwork,
        ocp: OCP,
        evaluation: str = "auto",
        control: Any = None,
        status: Status = Status.SOLVED,
        value_floor: float = -math.inf,
    ) -> None:
        self.network = network
        self.status = status
        self.value_floor = float(value_floor)
        self.ocp = ocp
        self.N = ocp.N
        self.evaluation = evaluation
        self.M_fun, self.M_constant = control if control is not None else control_map(ocp)
        self.M = constant_control_matrix(ocp, self.M_fun, self.M_constant)
        self.u_lb = np.asarray(ocp.u_lb, dtype=float)
        self.u_ub = np.asarray(ocp.u_ub, dtype=float)
        self._torch: dict[str, tuple[FBSDENetwork, TorchProblem]] = {}
        self._compiled: tuple[Any, str | None] | None = None
        self._numpy: NumpyPolicy | None = None

    def numpy(self) -> NumpyPolicy:
        """A fresh fused numpy evaluator of the weights (its own buffers; the fused weights are shared).

        Fusing costs far more than a step and every open-loop solve makes a controller, so the
        fused evaluator is built once and handed out as copies (``NumpyPolicy.__deepcopy__``).
        """
        if self._numpy is None:
            self._numpy = NumpyPolicy(
                self.network.arrays(),
                self.N,
                self.M,
                None if self.M_constant else self.M_fun,
                self.u_lb,
                self.u_ub,
            )
        return copy.deepcopy(self._numpy)

    def compiled(self, required: bool = False) -> Any:
        """A fresh copy of the policy compiled to C (the library is built once), or ``None``.

        ``None`` where no C compiler is found, the build fails or the control map depends on
        the state, unless ``required``, in which case that raises
        :class:`~ocp_toolbox.errors.SolverOptionError` saying why.
        """
        from .export import compiled_policy

        if self._compiled is None:
            try:
                built = compiled_policy(self.numpy())
                self._compiled = (built, None if built is not None else "no C compiler found (set $CC)")
            except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
                self._compiled = (None, str(exc))
        built, why = self._compiled
        if built is None:
            if required:
                raise SolverOptionError(
                    f"fbsde: the compiled controller path is unavailable ({why}); use backend='numpy'."
                )
            return None
        return built.clone()

    def torch(self, device: Any = "cpu") -> tuple[FBSDENetwork, TorchProblem]:
        """The network and the torch view of the problem on ``device`` (float64, built once per device)."""
        key = str(device)
        if key not in self._torch:
            net = copy.deepcopy(self.network).to(device=torch.device(device), dtype=torch.float64).eval()
            prob = TorchProblem(self.ocp, torch.float64, device, self.evaluation)
            self._torch[key] = (net, prob)
        return self._torch[key]

    def casadi_function(self, name: str = "fbsde_policy") -> Any:
        """The step as a CasADi ``Function`` ``(x, s, k, restart) -> (u, s_next)`` (see :mod:`solvers.fbsde.export`)."""
        from .export import policy_function

        return policy_function(self.numpy(), name)

    def value(self, x0: Any) -> Any:
        """The learned ``V(x0)`` (expected one-phase cost under the training noise), ``float`` or ``(B,)``."""
        x = self.ocp.check_state(x0, batch=True)
        with torch.no_grad():
            v = self.network.value(torch.as_tensor(np.atleast_2d(x), dtype=torch.float64)).numpy()
        v = np.maximum(v, self.value_floor)
        return float(v[0]) if x.ndim == 1 else v
