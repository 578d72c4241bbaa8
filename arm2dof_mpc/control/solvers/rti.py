# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Real-time iteration: one Gauss-Newton SQP step per sample on a structure-exploiting QP.

Each SQP step linearises the shared `MultipleShooting` NLP at the current iterate and solves

    min  1/2 dz' H dz + grad_f' dz
    s.t. lbg - g(z) <= J dz <= ubg - g(z),   lbz - z <= dz <= ubz - z

with HPIPM (Riccati-based interior point, linear in N). HPIPM wants stage k to hold a state
x'_k and a control u'_k, the dynamics as x'_{k+1} = A x'_k + B u'_k + b and every other
constraint of stage k as C x'_k + D u'_k, so the QP orders the NLP's variables as

    x'_k = [x_k, u_{k-1} (only with a torque-rate weight, k >= 1), s_N (k = N)]
    u'_k = [u_k, s_k, s_N copy (k = N - 1)]

with copy rows u_k - u'_{k+1} = 0 and s_N copy - s_N = 0 next to the gap rows (the
casadi HPIPM interface allows no control on stage N, and the rate term couples u_{k-1} and
u_k across stages). The initial-state constraint x_0 = x_init becomes a bound on x_0.

H is the Hessian of the cost (Gauss-Newton: the cost is quadratic, so this drops only the
curvature of the constraints and is positive semi-definite) plus a small diagonal, or the
Hessian of the Lagrangian ('exact', regularised the same way). A warm call (multipliers
given) takes one full step from the shifted previous solution, as real-time iteration
does; a cold call (no multipliers, or a `warm=False` solver) iterates SQP with a
backtracking line search on the L1 merit function until the step and the constraint
violation are below `tol`, or to an acceptable level (see ACCEPT_*).

Gauss-Newton and HPIPM are the measured choices (doc/design.md, Solvers: why these).
"""

from __future__ import annotations

import math
import time
from typing import Any

from arm2dof_mpc.config import HESSIANS
from arm2dof_mpc.control.model import NU
from arm2dof_mpc.control.problem.stage_layout import StageLayout
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers import jit_cache
from arm2dof_mpc.control.solvers.result import failed_result, SolveResult
from arm2dof_mpc.errors import ConfigError, last_line, SolverError
import casadi as ca
import numpy as np

__all__ = ['RtiSolver', 'StageQp', 'QP_SOLVERS', 'HESSIANS', 'qp_residuals']

QP_SOLVERS = ('hpipm',)
QP_INF = 1e3        # HPIPM bounds every variable; infinite bounds become +-QP_INF (1e8 stalls)
# chosen by measurement on closed-loop RTI QPs (400 at N = 20, far and near objects; 42 at
# N = 100, dt = 0.02 s, with noise): mu0 = 1e3 (the cost is scaled by Q = 1e3 and the slack
# weight 1e4) and tolerances 1e-6 took 7 (N = 20) and 6 (N = 100) IPM iterations (median; max
# 18) in every mode against 8-10 with the default mu0; 'speed' stalled at the iteration limit
# on 2 of the N = 100 QPs that 'robust' solved in 10-11, at the same time per iteration
HPIPM_OPTIONS = {'mode': 'robust', 'mu0': 1e3, 'iter_max': 100, 'res_g_max': 1e-6,
                 'res_b_max': 1e-6, 'res_d_max': 1e-6, 'res_m_max': 1e-6}
REGULARISATION = 1e-6   # added to the Hessian diagonal (slack directions have no curvature)
ACCEPT_VIOL, ACCEPT_DECREASE, ACCEPT_ITER = 1e-4, 1e-6, 5   # cold SQP: acceptable level
# a QP solution is accepted when its primal, dual and complementarity residuals are below
# these (absolute; converged HPIPM solutions have < 2e-6, unconverged ones > 1e-2)
QP_KKT_TOL = np.array([1e-6, 1e-4, 1e-4])


def qp_residuals(H, g, J, lba, uba, lbx, ubx, dz, lam_a, lam_x, lib: Any = np) -> Any:
    """
    (primal, dual, complementarity) residuals of a QP solution, numpy or CasADi (`lib`).

    The QP is min 1/2 dz' H dz + g' dz s.t. lba <= J dz <= uba, lbx <= dz <= ubx with the
    multipliers lam_a, lam_x (CasADi's signs); an active multiplier on an infinite bound
    counts as QP_INF away.
    """
    far = QP_INF
    if lib is ca:
        mul, fmax, fmin = ca.mtimes, ca.fmax, ca.fmin
        cat, mmax = ca.vertcat, ca.mmax
        norm_inf = ca.norm_inf
    else:
        mul, fmax, fmin = np.matmul, np.maximum, np.minimum
        cat, mmax = (lambda *a: np.concatenate(a)), (lambda a: np.max(a, initial=0.0))
        norm_inf = (lambda a: np.max(np.abs(a), initial=0.0))
    Jdz = mul(J, dz)
    prim = mmax(cat(fmax(lba - Jdz, 0), fmax(Jdz - uba, 0), fmax(lbx - dz, 0),
                    fmax(dz - ubx, 0)))
    dual = norm_inf(mul(H, dz) + g + mul(J.T, lam_a) + lam_x)
    comp = mmax(cat(fmax(lam_a, 0) * fmin(uba - Jdz, far) + fmax(-lam_a, 0) * fmin(Jdz - lba, far),
                    fmax(lam_x, 0) * fmin(ubx - dz, far) + fmax(-lam_x, 0) * fmin(dz - lbx, far)))
    return cat(prim, dual, comp) if lib is ca else np.array([prim, dual, comp])


class StageQp(StageLayout):
    """The stage-wise QP of one SQP step: the layout, its CasADi functions and the QP solver."""

    def __init__(self, ocp: MultipleShooting, rate: bool, hessian: str, qp_solver: str,
                 qp_options: dict, jit: bool) -> None:
        super().__init__(ocp, rate)
        self._functions(hessian, jit)
        self._solver(qp_solver, qp_options)

    # ---- CasADi functions ----
    def _functions(self, hessian: str, jit: bool) -> None:
        """QP data, the step through the QP solver, and cost and constraints for the merit."""
        ocp = self.ocp
        N = self.N
        z = ca.SX.sym('z', self.nz)
        p = ocp.p
        r_rate = ocp.layout.sym['r_rate']      # weight on torque changes
        w = ca.SX.zeros(ocp.nw)
        w[self.w_of_z.tolist()] = z[self.z_orig.tolist()]
        # the torque-rate term couples u_{k-1} and u_k across stages: drop it here (this QP
        # serves only r_rate = 0 then) or add it again on the stage-local copy of u_{k-1}
        f = ca.substitute(ocp.f, r_rate, ca.DM.zeros(NU))
        nlp = ca.Function('nlp', [ocp.w, p], [f, ocp.g])
        f, g = nlp(w, p)
        if self.rate:
            u_prev = ocp.layout.sym['u_prev']  # [N m] torque applied before u_0
            for k in range(N):
                u_k = w[ocp.u_index[k]]
                before = u_prev if k == 0 else z[self.zu_prev[k]]
                f += 0.5 * ca.dot(r_rate, (u_k - before) ** 2)
        c = ca.SX.zeros(self.nc)
        c[self.c_orig.tolist()] = g[self.g_of_c.tolist()]
        copy_rows = np.flatnonzero(np.isin(np.arange(self.nc), self.c_orig, invert=True))
        # copy rows in stage order: their z entries (original then copy, per stage block)
        c[copy_rows.tolist()] = self.copy_residuals(z)
        lam_c = ca.SX.sym('lam_c', self.nc)
        J = ca.jacobian(c, z)
        grad_f = ca.gradient(f, z)
        if hessian == 'gauss-newton':
            H = ca.hessian(f, z)[0]
        else:
            H = ca.hessian(f + ca.dot(lam_c, c), z)[0]
        H = H + REGULARISATION * ca.DM.eye(self.nz)
        self.lin = ca.Function('rti_lin', [z, p, lam_c], [H, grad_f, J, c, f])
        self.fc = ca.Function('rti_fc', [z, p], [f, c])
        if jit:  # compiled once per problem and cached on disk
            self.lin = jit_cache.function(self.lin)
            self.fc = jit_cache.function(self.fc)
        self.H_sp = H.sparsity()
        self.J_sp = J.sparsity()

    def _solver(self, name: str, qp_options: dict) -> None:
        """Build the QP solver on the stage-wise sparsity and one MX function for a whole step."""
        # error_on_fail stays off: inside an MX function a failing solver prints every input
        # to stderr; the step checks the QP's KKT conditions itself instead (see below)
        opts: dict = {'error_on_fail': False, 'print_time': False}
        hp = dict(HPIPM_OPTIONS)
        hp.update(qp_options)
        opts.update({'N': self.N, 'nx': self.nx_stage, 'nu': self.nu_stage + [0],
                     'ng': self.ng_stage, 'inf': QP_INF, 'hpipm': hp})
        try:
            self.conic = ca.conic('rti_qp', name, {'h': self.H_sp, 'a': self.J_sp}, opts)
        except RuntimeError as exc:
            raise SolverError(f'cannot build the {name} QP solver: {last_line(exc)}') from None
        z = ca.MX.sym('z', self.nz)
        p = ca.MX.sym('p', self.ocp.p.numel())
        lam_c = ca.MX.sym('lam_c', self.nc)
        lbz = ca.MX.sym('lbz', self.nz)
        ubz = ca.MX.sym('ubz', self.nz)
        H, grad_f, J, c, f = self.lin(z, p, lam_c)
        lba, uba, lbx, ubx = self.lbc - c, self.ubc - c, lbz - z, ubz - z
        sol = self.conic(h=H, g=grad_f, a=J, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        dz, lam_a, lam_x = sol['x'], sol['lam_a'], sol['lam_x']
        # ---- KKT residuals of the QP solution (the solver's own flag is not reachable) ----
        kkt = qp_residuals(H, grad_f, J, lba, uba, lbx, ubx, dz, lam_a, lam_x, ca)
        f1, c1 = self.fc(z + dz, p)
        self.step = ca.Function('rti_step', [z, p, lam_c, lbz, ubz],
                                [dz, lam_a, lam_x, f, c, ca.dot(grad_f, dz), f1, c1, kkt])


class RtiSolver:
    """SQP on a MultipleShooting problem: one step per warm call, iterated when cold."""

    def __init__(self, ocp: MultipleShooting, *, warm: bool = True, max_iter: int = 100,
                 max_wall_time: float | None = None, tol: float = 1e-6, jit: bool = False,
                 print_level: int = 0, qp_solver: str = 'hpipm',
                 hessian: str = 'gauss-newton', qp_options: dict | None = None,
                 steps: int = 1) -> None:
        if qp_solver not in QP_SOLVERS:
            raise ConfigError(f'rti qp_solver = {qp_solver!r}: allowed: {", ".join(QP_SOLVERS)}')
        if hessian not in HESSIANS:
            raise ConfigError(f'rti hessian = {hessian!r}: allowed: {", ".join(HESSIANS)}')
        self.ocp = ocp
        self.warm = warm
        self.max_iter = int(max_iter)
        self.max_wall_time = max_wall_time
        self.tol = float(tol)
        self.steps = max(1, int(steps))     # full SQP steps per warm call (RTI: 1)
        self._build = {'hessian': hessian, 'qp_solver': qp_solver,
                       'qp_options': qp_options or {}, 'jit': jit}
        self._qps: dict[bool, StageQp] = {}
        self._qp(False)   # without the torque-rate weight (the paper's cost); the other lazily

    def _qp(self, rate: bool) -> StageQp:
        if rate not in self._qps:
            self._qps[rate] = StageQp(self.ocp, rate, **self._build)
        return self._qps[rate]

    def solve(self, w0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None = None,
              lam_g0: np.ndarray | None = None) -> SolveResult:
        """One SQP step when warm (multipliers given), SQP iterations to tol when cold."""
        t0 = time.perf_counter()
        p = np.asarray(p, float).ravel()
        w0 = np.asarray(w0, float).ravel()
        if not (np.all(np.isfinite(w0)) and np.all(np.isfinite(p))):
            return self._failed('non-finite guess or parameters', t0)
        qp = self._qp(bool(np.any(self.ocp.layout.get(p, 'r_rate') != 0)))
        z = qp.to_z(w0)
        lam_c = np.zeros(qp.nc)
        if lam_g0 is not None:
            lam_c[qp.c_orig] = np.asarray(lam_g0, float).ravel()[qp.g_of_c]
        return self._iterate(qp, p, z, lam_c, np.zeros(qp.nz), bounds=qp.bounds(p),
                             one_step=self.warm and lam_g0 is not None, t0=t0)

    def _iterate(self, qp: StageQp, p, z, lam_c, lam_z, *, bounds, one_step: bool,
                 t0: float) -> SolveResult:
        """SQP iterations from z (one full step each when warm) until a stopping test."""
        lbz, ubz = bounds
        iters = 0
        acceptable_run = 0   # consecutive iterations that met the acceptable level
        while True:
            try:
                dz, lam_a, lam_x, f0, c0, df, f1, c1, kkt = qp.step(z, p, lam_c, lbz, ubz)
            except RuntimeError as exc:
                return self._failed(f'QP error: {last_line(exc)}', t0, iters + 1)
            iters += 1
            dz = dz.full().ravel()
            kkt = kkt.full().ravel()
            if not (np.all(np.isfinite(dz)) and np.all(kkt <= QP_KKT_TOL)):
                # the iterate before the failed step (finite: a cold start may resume there)
                why = ('QP failed: KKT residuals (primal, dual, complementarity) '
                       f'{kkt[0]:.1e}, {kkt[1]:.1e}, {kkt[2]:.1e}')
                return self._result(qp, z, lam_z, lam_c, float(f0), c0.full().ravel(), why,
                                    False, iters, t0)
            lam_a = lam_a.full().ravel()
            lam_x = lam_x.full().ravel()
            if one_step:
                z = np.clip(z + dz, lbz, ubz)
                lam_c, lam_z = lam_a, lam_x
                if iters < self.steps:
                    continue
                f, c = float(f1), c1.full().ravel()
                return self._result(qp, z, lam_z, lam_c, f, c, 'rti_step', True, iters, t0)
            alpha, f, c = self._line_search(qp, z, dz, p, float(f0), c0.full().ravel(),
                                            float(df), float(f1), c1.full().ravel(), lam_a)
            z = np.clip(z + alpha * dz, lbz, ubz)
            lam_c = lam_c + alpha * (lam_a - lam_c)
            lam_z = lam_z + alpha * (lam_x - lam_z)
            viol = float(qp.violation(c).max()) if c.size else 0.0
            # acceptable (as IPOPT's acceptable level): the constraints met to ACCEPT_VIOL
            # and the QP model promising less than ACCEPT_DECREASE (relative) of the cost,
            # ACCEPT_ITER times in a row; Gauss-Newton converges only linearly on long
            # horizons (the costates' curvature is left out), so this ends the cold solve
            acceptable_run = acceptable_run + 1 if viol < ACCEPT_VIOL and -float(
                df) < ACCEPT_DECREASE * max(1.0, abs(f)) else 0
            status = self._stop(float(np.max(np.abs(dz))), viol, acceptable_run, iters, t0)
            if status is not None:
                return self._result(qp, z, lam_z, lam_c, f, c, status,
                                    status in ('Solve_Succeeded', 'Solved_To_Acceptable_Level'),
                                    iters, t0)

    def _stop(self, step: float, viol: float, acceptable_run: int, iters: int,
              t0: float) -> str | None:
        """Return the status a cold SQP stops with after an iteration (None: go on)."""
        if step < self.tol and viol < self.tol:
            return 'Solve_Succeeded'
        if acceptable_run >= ACCEPT_ITER:
            return 'Solved_To_Acceptable_Level'
        if iters >= self.max_iter:
            return 'Maximum_Iterations_Exceeded'
        if self.max_wall_time is not None and time.perf_counter() - t0 > self.max_wall_time:
            return 'Maximum_WallTime_Exceeded'
        return None

    def _line_search(self, qp: StageQp, z, dz, p, f0, c0, df, f1, c1, lam_a):
        """Backtracking (Armijo) on the L1 merit f + sigma * sum(violation)."""
        sigma = 1.0 + 1.1 * float(np.max(np.abs(lam_a)))
        v0 = float(qp.violation(c0).sum())
        phi0 = f0 + sigma * v0
        slope = min(df - sigma * v0, 0.0)     # directional derivative of the merit (model)
        alpha = 1.0
        f, c = f1, c1
        while True:
            if f + sigma * float(qp.violation(c).sum()) <= phi0 + 1e-4 * alpha * slope:
                return alpha, f, c
            if alpha < 1e-3:
                return alpha, f, c
            alpha *= 0.5
            fa, ca_ = qp.fc(z + alpha * dz, p)
            f, c = float(fa), ca_.full().ravel()

    def _result(self, qp: StageQp, z, lam_z, lam_c, f, c, status, ok, iters, t0
                ) -> SolveResult:
        """Map the stage-wise vectors back to the NLP ordering."""
        ocp = self.ocp
        w = qp.to_w(z)
        lam_x = np.zeros(ocp.nw)
        lam_x[qp.w_of_z] = lam_z[qp.z_orig]
        lam_g = np.zeros(ocp.ng)
        lam_g[qp.g_of_c] = lam_c[qp.c_orig]
        # the bounds on x_0 and the terminal states are the init and terminal rows
        lam_g[qp.fixed_rows] = lam_z[qp.fixed_z]
        lam_x[qp.w_of_z[np.searchsorted(qp.z_orig, qp.fixed_z)]] = 0.0
        finite = bool(np.all(np.isfinite(w)) and np.all(np.isfinite(c)) and math.isfinite(f))
        viol = float(qp.violation(c).max()) if finite and c.size else math.nan
        return SolveResult(w, lam_x, lam_g, f, status, ok and finite, iters,
                           time.perf_counter() - t0, viol)

    def _failed(self, why: str, t0: float, iters: int = 0) -> SolveResult:
        return failed_result(self.ocp, why, time.perf_counter() - t0, iters)
