"""Checkpoint files of the FBSDE backend: weights, options and the problem's fingerprint.

A checkpoint is an uncompressed ``.npz`` archive (no pickled objects) holding every
array of the network under ``param/<name>`` and a JSON header under ``meta``: format
name and version, the OCP fingerprint and description, the solver options, training
information (iterations, seed, wall time, command line) and a SHA-256 of the arrays.
Reading never raises a NumPy or zip traceback: every failure is a
:class:`~ocp_toolbox.errors.CheckpointError` saying what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ocp_toolbox.errors import CheckpointError

__all__ = ["FORMAT", "VERSION", "save_checkpoint", "read_checkpoint", "read_meta", "arrays_digest"]

FORMAT = "ocp-toolbox-fbsde"
VERSION = 1


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the names, shapes and float64 bytes of ``arrays`` (sorted by name)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name], dtype=np.float64)
        h.update(name.encode())
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and not np.isfinite(value):
        return str(value)
    return value


def save_checkpoint(path: str | os.PathLike[str], arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Path:
    """Write a checkpoint atomically (temporary file, then rename).

    Parameters
    ----------
    path : path-like
        Destination (``.npz`` is appended if missing).
    arrays : dict of str to ndarray
        The network's arrays.
    meta : dict
        JSON-serialisable header; ``format``, ``version`` and ``sha256`` are filled in.

    Returns
    -------
    Path
        The path written.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    header = dict(_jsonable(meta))
    header.update(format=FORMAT, version=VERSION, sha256=arrays_digest(arrays))
    payload = {f"param/{k}": np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()}
    payload["meta"] = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **payload)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _open(path: str | os.PathLike[str]) -> Any:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {str(path)!r}.")
    try:
        return np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise CheckpointError(
            f"{str(path)!r} is not a readable FBSDE checkpoint (truncated or corrupt file: {exc}); "
            "re-create it with FBSDESolver.save or 'ocp-toolbox train fbsde'."
        ) from exc


def _meta(data: Any, path: str | os.PathLike[str]) -> dict[str, Any]:
    try:
        raw = data["meta"]
        meta = json.loads(bytes(np.asarray(raw, dtype=np.uint8)).decode())
    except KeyError as exc:
        raise CheckpointError(f"{str(path)!r} has no FBSDE checkpoint header; it is not an FBSDE checkpoint.") from exc
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{str(path)!r}: the checkpoint header is corrupt ({exc}).") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{str(path)!r} is not an FBSDE checkpoint (format {meta.get('format')!r}).")
    if meta.get("version") != VERSION:
        raise CheckpointError(
            f"{str(path)!r} is an FBSDE checkpoint of format version {meta.get('version')!r}; this toolbox reads "
            f"version {VERSION}. Retrain with 'ocp-toolbox train fbsde'."
        )
    return meta


def read_meta(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Only the JSON header of a checkpoint (cheap; used to find shipped checkpoints)."""
    data = _open(path)
    try:
        return _meta(data, path)
    finally:
        data.close()


def read_checkpoint(path: str | os.PathLike[str]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read and verify a checkpoint.

    Returns
    -------
    arrays : dict of str to ndarray
    meta : dict

    Raises
    ------
    CheckpointError
        If the file is missing, truncated, corrupt, of another format or version, or its
        arrays do not match the recorded digest.
    """
    data = _open(path)
    try:
        meta = _meta(data, path)
        arrays: dict[str, np.ndarray] = {}
        try:
            for key in data.files:
                if key.startswith("param/"):
                    arrays[key[len("param/") :]] = np.array(data[key], dtype=np.float64)
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as exc:
            raise CheckpointError(f"{str(path)!r}: the checkpoint's weights are corrupt ({exc}).") from exc
    finally:
        data.close()
    if arrays_digest(arrays) != meta.get("sha256"):
        raise CheckpointError(f"{str(path)!r}: the checkpoint's weights do not match its checksum (corrupt file).")
    return arrays, meta
