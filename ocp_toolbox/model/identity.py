"""A problem's identity that does not hang on the last bits of a float or on a printed form.

Raw float bytes are not an identity: numpy picks CPU-specific vector kernels (``np.cosh``
on AVX-512 and on AVX2 differ in the last bit), and ``str()`` of a CasADi expression
changes with CasADi's printer. So an OCP is identified by

- its numbers (tables, bounds, diffusion, ``dt``) rounded to :data:`SIGNIFICANT_DIGITS`
  significant digits, entries below :data:`RELATIVE_FLOOR` times the largest entry of their
  array counted as zero (so ``1e-17`` of round-off and ``0`` are the same);
- its expressions by their values, first and second derivatives at fixed probe points,
  rounded the same way, never by their printed form.

Rounding and formatting go through Python's own correctly rounded float formatting, never
through numpy's vectorised kernels, so the digest is the same on every CPU. Two numbers a
few ulps apart get the same digest unless they straddle a rounding boundary (a chance of
about ``1e-8`` per number); numbers ``1e-6`` apart in relative terms always differ.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable
from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "SIGNIFICANT_DIGITS",
    "RELATIVE_FLOOR",
    "canonical_numbers",
    "probe_points",
    "StableDigest",
    "problem_fingerprint",
]

#: Digits kept of every number: 8 significant digits resolve a relative change of 1e-7.
SIGNIFICANT_DIGITS = 8
#: Entries smaller than this times their array's largest entry are round-off, hashed as zero.
RELATIVE_FLOOR = 1e-11


def canonical_numbers(values: Any) -> str:
    """A CPU-independent text form of an array: shape, then each entry rounded (see the module docstring).

    Parameters
    ----------
    values : array_like
        Any real array (``inf`` and ``nan`` allowed).

    Returns
    -------
    str
    """
    arr = np.asarray(values, dtype=float)
    flat = [float(v) for v in arr.reshape(-1).tolist()]  # Python floats: no vector kernel below
    scale = max((abs(v) for v in flat if math.isfinite(v)), default=0.0)
    floor = RELATIVE_FLOOR * scale
    parts = []
    for v in flat:
        if math.isnan(v):
            parts.append("nan")
        elif math.isinf(v):
            parts.append("inf" if v > 0 else "-inf")
        elif abs(v) <= floor:
            parts.append("0")
        else:
            parts.append(format(v, f".{SIGNIFICANT_DIGITS - 1}e"))
    return f"{arr.shape}:" + ",".join(parts)


def probe_points(n: int, count: int, salt: int = 0) -> list[list[float]]:
    """``count`` fixed points in ``[-1, 1]^n``, the same on every machine.

    Coordinates are fractional parts of multiples of the golden ratio (a low-discrepancy
    sequence), computed in plain IEEE arithmetic, which every CPU rounds alike.
    """
    golden = 0.6180339887498949
    points = []
    for j in range(count):
        row = []
        for i in range(n):
            frac = ((j * 97 + i * 13 + salt * 7 + 1) * golden) % 1.0
            row.append(2.0 * frac - 1.0)
        points.append(row)
    return points


class StableDigest:
    """A SHA-256 over canonical texts of numbers and of expressions probed at fixed points."""

    def __init__(self, tag: str) -> None:
        self._hash = hashlib.sha256(tag.encode())

    def text(self, label: str, value: str) -> None:
        """Add a labelled string (a name or option that is part of the identity)."""
        self._hash.update(f"|{label}={value}".encode())

    def numbers(self, label: str, values: Any) -> None:
        """Add a labelled array through :func:`canonical_numbers`."""
        self.text(label, canonical_numbers(values))

    def expression(self, label: str, expr: ca.SX, inputs: Iterable[ca.SX], probes: int = 3) -> None:
        """Add an expression by its value, Jacobian and (for a scalar) Hessian at fixed probe points.

        Parameters
        ----------
        label : str
        expr : casadi.SX
            A column expression of ``inputs``.
        inputs : iterable of casadi.SX
            The symbol vectors it may depend on, in a fixed order.
        probes : int
            Number of probe points.
        """
        inputs = [ca.SX(v) for v in inputs]
        z = ca.vertcat(*inputs) if inputs else ca.SX(0, 1)
        outputs = [expr, ca.jacobian(expr, z)]
        if expr.numel() == 1 and z.numel():
            outputs.append(ca.hessian(expr, z)[0])
        fun = ca.Function("probe", [z], outputs)
        self.text(label, f"shape{expr.shape}")
        for point in probe_points(z.numel(), probes, salt=len(label)):
            for k, out in enumerate(fun(ca.DM(point).reshape((z.numel(), 1)))):
                self.numbers(f"{label}[{k}]", np.array(out))

    def hexdigest(self, length: int = 16) -> str:
        """The first ``length`` hex digits."""
        return self._hash.hexdigest()[:length]


def problem_fingerprint(ocp: Any) -> str:
    """The digest behind :meth:`ocp_toolbox.model.problem.OCP.fingerprint`: every number and expression of ``ocp``.

    Sizes, time structure, discretisation, ``dt``, the parameter table, bounds and diffusion (as
    numbers), then the step, costs, path constraints and reset (as probed expressions).
    """
    d = StableDigest("ocp-fingerprint-v2")
    d.text("sizes", f"{ocp.nx},{ocp.nu},{ocp.np},{ocp.nh},{ocp.nw},{ocp.N}")
    if ocp.time_invariant:  # only here, so that the identity of every phased problem is unchanged
        d.text("time structure", "time-invariant")
    d.text("discretization", ocp.discretization)
    d.numbers("dt", ocp.dt)
    for label, arr in (
        ("parameter_values", ocp.parameter_values),
        ("u_lb", ocp.u_lb),
        ("u_ub", ocp.u_ub),
        ("h_lb", ocp.h_lb),
        ("h_ub", ocp.h_ub),
        ("diffusion", ocp.diffusion),
    ):
        d.numbers(label, arr)
    x, u, p = ocp.x, ocp.u, ocp.p
    step = ocp.step(x, u, p)
    # Inputs an expression of a problem written before the model could use them did not take are
    # probed only where it uses them, so the identity of every such problem is unchanged.
    d.expression("step", step, (x, u, p) if _uses(step, p) else (x, u))
    d.expression("running_cost", ocp.running_cost_expr, (x, u, p))
    d.expression("terminal_cost", ocp.terminal_cost_expr, (x, p))
    d.expression("path_constraints", ocp.path_expr, (x, u, p) if _uses(ocp.path_expr, u) else (x, p))
    d.expression("reset", ocp.reset_expr, (x, p) if _uses(ocp.reset_expr, p) else (x,))
    if ocp.discretization == "discrete":  # the step is given: its identity is its values, named apart
        d.text("model", "discrete-time")
    for label, rows in (("path_soft", ocp.path_rows), ("terminal", ocp.terminal_rows)):
        if rows.any_soft:
            d.numbers(f"{label} l1", rows.l1)
            d.numbers(f"{label} l2", rows.l2)
    if ocp.terminal_rows.n:
        d.numbers("terminal_bounds", np.concatenate([ocp.terminal_rows.lb, ocp.terminal_rows.ub]))
        d.expression("terminal_constraints", ocp.terminal_rows.expr, (x, p))
    return d.hexdigest()


def _uses(expr: ca.SX, symbols: ca.SX) -> bool:
    return bool(symbols.size1() and ca.depends_on(expr, symbols))
