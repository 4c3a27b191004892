"""CasADi -> PyTorch bridge: any SX ``Function`` as a batched, differentiable torch callable.

The bridge walks the function's instruction list once (``n_instructions``,
``instruction_id``, ``instruction_input``, ``instruction_output``,
``instruction_constant``) and emits straight-line Python source in which every work
variable is a torch tensor over the batch. The source is compiled once; calling the
result costs one torch kernel per CasADi instruction, on any device and dtype, and
autograd differentiates through it. One problem definition thus serves both the CasADi
solvers and the torch learner.

Inputs and outputs are dense: an ``(n, 1)`` CasADi input takes a tensor ``(..., n)``,
an ``(n, m)`` input a tensor ``(..., n, m)``; outputs come back the same way (structural
zeros filled in). Leading batch dimensions broadcast across inputs; an input without a
batch dimension gives an output without one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import casadi as ca
import torch

from ..errors import BridgeError

__all__ = ["TorchFunction", "to_torch", "SUPPORTED_OPERATIONS"]


def _torch_namesakes(names: str, arity: int) -> dict[int, tuple[str, str]]:
    """The opcodes ``OP_<NAME>`` whose torch function has the same name: ``torch.<name>`` of ``arity`` arguments.

    Parameters
    ----------
    names : str
        The operation names (lower case), separated by spaces.
    arity : int
        1 (templates over ``a``) or 2 (over ``a`` and ``b``).

    Returns
    -------
    dict
        Opcode -> ``(name, Python expression template)``.
    """
    args = ", ".join(("{a}", "{b}")[:arity])
    return {getattr(ca, f"OP_{name.upper()}"): (name, f"torch.{name}({args})") for name in names.split()}


# CasADi opcode -> (name, Python expression template over a, b): the torch namesakes, then the rest.
_UNARY: dict[int, tuple[str, str]] = {
    **_torch_namesakes(
        "exp log sqrt sin cos tan asin acos atan sinh cosh tanh asinh acosh atanh sign floor ceil erf erfinv "
        "log1p expm1",
        1,
    ),
    ca.OP_ASSIGN: ("assign", "{a}"),
    ca.OP_NEG: ("neg", "-{a}"),
    ca.OP_SQ: ("sq", "({a} * {a})"),
    ca.OP_TWICE: ("twice", "(2.0 * {a})"),
    ca.OP_INV: ("inv", "torch.reciprocal({a})"),
    ca.OP_FABS: ("fabs", "torch.abs({a})"),
    ca.OP_NOT: ("not", "({a} == 0).to({a}.dtype)"),
}
_BINARY: dict[int, tuple[str, str]] = {
    **_torch_namesakes("pow fmin fmax atan2 hypot copysign fmod", 2),
    ca.OP_ADD: ("add", "({a} + {b})"),
    ca.OP_SUB: ("sub", "({a} - {b})"),
    ca.OP_MUL: ("mul", "({a} * {b})"),
    ca.OP_DIV: ("div", "({a} / {b})"),
    ca.OP_CONSTPOW: ("constpow", "torch.pow({a}, {b})"),
    # C's remainder(): x - n y with n = x / y rounded to nearest (ties to even), as torch.round does.
    ca.OP_REMAINDER: ("remainder", "({a} - torch.round({a} / {b}) * {b})"),
    ca.OP_LT: ("lt", "({a} < {b}).to(_dtype)"),
    ca.OP_LE: ("le", "({a} <= {b}).to(_dtype)"),
    ca.OP_EQ: ("eq", "({a} == {b}).to(_dtype)"),
    ca.OP_NE: ("ne", "({a} != {b}).to(_dtype)"),
    ca.OP_AND: ("and", "(({a} != 0) & ({b} != 0)).to(_dtype)"),
    ca.OP_OR: ("or", "(({a} != 0) | ({b} != 0)).to(_dtype)"),
    ca.OP_IF_ELSE_ZERO: ("if_else_zero", "torch.where({a} != 0, {b}, _zero)"),
}

SUPPORTED_OPERATIONS: tuple[str, ...] = tuple(
    sorted({name for name, _ in _UNARY.values()} | {name for name, _ in _BINARY.values()})
)
_OP_NAMES = {getattr(ca, n): n[3:].lower() for n in dir(ca) if n.startswith("OP_")}


class TorchFunction:
    """A CasADi SX function compiled to batched torch code.

    Parameters
    ----------
    fun : casadi.Function
        An SX function (an MX function is expanded to SX first).

    Notes
    -----
    ``source`` holds the generated Python code, for inspection.
    """

    def __init__(self, fun: ca.Function) -> None:
        if not isinstance(fun, ca.Function):
            raise BridgeError(f"to_torch expects a casadi.Function; got {type(fun).__name__}.")
        if not fun.is_a("SXFunction"):
            try:
                fun = fun.expand()
            except Exception as exc:
                raise BridgeError(
                    f"CasADi function {fun.name()!r} cannot be expanded to SX ({exc}); build it from SX symbols."
                ) from exc
        if fun.has_free():
            raise BridgeError(f"CasADi function {fun.name()!r} has free symbols {fun.free_sx()}; make them inputs.")
        self.casadi_function = fun
        self.name = fun.name()
        self.n_in, self.n_out = fun.n_in(), fun.n_out()
        self.in_shapes = [fun.size_in(i) for i in range(self.n_in)]
        self.out_shapes = [fun.size_out(i) for i in range(self.n_out)]
        self._in_pos = [fun.sparsity_in(i).find() for i in range(self.n_in)]
        self._out_pos = [fun.sparsity_out(i).find() for i in range(self.n_out)]
        self.source, self._constants, code = self._generate(fun)
        namespace: dict[str, Any] = {"torch": torch}
        exec(code, namespace)  # noqa: S102 - our own generated code
        self._kernel: Callable[..., list[list[torch.Tensor]]] = namespace["_kernel"]
        self._const_cache: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}

    # -------------------------------------------------------------- code generation
    def _generate(self, fun: ca.Function) -> tuple[str, list[float], Any]:
        lines = ["def _kernel(inputs, consts, _zero, _dtype):"]
        constants: list[float] = []
        outputs: dict[tuple[int, int], str] = {}
        for k in range(fun.n_instructions()):
            op = fun.instruction_id(k)
            ins = fun.instruction_input(k)
            outs = fun.instruction_output(k)
            if op == ca.OP_INPUT:
                lines.append(f"    w{outs[0]} = inputs[{ins[0]}][{ins[1]}]")
            elif op == ca.OP_OUTPUT:
                name = f"o{outs[0]}_{outs[1]}"
                lines.append(f"    {name} = w{ins[0]}")
                outputs[(outs[0], outs[1])] = name
            elif op == ca.OP_CONST:
                value = fun.instruction_constant(k)
                constants.append(value)
                lines.append(f"    w{outs[0]} = consts[{len(constants) - 1}]")
            elif op in _UNARY:
                lines.append(f"    w{outs[0]} = " + _UNARY[op][1].format(a=f"w{ins[0]}"))
            elif op in _BINARY:
                lines.append(f"    w{outs[0]} = " + _BINARY[op][1].format(a=f"w{ins[0]}", b=f"w{ins[1]}"))
            else:
                name = _OP_NAMES.get(op, f"opcode {op}")
                raise BridgeError(
                    f"CasADi operation {name!r} in function {fun.name()!r} is not supported by the torch bridge "
                    f"(supported: {', '.join(SUPPORTED_OPERATIONS)}); rewrite the expression without it."
                )
        result = []
        for o in range(fun.n_out()):
            names = [outputs.get((o, nz), "_zero") for nz in range(fun.nnz_out(o))]
            result.append("[" + ", ".join(names) + "]")
        lines.append("    return [" + ", ".join(result) + "]")
        source = "\n".join(lines) + "\n"
        return source, constants, compile(source, f"<casadi:{fun.name()}>", "exec")

    # -------------------------------------------------------------- evaluation
    def _consts(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
        key = (dtype, device)
        cached = self._const_cache.get(key)
        if cached is None:
            values = torch.tensor(self._constants + [0.0], dtype=dtype, device=device)
            cached = tuple(values.unbind(0))
            self._const_cache[key] = cached
        return cached

    def __call__(self, *args: Any) -> Any:
        """Evaluate on tensors; returns one tensor, or a tuple if the function has several outputs."""
        if len(args) != self.n_in:
            raise BridgeError(f"{self.name} takes {self.n_in} input(s); got {len(args)}.")
        ref = next((a for a in args if isinstance(a, torch.Tensor)), None)
        dtype = ref.dtype if ref is not None and ref.is_floating_point() else torch.float64
        device = ref.device if ref is not None else torch.device("cpu")
        columns: list[list[torch.Tensor]] = []
        batch_shapes = []
        for i, arg in enumerate(args):
            t = torch.as_tensor(arg, dtype=dtype, device=device)
            n, m = self.in_shapes[i]
            if m == 1 and t.ndim >= 1 and t.shape[-1] == n:
                flat = t
            elif t.ndim >= 2 and tuple(t.shape[-2:]) == (n, m):
                flat = t.transpose(-1, -2).reshape(*t.shape[:-2], n * m)
            else:
                expected = f"(..., {n})" if m == 1 else f"(..., {n}, {m})"
                raise BridgeError(
                    f"input {i} ({self.casadi_function.name_in(i)}) of {self.name} must have shape {expected}; "
                    f"got {tuple(t.shape)}."
                )
            batch_shapes.append(flat.shape[:-1])
            pos = self._in_pos[i]
            columns.append([flat[..., p] for p in pos])
        batch = torch.broadcast_shapes(*batch_shapes) if batch_shapes else torch.Size([])
        consts = self._consts(dtype, device)
        raw = self._kernel(columns, consts[:-1], consts[-1], dtype)
        outs = []
        for o, nzs in enumerate(raw):
            n, m = self.out_shapes[o]
            dense: list[torch.Tensor] = [consts[-1]] * (n * m)
            for value, p in zip(nzs, self._out_pos[o]):
                dense[p] = value
            if dense:
                flat = (
                    torch.stack(torch.broadcast_tensors(*dense), dim=-1) if len(dense) > 1 else dense[0].unsqueeze(-1)
                )
                flat = flat.expand(*batch, n * m) if flat.shape[:-1] != batch else flat
            else:
                flat = torch.zeros(*batch, 0, dtype=dtype, device=device)
            out = flat if m == 1 else flat.reshape(*batch, m, n).transpose(-1, -2)
            outs.append(out)
        return outs[0] if self.n_out == 1 else tuple(outs)

    def __repr__(self) -> str:
        return f"<TorchFunction {self.name}: {self.n_in} in, {self.n_out} out, {len(self.source.splitlines()) - 2} ops>"


def to_torch(fun: ca.Function) -> TorchFunction:
    """Compile a CasADi SX function to a batched, differentiable torch callable.

    Parameters
    ----------
    fun : casadi.Function

    Returns
    -------
    TorchFunction

    Examples
    --------
    >>> import casadi as ca, torch
    >>> x = ca.SX.sym("x", 2)
    >>> f = to_torch(ca.Function("f", [x], [ca.sin(x[0]) * x[1]]))
    >>> f(torch.tensor([[0.0, 1.0], [math.pi / 2, 2.0]], dtype=torch.float64))
    tensor([[0.],
            [2.]], dtype=torch.float64)
    """
    return TorchFunction(fun)
