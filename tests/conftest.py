"""Small problems shared by several test files, as factories, and tolerances shared by several files.

Import them by name: ``from conftest import double_integrator`` (pytest puts ``tests/`` on
``sys.path`` when it loads this file). Every factory builds a fresh ``ot.OCP`` from new
symbols, so a test may change or solve what it gets without affecting another.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

import ocp_toolbox as ot

# ---------------------------------------------------------------------- tolerances shared by several files
# What a comparison's tolerance stands for; a file's own tolerances are named at its top.
ROUND_OFF = 1e-12  # one quantity computed two ways in double precision (by hand and by the library): round-off only
IPOPT_TOL = 1e-6  # IPOPT's default tol 1e-8 on the scaled KKT residual: ~1e-6 on the plan
QP_TOL = 1e-6  # OSQP (eps 1e-7, polished) and cvxpy's solvers (eps 1e-9) as the backends set them: ~1e-6 on the plan
CLIPPED = 1e-12  # a control clipped into its box (osqp-mpc's answers, a safe fallback): round-off only
# One backend against another (cvxpy-mpc, ipopt-ms, another QP solver) with active constraints, the agreement the
# comparators promise: first control to 1e-4 (absolute), cost to 1e-5 (relative); whole plans agree less well.
COMPARATOR_U0, COMPARATOR_COST = 1e-4, 1e-5
FEW_OPERATIONS = 1e-15  # a number against the same few floating-point operations done here: an ulp or so
SAME_STEPS = 1e-14  # a rollout of the model's own steps redone by hand in the same order
# The LIPM's nominal orbit is unstable: under the fixed-start reset an error grows by cosh(w T) ~ 4.53 a phase.
PHASE_ROUND_OFF = 1e-14  # the round-off of one phase of exact steps along the orbit, before it grows
EARLY_PHASES = 1e-9  # what that round-off stays below over the first six phases


ROOT = Path(__file__).resolve().parents[1]  # the repository


def run_benchmark(script: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """Run ``benchmarks/<script>`` with ``args`` in a new process from the repository root, its output as text.

    A new process, because the benchmarks set BLAS thread variables before numpy is imported,
    which must not leak into the test process.
    """
    command = [sys.executable, str(ROOT / "benchmarks" / script), *args]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def sphinx_project(tmp_path: Path) -> Path:
    """A Sphinx source folder under ``tmp_path`` with the docs' extension loaded and no reproduction run."""
    src = tmp_path / "src"
    src.mkdir()
    (src / "conf.py").write_text(
        f"import sys\nsys.path.insert(0, {str(ROOT / 'docs' / '_ext')!r})\n"
        "extensions = ['ocp_docs']\nocp_docs_reproduce = False\nexclude_patterns = ['generated']\n"
    )
    return src


# ---------------------------------------------------------------------- problems
def _time(T: float, time_invariant: bool) -> dict[str, Any]:
    """The constructor's time keywords: phases of ``T`` s, or no phases and a horizon of ``T`` s."""
    return {"phase_duration": None, "horizon": T} if time_invariant else {"phase_duration": T}


def double_integrator_model(x: ca.SX, u: ca.SX) -> dict[str, ca.SX]:
    """The constructor's ``states``, ``controls``, ``dynamics`` and Euler step of the double integrator, ``x = [p, v]``.

    ``p' = v``, ``v' = u`` by forward Euler (``A = [[1, dt], [0, 1]]``, ``B = [0, dt]``, the step the
    tests' hand recursions write): a test writes its own costs, rows and time on the same symbols,
    ``ot.OCP(**double_integrator_model(x, u), dt=..., running_cost=..., ...)``.
    """
    return {"states": x, "controls": u, "dynamics": ca.vertcat(x[1], u), "discretization": "euler"}


def double_integrator(
    dt: float = 0.1,
    T: float = 1.0,
    *,
    time_invariant: bool = False,
    Q: float | np.ndarray = 1.0,
    R: float = 1.0,
    Qf: float | np.ndarray | None = None,
    target: float | None = None,
    box: float | tuple[float, float] | None = None,
    wall: float | None = None,
    diffusion: np.ndarray | None = None,
    initial_state: Sequence[float] | None = None,
    name: str | None = None,
) -> ot.OCP:
    """The double integrator: states ``x = [p, v]`` (symbol ``x``), control ``u``, ``p' = v``, ``v' = u`` (Euler).

    Running cost ``Q |x|^2 + R u^2`` (``Q * sumsqr(x)`` for a scalar ``Q``, ``x' Q x`` for a
    2x2 matrix; with ``target`` the state term is ``Q (p - target)^2`` instead, position only;
    ``R = 0``: no control cost). Terminal cost ``Qf |x|^2`` or ``x' Qf x`` likewise, none when
    ``Qf`` is None. Time: phases of ``T`` s, or with ``time_invariant`` no phases and a horizon
    of ``T`` s. ``box``: the control bounds ``|u| <= box`` or ``(lo, hi)``; ``wall``: the path
    constraint ``p <= wall``; ``diffusion``, ``initial_state``, ``name`` go to the constructor
    as they are (left out when None).
    """
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    if target is not None and Qf is not None:
        raise ValueError("target sets the running cost only; give a terminal cost without it or extend the factory")
    state_cost = Q * (x[0] - target) ** 2 if target is not None else _quadratic(Q, x)
    running = state_cost + R * u**2 if R else state_cost
    kw: dict[str, Any] = {}
    if Qf is not None:
        kw["terminal_cost"] = _quadratic(Qf, x)
    if box is not None:
        lo, hi = (-box, box) if np.ndim(box) == 0 else box
        kw["control_bounds"] = ([lo], [hi])
    if wall is not None:
        kw["path_constraints"], kw["path_bounds"] = x[0], ([-np.inf], [wall])
    for key, value in (("diffusion", diffusion), ("initial_state", initial_state), ("name", name)):
        if value is not None:
            kw[key] = value
    return ot.OCP(**double_integrator_model(x, u), dt=dt, **_time(T, time_invariant), running_cost=running, **kw)


def integrator_before_a_wall() -> ot.OCP:
    """The double integrator driven towards ``p = 2`` past a wall at ``p <= 0.5``, ``|u| <= 1``, 1 s, no phases.

    From ``(0.8, 1.0)`` (past the wall and moving away) no control in the box meets the wall row: every
    QP of it is infeasible, and its soft QP answers.
    """
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.OCP(
        **double_integrator_model(x, u),
        dt=0.1,
        phase_duration=None,
        horizon=1.0,
        running_cost=(x[0] - 2.0) ** 2 + u**2,
        control_bounds=([-1.0], [1.0]),
        path_constraints=x[0],
        path_bounds=([-np.inf], [0.5]),
        name="integrator-before-a-wall",
    )


def _quadratic(weight: float | np.ndarray, x: ca.SX) -> ca.SX:
    """``weight * |x|^2`` for a scalar weight, ``x' W x`` for a matrix."""
    return weight * ca.sumsqr(x) if np.ndim(weight) == 0 else ca.bilin(ca.DM(weight), x, x)


def planar_point_mass(
    dt: float = 0.1,
    T: float = 1.0,
    *,
    time_invariant: bool = False,
    goal: Any = (1.5, 1.0),
    wall: float = 1.0,
    goal_symbol: str = "goal",
    initial_state: Sequence[float] | None = None,
    name: str | None = None,
) -> ot.OCP:
    """A planar point mass pulled to a goal behind the wall ``px <= wall``; the goal is a parameter.

    States ``x = [px, py, vx, vy]``, controls ``u = [ax, ay]`` in the box ``+-2``, ``p' = v``,
    ``v' = u`` discretised exactly. With ``e = p - goal``: running cost ``|e|^2 + 0.1 |v|^2 +
    0.1 |u|^2``, terminal cost ``20 (|e|^2 + |v|^2)``. The goal is the parameter (symbol
    ``goal_symbol``) with the values ``goal``: unlike ``problems.point_mass.wall_ocp``, whose goal
    is a constant, it can be changed at run time. Time: phases of ``T`` s (no reset), or with
    ``time_invariant`` no phases and a horizon of ``T`` s. ``initial_state`` and ``name`` go to
    the constructor (left out when None).
    """
    x, u, g = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym(goal_symbol, 2)
    e, v = x[:2] - g, x[2:]
    kw: dict[str, Any] = {}
    for key, value in (("initial_state", initial_state), ("name", name)):
        if value is not None:
            kw[key] = value
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(v, u),
        dt=dt,
        **_time(T, time_invariant),
        running_cost=ca.sumsqr(e) + 0.1 * ca.sumsqr(v) + 0.1 * ca.sumsqr(u),
        terminal_cost=20 * (ca.sumsqr(e) + ca.sumsqr(v)),
        parameters=g,
        parameter_values=np.asarray(goal, dtype=float),
        control_bounds=([-2.0, -2.0], [2.0, 2.0]),
        path_constraints=x[0:1],
        path_bounds=([-np.inf], [wall]),
        discretization="exact",
        **kw,
    )
