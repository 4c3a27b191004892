"""The shipped checkpoints of the ``fbsde`` backend: the index in ``checkpoints/`` and the lookup by problem.

``checkpoints/index.json`` lists every shipped checkpoint with its scenario name, the
problem it was trained for (its call and :meth:`~ocp_toolbox.OCP.fingerprint`), whether it is
that problem's default, and the command and seed that made it (see ``checkpoints/README.md``).
:func:`record_checkpoint` adds an entry (``ocp-toolbox train fbsde --ship``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ocp_toolbox.errors import CheckpointError
from ocp_toolbox.model.problem import OCP

__all__ = ["CHECKPOINT_DIR", "shipped_checkpoints", "find_pretrained", "record_checkpoint"]

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"


def shipped_checkpoints() -> list[dict[str, Any]]:
    """Entries of the shipped-checkpoint index (``checkpoints/index.json``), each with its ``path``."""
    index = CHECKPOINT_DIR / "index.json"
    if not index.is_file():
        return []
    try:
        entries = json.loads(index.read_text())["checkpoints"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"the shipped checkpoint index {str(index)!r} is corrupt ({exc}).") from exc
    for entry in entries:
        entry["path"] = str(CHECKPOINT_DIR / entry["file"])
    return entries


def find_pretrained(ocp: OCP, which: bool | str = True) -> Path:
    """The shipped checkpoint for ``ocp``: the default-options one whose fingerprint matches.

    Parameters
    ----------
    ocp : OCP
    which : True or str
        ``True``: the default checkpoint for this problem; a string: the shipped scenario of that name.

    Raises
    ------
    CheckpointError
        If none fits, listing the shipped scenarios and how to train one.
    """
    entries = shipped_checkpoints()
    fp = ocp.fingerprint()
    listing = "; ".join(f"{e['scenario']} ({e['problem']}, fingerprint {e['fingerprint']})" for e in entries) or "none"
    if isinstance(which, str):
        match = [e for e in entries if e["scenario"] == which]
        if not match:
            raise CheckpointError(f"fbsde: no shipped checkpoint named {which!r}. Shipped scenarios: {listing}.")
        if match[0]["fingerprint"] != fp:
            raise CheckpointError(
                f"fbsde: the shipped checkpoint {which!r} is for {match[0]['problem']} (fingerprint "
                f"{match[0]['fingerprint']}), not for this problem (fingerprint {fp})."
            )
        return Path(match[0]["path"])
    match = [e for e in entries if e["fingerprint"] == fp]
    match.sort(key=lambda e: not e.get("default", False))
    if not match:
        raise CheckpointError(
            f"fbsde: no shipped checkpoint fits this problem (fingerprint {fp}: {ocp.describe()}). "
            f"Shipped scenarios: {listing}. Train one with FBSDESolver.train or 'ocp-toolbox train fbsde'."
        )
    return Path(match[0]["path"])


def record_checkpoint(entry: dict[str, Any], directory: Path = CHECKPOINT_DIR) -> None:
    """Add or replace ``entry`` (by its ``scenario``) in ``directory/index.json``, under a lock and written atomically.

    Parameters
    ----------
    entry : dict
        The index entry: ``scenario``, ``file``, ``problem``, ``fingerprint``, ``command``,
        ``seed`` and what else the training command records.
    directory : Path
        The folder of the index (default the shipped checkpoints').
    """
    index_path = directory / "index.json"
    with open(directory / ".index.lock", "w") as lock:
        try:  # concurrent --ship runs must not lose each other's entries
            import fcntl

            fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover - not POSIX
            pass
        index = {"checkpoints": []}
        if index_path.is_file():
            index = json.loads(index_path.read_text())
        index["checkpoints"] = [e for e in index["checkpoints"] if e["scenario"] != entry["scenario"]] + [entry]
        index["checkpoints"].sort(key=lambda e: e["scenario"])
        tmp = index_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, index_path)
