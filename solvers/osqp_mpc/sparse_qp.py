"""The multiple-shooting QP of a linearisation, solved by HPIPM through ``casadi.conic`` (``qp_solver="hpipm"``).

Beside the condensed dense QP (:mod:`~solvers.osqp_mpc.sqp_condense`), the structure-exploiting
path: the states and controls of every stage are the QP's variables, ``z = (x_0, u_0, x_1, u_1,
..., x_H)``, the linearised model ``x_{k+1} = A_k x_k + B_k u_k + c_k`` (the reset folded in where a
phase ends) its equality rows, and HPIPM's Riccati-based interior point solves it in time linear in
the horizon. CasADi's interface asks for that order, the rows ``[gap_0, rows_0, gap_1, rows_1, ...]``
and matrices whose sparsity shows the blocks; it interfaces no slack variables, so every row is a
stage's row on its own ``(x_k, u_k)``: the mixed rows as they are, the rows on ``x_{k+1}`` (the state
rows, the terminal rows on a phase end's value ``y_k`` and on ``x_H``) through the linearised step.

The QP is the condensed one's in other coordinates (absolute ones, as
:func:`~solvers.osqp_mpc.sqp_condense.condense_model` writes it, from the same helpers), so both
give the same plan. What HPIPM cannot pose, the driver gives to the condensed path: declared soft
rows are refused when the solver is built (:func:`refusal`), and a QP that HPIPM does not solve (an
infeasible linearisation, a Hessian whose Riccati blocks are not positive definite) is condensed and
solved there, with its soft fallback and regularisation.

CasADi's interface bounds every variable (``nbx = nx``, ``nbu = nu``) and puts an infinite bound at
its option ``inf``: at its default 1e8 HPIPM's mode ``"speed"`` stopped at residuals 1e-8 with
controls 3e-5 away from an exact active-set answer on a 15-state chain of masses, and at 1e-10 hit its
iteration limit; with the bound at 1e4 (here: 1e4 times the plan's largest magnitude) it converged in
11 iterations to 6e-9 (``benchmarks/bench_qp_structure.py``).
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from ocp_toolbox.contract.status import Status
from ocp_toolbox.model.problem import OCP

from .sqp_condense import HorizonRows, affine_steps, batched_matvec, quadratic_model

__all__ = ["SparseStageQP", "refusal", "HPIPM_STATUS"]

#: HPIPM's return codes (``hpipm_common.h``) as the shared table reads them.
HPIPM_STATUS = {0: Status.SOLVED, 1: Status.ITERATION_LIMIT, 2: Status.NUMERICAL_ERROR, 3: Status.NUMERICAL_ERROR}
_TOL = 1e-10  # HPIPM's residual tolerances (stationarity, equalities, inequalities, complementarity)
_MAX_ITER = 100
_bmv = batched_matvec


_INF = 1e4  # times the plan's largest magnitude: CasADi's stand-in for an infinite bound (see the module notes)


def refusal(ocp: OCP) -> str:
    """Why ``qp_solver="hpipm"`` cannot pose ``ocp``'s QPs (``""`` where it can)."""
    soft = np.flatnonzero(ocp.path_rows.soft).size + np.flatnonzero(ocp.terminal_rows.soft).size
    if soft:
        return (
            f"qp_solver='hpipm' poses hard rows only (CasADi's HPIPM interface has no slack variables), and "
            f"{ocp.name!r} declares {soft} soft row(s); use qp_solver='daqp' (or 'auto')"
        )
    if not ca.has_conic("hpipm"):  # pragma: no cover - CasADi's wheels ship it
        return "qp_solver='hpipm' needs CasADi's hpipm plugin, which this CasADi build lacks; use qp_solver='daqp'"
    return ""


class SparseStageQP:
    """HPIPM on the stage-wise QP of one phase offset's linearisations (the sparsity fixed by the layout).

    Parameters
    ----------
    ocp : OCP
    horizon : int
    layout : HorizonLayout
        The offset's horizon rule (where the resets and terminal charges fall).
    rows : HorizonRows
        The rows imposed (a finite bound).
    settings : mapping, optional
        HPIPM's own settings (``solver_options``), over the defaults here (mode ``"speed"``, residual
        tolerances 1e-10, 100 iterations).
    """

    def __init__(self, ocp: OCP, horizon: int, layout: Any, rows: HorizonRows, settings: Any = None) -> None:
        self.ocp, self.H, self.layout, self.rows = ocp, int(horizon), layout, rows
        self.settings = {"mode": "speed", "iter_max": _MAX_ITER, **{f"res_{c}_max": _TOL for c in "gbdm"}}
        self.settings.update(dict(settings or {}))
        nx, nu, H = ocp.nx, ocp.nu, self.H
        self.nz = nz = nx + nu
        self.n = H * nz + nx
        self.charged = np.flatnonzero(layout.terminal_row >= 0)
        self.final = bool(layout.final_row >= 0 and rows.terminal.size > 0)
        nm, ns, nt = rows.mixed.size, rows.state.size, rows.terminal.size
        nc = self.charged.size if nt else 0
        # Each stage's rows, in this order: mixed on (x_k, u_k), state rows on x_{k+1}, terminal rows on y_k where
        # a phase ends, the final terminal rows on x_H (stage H - 1). Their values come grouped by kind (every
        # stage's mixed rows, then every stage's state rows, ...): the flat layouts below, filled with whole-array
        # operations; fixed index maps put them where the stage order wants them.
        extra = np.zeros(H, dtype=int)
        if nc:
            extra[self.charged] += nt
        if self.final:
            extra[H - 1] += nt
        self.ng = [int(v) for v in nm + ns + extra] + [0]
        self.m = H * nx + int(sum(self.ng))
        # Flat value layout of the constraint matrix: the steps [A_k B_k], the -I entry, the row blocks by kind.
        at_step, at_eye = 0, H * nx * nz
        at_mixed = at_eye + 1
        at_state = at_mixed + H * nm * nz
        at_term = at_state + H * ns * nz
        at_final = at_term + nc * nt * nz
        self._n_values = at_final + (nt * nz if self.final else 0)
        # ... and of the rows' constants: mixed, state, terminal, final.
        c_state, c_term = H * nm, H * nm + H * ns
        c_final = c_term + nc * nt
        src = np.full((self.m, self.n), -1, dtype=np.int64)
        gap_rows, con_rows, con_src = [], [], []
        path, term = ocp.path_rows, ocp.terminal_rows
        lb, ub = [], []
        r = 0
        grid = np.arange(nx * nz).reshape(nx, nz)
        for k in range(H):
            cols = slice(k * nz, (k + 1) * nz)
            src[r : r + nx, cols] = at_step + k * nx * nz + grid
            src[r : r + nx, (k + 1) * nz : (k + 1) * nz + nx][np.diag_indices(nx)] = at_eye
            gap_rows.append(np.arange(r, r + nx))
            r += nx
            blocks = [(nm, at_mixed + k * nm * nz, k * nm, path, rows.mixed)]
            blocks.append((ns, at_state + k * ns * nz, c_state + k * ns, path, rows.state))
            if nc and k in self.charged:
                c = int(np.flatnonzero(self.charged == k)[0])
                blocks.append((nt, at_term + c * nt * nz, c_term + c * nt, term, rows.terminal))
            if self.final and k == H - 1:
                blocks.append((nt, at_final, c_final, term, rows.terminal))
            for count, at, c_at, which, idx in blocks:
                if not count:
                    continue
                src[r : r + count, cols] = at + np.arange(count * nz).reshape(count, nz)
                con_rows.append(np.arange(r, r + count))
                con_src.append(np.arange(c_at, c_at + count))
                lb.append(which.lb[idx])
                ub.append(which.ub[idx])
                r += count
        self._gap_rows = np.concatenate(gap_rows)
        self._con_rows = np.concatenate(con_rows) if con_rows else np.zeros(0, dtype=int)
        self._con_src = np.concatenate(con_src) if con_src else np.zeros(0, dtype=int)
        self._row_lb = np.concatenate(lb) if lb else np.zeros(0)
        self._row_ub = np.concatenate(ub) if ub else np.zeros(0)
        pattern = np.zeros((self.n, self.n))
        for k in range(H + 1):
            size = nz if k < H else nx
            pattern[k * nz : k * nz + size, k * nz : k * nz + size] = 1.0
        self.h_sparsity = ca.sparsify(ca.DM(pattern)).sparsity()
        self.a_sparsity = ca.sparsify(ca.DM((src >= 0).astype(float))).sparsity()
        rows_h, cols_h = _nonzeros(self.h_sparsity)
        k_h = rows_h // nz  # block-diagonal: the stage of the row is the stage of the column
        self._h_src = k_h * nz * nz + (rows_h - k_h * nz) * nz + (cols_h - k_h * nz)  # into hess (H + 1, nz, nz)
        rows_a, cols_a = _nonzeros(self.a_sparsity)
        self._a_src = src[rows_a, cols_a]
        self._values = np.empty(self._n_values)
        self._values[at_eye] = -1.0
        self._layout_at = (at_step, at_eye, at_mixed, at_state, at_term, at_final)
        self._solvers: dict[float, ca.Function] = {}
        self.lbx, self.ubx = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        for k in range(H):
            self.lbx[k * nz + nx : (k + 1) * nz] = ocp.u_lb
            self.ubx[k * nz + nx : (k + 1) * nz] = ocp.u_ub

    def _solver(self, inf: float) -> ca.Function:
        """The conic of stand-in bound ``inf`` (a power of ten: few distinct ones are ever built).

        Called with ``DM`` arguments. (Through its buffer interface, CasADi 3.8's HPIPM conic answered the
        cart-pole's third SQP subproblem 5e-4 away from its plain call on the same data, and wrapped in an
        MX function of dense vectors it crashed: the plain call is the one used.)
        """
        fn = self._solvers.get(inf)
        if fn is None:
            H, nx, nu = self.H, self.ocp.nx, self.ocp.nu
            opts = {
                "N": H,
                "nx": [nx] * (H + 1),
                "nu": [nu] * H + [0],
                "ng": self.ng,
                "inf": inf,
                "error_on_fail": False,
                "hpipm": self.settings,
            }
            fn = ca.conic("osqp_mpc_hpipm", "hpipm", {"h": self.h_sparsity, "a": self.a_sparsity}, opts)
            self._solvers[inf] = fn
        return fn

    def assemble(self, st: Any, nd: Any, X: np.ndarray, U: np.ndarray) -> dict[str, Any]:
        """The QP's data about the plan ``(X, U)`` (all but the start, which :meth:`solve` fixes)."""
        H, nx = self.H, self.ocp.nx
        layout, rows = self.layout, self.rows
        A_hat, B_hat, c_hat, c0 = affine_steps(st, X, U, layout.reset, nx)
        zbar = np.concatenate([X[:H], U], axis=1)
        hess, lin = quadratic_model(st, nd, X, zbar, c0, layout)
        step = np.concatenate([A_hat, B_hat], axis=2)  # x_{k+1} as a map of z_k, c_hat aside: (H, nx, nz)
        values = self._values
        at_step, _, at_mixed, at_state, at_term, at_final = self._layout_at
        values[at_step : at_step + step.size] = step.ravel()
        consts = []
        if rows.mixed.size:
            J = st.mixed_jac
            values[at_mixed : at_mixed + J.size] = J.ravel()
            consts.append(st.mixed - _bmv(J, zbar))
        if rows.state.size:
            J = nd.state_jac[1:]
            values[at_state : at_state + J.shape[0] * J.shape[1] * self.nz] = np.matmul(J, step).ravel()
            consts.append(_bmv(J, c_hat) + nd.state[1:] - _bmv(J, X[1:]))
        if rows.terminal.size and self.charged.size:
            ch = self.charged
            J = st.term_rows_jac[ch]
            G = np.matmul(J, st.jac[ch])  # on y_k = A x_k + B u_k + c0_k, before the reset
            values[at_term : at_term + G.size] = G.ravel()
            consts.append(_bmv(J, c0[ch]) + st.term_rows[ch] - _bmv(J, st.y[ch]))
        if self.final:
            J = nd.term_rows_jac[H]
            G = J @ step[H - 1]
            values[at_final : at_final + G.size] = G.ravel()
            consts.append((J @ c_hat[H - 1] + nd.term_rows[H] - J @ X[H])[None])
        lba = np.empty(self.m)
        lba[self._gap_rows] = -c_hat.ravel()
        uba = lba.copy()
        if self._con_rows.size:
            const = np.concatenate([c.ravel() for c in consts])[self._con_src]
            lba[self._con_rows] = self._row_lb - const
            uba[self._con_rows] = self._row_ub - const
        g = np.concatenate([lin[:H].ravel(), lin[H, :nx]])
        h_nz, a_nz = hess.ravel()[self._h_src], values[self._a_src]
        scale = max(1.0, float(np.abs(X).max(initial=0.0)), float(np.abs(U).max(initial=0.0)))
        return {
            "h": ca.DM(self.h_sparsity, h_nz),
            "a": ca.DM(self.a_sparsity, a_nz),
            "g": g,
            "lba": lba,
            "uba": uba,
            "inf": _INF * 10.0 ** np.ceil(np.log10(scale)),
            "finite": bool(np.isfinite(h_nz).all() and np.isfinite(a_nz).all() and np.isfinite(g).all()),
        }

    def solve(self, data: dict[str, Any], x0: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, Status, dict]:
        """The plan ``(X, U)`` of the QP ``data`` from ``x0`` (``None`` unless HPIPM solved it), status, stats."""
        nx, nu, nz, H = self.ocp.nx, self.ocp.nu, self.nz, self.H
        if not data["finite"]:
            return None, None, Status.NUMERICAL_ERROR, {"iterations": 0, "solver_status": "not finite"}
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        lbx[:nx] = ubx[:nx] = x0
        fn = self._solver(data["inf"])
        t0 = time.perf_counter()
        out = fn(h=data["h"], g=data["g"], a=data["a"], lba=data["lba"], uba=data["uba"], lbx=lbx, ubx=ubx)
        seconds = time.perf_counter() - t0
        z = np.asarray(out["x"]).ravel()
        raw = fn.stats()
        code = int(raw.get("return_status", -1)) if not isinstance(raw.get("return_status"), str) else -1
        status = HPIPM_STATUS.get(code, Status.NUMERICAL_ERROR)
        stats = {"iterations": int(raw.get("iter_count", 0)), "solver_status": f"hpipm {code}", "solver_time": seconds}
        if not status.success or not np.isfinite(z).all():
            return None, None, status if not status.success else Status.NUMERICAL_ERROR, stats
        stages = z[: H * nz].reshape(H, nz)
        X = np.concatenate([stages[:, :nx], z[H * nz :][None]])
        U = np.ascontiguousarray(stages[:, nx:]).reshape(H, nu)
        return X, np.clip(U, self.ocp.u_lb, self.ocp.u_ub), status, stats


def _nonzeros(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each structural nonzero of ``sp`` in CasADi's (column-major) order."""
    cols = np.repeat(np.arange(sp.size2()), np.diff(np.asarray(sp.colind())))
    return np.asarray(sp.row()), cols
