"""A checkpoint read for a problem: checked against it, its options and weights handed to the solver.

:func:`load_for` is what :class:`~solvers.fbsde.solver.FBSDESolver` runs for ``checkpoint=``
or ``pretrained=``: it reads the file (:mod:`solvers.fbsde.checkpoint`), refuses one made for
another problem, for another kind of network, or whose architecture the user's keywords
contradict, and returns the stored options (from any format version) with the weights.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocp_toolbox.errors import CheckpointError, SolverOptionError
from ocp_toolbox.model.problem import OCP

from .checkpoint import read_checkpoint
from .options import ARCHITECTURE, FBSDEOptions
from .stationary import NETWORK_KIND

__all__ = ["LoadedCheckpoint", "load_for"]


@dataclass
class LoadedCheckpoint:
    """What a checkpoint gives a solver.

    Attributes
    ----------
    options : FBSDEOptions
        The stored options (before the user's keywords, which override all but the architecture).
    arrays : dict of str to ndarray
        The network's weights and buffers.
    training_info : dict
        The stored training information.
    path : str
    notes : list of str
        One line per stored option this version dropped.
    """

    options: FBSDEOptions
    arrays: dict[str, np.ndarray]
    training_info: dict[str, Any]
    path: str
    notes: list[str]


def load_for(ocp: OCP, checkpoint: Any, given: Mapping[str, Any], who: str, logger: logging.Logger) -> LoadedCheckpoint:
    """Read ``checkpoint`` for ``ocp`` with the user's keywords ``given``.

    Raises
    ------
    CheckpointError
        For a checkpoint made for another problem or holding another kind of network.
    SolverOptionError
        Where ``given`` contradicts the checkpoint's architecture.
    """
    arrays, meta = read_checkpoint(checkpoint)
    if meta.get("fingerprint") != ocp.fingerprint():
        raise CheckpointError(
            f"fbsde: checkpoint {str(checkpoint)!r} was trained for another problem "
            f"({meta.get('problem', '?')}, fingerprint {meta.get('fingerprint')}); this problem is "
            f"{ocp.describe()} (fingerprint {ocp.fingerprint()})."
        )
    base, notes = FBSDEOptions.from_checkpoint(meta.get("options", {}), who)
    for note in notes:
        logger.warning("%s (%s)", note, checkpoint)
    fixed = base.as_dict()
    for key in ARCHITECTURE:
        if key in given and given[key] != fixed[key]:
            raise SolverOptionError(
                f"fbsde: option {key}={given[key]!r} contradicts the checkpoint's {fixed[key]!r}; "
                "the architecture comes from the checkpoint."
            )
    kind = meta.get("network", "lstm")  # checkpoints from before the stationary network are LSTM ones
    wanted = NETWORK_KIND if ocp.time_invariant and base.network.time_invariant_policy == "stationary" else "lstm"
    if kind != wanted:
        raise CheckpointError(
            f"fbsde: checkpoint {str(checkpoint)!r} holds a {kind} network; this problem needs a {wanted} one "
            f"({'time-invariant' if ocp.time_invariant else 'phased'})."
        )
    return LoadedCheckpoint(base, arrays, dict(meta.get("training", {})), str(checkpoint), notes)
