"""The order in which fatrop takes the multiple-shooting NLP: stage by stage, each stage's rows after its gap.

CasADi's fatrop interface detects the stages from the sparsity and needs the decisions as
``[x_0, u_0, x_1, u_1, ..., x_H]`` (``u_k``: every variable of stage ``k`` but its state) and the
constraint rows as ``[gap_0, rows_0, gap_1, rows_1, ..., rows_H]``: ``gap_k`` the
``x_{k+1} - F(x_k, u_k)`` rows, ``rows_k`` those of stage ``k``'s own variables. The NLP of
:mod:`ocp_toolbox.model.shooting` has its decisions in blocks ``[u_j, x_{j+1}, s_j]`` and its
rows in blocks ``[gap_j; rows]``: a path row of the states alone on ``x_{j+1}`` belongs to stage
``j + 1``, a mixed row on ``(x_j, u_j)`` and a terminal row on the state a step reaches to stage
``j``, and a slack to the stage of the rows that read it. :func:`stage_order` finds each stage
from the Jacobian's sparsity and orders the decisions and the rows so.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["StageError", "stage_order"]


class StageError(ValueError):
    """The NLP does not fall into fatrop's stages (a row reads the variables of two stages other than by a gap)."""


def stage_order(nlp: dict[str, Any], horizon: int, nu: int, nx: int) -> tuple[np.ndarray, np.ndarray]:
    """The permutations of ``nlp["x"]`` and of ``nlp["g"]`` into fatrop's stage order (see the module notes).

    Parameters
    ----------
    nlp : dict
        The NLP: ``x`` in ``horizon`` equal blocks ``[u_j, x_{j+1}, slacks]``, ``g`` in ``horizon``
        equal blocks whose first ``nx`` rows are the gap ``x_{j+1} - F(x_j, u_j)``.
    horizon, nu, nx : int

    Returns
    -------
    columns, rows : ndarray of int
        Indices of ``x`` and of ``g`` in fatrop's order.

    Raises
    ------
    StageError
        Where a row other than a gap reads the variables of two stages, or a slack is read by the
        rows of two stages (the row or slack named).
    """
    H = int(horizon)
    n, m = int(nlp["x"].numel()), int(nlp["g"].numel())
    if H < 1 or n % H or m % H:
        raise StageError(f"the NLP's {n} variables and {m} rows are not {H} equal blocks")
    nb, mb = n // H, m // H
    block, offset = np.divmod(np.arange(n), nb)
    # u_j is stage j's control, x_{j+1} stage j + 1's state; a slack (-1 here) takes the stage of its rows.
    var_stage = np.where(offset < nu, block, np.where(offset < nu + nx, block + 1, -1))
    jac = ca.jacobian(nlp["g"], nlp["x"]).sparsity()
    rows_of, cols_of = (np.asarray(v, dtype=int) for v in jac.get_triplet())
    cols_by_row: list[list[int]] = [[] for _ in range(m)]
    for r, c in zip(rows_of.tolist(), cols_of.tolist()):
        cols_by_row[r].append(c)
    row_stage = np.full(m, -1)
    for r in range(m):
        j, k = divmod(r, mb)
        if k < nx:
            continue  # a gap: stage j's, placed before the rows of stage j
        cols = np.asarray(cols_by_row[r], dtype=int)
        fixed = np.unique(var_stage[cols[var_stage[cols] >= 0]]) if cols.size else np.zeros(0, dtype=int)
        if fixed.size > 1:
            raise StageError(f"row {k} of step {j} reads the variables of stages {fixed.tolist()}")
        row_stage[r] = int(fixed[0]) if fixed.size else j
        for c in cols[var_stage[cols] < 0].tolist():
            slack_stage = var_stage[c]
            if slack_stage == -1 or slack_stage == -2 - row_stage[r]:
                var_stage[c] = -2 - row_stage[r]  # claimed by this stage (kept negative until every row is seen)
            else:
                raise StageError(f"slack {offset[c] - nu - nx} of step {block[c]} is read by rows of two stages")
    claimed = var_stage < -1
    var_stage[claimed] = -2 - var_stage[claimed]
    var_stage[var_stage == -1] = block[var_stage == -1]  # a slack no row reads (none is built so): its block's
    # Stage k's variables: its state, then its controls and slacks, each in the NLP's order.
    is_state = (offset >= nu) & (offset < nu + nx)
    columns = np.lexsort((np.arange(n), ~is_state, var_stage))
    gap = np.arange(m) % mb < nx
    key = np.where(gap, 2 * (np.arange(m) // mb), 2 * row_stage + 1)  # gap_k (key 2k) before rows_k (key 2k+1)
    rows = np.lexsort((np.arange(m), key))
    return columns, rows
