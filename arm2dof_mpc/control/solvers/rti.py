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

from dataclasses import dataclass
import math
import time

from arm2dof_mpc.config import HESSIANS
from arm2dof_mpc.control.model import NU
from arm2dof_mpc.control.problem.stage_layout import StageLayout
from arm2dof_mpc.control.problem.structured import REGULARISATION, stage_functions
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers import jit_cache
from arm2dof_mpc.control.solvers.hpipm import HpipmQp
from arm2dof_mpc.control.solvers.result import failed_result, SolveResult
from arm2dof_mpc.errors import ConfigError
import casadi as ca
import numpy as np

__all__ = ['RtiSolver', 'StageQp', 'SqpTolerances', 'QP_SOLVERS', 'HESSIANS']

QP_SOLVERS = ('hpipm',)
QP_INF = 1e3        # HPIPM bounds every variable; infinite bounds become +-QP_INF (1e8 stalls)
# chosen by measurement on closed-loop RTI QPs (400 at N = 20, far and near objects; 42 at
# N = 100, dt = 0.02 s, with noise): mu0 = 1e3 (the cost is scaled by Q = 1e3 and the slack
# weight 1e4) and tolerances 1e-6 took 7 (N = 20) and 6 (N = 100) IPM iterations (median; max
# 18) in every mode against 8-10 with the default mu0; 'speed' stalled at the iteration limit
# on 2 of the N = 100 QPs that 'robust' solved in 10-11, at the same time per iteration
HPIPM_OPTIONS = {'mode': 'robust', 'mu0': 1e3, 'iter_max': 100, 'res_g_max': 1e-6,
                 'res_b_max': 1e-6, 'res_d_max': 1e-6, 'res_m_max': 1e-6}
ACCEPT_FACTOR, ACCEPT_ITER = 10.0, 5   # SQP: acceptable level (SqpTolerances x 10, 5 times)
# a QP solution is accepted when its primal, dual and complementarity residuals are below
# these (absolute; converged HPIPM solutions have < 2e-6, unconverged ones > 1e-2)
QP_KKT_TOL = np.array([1e-6, 1e-4, 1e-4])
STAT_SCALE = 100.0   # SqpTolerances: IPOPT's objective scaling of this problem's cost
# line search (RtiSolver._line_search): IPOPT's filter constants against the current iterate
ARMIJO, FILTER_GAMMA, ALPHA_MIN = 1e-4, 1e-5, 1e-3
CUT = 'Maximum_WallTime_Exceeded'
H_MAX_FACTOR = 1e4   # the largest violation a step may reach: 1e4 max(1, h at the start)


def _bound(fn: ca.Function, args: list, res: list) -> tuple:
    """Return a FunctionBuffer of fn bound to numpy arrays once: (buffer, trigger)."""
    buf, trigger = fn.buffer()
    for k, a in enumerate(args):
        buf.set_arg(k, memoryview(a))
    for k, a in enumerate(res):
        buf.set_res(k, memoryview(a))
    return buf, trigger


@dataclass(frozen=True)
class SqpTolerances:
    """
    When a converging SQP stops: the NLP's KKT residuals at the iterate, unscaled.

    `tol` means what IPOPT's `tol` means after its gradient-based objective scaling: IPOPT
    scales the cost so that its largest gradient entry is at most 100, and this problem's
    cost gradient reaches 1e4 (Q = 1e3, the slack weight 1e4), so IPOPT's tol on the scaled
    dual infeasibility is STAT_SCALE * tol on the unscaled Lagrangian gradient; constraint
    violation and complementarity are not scaled.
    """

    stat: float   # max |grad f + J' lam_c + lam_z|
    viol: float   # max violation of rows and bounds
    comp: float   # max |multiplier| * distance to its bound

    @property
    def array(self) -> np.ndarray:
        """(stat, viol, comp) as an array, in the order of `StageQp.kkt_residuals`."""
        return np.array([self.stat, self.viol, self.comp])

    @classmethod
    def of(cls, tol: float) -> SqpTolerances:
        """Return the tolerances that `tol` stands for."""
        return cls(stat=STAT_SCALE * tol, viol=tol, comp=tol)


class StageQp(StageLayout):
    """The stage-wise QP of one SQP step: the layout, its CasADi functions and the QP solver."""

    def __init__(self, ocp: MultipleShooting, rate: bool, hessian: str, qp_solver: str,
                 qp_options: dict, jit: bool) -> None:
        super().__init__(ocp, rate)
        self.hessian = hessian
        self.linearisations = 0   # linearise() calls (the QP data's identity)
        self._functions(hessian, jit)
        self._solver(qp_solver, qp_options)

    # ---- CasADi functions ----
    def _functions(self, hessian: str, jit: bool) -> None:
        """
        QP data at z (H, grad f, J, c, f) and the cost and rows alone (for the line search).

        Interpreted, from the transcription's flat SX NLP; compiled (`jit`), from per-node
        functions mapped over the horizon (control/problem/structured.py): the same values
        from code the size of one node (at N = 100 compiled in seconds, not 35 s each).
        """
        if jit:
            lin0, fc0, self.H_sp, self.J_sp = stage_functions(self, hessian)
            self.lin, self.fc = self._with_residuals(lin0, fc0)
            self.lin = jit_cache.function(self.lin)    # compiled once, cached on disk
            self.fc = jit_cache.function(self.fc)
            self.lin0 = jit_cache.function(lin0)
            return
        lin0, fc0 = self._flat_functions(hessian)
        lin, fc = self._with_residuals(lin0, fc0)
        self.lin, self.fc = lin.expand(), fc.expand()   # one SX function each
        self.lin0 = lin0.expand()

    def _with_residuals(self, lin0: ca.Function, fc0: ca.Function):
        """
        Add the NLP's KKT residuals and the rows' violation to the QP data functions.

        lin (z, p, lam_c, lam_z, lbz, ubz) -> (H, grad f, J, c, f, residuals, h) and fc
        (z, p) -> (f, c, h), h the rows' violation summed and the residuals those of
        `kkt_residuals` (stationarity, violation, complementarity): computed where the rest
        is, not by some 40 numpy operations per iterate.
        """
        nz, nc = self.nz, self.nc
        z, p, lam_c, lam_z = (ca.MX.sym(n, k) for n, k in (
            ('z', nz), ('p', self.ocp.n_p), ('lam_c', nc), ('lam_z', nz)))
        lbz, ubz = ca.MX.sym('lbz', nz), ca.MX.sym('ubz', nz)
        H, g, J, c, f = lin0(z, p, lam_c)
        Jm = J if J.shape == (nc, nz) else ca.MX(self.J_sp, J)
        lbc, ubc = ca.DM(self.lbc), ca.DM(self.ubc)
        stat = g + ca.mtimes(Jm.T, lam_c) + lam_z

        def dist(lam, v, lo, hi):       # how far a multiplier's bound is (QP_INF at most)
            return ca.fabs(lam) * ca.fmin(ca.if_else(lam > 0, hi - v, v - lo), QP_INF)

        rows = ca.fmax(lbc - c, 0) + ca.fmax(c - ubc, 0)
        bounds = ca.fmax(lbz - z, 0) + ca.fmax(z - ubz, 0)
        res = ca.vertcat(ca.mmax(ca.fabs(stat)), ca.fmax(ca.mmax(rows), ca.mmax(bounds)),
                         ca.fmax(ca.mmax(dist(lam_c, c, lbc, ubc)),
                                 ca.mmax(dist(lam_z, z, lbz, ubz))))
        lin = ca.Function('rti_lin', [z, p, lam_c, lam_z, lbz, ubz],
                          [H, g, J, c, f, res, ca.sum1(rows)])
        f1, c1 = fc0(z, p)
        h1 = ca.sum1(ca.fmax(lbc - c1, 0) + ca.fmax(c1 - ubc, 0))
        return lin, ca.Function('rti_fc', [z, p], [f1, c1, h1])

    def _flat_functions(self, hessian: str):
        """Build the QP data functions from the transcription's flat SX NLP (_functions)."""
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
        self.H_sp = H.sparsity()
        self.J_sp = J.sparsity()
        self.qp_fn = ca.Function('rti_qp', [z, p, lam_c], [H, grad_f, J, c, f])
        return self.qp_fn, ca.Function('rti_rows', [z, p], [f, c])

    def _solver(self, name: str, qp_options: dict) -> None:
        """HPIPM on the stage-wise sparsity; FunctionBuffers that write the QP data in place."""
        if name not in QP_SOLVERS:
            raise ConfigError(f'rti qp_solver = {name!r}: allowed: {", ".join(QP_SOLVERS)}')
        hp = dict(HPIPM_OPTIONS)
        hp.update(qp_options)
        bounded = np.isfinite(self.lbz) | np.isfinite(self.ubz)
        bounded[self.zx0] = True
        bounded[self.terminal_z] = True
        self.hpipm = HpipmQp(self, self.H_sp, self.J_sp, hp, bounded)
        d, sl = self.hpipm.data, self.hpipm.data_slices
        self.qp_data = {name: d[sl[name]] for name in sl}     # views into HPIPM's data vector
        self.c = np.zeros(self.nc)
        self.f = np.zeros(1)
        self._z = np.zeros(self.nz)
        self._p = np.zeros(self.ocp.p.numel())
        self._lam = np.zeros(self.nc)
        self._lam_z = np.zeros(self.nz)
        self._lbz = np.zeros(self.nz)
        self._ubz = np.zeros(self.nz)
        self.res = np.zeros(3)     # the last linearisation's KKT residuals
        self.h = np.zeros(1)       # ... and its rows' violation, summed
        self._fc_out = (np.zeros(1), np.zeros(self.nc), np.zeros(1))
        # FunctionBuffers bound once (numpy in, numpy out, no DM objects; rebinding them on
        # every call cost 13 us at N = 20, and bound once they gave the same values)
        self._lin = _bound(self.lin, [self._z, self._p, self._lam, self._lam_z, self._lbz,
                                      self._ubz],
                           [self.qp_data['h'], self.qp_data['g'], self.qp_data['a'], self.c,
                            self.f, self.res, self.h])
        self._fc = _bound(self.fc, [self._z, self._p], list(self._fc_out))
        # the QP data alone (no KKT residuals: 20 against 34 us at N = 20, compiled), for
        # RTI's step and the feedback law's QP data
        self._lin0 = _bound(self.lin0, [self._z, self._p, self._lam],
                            [self.qp_data['h'], self.qp_data['g'], self.qp_data['a'], self.c,
                             self.f])

    # ---- evaluations (numpy in, numpy out; the QP data written where HPIPM reads it) ----
    def linearise(self, z: np.ndarray, p: np.ndarray, lam_c: np.ndarray,
                  lam_z: np.ndarray | None = None, bounds: tuple | None = None,
                  residuals: bool = True) -> tuple[float, np.ndarray]:
        """
        Write H, grad f, J at z into the QP data; return (f, c) (c: valid until the next).

        With the bound multipliers lam_z and the bounds (lbz, ubz), `res` holds the NLP's
        KKT residuals at (z, lam_c, lam_z) and `h` the rows' violation summed; with
        `residuals=False` neither is computed (`res` and `h` keep their values).
        """
        self._z[:] = z
        self._p[:] = p
        self._lam[:] = lam_c
        self.linearisations += 1
        if not residuals:
            self._lin0[1]()
            return float(self.f[0]), self.c
        if lam_z is not None:
            self._lam_z[:] = lam_z
        if bounds is not None:
            self._lbz[:], self._ubz[:] = bounds
        self._lin[1]()
        return float(self.f[0]), self.c

    def cost_and_rows(self, z: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, float]:
        """(f, c, h) at z (a copy of c; h: the rows' violation summed)."""
        self._z[:] = z
        self._p[:] = p
        self._fc[1]()
        return float(self._fc_out[0][0]), self._fc_out[1].copy(), float(self._fc_out[2][0])

    def solve_qp(self, z: np.ndarray, c: np.ndarray, lbz: np.ndarray, ubz: np.ndarray
                 ) -> str | None:
        """Solve the QP linearised at z (bounds shifted to z); None, or why it failed."""
        d = self.qp_data
        # written in place: no temporaries
        np.subtract(self.lbc, c, out=d['lba'])
        np.maximum(d['lba'], -QP_INF, out=d['lba'])
        np.subtract(self.ubc, c, out=d['uba'])
        np.minimum(d['uba'], QP_INF, out=d['uba'])
        np.subtract(lbz, z, out=d['lbx'])
        np.maximum(d['lbx'], -QP_INF, out=d['lbx'])
        np.subtract(ubz, z, out=d['ubx'])
        np.minimum(d['ubx'], QP_INF, out=d['ubx'])
        status, _ = self.hpipm.solve()
        finite = bool(np.isfinite(self.hpipm.dz).all())
        if status == 0 and finite:
            return None
        res = self.hpipm.residuals()
        if finite and np.all(res <= QP_KKT_TOL):
            return None    # stopped short of HPIPM's own tolerances, within the KKT check
        return (f'QP failed: HPIPM status {status}, residuals (primal, dual, complementarity) '
                f'{res[0]:.1e}, {res[1]:.1e}, {res[2]:.1e}')


@dataclass
class QpFactorisation:
    """
    The last QP of a converged SQP solve: HPIPM's factorisation in its workspace.

    The feedback law takes its sensitivities and its QP's data from it (HpipmQp.sensitivity)
    instead of factorising a KKT system and linearising of its own; valid until that QP is
    solved or linearised again (`valid`). `c` holds the rows at the solution (c order); the
    QP data (`qp.qp_data`: H, g, J) are the solution's linearisation, the factorisation the
    last QP's (one step before it).
    """

    qp: StageQp
    token: tuple[int, int]   # (qp.hpipm.solves, qp.linearisations) when the solve returned
    c: np.ndarray

    @classmethod
    def of(cls, qp: StageQp, c: np.ndarray) -> QpFactorisation:
        """Return the factorisation and linearisation in qp now, with the rows c."""
        return cls(qp, (qp.hpipm.solves, qp.linearisations), c)

    def valid(self) -> bool:
        """Tell whether the factorisation and the linearisation are still in the QP."""
        hp = self.qp.hpipm
        return (hp.solves, self.qp.linearisations) == self.token and hp.factorised


class RtiSolver:
    """
    SQP on a MultipleShooting problem: one step per warm call (RTI), or to convergence (SQP).

    `converge=False` is real-time iteration: a warm call (multipliers given) takes `steps`
    full steps from the shifted previous solution. `converge=True` (`solver: sqp`) iterates
    every call until the NLP's KKT conditions hold (see `SqpTolerances`); a cold call (no
    multipliers) iterates either way.
    """

    def __init__(self, ocp: MultipleShooting, *, warm: bool = True, max_iter: int = 100,
                 max_wall_time: float | None = None, tol: float = 1e-6, jit: bool = False,
                 print_level: int = 0, qp_solver: str = 'hpipm',
                 hessian: str = 'gauss-newton', qp_options: dict | None = None,
                 steps: int = 1, converge: bool = False) -> None:
        if qp_solver not in QP_SOLVERS:
            raise ConfigError(f'rti qp_solver = {qp_solver!r}: allowed: {", ".join(QP_SOLVERS)}')
        if hessian not in HESSIANS:
            raise ConfigError(f'rti hessian = {hessian!r}: allowed: {", ".join(HESSIANS)}')
        self.ocp = ocp
        self.warm = warm
        self.converge = bool(converge)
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
        """RTI: one step when warm (multipliers given); SQP or a cold call: iterate to tol."""
        t0 = time.perf_counter()
        p = np.asarray(p, float).ravel()
        w0 = np.asarray(w0, float).ravel()
        if not (np.all(np.isfinite(w0)) and np.all(np.isfinite(p))):
            return self._failed('non-finite guess or parameters', t0)
        qp = self._qp(bool(np.any(self.ocp.layout.get(p, 'r_rate') != 0)))
        z = qp.to_z(w0)
        warm = lam_g0 is not None
        if warm:
            lam_c, lam_z = qp.to_stage_multipliers(lam_x0, lam_g0)
        else:
            lam_c, lam_z = np.zeros(qp.nc), np.zeros(qp.nz)
        lbz, ubz = qp.bounds(p)
        if self.warm and warm and not self.converge:
            return self._real_time(qp, p, z, lam_c, lbz, ubz, t0)
        return self._iterate(qp, p, np.clip(z, lbz, ubz), lam_c, lam_z, lbz, ubz, t0,
                             warm=warm)

    def _real_time(self, qp: StageQp, p, z, lam_c, lbz, ubz, t0: float) -> SolveResult:
        """Take `steps` full SQP steps from z (real-time iteration)."""
        lam_z = np.zeros(qp.nz)
        for it in range(1, self.steps + 1):
            f, c = qp.linearise(z, p, lam_c, residuals=False)
            why = qp.solve_qp(z, c, lbz, ubz)
            if why is not None:
                return self._result(qp, z, lam_z, lam_c, f, c.copy(), why, False, it, t0)
            z = np.clip(z + qp.hpipm.dz, lbz, ubz)
            lam_c, lam_z = qp.hpipm.lam_a.copy(), qp.hpipm.lam_x.copy()
        f, c, _ = qp.cost_and_rows(z, p)
        return self._result(qp, z, lam_z, lam_c, f, c, 'rti_step', True, self.steps, t0)

    def _iterate(self, qp: StageQp, p, z, lam_c, lam_z, lbz, ubz, t0: float, *,
                 warm: bool) -> SolveResult:
        """
        SQP iterations with a filter line search until a stopping test holds.

        A warm solve cut by its wall time after at least one step returns its last iterate
        as a usable plan ('sqp_truncated': real-time iteration's plan, with more steps;
        keeping it only while its rows held to 1e-3, or as well as at its start, left 62-72
        samples of a noisy 50 Hz swing-up on the shifted plan on a slow machine, and the
        reach 2.24 -> 2.6 s); a cut cold solve is a failure (the caller falls back to the
        shifted plan).
        """
        tol = SqpTolerances.of(self.tol)
        self._longest = 0.0     # the longest iteration so far [s] (the wall-time forecast)
        iters = 0
        acceptable_run = 0   # consecutive iterations that met the acceptable level
        bounds = (lbz, ubz)
        f, c = qp.linearise(z, p, lam_c, lam_z, bounds)
        filt: list[tuple[float, float]] = []      # the filter: (h, f) pairs to improve on
        h_max = H_MAX_FACTOR * max(1.0, float(qp.h[0]))   # IPOPT's theta_max
        step = math.inf
        while True:
            res = qp.res.copy()          # the KKT residuals at (z, lam_c, lam_z)
            # acceptable (as IPOPT's acceptable level): every residual within ACCEPT_FACTOR
            # times its tolerance, ACCEPT_ITER iterates in a row; Gauss-Newton converges only
            # linearly on long horizons (the costates' curvature is left out)
            acceptable_run = acceptable_run + 1 if np.all(
                res <= ACCEPT_FACTOR * tol.array) else 0
            status = self._stop(res, tol, step, acceptable_run, iters, t0)
            if status is not None:
                ok = status in ('Solve_Succeeded', 'Solved_To_Acceptable_Level')
                if not ok and warm and iters >= 1 and status == CUT:
                    status, ok = 'sqp_truncated', True
                return self._result(qp, z, lam_z, lam_c, f, c.copy(), status, ok, iters, t0)
            t_iter = time.perf_counter()
            why = qp.solve_qp(z, c, lbz, ubz)
            iters += 1
            if why is not None:
                return self._result(qp, z, lam_z, lam_c, f, c.copy(), why, False, iters, t0)
            hp = qp.hpipm
            dz, lam_a, lam_x = hp.dz.copy(), hp.lam_a.copy(), hp.lam_x.copy()
            df = float(qp.qp_data['g'] @ dz)       # the model's decrease of the cost
            z_new, f, c, alpha = self._line_search(qp, z, dz, p, f, df, h_max, filt, bounds)
            step = float(np.max(np.abs(z_new - z), initial=0.0))
            z = z_new
            lam_c = lam_c + alpha * (lam_a - lam_c)
            lam_z = lam_z + alpha * (lam_x - lam_z)
            if alpha < 1.0:       # the full step's linearisation was not kept
                f, c = qp.linearise(z, p, lam_c, lam_z, bounds)
            self._longest = max(self._longest, time.perf_counter() - t_iter)

    def _stop(self, res: np.ndarray, tol: SqpTolerances, step: float, acceptable_run: int,
              iters: int, t0: float) -> str | None:
        """Return the status the SQP stops with at an iterate (None: go on)."""
        if res[0] <= tol.stat and res[1] <= tol.viol and res[2] <= tol.comp:
            return 'Solve_Succeeded'
        if step < self.tol and res[1] < self.tol:
            return 'Solve_Succeeded'       # no progress left to make
        if acceptable_run >= ACCEPT_ITER:
            return 'Solved_To_Acceptable_Level'
        if iters >= self.max_iter:
            return 'Maximum_Iterations_Exceeded'
        # stop before an iteration that would end past the budget (as long as the longest)
        if self.max_wall_time is not None and (
                time.perf_counter() - t0 + self._longest > self.max_wall_time):
            return 'Maximum_WallTime_Exceeded'
        return None

    def _line_search(self, qp: StageQp, z, dz, p, f0, df, h_max, filt, bounds):
        """
        Backtracking line search with IPOPT's filter (Waechter and Biegler's conditions).

        With h the constraint violation (sum over rows), a trial point is accepted when
        h <= h_max, no point of the filter `filt` dominates it, and either the cost
        decreases as the model promises (Armijo, when the model's decrease dominates the
        violation: the switching condition) or h or f improves on the current iterate by a
        fraction of h; after such a step the current iterate joins the filter (no cycling).
        An L1 merit function rejected the full steps of the N = 100 swing-up (its weight
        must exceed the largest multiplier, 6e4 there, and the dynamics' curvature adds
        some 1e-3 of violation to a full step): 100 steps of alpha = 0.008 per sample.
        The full step is tried by linearising there with the QP's multipliers (kept for
        the next QP when accepted, as it almost always is); shorter ones by (f, c, h) alone.
        Returns (z, f, c, alpha).
        """
        lbz, ubz = bounds
        h0 = float(qp.h[0])                 # at z: the current linearisation's
        hp = qp.hpipm
        alpha = 1.0
        z_try = np.clip(z + dz, lbz, ubz)
        f, c = qp.linearise(z_try, p, hp.lam_a, hp.lam_x, bounds)
        h = float(qp.h[0])
        while True:
            if h <= h_max and all(h <= (1 - FILTER_GAMMA) * hi or f <= fi - FILTER_GAMMA * hi
                                  for hi, fi in filt):
                if df < 0 and -alpha * df > h0:      # switching condition: Armijo on f
                    if f <= f0 + ARMIJO * alpha * df:
                        return z_try, f, c, alpha
                elif h <= (1 - FILTER_GAMMA) * h0 or f <= f0 - FILTER_GAMMA * h0:
                    filt.append(((1 - FILTER_GAMMA) * h0, f0 - FILTER_GAMMA * h0))
                    return z_try, f, c, alpha
            if alpha < ALPHA_MIN:
                return z_try, f, c, alpha
            alpha *= 0.5
            z_try = np.clip(z + alpha * dz, lbz, ubz)
            f, c, h = qp.cost_and_rows(z_try, p)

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
        lam_x[qp.w_fixed] = 0.0
        finite = bool(np.isfinite(w).all() and np.isfinite(c).all() and math.isfinite(f))
        viol = float(qp.violation(c).max()) if finite and c.size else math.nan
        # the converged SQP's last QP (solved in this call) serves the feedback law
        fac = QpFactorisation.of(qp, c) if (
            self.converge and ok and finite and iters >= 1 and qp.hpipm.factorised) else None
        return SolveResult(w, lam_x, lam_g, f, status, ok and finite, iters,
                           time.perf_counter() - t0, viol, fac)

    def _failed(self, why: str, t0: float, iters: int = 0) -> SolveResult:
        return failed_result(self.ocp, why, time.perf_counter() - t0, iters)
