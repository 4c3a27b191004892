"""Code generation for ``osqp-mpc``'s horizon functions: flat layouts, row-major blocks, C compilation.

The compiled functions of :mod:`~solvers.osqp_mpc.linearize` and :mod:`~solvers.osqp_mpc.riccati`
each take one flat input and give one flat output, bound to NumPy buffers
(:class:`~ocp_toolbox.model.buffered.BufferedFunction`); a :class:`Packer` names the blocks of
such a vector, and :class:`FlatFunction` sets the named inputs and reads the named outputs.
Without ``jit`` a horizon's steps are inlined into one SX function; with ``jit`` one step is
compiled to C (:func:`compile_function`) and mapped over the horizon by an MX function.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ocp_toolbox.model.buffered import BufferedFunction

__all__ = ["compile_function", "Packer", "FlatFunction", "rowmajor", "from_rowmajor", "columns", "horizon_function"]


def compile_function(name: str, inputs: list[ca.SX], outputs: list[ca.SX], jit: bool) -> ca.Function:
    """``ca.Function(name, inputs, outputs)``, compiled to C when ``jit`` (``RuntimeError`` without a compiler).

    The C source and the objects go to a temporary directory of their own (CasADi writes them to
    the working directory otherwise), removed with the function.
    """
    if not jit:
        return ca.Function(name, inputs, outputs)
    folder = tempfile.mkdtemp(prefix="ocp-toolbox-jit-")
    options = {
        "jit": True,
        "compiler": "shell",
        "jit_name": name,
        "jit_temp_suffix": False,
        "jit_cleanup": False,  # the folder goes as a whole, below (CasADi's own clean-up would find it gone)
        "jit_options": {"flags": ["-O1"], "verbose": False, "directory": folder + os.sep, "cleanup": False},
    }
    try:
        fn = ca.Function(name, inputs, outputs, options)
    except Exception:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    weakref.finalize(fn, shutil.rmtree, folder, True)
    return fn


class Packer:
    """Named pieces of a flat vector: ``(count, rows, cols)`` blocks stored row-major, one after the other."""

    def __init__(self) -> None:
        self.slots: dict[str, tuple[int, tuple[int, ...]]] = {}
        self._ranges: dict[str, tuple[int, int, tuple[int, ...]]] = {}  # read on every evaluation
        self.size = 0

    def add(self, name: str, *shape: int) -> None:
        """Append block ``name`` of ``shape`` (``()`` for one number)."""
        n = int(np.prod(shape)) if shape else 1
        self.slots[name] = (self.size, shape)
        self._ranges[name] = (self.size, self.size + n, shape)
        self.size += n

    def view(self, flat: np.ndarray, name: str) -> np.ndarray:
        """Block ``name`` of the flat array ``flat``, shaped (a view: writing to it writes ``flat``)."""
        start, stop, shape = self._ranges[name]
        return flat[start:stop].reshape(shape)

    def symbols(self, flat: ca.SX, name: str) -> list[ca.SX]:
        """The pieces of ``name`` as SX matrices, one per leading index: ``(rows, cols)`` blocks, columns for 2-D."""
        start, shape = self.slots[name]
        count, rows, cols = (shape + (1, 1))[:3] if len(shape) < 3 else shape
        out = []
        for k in range(count):
            v = flat[start + k * rows * cols : start + (k + 1) * rows * cols]
            out.append(ca.reshape(v, cols, rows).T if rows * cols else ca.SX(rows, cols))
        return out


def rowmajor(M: ca.SX) -> ca.SX:
    """``M``'s entries, row by row, structural zeros included (the buffers hold dense blocks)."""
    return ca.vec(ca.densify(M).T)


def from_rowmajor(v: ca.SX, rows: int, cols: int) -> ca.SX:
    """A ``(rows, cols)`` matrix from its entries row by row (the inverse of :func:`rowmajor`)."""
    return ca.reshape(v, cols, rows).T


def columns(inp: Packer, w: ca.MX, key: str) -> ca.MX:
    """Block ``key`` of the flat input ``w`` as a matrix whose column ``j`` is the ``j``-th row of the block."""
    start, shape = inp.slots[key]
    count, width = shape[0], int(np.prod(shape[1:])) if len(shape) > 1 else 1
    return ca.reshape(w[start : start + count * width], width, count)


@dataclass
class FlatFunction:
    """A function of one flat input and one flat output, evaluated on buffers, with the layouts of both.

    Attributes
    ----------
    fn : BufferedFunction
    inputs, outputs : Packer
        The named blocks of its input and of its output.
    """

    fn: BufferedFunction
    inputs: Packer
    outputs: Packer

    def __call__(self, **values: np.ndarray | float) -> np.ndarray:
        """Evaluate with the input blocks ``values`` by name (the others as last set); a copy of the output."""
        arg, inp = self.fn.arg, self.inputs
        for name, value in values.items():
            inp.view(arg, name)[:] = value
        return self.fn()


def horizon_function(
    name: str,
    inp: Packer,
    H: int,
    stage: ca.Function,
    stage_in: tuple[str, ...],
    node: ca.Function,
    node_in: tuple[str, ...],
    jit: bool,
) -> ca.Function:
    """One function of the flat input: ``stage`` on each of the ``H`` steps, ``node`` on each of the ``H + 1`` nodes.

    The output is field by field (each of ``stage``'s outputs over the steps, then each of ``node``'s
    over the nodes), each block row-major per step, as :class:`Packer` reads it. Without ``jit`` the
    steps are inlined into one SX function (the fastest to evaluate in CasADi's virtual machine);
    with ``jit`` only ``stage`` and ``node`` are compiled to C (seconds, whatever ``H``) and mapped
    over the horizon by an MX function around them.
    """
    if not jit:
        w = ca.SX.sym("w", inp.size)
        pieces = {key: inp.symbols(w, key) for key in set(stage_in) | set(node_in)}
        st = [stage(*[pieces[key][j] for key in stage_in]) for j in range(H)]
        final = pieces["p_final"][0]
        nd = [node(*[final if key == "p_final" else pieces[key][j] for key in node_in]) for j in range(H + 1)]
        out = [ca.vertcat(*[rowmajor(s[k]) for s in st]) for k in range(stage.n_out())]
        out += [ca.vertcat(*[rowmajor(n[k]) for n in nd]) for k in range(node.n_out())]
        return ca.Function(name, [w], [ca.vertcat(*out)])

    def rowmajor_outputs(fn: ca.Function, tag: str) -> ca.Function:
        args = fn.sx_in()
        return compile_function(f"{name}_{tag}", args, [rowmajor(o) for o in fn.call(args)], True)

    stage_c, node_c = rowmajor_outputs(stage, "stage"), rowmajor_outputs(node, "node")
    w = ca.MX.sym("w", inp.size)

    def block(key: str) -> ca.MX:
        return columns(inp, w, key)

    st = stage_c.map(H)(*[block(key)[:, :H] if key == "X" else block(key) for key in stage_in])
    nd_args = [ca.repmat(block(key), 1, H + 1) if key == "p_final" else block(key) for key in node_in]
    nd = node_c.map(H + 1)(*nd_args)
    st = st if isinstance(st, (list, tuple)) else [st]
    nd = nd if isinstance(nd, (list, tuple)) else [nd]
    return ca.Function(name, [w], [ca.vertcat(*[ca.vec(o) for o in (*st, *nd)])])
