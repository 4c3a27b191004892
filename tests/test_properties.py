"""Property-based tests (hypothesis) of the torch bridge and the problem layer."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ocp_toolbox as ot

# Random compositions through the torch bridge against CasADi: round-off grows with the depth of the expression,
VALUE_RTOL, VALUE_ATOL = 1e-11, 1e-12
GRADIENT_RTOL, GRADIENT_ATOL = 1e-9, 1e-10  # and more for the gradients (products of the chain rule)

SYMS = ca.SX.sym("s", 3)
LEAVES = [SYMS[0], SYMS[1], SYMS[2], ca.SX(0.5), ca.SX(-1.25), ca.SX(2.0)]

# Operations that are smooth (or piecewise smooth) and finite for every finite input.
UNARY = [ca.sin, ca.cos, ca.tanh, ca.atan, lambda e: e * e, lambda e: -e, lambda e: ca.exp(ca.tanh(e)),
         ca.fabs, lambda e: ca.sqrt(1 + e * e), ca.asinh, ca.erf]  # fmt: skip
BINARY = [lambda p, q: p + q, lambda p, q: p - q, lambda p, q: p * q, ca.fmin, ca.fmax,
          lambda p, q: p / (1 + q * q), lambda p, q: ca.if_else(p > q, p * q, p - q), ca.hypot]  # fmt: skip

expressions = st.recursive(
    st.sampled_from(LEAVES),
    lambda children: st.one_of(
        st.tuples(st.sampled_from(UNARY), children).map(lambda t: t[0](t[1])),
        st.tuples(st.sampled_from(BINARY), children, children).map(lambda t: t[0](t[1], t[2])),
    ),
    max_leaves=12,
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(exprs=st.lists(expressions, min_size=1, max_size=3), seed=st.integers(0, 2**16))
def test_random_expressions_agree_with_casadi(exprs, seed):
    out = ca.vertcat(*exprs)
    fun = ca.Function("f", [SYMS], [out])
    jac = ca.Function("J", [SYMS], [ca.gradient(ca.sum1(out), SYMS)])
    xs = np.random.default_rng(seed).uniform(-2, 2, (16, 3))
    t = torch.tensor(xs, requires_grad=True)
    got = ot.to_torch(fun)(t)
    np.testing.assert_allclose(got.detach().numpy(), np.array(fun.map(16)(xs.T)).T, rtol=VALUE_RTOL, atol=VALUE_ATOL)
    (got.sum() + 0.0 * t.sum()).backward()  # a constant output has no graph of its own
    np.testing.assert_allclose(t.grad.numpy(), np.array(jac.map(16)(xs.T)).T, rtol=GRADIENT_RTOL, atol=GRADIENT_ATOL)


def _definition(nx: int, nu: int) -> dict:
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    dyn = ca.vertcat(*[x[(i + 1) % nx] + (u[i % nu] if i % 2 else 0) for i in range(nx)])
    return {"states": x, "controls": u, "dynamics": dyn, "dt": 0.1, "phase_duration": 1.0,
            "running_cost": ca.sumsqr(x) + ca.sumsqr(u)}  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(nx=st.integers(1, 5), nu=st.integers(1, 3), wrong=st.integers(1, 6))
def test_dynamics_of_the_wrong_size_are_refused(nx, nu, wrong):
    d = _definition(nx, nu)
    if wrong == nx:
        ot.OCP(**d)  # accepted when the size is right
        return
    d["dynamics"] = ca.SX.ones(wrong) * d["states"][0]
    try:
        ot.OCP(**d)
    except ot.ProblemDefinitionError as exc:
        assert "dynamics" in str(exc)
    else:  # pragma: no cover - must not happen
        raise AssertionError("wrong-sized dynamics accepted")


@settings(max_examples=40, deadline=None)
@given(
    nu=st.integers(1, 4),
    lb=st.lists(st.floats(-5, 5), min_size=4, max_size=4),
    width=st.lists(st.floats(-3, 3), min_size=4, max_size=4),
)
def test_bounds_accepted_iff_ordered(nu, lb, width):
    lo = np.array(lb[:nu])
    hi = lo + np.array(width[:nu])
    d = _definition(2, nu)
    d["control_bounds"] = (lo, hi)
    if (hi >= lo).all():
        ocp = ot.OCP(**d)
        np.testing.assert_array_equal(ocp.u_lb, lo)
    else:
        with pytest.raises(ot.ProblemDefinitionError, match="exceeds upper bound"):
            ot.OCP(**d)


@settings(max_examples=60, deadline=None)
@given(samples=st.integers(1, 200), dt=st.sampled_from([0.01, 0.02, 0.05, 0.1, 0.3]), extra=st.sampled_from([0, 0.37]))
def test_phase_must_be_whole_samples(samples, dt, extra):
    d = _definition(2, 1)
    d["dt"], d["phase_duration"] = dt, (samples + extra) * dt
    if extra == 0:
        assert ot.OCP(**d).N == samples
    else:
        with pytest.raises(ot.ProblemDefinitionError, match="whole number of samples"):
            ot.OCP(**d)


@settings(max_examples=30, deadline=None)
@given(bad=st.sampled_from([np.nan, np.inf, -np.inf]), where=st.sampled_from(["diffusion", "initial_state", "dt"]))
def test_non_finite_numbers_are_refused(bad, where):
    d = _definition(2, 1)
    if where == "diffusion":
        d["diffusion"] = np.array([[0.0], [bad]])
    elif where == "initial_state":
        d["initial_state"] = [0.0, bad]
    else:
        d["dt"] = bad
    with pytest.raises(ot.ProblemDefinitionError):
        ot.OCP(**d)
