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
    # The sparsity alone (ca.jacobian_sparsity: 17 ms on the 39-state chain at H = 80, the Jacobian 1.1 s).
    rows_of, cols_of = (np.asarray(v, dtype=int) for v in ca.jacobian_sparsity(nlp["g"], nlp["x"]).get_triplet())
    gap = np.arange(m) % mb < nx  # the first nx rows of each block: x_{j+1} - F(x_j, u_j), stage j's
    entry = ~gap[rows_of]  # the Jacobian's entries of the rows other than the gaps
    r, c = rows_of[entry], cols_of[entry]
    fixed = var_stage[c] >= 0  # entries on a state or a control (their stage is known)
    lowest, highest = np.full(m, H + 1), np.full(m, -1)
    np.minimum.at(lowest, r[fixed], var_stage[c[fixed]])
    np.maximum.at(highest, r[fixed], var_stage[c[fixed]])
    two = np.flatnonzero(highest > lowest)
    if two.size:
        j, k = divmod(int(two[0]), mb)
        raise StageError(
            f"row {k} of step {j} reads the variables of stages {int(lowest[two[0]])} to {int(highest[two[0]])}"
        )
    # A row on no state or control (slacks alone, or a constant) belongs to its own block's stage.
    row_stage = np.where(highest >= 0, highest, np.arange(m) // mb)
    # Each slack takes the stage of the rows that read it, which must be one.
    slack = ~fixed
    low, high = np.full(n, H + 1), np.full(n, -1)
    np.minimum.at(low, c[slack], row_stage[r[slack]])
    np.maximum.at(high, c[slack], row_stage[r[slack]])
    split = np.flatnonzero(high > low)
    if split.size:
        v = int(split[0])
        raise StageError(f"slack {offset[v] - nu - nx} of step {block[v]} is read by rows of two stages")
    unread = (var_stage < 0) & (high < 0)
    var_stage = np.where(var_stage >= 0, var_stage, np.where(unread, block, high))  # an unread slack: its block's
    # Stage k's variables: its state, then its controls and slacks, each in the NLP's order.
    is_state = (offset >= nu) & (offset < nu + nx)
    columns = np.lexsort((np.arange(n), ~is_state, var_stage))
    key = np.where(gap, 2 * (np.arange(m) // mb), 2 * row_stage + 1)  # gap_k (key 2k) before rows_k (key 2k+1)
    rows = np.lexsort((np.arange(m), key))
    return columns, rows
