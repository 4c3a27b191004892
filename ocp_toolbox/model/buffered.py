"""CasADi functions evaluated on NumPy buffers (``casadi.Function.buffer``): no conversion per call.

Calling a :class:`casadi.Function` with NumPy arrays converts each one to a ``DM`` and each result
back, about 30 us per vector of a few hundred entries; through the buffer interface the function
reads and writes the bound arrays in place. The results are bit-identical to the plain call's.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["BufferedFunction"]


class BufferedFunction:
    """A CasADi function evaluated on NumPy arrays bound to its inputs and outputs.

    Every input and output must be dense (``nnz == numel``), as ``nlpsol``'s and the flat
    functions of the backends are.

    Parameters
    ----------
    fn : casadi.Function

    Attributes
    ----------
    fn : casadi.Function
    args : list of numpy.ndarray
        One flat float64 array per input, in ``fn``'s order: write the inputs here.
    results : list of numpy.ndarray
        One flat float64 array per output, overwritten by each evaluation.

    Notes
    -----
    The buffers (and CasADi's memory slot behind them) are the instance's: one instance serves
    one thread at a time.
    """

    def __init__(self, fn: ca.Function) -> None:
        sides = (("input", fn.n_in(), fn.nnz_in, fn.numel_in), ("output", fn.n_out(), fn.nnz_out, fn.numel_out))
        for what, n, nnz, numel in sides:
            for i in range(n):
                if nnz(i) != numel(i):
                    raise ValueError(
                        f"BufferedFunction: {fn.name()!r}'s {what} {i} is sparse; the buffers hold dense vectors "
                        "(densify it with casadi.densify when building the function)"
                    )
        self.fn = fn
        self.args = [np.full(fn.nnz_in(i), float(fn.default_in(i))) for i in range(fn.n_in())]
        self.results = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._defaults = [a.copy() for a in self.args]
        self._in = {fn.name_in(i): i for i in range(fn.n_in())}
        self._out = [fn.name_out(i) for i in range(fn.n_out())]
        self._buffer, self._eval = fn.buffer()
        for i, a in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self.results):
            self._buffer.set_res(i, memoryview(r))

    @property
    def arg(self) -> np.ndarray:
        """The first input's buffer (the whole input of a one-input function)."""
        return self.args[0]

    def __call__(self) -> np.ndarray:
        """Evaluate on :attr:`args`; a copy of the first output (the buffers are reused by the next call)."""
        self._eval()
        return self.results[0].copy()

    def call(self, **inputs: Any) -> dict[str, np.ndarray]:
        """Evaluate with named inputs, as ``fn(**inputs)`` does; the unnamed ones take their defaults.

        Returns
        -------
        dict
            A copy of every output, flat, by name.

        Raises
        ------
        KeyError
            If an input name is not one of ``fn``'s.
        """
        given = [False] * len(self.args)
        for name, value in inputs.items():
            i = self._in[name]
            np.copyto(self.args[i], np.ravel(value))
            given[i] = True
        for i, g in enumerate(given):
            if not g:
                np.copyto(self.args[i], self._defaults[i])
        self._eval()
        return {name: r.copy() for name, r in zip(self._out, self.results)}

    def stats(self) -> dict[str, Any]:
        """The statistics of the last evaluation (of this instance's memory slot, not ``fn.stats()``'s)."""
        return self._buffer.stats()
