"""Typed errors of the toolbox.

Every error raised on purpose by the toolbox derives from :class:`OCPToolboxError`,
so callers can catch one base class; each message says what is wrong and how to fix it.
"""

from __future__ import annotations

__all__ = [
    "OCPToolboxError",
    "ProblemDefinitionError",
    "UnknownSolverError",
    "UnknownProblemError",
    "UnsupportedProblemError",
    "SolverOptionError",
    "InvalidInputError",
    "CheckpointError",
    "ConfigError",
    "BridgeError",
    "TrainingWarning",
    "DistributedError",
]


class OCPToolboxError(Exception):
    """Base class of every error the toolbox raises on purpose."""


class ProblemDefinitionError(OCPToolboxError, ValueError):
    """The optimal-control problem is malformed (dimensions, bounds, symbols, numbers)."""


class UnknownSolverError(OCPToolboxError, KeyError):
    """No backend is registered under the requested name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class UnknownProblemError(OCPToolboxError, KeyError):
    """No problem factory is registered under the requested name (or a ``module:function`` cannot be loaded)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class UnsupportedProblemError(OCPToolboxError, ValueError):
    """A backend cannot take this problem (it lacks a structure the backend needs).

    ``feature`` names the structure that is missing (a field of
    :class:`ocp_toolbox.model.structure.ProblemFeatures`) and ``detail`` what is in the way,
    where the refusal comes from a structural question; both are ``None`` otherwise.
    """

    def __init__(self, message: str = "", *, feature: str | None = None, detail: str | None = None) -> None:
        super().__init__(message)
        self.feature = feature
        self.detail = detail


class SolverOptionError(OCPToolboxError, ValueError):
    """An option passed to a backend is unknown or has an invalid value."""


class InvalidInputError(OCPToolboxError, ValueError):
    """A start state, control or other runtime input has the wrong shape or non-finite values."""


class CheckpointError(OCPToolboxError, ValueError):
    """A checkpoint file is truncated, corrupt, from another version or for another problem."""


class ConfigError(OCPToolboxError, ValueError):
    """A benchmark or reproduction configuration is malformed."""


class BridgeError(OCPToolboxError, ValueError):
    """A CasADi function cannot be translated to PyTorch (e.g. an unsupported operation)."""


class TrainingWarning(UserWarning):
    """A learned policy finished training far from its reference, or its loss did not go down.

    Issued through :func:`warnings.warn` (and logged) by learning backends at the end of
    training; the numbers are in the backend's training report.
    """


class DistributedError(OCPToolboxError, RuntimeError):
    """Running on Dask is not possible: the ``distributed`` extra is missing, or the cluster cannot be used."""
