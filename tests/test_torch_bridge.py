"""The CasADi -> torch bridge against CasADi's own numbers: values and gradients, every operation."""

from __future__ import annotations

import zlib

import casadi as ca
import numpy as np
import pytest
import torch
from conftest import FEW_OPERATIONS, ROUND_OFF

import ocp_toolbox as ot
from ocp_toolbox.model.torch_bridge import SUPPORTED_OPERATIONS
from problems import lipm, pendulum

a, b = ca.SX.sym("a"), ca.SX.sym("b")

CASADI_ERFINV = 1e-5  # CasADi's own erfinv is an approximation good to ~1e-7 (torch's is exact to round-off)
GRADIENT_FACTOR = 1e2  # a gradient against CasADi's: two digits more than its value (the chain rule's products)
FEW_ULPS = 1e-14  # a few elementary operations, torch against CasADi or numpy: some ulps relative
FLOAT32_RTOL, FLOAT32_ATOL = 1e-5, 1e-6  # float32 evaluation against CasADi's float64: ~100 float32 ulps
NEAR_ZERO = 1e-14  # the absolute floor for entries near zero, where a relative tolerance means nothing

# name -> (expression in a, b, sampler of (a, b) inside the domain)
OPERATIONS = {
    "add": (a + b, None),
    "sub": (a - b, None),
    "mul": (a * b, None),
    "div": (a / b, "b_away_from_zero"),
    "neg": (-a + 0 * b, None),
    "exp": (ca.exp(a) * b, None),
    "log": (ca.log(a) + b, "a_positive"),
    "pow": (a**b, "a_positive"),
    "constpow": (a**3 + b, None),
    "sqrt": (ca.sqrt(a) * b, "a_positive"),
    "sq": (a**2 + b, None),
    "twice": (2 * a + b, None),
    "inv": (1 / a + b, "a_away_from_zero"),
    "sin": (ca.sin(a) * b, None),
    "cos": (ca.cos(a) * b, None),
    "tan": (ca.tan(a) + b, "a_small"),
    "asin": (ca.asin(a) + b, "a_unit"),
    "acos": (ca.acos(a) + b, "a_unit"),
    "atan": (ca.atan(a) * b, None),
    "sinh": (ca.sinh(a) + b, None),
    "cosh": (ca.cosh(a) * b, None),
    "tanh": (ca.tanh(a) + b, None),
    "asinh": (ca.asinh(a) + b, None),
    "acosh": (ca.acosh(a) + b, "a_above_one"),
    "atanh": (ca.atanh(a) + b, "a_unit"),
    "fabs": (ca.fabs(a) * b, "a_away_from_zero"),
    "sign": (ca.sign(a) * b, "a_away_from_zero"),
    "floor": (ca.floor(a) + b, "a_off_integers"),
    "ceil": (ca.ceil(a) + b, "a_off_integers"),
    "erf": (ca.erf(a) + b, None),
    "erfinv": (ca.erfinv(a) + b, "a_unit"),
    "log1p": (ca.log1p(a) + b, "a_positive"),
    "expm1": (ca.expm1(a) + b, None),
    "fmin": (ca.fmin(a, b), None),
    "fmax": (ca.fmax(a, b), None),
    "atan2": (ca.atan2(a, b), "b_away_from_zero"),
    "hypot": (ca.hypot(a, b), None),
    "copysign": (ca.copysign(a, b), "b_away_from_zero"),
    "fmod": (ca.fmod(a, b), "b_positive"),
    "remainder": (ca.remainder(a, b), "b_positive"),
    "lt": ((a < b) * a, None),
    "le": ((a <= b) * a, None),
    "eq": ((a == ca.floor(a)) + b, None),
    "ne": ((a != b) * b, None),
    "not": (ca.logic_not(a > b) * a, None),
    "and": (ca.logic_and(a > 0, b > 0) * a, None),
    "or": (ca.logic_or(a > 0, b > 0) * b, None),
    "if_else_zero": (ca.if_else(a > b, a * b, a - b), None),
    "assign": (ca.vertcat(a, a * b)[0] * 1 + b, None),
}


def sample(kind: str | None, n: int, rng: np.random.Generator) -> np.ndarray:
    x = rng.uniform(-2, 2, (n, 2))
    if kind == "a_positive":
        x[:, 0] = rng.uniform(0.1, 3, n)
    elif kind == "b_positive":
        x[:, 1] = rng.uniform(0.3, 3, n)
    elif kind in ("a_away_from_zero", "b_away_from_zero"):
        i = 0 if kind.startswith("a") else 1
        x[:, i] = rng.choice([-1, 1], n) * rng.uniform(0.2, 2, n)
    elif kind == "a_small":
        x[:, 0] = rng.uniform(-1.2, 1.2, n)
    elif kind == "a_unit":
        x[:, 0] = rng.uniform(-0.95, 0.95, n)
    elif kind == "a_above_one":
        x[:, 0] = rng.uniform(1.1, 3, n)
    elif kind == "a_off_integers":
        x[:, 0] = np.floor(x[:, 0]) + rng.uniform(0.1, 0.9, n)
    return x


def test_every_supported_operation_is_covered():
    assert set(OPERATIONS) == set(SUPPORTED_OPERATIONS)


@pytest.mark.parametrize("name", sorted(OPERATIONS))
def test_operation_values_and_gradients_match_casadi(name):
    expr, kind = OPERATIONS[name]
    fun = ca.Function(name, [ca.vertcat(a, b)], [expr])
    grad = ca.Function("g", [ca.vertcat(a, b)], [ca.gradient(expr, ca.vertcat(a, b))])
    bridged = ot.to_torch(fun)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    xs = sample(kind, 64, rng)
    if name == "eq":
        xs[::2, 0] = np.round(xs[::2, 0])  # make equality happen
    t = torch.tensor(xs, dtype=torch.float64, requires_grad=True)
    out = bridged(t)
    expected = np.array(fun.map(64)(xs.T)).T
    # CasADi's own erfinv is an approximation good to ~1e-7 (torch's is exact to round-off; checked below).
    tol = CASADI_ERFINV if name == "erfinv" else ROUND_OFF
    np.testing.assert_allclose(out.detach().numpy(), expected, rtol=tol, atol=tol)
    out.sum().backward()
    gtol = GRADIENT_FACTOR * tol
    np.testing.assert_allclose(t.grad.numpy(), np.array(grad.map(64)(xs.T)).T, rtol=gtol, atol=gtol)


def test_erfinv_is_the_exact_inverse():
    y = torch.linspace(-0.99, 0.99, 101, dtype=torch.float64)
    x = ot.to_torch(ca.Function("f", [a], [ca.erfinv(a)]))(y.reshape(-1, 1))
    np.testing.assert_allclose(torch.erf(x).numpy().reshape(-1), y.numpy(), rtol=FEW_ULPS, atol=FEW_OPERATIONS)


def test_float32_and_unbatched_inputs():
    x = ca.SX.sym("x", 3)
    fun = ca.Function("f", [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.exp(-(x[2] ** 2)))])
    bridged = ot.to_torch(fun)
    xs = np.random.default_rng(0).normal(size=(10, 3))
    out32 = bridged(torch.tensor(xs, dtype=torch.float32))
    assert out32.dtype == torch.float32 and out32.shape == (10, 2)
    np.testing.assert_allclose(out32.numpy(), np.array(fun.map(10)(xs.T)).T, rtol=FLOAT32_RTOL, atol=FLOAT32_ATOL)
    single = bridged(torch.tensor(xs[0]))
    assert single.shape == (2,)
    np.testing.assert_allclose(single.numpy(), np.array(fun(xs[0])).reshape(-1), rtol=FEW_ULPS)


def test_matrix_inputs_outputs_and_broadcasting():
    M = ca.SX.sym("M", 2, 3)
    v = ca.SX.sym("v", 3)
    fun = ca.Function("f", [M, v], [ca.mtimes(M, v), M.T, ca.DM([[1.0, 0.0], [0.0, 2.0]])])
    bridged = ot.to_torch(fun)
    rng = np.random.default_rng(1)
    Ms = rng.normal(size=(5, 2, 3))
    vs = rng.normal(size=(3,))  # broadcast over the batch
    Mv, MT, const = bridged(torch.tensor(Ms), torch.tensor(vs))
    assert Mv.shape == (5, 2) and MT.shape == (5, 3, 2) and const.shape == (5, 2, 2)
    np.testing.assert_allclose(Mv.numpy(), Ms @ vs, rtol=FEW_ULPS)
    np.testing.assert_allclose(MT.numpy(), np.transpose(Ms, (0, 2, 1)))
    np.testing.assert_allclose(const.numpy()[3], [[1, 0], [0, 2]])


def test_ocp_functions_agree_with_casadi():
    """The OCP's own functions (matrix products expanded to SX) through the bridge."""
    rng = np.random.default_rng(2)
    for ocp in (lipm.walking_ocp(v_min=1.0), pendulum.swing_up_ocp()):
        xs = rng.normal(size=(8, ocp.nx))
        us = rng.normal(size=(8, ocp.nu))
        ps = rng.normal(size=(8, ocp.np)) if ocp.np else np.zeros((8, 0))
        pairs = {
            "step": (xs, us, ps),
            "stage_cost": (xs, us, ps),
            "terminal_cost": (xs, ps),
            "path_constraints": (xs, us, ps),
            "terminal_constraints": (xs, ps),
            "reset": (xs, ps),
        }
        for name, args in pairs.items():
            fun = getattr(ocp, name)
            out = ocp.torch_function(name)(*(torch.tensor(arg) for arg in args))
            expected = np.array(fun.map(8)(*(arg.T for arg in args))).T
            np.testing.assert_allclose(out.numpy().reshape(expected.shape), expected, rtol=ROUND_OFF, atol=NEAR_ZERO)


def test_gradients_of_a_composite_expression_match_casadi_jacobian():
    ocp = pendulum.swing_up_ocp()
    z = ca.vertcat(ocp.x, ocp.u)
    p = ocp.parameter(0)
    jac = ca.Function("J", [ocp.x, ocp.u], [ca.jacobian(ocp.step(ocp.x, ocp.u, p), z)])
    x = torch.tensor([[0.4, -1.2]], dtype=torch.float64)
    u = torch.tensor([[0.7]], dtype=torch.float64)
    pt = torch.tensor(p, dtype=torch.float64)
    J = torch.autograd.functional.jacobian(lambda xx, uu: ocp.torch_function("step")(xx, uu, pt)[0], (x, u))
    J = np.concatenate([J[0][:, 0, :].numpy(), J[1][:, 0, :].numpy()], axis=1)
    np.testing.assert_allclose(J, np.array(jac(x.numpy()[0], u.numpy()[0])), rtol=ROUND_OFF)


def test_unsupported_operation_is_named():
    x = ca.SX.sym("x", 2)
    inner = ca.Function("inner", [x], [ca.sin(x)])
    outer = ca.Function("outer", [x], [inner.call([x], False, True)[0]])  # a call kept as OP_CALL
    with pytest.raises(ot.BridgeError, match="'call'.*not supported"):
        ot.to_torch(outer)


def test_bad_inputs_are_typed_errors():
    x = ca.SX.sym("x", 2)
    bridged = ot.to_torch(ca.Function("f", [x], [x * 2]))
    with pytest.raises(ot.BridgeError, match=r"shape \(\.\.\., 2\)"):
        bridged(torch.zeros(4, 3))
    with pytest.raises(ot.BridgeError, match="takes 1 input"):
        bridged(torch.zeros(2), torch.zeros(2))
    with pytest.raises(ot.BridgeError, match="casadi.Function"):
        ot.to_torch(lambda v: v)


def test_mx_function_is_expanded():
    x = ca.MX.sym("x", 2)
    fun = ca.Function("f", [x], [ca.sin(x) * 3])
    out = ot.to_torch(fun)(torch.tensor([0.5, 1.0], dtype=torch.float64))
    np.testing.assert_allclose(out.numpy(), 3 * np.sin([0.5, 1.0]))
