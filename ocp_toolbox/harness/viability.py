"""Which starts any controller can keep within the constraints: the clairvoyant viability check.

A closed-loop rollout from ``x0`` can only succeed (:func:`~ocp_toolbox.harness.evaluation.evaluate`)
if *some* sequence of controls in the box keeps every hard constraint that ``evaluate`` judges
within :data:`~ocp_toolbox.harness.evaluation.VIOLATION_TOLERANCE` over the whole loop. For each
start, :func:`viability` solves that question as one open-loop problem over the loop's ``K``
samples, the resets at the phase ends included:

    minimise ``t`` over the controls ``u_0..u_{K-1}`` (in the control box) and ``t >= 0``, such
    that every judged row is within its bounds widened by ``t``.

The rows are those of ``evaluate``, on the same samples with the same parameter rows: the hard
path rows of the states on every state after the start (after any reset) and on every phase end
(before the reset); the hard rows that involve the controls on every state with its control; the
hard terminal rows where the terminal cost is charged (every phase end; the final state of a
time-invariant problem); and the divergence bound ``|x_i| <= divergence_bound`` on every state after
the start, which ``simulate`` stops a rollout at and ``evaluate`` fails. Soft rows are priced, not
judged, and the control box is met exactly by the plan. The optimum ``t*`` is the least *worst*
violation any plan achieves: the figure ``evaluate`` compares with its tolerance (a sum of
per-row slacks would not decide it: many small violations within the tolerance can sum past it).

The plan knows the rollout's noise increments in advance (they are drawn from the seed, as
:func:`~ocp_toolbox.harness.simulation.simulate` draws them): a causal controller can do no better
than this clairvoyant one, so a start it cannot keep within the constraints no controller
recovers. Without noise the plan is itself a controller (an open-loop one).

The verdict per start (:attr:`Viability.recoverable`):

- ``True``: ``t* <= VIOLATION_TOLERANCE`` and the plan, replayed by ``simulate`` on the same noise
  and judged by ``evaluate``, succeeds: a certificate that a control sequence exists;
- ``False``: ``t*`` is above the tolerance and is the global optimum: the dynamics, the reset and
  every judged row are affine in the states and controls, so the problem is a linear programme
  (solved exactly by CasADi's HiGHS interface): a certificate that no controller recovers it;
- ``None`` (unknown, never guessed): the solver failed; or the problem is not linear, so the
  optimum is an NLP's local one (Ipopt from a rollout of the mid-box controls) and ``t*`` above the
  tolerance certifies nothing; or a plan within the tolerance did not replay as a success.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..contract.workspace import ProblemCache
from ..errors import InvalidInputError
from ..model.problem import OCP
from .evaluation import VIOLATION_TOLERANCE, evaluate
from .simulation import draw_noise, loop_blocks, simulate

__all__ = ["Viability", "viability"]

#: The transcriptions built per problem, loop length, divergence bound and parameter table.
_TRANSCRIPTIONS: ProblemCache[_Transcription] = ProblemCache("viability")

#: HiGHS, an exact simplex code for the LP; quiet, and failures reported in the stats, not raised.
_LP_OPTIONS = {"error_on_fail": False, "highs": {"output_flag": False, "threads": 1}}
_NLP_OPTIONS = {
    "error_on_fail": False,
    "print_time": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.max_iter": 1000,
    "ipopt.tol": 1e-9,
}


@dataclass(frozen=True)
class Viability:
    """What the best clairvoyant plan achieves from each of ``B`` starts (see the module docstring).

    Attributes
    ----------
    recoverable : list of bool or None
        Per start: ``True`` a plan keeps it within the constraints, ``False`` none does (certified
        by a linear programme), ``None`` unknown.
    min_violation : ndarray, shape (B,)
        The least worst violation of a judged row over the loop (``t*``, in the rows' own units);
        NaN where the solve failed. A local optimum where :attr:`method` is ``"nlp"``.
    plan : ndarray, shape (B, K, nu)
        The optimal controls (NaN where the solve failed).
    status : list of str
        The solver's return status per start.
    method : {"lp", "nlp"}
        A linear programme (HiGHS; its optimum is global) or a nonlinear one (Ipopt; local).
    tolerance : float
        The tolerance of the verdict, ``evaluate``'s :data:`VIOLATION_TOLERANCE`.
    n_samples : int
        ``K``, the samples of the loop.
    divergence_bound : float
        The bound the states were held to.
    """

    recoverable: list[bool | None]
    min_violation: np.ndarray
    plan: np.ndarray
    status: list[str]
    method: str
    tolerance: float
    n_samples: int
    divergence_bound: float

    @property
    def exact(self) -> bool:
        """Whether :attr:`min_violation` is a global optimum (a linear programme)."""
        return self.method == "lp"

    @property
    def n_recoverable(self) -> int:
        """Starts certified recoverable."""
        return sum(v is True for v in self.recoverable)

    @property
    def n_unrecoverable(self) -> int:
        """Starts certified unrecoverable."""
        return sum(v is False for v in self.recoverable)

    def as_dict(self) -> dict[str, Any]:
        """Plain, JSON-serialisable data: ``recoverable``, ``min_violation`` (None where unknown), the rest."""
        return {
            "recoverable": list(self.recoverable),
            "min_violation": [float(v) if math.isfinite(v) else None for v in self.min_violation],
            "status": list(self.status),
            "method": self.method,
            "tolerance": self.tolerance,
            "n_samples": self.n_samples,
            "divergence_bound": self.divergence_bound,
        }


@dataclass
class _Transcription:
    """The open-loop problem of one loop: the solver, its bounds, where the controls sit in the decisions."""

    solver: ca.Function
    linear: bool
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    K: int
    nx: int
    nu: int

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """The controls ``(K, nu)``, the pre-reset states ``(K, nx)`` and ``t`` of a decision vector."""
        body = z[:-1].reshape(self.K, self.nu + self.nx)
        return body[:, : self.nu], body[:, self.nu :], float(z[-1])


def _state_row(ocp: OCP, k: int) -> int:
    """The parameter row ``evaluate`` judges the state of global sample ``k`` with (after any reset)."""
    return min(k, ocp.n_rows - 1) if ocp.time_invariant else k % ocp.N


def _transcribe(ocp: OCP, K: int, bound: float, table: np.ndarray, N: int) -> _Transcription:
    """Build the open-loop problem over ``K`` samples, parametric in the start and the noise increments.

    ``N`` is the loop's phase length (a time-invariant problem's block, where ``evaluate`` judges the
    state rows of the block's end too).

    Decisions per sample ``k``: the control ``u_k`` and the state ``z_{k+1}`` the step reaches
    (before any reset), then the slack ``t``; parameters: ``x_0`` and the increments ``w_k``.
    """
    nx, nu = ocp.nx, ocp.nu
    x0 = ca.SX.sym("x0", nx)
    w = ca.SX.sym("w", nx, K)
    dec = ca.SX.sym("z", (nu + nx) * K + 1)
    t = dec[-1]
    body = ca.reshape(dec[:-1], nu + nx, K)
    path, term = ocp.path_rows, ocp.terminal_rows
    state_rows = np.flatnonzero(~path.soft & ~path.mixed)
    mixed_rows = np.flatnonzero(~path.soft & path.mixed)
    end_rows = np.flatnonzero(~term.soft)
    zero_u = ca.DM.zeros(nu)

    g: list[ca.SX] = []
    lbg: list[np.ndarray] = []
    ubg: list[np.ndarray] = []

    def equal(expr: ca.SX) -> None:
        g.append(expr)
        lbg.append(np.zeros(expr.numel()))
        ubg.append(np.zeros(expr.numel()))

    def within(expr: ca.SX, lb: np.ndarray, ub: np.ndarray) -> None:
        """``lb - t <= expr <= ub + t`` on the finite sides."""
        lo, hi = np.isfinite(lb), np.isfinite(ub)
        if lo.any():
            g.append(expr[np.flatnonzero(lo).tolist()] + t)
            lbg.append(lb[lo])
            ubg.append(np.full(int(lo.sum()), np.inf))
        if hi.any():
            g.append(expr[np.flatnonzero(hi).tolist()] - t)
            lbg.append(np.full(int(hi.sum()), -np.inf))
            ubg.append(ub[hi])

    def rows(which: np.ndarray, lb: np.ndarray, ub: np.ndarray, values: ca.SX) -> None:
        if which.size:
            within(values[which.tolist()], lb[which], ub[which])

    x = x0
    for k in range(K):
        u, z = body[:nu, k], body[nu:, k]
        row = _state_row(ocp, k)
        if mixed_rows.size:
            rows(mixed_rows, path.lb, path.ub, ocp.path_constraints(x, u, table[row]))
        equal(z - ocp.step(x, u, table[ocp.sample_row(k)]) - w[:, k])
        x = z
        if (k + 1) % N == 0:  # a phase end (a block end of a time-invariant problem): its state before the reset
            if state_rows.size:
                rows(state_rows, path.lb, path.ub, ocp.path_constraints(z, zero_u, table[ocp.end_row]))
            if end_rows.size and not ocp.time_invariant:
                rows(end_rows, term.lb, term.ub, ocp.terminal_constraints(z, table[ocp.end_row]))
            if not ocp.time_invariant:
                x = ocp.reset(z, table[ocp.end_row])
        if state_rows.size:
            rows(state_rows, path.lb, path.ub, ocp.path_constraints(x, zero_u, table[_state_row(ocp, k + 1)]))
        if math.isfinite(bound):  # simulate stops a rollout whose state (after any reset) leaves the bound
            within(x, np.full(nx, -bound), np.full(nx, bound))
    if end_rows.size and ocp.time_invariant:
        final = ocp.horizon_layout(0, K).final_row
        if final >= 0:
            rows(end_rows, term.lb, term.ub, ocp.terminal_constraints(x, table[final]))

    G = ca.vertcat(*g) if g else ca.SX(0, 1)
    problem = {"x": dec, "p": ca.vertcat(x0, ca.vec(w)), "f": t, "g": G}
    linear = bool(ca.is_linear(G, dec)) if G.numel() else True
    if linear:
        solver = ca.qpsol("viability", "highs", problem, _LP_OPTIONS)
    else:
        solver = ca.nlpsol("viability", "ipopt", problem, _NLP_OPTIONS)
    per_sample_lb = np.concatenate([ocp.u_lb, np.full(nx, -np.inf)])
    per_sample_ub = np.concatenate([ocp.u_ub, np.full(nx, np.inf)])
    return _Transcription(
        solver=solver,
        linear=linear,
        lbx=np.concatenate([np.tile(per_sample_lb, K), [0.0]]),
        ubx=np.concatenate([np.tile(per_sample_ub, K), [np.inf]]),
        lbg=np.concatenate(lbg) if lbg else np.zeros(0),
        ubg=np.concatenate(ubg) if ubg else np.zeros(0),
        K=K,
        nx=nx,
        nu=nu,
    )


def _mid_box(ocp: OCP) -> np.ndarray:
    """The guess control: the box's centre where both sides are finite, else zero clipped into the box."""
    lb, ub = ocp.u_lb, ocp.u_ub
    finite = np.isfinite(lb) & np.isfinite(ub)
    centre = np.where(finite, (np.where(finite, lb, 0.0) + np.where(finite, ub, 0.0)) / 2, 0.0)
    return np.clip(centre, lb, ub)


def _guess(
    ocp: OCP, tr: _Transcription, x0: np.ndarray, w: np.ndarray, table: np.ndarray, bound: float, N: int
) -> np.ndarray:
    """An NLP start: the rollout of the mid-box controls (states clipped to the bound), ``t`` at zero."""
    u = _mid_box(ocp)
    x, body = x0, np.zeros((tr.K, tr.nu + tr.nx))
    lim = bound if math.isfinite(bound) else 1e6
    for k in range(tr.K):
        z = np.asarray(ocp.step(x, u, table[ocp.sample_row(k)])).ravel() + w[k]
        z = np.clip(np.nan_to_num(z, nan=0.0), -lim, lim)
        body[k] = np.concatenate([u, z])
        x = z
        if (k + 1) % N == 0 and not ocp.time_invariant:
            x = np.clip(np.asarray(ocp.reset(z, table[ocp.end_row])).ravel(), -lim, lim)
    return np.concatenate([body.ravel(), [0.0]])


def viability(
    ocp: OCP,
    x0: Any,
    n_phases: int | None = None,
    noise_scale: float = 0.0,
    seed: int | None = 0,
    *,
    duration: float | None = None,
    noise: Any = None,
    divergence_bound: float = 100.0,
    parameter_values: Any = None,
) -> Viability:
    """Whether some control in the box keeps each start within its constraints over the closed loop.

    The loop is the one :func:`~ocp_toolbox.harness.simulation.simulate` runs with the same
    arguments (``n_phases`` phases, or blocks of a time-invariant problem's horizon; the same noise
    increments; the resets at the phase ends); the constraints are those
    :func:`~ocp_toolbox.harness.evaluation.evaluate` judges, and the divergence bound. See the
    module docstring for the problem solved and what each verdict certifies.

    Parameters
    ----------
    ocp : OCP
    x0 : array_like, shape (nx,) or (B, nx)
        Start state(s).
    n_phases : int, optional
        As for ``simulate``: ``K = n_phases * ocp.N`` samples (default 1 phase, unless ``duration``).
    noise_scale : float
        Multiplies the OCP's diffusion, as for ``simulate``.
    seed : int or None
        Seed of the noise, as for ``simulate`` (rollout ``b`` draws from ``(seed, b)``). ``None``
        draws afresh, so the verdict is about draws no rollout saw: give ``noise`` instead.
    noise : ndarray, shape (B, K, nw), optional
        The standard normal draws of the rollouts, as for ``simulate``.
    duration : float, optional
        The loop's length in seconds, as for ``simulate`` (instead of ``n_phases``).
    divergence_bound : float
        The bound ``|x_i| <= divergence_bound`` of ``simulate`` (``inf``: none).
    parameter_values : array_like, optional
        The plant's parameter table (default the OCP's own).

    Returns
    -------
    Viability

    Raises
    ------
    InvalidInputError
        For something other than an OCP, a start of the wrong shape or not finite, a number of
        phases that is not a positive integer, a negative noise scale or divergence bound, or
        draws of the wrong shape.
    """
    if not isinstance(ocp, OCP):
        raise InvalidInputError(f"viability expects an ocp_toolbox.OCP; got {type(ocp).__name__}.")
    X0 = ocp.check_state(x0, batch=True)
    X0 = X0.reshape(1, -1) if X0.ndim == 1 else X0
    P, N = loop_blocks(ocp, n_phases, duration)
    if isinstance(noise_scale, bool) or not isinstance(noise_scale, (int, float, np.floating, np.integer)):
        raise InvalidInputError(f"noise_scale must be a non-negative number; got {noise_scale!r}.")
    if not math.isfinite(noise_scale) or noise_scale < 0:
        raise InvalidInputError(f"noise_scale must be a non-negative number; got {noise_scale!r}.")
    if isinstance(divergence_bound, bool) or not isinstance(divergence_bound, (int, float, np.floating, np.integer)):
        raise InvalidInputError(f"divergence_bound must be a positive number (inf: none); got {divergence_bound!r}.")
    bound = float(divergence_bound)
    if not bound > 0:
        raise InvalidInputError(f"divergence_bound must be a positive number (inf: none); got {divergence_bound!r}.")
    B, K = X0.shape[0], P * N
    table = np.asarray(ocp.check_parameter_values(parameter_values))
    # The increments simulate adds: the draws scaled by the diffusion, noise_scale and sqrt(dt).
    sigma = ocp.diffusion * float(noise_scale) * np.sqrt(ocp.dt)
    draws = None
    if noise is not None:
        draws = np.asarray(noise, dtype=float)
        if draws.shape != (B, K, ocp.nw):
            raise InvalidInputError(f"noise must have shape (B, K, nw) = {(B, K, ocp.nw)}; got {draws.shape}.")
        if not np.isfinite(draws).all():
            raise InvalidInputError("noise must be finite.")
    elif noise_scale > 0 and np.any(sigma):
        draws = draw_noise(seed, B, K, ocp.nw)
    W = np.zeros((B, K, ocp.nx)) if draws is None else draws @ sigma.T

    key = (K, N, bound, table.shape, table.tobytes())
    tr = _TRANSCRIPTIONS.get(ocp, key, lambda: _transcribe(ocp, K, bound, table, N))
    plan = np.full((B, K, ocp.nu), np.nan)
    t_star = np.full(B, np.nan)
    status: list[str] = []
    for b in range(B):
        args: dict[str, Any] = dict(p=np.concatenate([X0[b], W[b].ravel()]), lbx=tr.lbx, ubx=tr.ubx)
        args.update(lbg=tr.lbg, ubg=tr.ubg)
        if not tr.linear:
            args["x0"] = _guess(ocp, tr, X0[b], W[b], table, bound, N)
        try:
            sol = tr.solver(**args)
            stats = tr.solver.stats()
        except RuntimeError as exc:  # a solver that raises despite error_on_fail: unknown, not guessed
            status.append(f"failed: {exc}")
            continue
        status.append(str(stats.get("return_status", "unknown")))
        if not stats.get("success", False):
            continue
        u, _, t = tr.split(np.asarray(sol["x"]).ravel())
        if np.isfinite(u).all() and math.isfinite(t):
            plan[b] = np.clip(u, ocp.u_lb, ocp.u_ub)
            t_star[b] = max(t, 0.0)

    verdict: list[bool | None] = [None] * B
    within = np.isfinite(t_star) & (t_star <= VIOLATION_TOLERANCE)
    if within.any():  # a plan within the tolerance is a certificate only once it replays as a success
        idx = np.flatnonzero(within)
        picked = None if draws is None else draws[idx]
        replayed = _replay(ocp, X0[idx], plan[idx], (P, N), noise_scale, picked, bound, table)
        for b, ok in zip(idx, replayed):
            verdict[b] = True if ok else None
    if tr.linear:
        for b in np.flatnonzero(np.isfinite(t_star) & (t_star > VIOLATION_TOLERANCE)):
            verdict[b] = False
    return Viability(
        recoverable=verdict,
        min_violation=t_star,
        plan=plan,
        status=status,
        method="lp" if tr.linear else "nlp",
        tolerance=VIOLATION_TOLERANCE,
        n_samples=K,
        divergence_bound=bound,
    )


class _Plan:
    """The open-loop controller of a batch of plans: sample ``k``'s controls of every rollout."""

    name = "viability plan"

    def __init__(self, plan: np.ndarray) -> None:
        self.plan = plan

    def __call__(self, x: np.ndarray, k: int) -> np.ndarray:
        return self.plan[:, k]


def _replay(
    ocp: OCP,
    X0: np.ndarray,
    plan: np.ndarray,
    blocks: tuple[int, int],
    noise_scale: float,
    draws: np.ndarray | None,
    bound: float,
    table: np.ndarray,
) -> list[bool]:
    """Whether each plan, simulated on its rollout's noise and judged by ``evaluate``, succeeds."""
    scale = noise_scale if draws is not None else 0.0  # no draws: no noise (the seed is never drawn from here)
    P, N = blocks
    loop = {"n_phases": P} if N == ocp.N else {"duration": P * N * ocp.dt}  # the loop the check ran over
    traj = simulate(
        ocp,
        _Plan(plan),
        X0,
        noise_scale=scale,
        seed=None,
        noise=draws,
        divergence_bound=bound,
        parameter_values=table,
        **loop,
    )
    return evaluate(ocp, traj, table)["rollout_success"]
