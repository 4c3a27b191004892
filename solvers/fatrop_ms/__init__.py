"""Backend ``fatrop-ms``: CasADi/fatrop multiple shooting, open loop and receding horizon.

The multiple-shooting NLP of ``ipopt-ms`` (:mod:`ocp_toolbox.model.shooting`: one NLP per layout
of the phase ends, the start state and the parameter table as NLP parameters, the soft fallback,
the pricing), solved by fatrop, the structure-exploiting interior-point method that ships in
CasADi's wheel. The NLP's blocks are stage-wise (``[u_j, x_{j+1}, s_j]`` beside the constraint
block of step ``j``), so CasADi's fatrop interface finds the stages from the sparsity; fatrop
then factors the KKT system by a Riccati recursion, linear in the horizon, where IPOPT's sparse
LDL^T with MUMPS treats it as a general sparse matrix.

The package, one job per module: :mod:`.status` (fatrop's return statuses), :mod:`.options` (the
options and their checks), :mod:`.solver` (:class:`FatropMultipleShooting`: fatrop's part; the
rest is :class:`ocp_toolbox.contract.shooting.MultipleShootingSolver`'s).
"""

from __future__ import annotations

from .options import FatropOptions
from .solver import FatropMultipleShooting
from .status import FATROP_STATUS, fatrop_status

__all__ = ["FatropMultipleShooting", "FatropOptions", "FATROP_STATUS", "fatrop_status"]
