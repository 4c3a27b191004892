"""One step of a trained FBSDE policy as an ONNX model, for deployment outside Python.

:func:`export_onnx` writes the arithmetic of the controller's fused evaluator
(:class:`~solvers.fbsde.fused.NumpyPolicy`, the weights every controller path runs) as an
ONNX graph in float64, built with :mod:`onnx.helper` (no torch exporter involved)::

    u, s_next, safe_fallback = step(x, s, k, restart)

========================  ===============  ============================================================
name                      type, shape      meaning
========================  ===============  ============================================================
``x``                     double (B, nx)   the measured states
``s``                     double (B, 2H)   the recurrent (LSTM) state ``[h, c]`` the previous call returned
``k``                     int64 ()         the global sample index (the graph takes ``k mod N``)
``restart``               bool ()          re-initialise the recurrent state from ``x`` (``H0(x)``)
``u``                     double (B, nu)   the control the controller applies
``s_next``                double (B, 2H)   the recurrent state for the next call
``safe_fallback``         bool (B,)        rows whose control was not finite and were given the safe control
========================  ===============  ============================================================

The graph re-initialises the recurrent state itself at every phase start (``k mod N == 0``),
as :class:`~solvers.fbsde.controller.FBSDEController` does; ``restart`` is needed only for a
first call in the middle of a phase (the controller's first call after ``reset()``). The
control is everything the controller applies: ``-1/2 R^{-1} G(x)^T Vx`` (the state-dependent
control matrix ``G(x)`` written out as ONNX operations where it is not constant), clipped to
the control box, and for a row whose control is not finite the safe control (zero projected
onto the box), flagged in ``safe_fallback`` (the controller's ``Status.SAFE_FALLBACK``).

The deployment loop::

    import numpy as np
    import onnxruntime as ort

    sess = ort.InferenceSession("policy.onnx", providers=["CPUExecutionProvider"])
    hidden = int(sess.get_modelmeta().custom_metadata_map["hidden"])
    s = np.zeros((1, 2 * hidden))
    for k in range(n_samples):
        x = measure()  # (1, nx) float64
        u, s, fallback = sess.run(None, {"x": x, "s": s, "k": np.array(k, dtype=np.int64),
                                         "restart": np.array(k == 0)})
        apply(u[0])

The model's metadata (``sess.get_modelmeta().custom_metadata_map``) records ``N``, ``nx``,
``nu``, ``hidden``, the state and control names, the problem's description and fingerprint.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.contract.solution import safe_control
from ocp_toolbox.errors import OCPToolboxError, SolverOptionError, UnsupportedProblemError

__all__ = ["export_onnx", "onnx_model", "OnnxUnavailableError", "OPSET", "IR_VERSION", "SUPPORTED_OPERATIONS"]

#: ONNX operator set of the exported graph (onnxruntime >= 1.12 runs it).
OPSET = 17
#: ONNX IR version written into the model (the one that goes with :data:`OPSET`).
IR_VERSION = 8

_INSTALL = 'pip install -e ".[onnx]"'


class OnnxUnavailableError(OCPToolboxError, ImportError):
    """The ``onnx`` package is not installed (``pip install -e ".[onnx]"``)."""


def _onnx() -> Any:
    try:
        import onnx
    except ImportError as exc:
        raise OnnxUnavailableError(
            f"fbsde: exporting a policy to ONNX needs the 'onnx' package, which is not installed; {_INSTALL} "
            "(it also installs onnxruntime, to run the exported model)."
        ) from exc
    return onnx


class _Graph:
    """A small builder over :mod:`onnx.helper`: unique names, initializers, nodes."""

    def __init__(self, onnx: Any) -> None:
        self.onnx = onnx
        self.helper = onnx.helper
        self.nodes: list[Any] = []
        self.initializers: list[Any] = []
        self._count = 0

    def name(self, stem: str) -> str:
        self._count += 1
        return f"{stem}_{self._count}"

    def const(self, value: Any, stem: str = "c", dtype: Any = np.float64) -> str:
        """An initializer holding ``value`` (float64 unless ``dtype`` says otherwise)."""
        arr = np.array(value, dtype=dtype, order="C")  # (np.ascontiguousarray would make a scalar (1,))
        name = self.name(stem)
        self.initializers.append(self.onnx.numpy_helper.from_array(arr, name))
        return name

    def op(self, op_type: str, *inputs: str, stem: str | None = None, **attrs: Any) -> str:
        """Append one node with one output; returns the output's name."""
        out = self.name(stem or op_type.lower())
        self.nodes.append(self.helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def cols(self, t: str, start: int, stop: int, stem: str) -> str:
        """``t[:, start:stop]``."""
        starts, ends, axes = (self.const([v], dtype=np.int64) for v in (start, stop, 1))
        return self.op("Slice", t, starts, ends, axes, stem=stem)

    def col(self, t: str, j: int) -> str:
        """``t[:, j]`` as a ``(B,)`` tensor."""
        return self.op("Gather", t, self.const(j, dtype=np.int64), axis=1, stem="col")

    def per_sample(self, stack: np.ndarray, kk: str, stem: str) -> str:
        """``stack[kk]``: a constant where every sample has the same array, else a gather by ``kk``."""
        if np.array_equal(stack, np.broadcast_to(stack[:1], stack.shape)):
            return self.const(stack[0], stem)
        return self.op("Gather", self.const(stack, stem), kk, axis=0, stem=stem)


# CasADi opcode -> how to write it in ONNX (only operations onnxruntime's CPU provider runs in float64).
_UNARY = {
    ca.OP_NEG: "Neg",
    ca.OP_EXP: "Exp",
    ca.OP_LOG: "Log",
    ca.OP_SQRT: "Sqrt",
    ca.OP_INV: "Reciprocal",
    ca.OP_SIN: "Sin",
    ca.OP_COS: "Cos",
    ca.OP_TANH: "Tanh",
    ca.OP_FABS: "Abs",
    ca.OP_SIGN: "Sign",
    ca.OP_FLOOR: "Floor",
    ca.OP_CEIL: "Ceil",
}
_BINARY = {
    ca.OP_ADD: "Add",
    ca.OP_SUB: "Sub",
    ca.OP_MUL: "Mul",
    ca.OP_DIV: "Div",
    ca.OP_POW: "Pow",
    ca.OP_CONSTPOW: "Pow",
    ca.OP_FMIN: "Min",
    ca.OP_FMAX: "Max",
}
_COMPARE = {ca.OP_LT: ("Less", False), ca.OP_LE: ("LessOrEqual", False), ca.OP_EQ: ("Equal", False),
            ca.OP_NE: ("Equal", True)}  # fmt: skip
_OP_NAMES = {getattr(ca, n): n[3:].lower() for n in dir(ca) if n.startswith("OP_")}
#: The CasADi operations a state-dependent control matrix may use in an exported policy.
SUPPORTED_OPERATIONS: tuple[str, ...] = tuple(
    sorted({_OP_NAMES[o] for o in (*_UNARY, *_BINARY, *_COMPARE)} | {"assign", "sq", "twice", "tan"})
)


def _casadi_matrix(g: _Graph, fun: ca.Function, x: str) -> str:
    """``fun(x)`` for an SX function ``(nx,) -> (r, c)``, batched over the rows of ``x``: a ``(B, r, c)`` tensor.

    The function's instruction list is written out one ONNX node per operation, each work
    variable a ``(B,)`` tensor (the way :mod:`ocp_toolbox.model.torch_bridge` writes it in torch).
    """
    if not fun.is_a("SXFunction"):
        fun = fun.expand()
    work: dict[int, str] = {}
    outputs: dict[int, str] = {}
    for i in range(fun.n_instructions()):
        op = fun.instruction_id(i)
        ins = fun.instruction_input(i)
        outs = fun.instruction_output(i)
        if op == ca.OP_INPUT:
            work[outs[0]] = g.col(x, int(ins[1]))
        elif op == ca.OP_OUTPUT:
            outputs[int(outs[1])] = work[ins[0]]
        elif op == ca.OP_CONST:
            work[outs[0]] = g.const(fun.instruction_constant(i))
        elif op == ca.OP_ASSIGN:
            work[outs[0]] = work[ins[0]]
        elif op == ca.OP_SQ:
            work[outs[0]] = g.op("Mul", work[ins[0]], work[ins[0]])
        elif op == ca.OP_TWICE:
            work[outs[0]] = g.op("Add", work[ins[0]], work[ins[0]])
        elif op == ca.OP_TAN:
            a = work[ins[0]]
            work[outs[0]] = g.op("Div", g.op("Sin", a), g.op("Cos", a))
        elif op in _UNARY:
            work[outs[0]] = g.op(_UNARY[op], work[ins[0]])
        elif op in _BINARY:
            work[outs[0]] = g.op(_BINARY[op], work[ins[0]], work[ins[1]])
        elif op in _COMPARE:
            onnx_op, negate = _COMPARE[op]
            flag = g.op(onnx_op, work[ins[0]], work[ins[1]])
            if negate:
                flag = g.op("Not", flag)
            work[outs[0]] = g.op("Cast", flag, to=g.onnx.TensorProto.DOUBLE)
        else:
            raise UnsupportedProblemError(
                f"fbsde: the control matrix -1/2 R^-1 G(x)^T of this problem uses the CasADi operation "
                f"{_OP_NAMES.get(op, f'opcode {op}')!r}, which the ONNX export cannot write in float64 "
                f"(it writes {', '.join(SUPPORTED_OPERATIONS)}); use fb.policy_function() (CasADi) for this problem "
                "instead."
            )
    sp = fun.sparsity_out(0)
    rows, cols = sp.get_triplet()
    r, c = sp.size1(), sp.size2()
    dense: list[str | None] = [None] * (r * c)
    for nz, (i, j) in enumerate(zip(rows, cols)):
        dense[i * c + j] = outputs.get(nz)
    batch = g.op("Shape", x, start=0, end=1, stem="batch")  # [B]
    zero = g.op("ConstantOfShape", batch, value=g.onnx.numpy_helper.from_array(np.zeros(1)), stem="zero")  # (B,)
    axis1 = g.const([1], dtype=np.int64)
    entries = [g.op("Unsqueeze", name if name is not None else zero, axis1) for name in dense]
    flat = g.op("Concat", *entries, axis=1, stem="M_flat")  # (B, r c), row-major
    shape = g.op("Concat", batch, g.const([r, c], dtype=np.int64), axis=0)
    return g.op("Reshape", flat, shape, stem="M")


def _xh_product(g: _Graph, h: str, stack: np.ndarray, kk: str, nx: int, stem: str) -> str:
    """``[x, 1, h] @ stack[k]`` at the sample ``kk``: the fused layout of a gate or head matrix (rows x, 1, h)."""
    return g.op(
        "Add",
        g.op(
            "Add",
            g.op("MatMul", "x", g.per_sample(stack[:, :nx], kk, f"{stem}_x")),
            g.per_sample(stack[:, nx], kk, f"{stem}_1"),
        ),
        g.op("MatMul", h, g.per_sample(stack[:, nx + 1 :], kk, f"{stem}_h")),
        stem=f"{stem}s" if stem == "gate" else stem,
    )


def onnx_model(
    policy: Any, safe: np.ndarray, metadata: dict[str, str] | None = None, name: str = "fbsde_policy"
) -> Any:
    """The ONNX model of one step of ``policy`` (see the module docstring for its inputs and outputs).

    Parameters
    ----------
    policy : NumpyPolicy
        The fused evaluator whose weights, control map and box the model writes out.
    safe : ndarray, shape (nu,)
        The control given to a row whose control is not finite.
    metadata : dict of str to str, optional
        Stored in the model's ``metadata_props``.
    name : str
        Name of the graph.

    Returns
    -------
    onnx.ModelProto
        Checked with :func:`onnx.checker.check_model`.
    """
    onnx = _onnx()
    helper, T = onnx.helper, onnx.TensorProto
    g = _Graph(onnx)
    nx, H, N, nu = policy.nx, policy.H, policy.N, policy.nu
    gate = np.stack(policy.W)  # (N, nx + 1 + H, 4H): rows x, 1, h; gates f, i, o, g
    head = np.stack(policy.Wout)  # (N, nx + 1 + H, nout)

    # Phase sample and restart: at k mod N == 0, or when asked.
    kk = g.op("Mod", "k", g.const(N, dtype=np.int64), stem="kk")
    start = g.op("Or", "restart", g.op("Equal", kk, g.const(0, dtype=np.int64)), stem="phase_start")
    a0 = g.op("Add", g.op("MatMul", "x", g.const(policy.init_W, "init_W")), g.const(policy.init_b, "init_b"))
    h = g.op("Where", start, g.op("Tanh", g.cols(a0, 0, H, "a_h")), g.cols("s", 0, H, "s_h"), stem="h")
    c = g.op("Where", start, g.cols(a0, H, 2 * H, "a_c"), g.cols("s", H, 2 * H, "s_c"), stem="c")

    # The LSTM cell at sample kk: one product per input block, gates f, i, o (sigmoid) and g (tanh).
    pre = _xh_product(g, h, gate, kk, nx, "gate")
    sig = g.op("Sigmoid", g.cols(pre, 0, 3 * H, "pre_sig"))
    f, i, o = (g.cols(sig, j * H, (j + 1) * H, n) for j, n in enumerate(("f", "i", "o")))
    cell = g.op("Tanh", g.cols(pre, 3 * H, 4 * H, "pre_g"))
    c_next = g.op("Add", g.op("Mul", f, c), g.op("Mul", i, cell), stem="c_next")
    h_next = g.op("Mul", o, g.op("Tanh", c_next), stem="h_next")
    nodes_s = helper.make_node("Concat", [h_next, c_next], ["s_next"], axis=1)

    # The head: the value gradient's head, the affine skip and (for a constant G) -1/2 R^-1 G^T, folded.
    out = _xh_product(g, h_next, head, kk, nx, "head")
    if policy.M_fun is not None:  # u = M(x) Vx, with M written out from its CasADi expression
        M = _casadi_matrix(g, policy.M_fun, "x")
        axis = g.const([2], dtype=np.int64)
        out = g.op("Squeeze", g.op("MatMul", M, g.op("Unsqueeze", out, axis)), axis, stem="u_free")
    u = out
    if policy.bounded:
        u = g.op("Min", g.op("Max", out, g.const(policy.lb, "u_lb")), g.const(policy.ub, "u_ub"), stem="u_clipped")
    # The controller's guard: a row with a control that is not finite gets the safe control.
    bad = g.op("Or", g.op("IsNaN", out), g.op("IsInf", u))
    bad_row = g.op("Cast", g.op("ReduceMax", g.op("Cast", bad, to=T.INT32), axes=[1], keepdims=0), to=T.BOOL)
    nodes_fb = helper.make_node("Identity", [bad_row], ["safe_fallback"])
    u_final = helper.make_node(
        "Where", [g.op("Unsqueeze", bad_row, g.const([1], dtype=np.int64)), g.const(safe, "u_safe"), u], ["u"]
    )

    inputs = [
        helper.make_tensor_value_info("x", T.DOUBLE, ["batch", nx], "measured states, one row per state"),
        helper.make_tensor_value_info("s", T.DOUBLE, ["batch", 2 * H], "recurrent state [h, c] from the last call"),
        helper.make_tensor_value_info("k", T.INT64, [], "global sample index (the phase sample is k mod N)"),
        helper.make_tensor_value_info("restart", T.BOOL, [], "re-initialise the recurrent state from x"),
    ]
    outputs = [
        helper.make_tensor_value_info("u", T.DOUBLE, ["batch", nu], "control (clipped to the box)"),
        helper.make_tensor_value_info("s_next", T.DOUBLE, ["batch", 2 * H], "recurrent state for the next call"),
        helper.make_tensor_value_info("safe_fallback", T.BOOL, ["batch"], "the safe control was applied"),
    ]
    graph = helper.make_graph(
        g.nodes + [nodes_s, nodes_fb, u_final], name, inputs, outputs, g.initializers,
        doc_string="One step of a trained FBSDE policy (ocp-toolbox, solvers/fbsde/onnx_export.py).",
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="ocp-toolbox")
    model.ir_version = IR_VERSION
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = str(key), str(value)
    onnx.checker.check_model(model)
    return model


def export_onnx(solver: Any, path: str | Path) -> Path:
    """Write one step of ``solver``'s trained policy to ``path`` as an ONNX model.

    Parameters
    ----------
    solver : FBSDESolver
        A trained (or loaded) ``fbsde`` solver.
    path : path-like
        Where to write the model (conventionally ``.onnx``); its folder must exist.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    OnnxUnavailableError
        If the ``onnx`` package is not installed (``pip install -e ".[onnx]"``).
    SolverOptionError
        If the solver has no trained policy.

    Notes
    -----
    The inputs, outputs and the deployment loop are described in :mod:`solvers.fbsde.onnx_export`.
    The model is float64 and reproduces :meth:`FBSDESolver.controller`'s controls to float64
    rounding (the tests hold it to 1e-6 over whole phases).
    """
    onnx = _onnx()
    if not getattr(solver, "trained", False):
        raise SolverOptionError(
            "fbsde has no trained policy to export: train() it, or load one (checkpoint= or pretrained=True)."
        )
    trained = solver.policy
    ocp = trained.ocp
    policy = trained.numpy()
    meta = {
        "producer": "ocp-toolbox fbsde",
        "N": str(policy.N),
        "nx": str(policy.nx),
        "nu": str(policy.nu),
        "hidden": str(policy.H),
        "dt": repr(float(ocp.dt)),
        "state_names": json.dumps(list(ocp.state_names)),
        "control_names": json.dumps(list(ocp.control_names)),
        "u_lb": json.dumps([float(v) for v in policy.lb]),
        "u_ub": json.dumps([float(v) for v in policy.ub]),
        "problem": ocp.describe(),
        "fingerprint": str(ocp.fingerprint()),
        "inputs": "x (batch, nx) float64; s (batch, 2 hidden) float64; k () int64; restart () bool",
        "outputs": "u (batch, nu) float64; s_next (batch, 2 hidden) float64; safe_fallback (batch,) bool",
    }
    model = onnx_model(policy, safe_control(ocp), meta)
    path = Path(path)
    onnx.save_model(model, str(path))
    return path
