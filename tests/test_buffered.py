"""The buffered CasADi call gives the plain call's numbers, bit for bit, and says when it cannot serve."""

import casadi as ca
import numpy as np
import pytest

from ocp_toolbox.model.buffered import BufferedFunction


def _nlpsol() -> ca.Function:
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 2)
    nlp = {"x": x, "p": p, "f": ca.sumsqr(x - ca.vertcat(p, 1.0)) + ca.exp(x[0] * x[1]), "g": x[0] + x[2]}
    opts = {"print_time": False, "error_on_fail": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-12}}
    return ca.nlpsol("probe", "ipopt", nlp, opts)


def test_nlpsol_through_buffers_equals_the_plain_call_bit_for_bit():
    fn = _nlpsol()
    buffered = BufferedFunction(fn)
    rng = np.random.default_rng(3)
    for _ in range(3):
        args = {"x0": rng.standard_normal(3), "p": rng.standard_normal(2), "lbg": -0.5, "ubg": 0.5}
        want = fn(**args)
        got = buffered.call(**args)
        for name in ("x", "f", "g", "lam_x", "lam_g"):
            np.testing.assert_array_equal(got[name], np.array(want[name]).ravel(), err_msg=name)
        assert buffered.stats()["return_status"] == fn.stats()["return_status"] == "Solve_Succeeded"


def test_unnamed_inputs_take_their_defaults_again():
    fn = _nlpsol()
    buffered = BufferedFunction(fn)
    buffered.call(x0=np.zeros(3), p=np.ones(2), lbg=0.2, ubg=0.2)  # g pinned at 0.2
    free = buffered.call(x0=np.zeros(3), p=np.ones(2))  # lbg, ubg back to -inf, inf
    np.testing.assert_array_equal(free["x"], np.array(fn(x0=np.zeros(3), p=np.ones(2))["x"]).ravel())
    assert abs(free["g"][0] - 0.2) > 1e-3


def test_results_are_copies_and_one_output_functions_return_their_output():
    x = ca.SX.sym("x", 2)
    buffered = BufferedFunction(ca.Function("twice", [x], [2 * x]))
    buffered.arg[:] = [1.0, -3.0]
    first = buffered()
    buffered.arg[:] = [5.0, 5.0]
    buffered()
    np.testing.assert_array_equal(first, [2.0, -6.0])
    with pytest.raises(KeyError):
        buffered.call(y=1.0)


def test_sparse_outputs_are_refused_with_the_fix():
    x = ca.SX.sym("x", 2)
    fn = ca.Function("diag", [x], [ca.diag(x)])
    with pytest.raises(ValueError, match="densify"):
        BufferedFunction(fn)
