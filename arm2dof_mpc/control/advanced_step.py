# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Advanced-step NMPC: the numerical core of a preparation / feedback split.

Between samples (preparation) the NLP is solved from the *predicted* next state x_pred
(Zavala & Biegler 2009, asNMPC); when the measurement arrives (feedback) only a cheap
correction is computed from the estimate x_hat (the feedback phase of real-time iteration,
Diehl et al. 2005):

    prepare(w, lam_x, lam_g, p)  at a converged solution for x_init = x_pred:
        u0*, K = d u0* / d x_init (2 x 4) from the KKT system at the solution, the data of
        the active-set check, and the QP of the linearisation at the solution (stage-wise,
        for HPIPM; only the x_0 bound is left to set)
    feedback(prepared, x_hat):  dx = x_hat - x_pred
        linear path:  u = u0* + K dx             no torque bound of u_0 active or near at
                                                 x_pred, u strictly inside the bounds, and
                                                 (check='full') no other predicted change of
                                                 the active set
        QP path:      u = clip(u0* + du0)        otherwise; du0 from HPIPM with dz_0 = dx
        clip path:    u = clip(u0* + K dx)       the QP failed (never without a torque)

Sensitivity (K). The NLP is min f(w) s.t. g(w, p) in [lbg, ubg], w in [lbw, ubw]; x_init
enters only through the init rows g_init = x_0 - x_init, so the parametric KKT system has
the right-hand side "dx_0 = dx_init" and no Lagrangian cross term (d/dp grad_w L = 0):

    [ H_FF   J_AF' ] [ dw_F ]   [ 0 ]
    [ J_AF   0     ] [ dlam ] = [ E ]      E: identity in the init rows, 0 elsewhere

H = exact Hessian of the Lagrangian f + lam_g' g (bound terms are linear), F = variables not
fixed by a bound, A = active rows; dense numpy (about 200 x 200: 0.3 ms of the ~2 ms
sensitivity, the rest is the CasADi Hessian / Jacobian evaluation). The active set comes from
the multipliers and the distances to the bounds (CasADi's signs: lam > 0 upper, lam < 0
lower): a bound or inequality row is active when |lam| > its distance (where an interior
point's lam * distance = mu splits), *weakly* active when both are below WEAK_TOL; weakly
active constraints are dropped from K (K is then the one-sided derivative in the direction
that leaves the constraint) and left to the checks: a weak bound of u_0 sends the sample to
the QP, any other is checked like an inactive one (check='full'). Equality rows (init, gaps,
terminal) are always in A; variables with lbw = ubw (s_0) are always fixed. A singular KKT
matrix (no LICQ / SOSC) leaves ok = False and every sample to the QP.

Active-set check (check='full', the default). The whole primal sensitivity S = dw/dx_init and
the active multipliers' sensitivities give, for the linear prediction w + S dx, the rows
"inactive bounds and rows stay feasible, active multipliers keep their sign" as one matrix
test chk_A dx <= chk_b (one 4-column product per sample). check='u0' looks at u_0's torque
bounds only, as the brief's rule; measured, it misses active-set changes further down the
horizon (linear-path p99 error 0.63 against 0.04 N m, measured when the check was chosen).

QP. The stage-wise layout of rti._StageQp linearised at the prepared solution:

    min 1/2 dz' H dz + grad_f' dz   s.t.  lbc - c <= J dz <= ubc - c,  lbz - z <= dz <= ubz - z

At dx = 0 its solution is dz = 0 with the NLP's multipliers, for either Hessian. With the
exact Lagrangian Hessian its du0 equals K dx while the active set stays, but it may be
nonconvex after an active-set change (HPIPM then runs to its iteration limit). The default is
the Gauss-Newton (cost) Hessian: PSD, bounded iterations, no failures measured, accuracy on
the QP path within about 10 % of the exact one; qp_hessian='exact' retries a failed QP with
the cost Hessian (qp_fallback). HPIPM is called through a prebuilt FunctionBuffer on numpy
arrays (no DM conversions) and judged by its own return status (readable through the buffer;
verify_qp=True adds rti.py's numpy KKT residual check).

Use (see runs.simulation.simulate_advanced_step for a loop): build one FeedbackLaw per
MultipleShooting problem (per MpcController variant); after a torque is applied, predict
the estimate to the next sample, solve the NLP there, prepare(); at the measurement,
feedback(prep, x_hat) with x_hat in the solve's (centred) angles. prepare() and feedback()
use separate CasADi buffers (the KKT and linearisation functions, the QP), so one thread may
prepare while another feeds back; two prepares or two feedbacks must not run at once.

Pure numpy + casadi; no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import time

from arm2dof_mpc.control import jit_cache
from arm2dof_mpc.control.model import NX
from arm2dof_mpc.control.ocp import MultipleShooting
from arm2dof_mpc.control.rti import _StageQp, HPIPM_OPTIONS, QP_INF, QP_KKT_TOL
import casadi as ca
import numpy as np

__all__ = ['FeedbackLaw', 'Prepared', 'WEAK_TOL', 'NEAR_BOUND']

# a bound / inequality row with both |multiplier| and distance below this is weakly active
WEAK_TOL = 1e-3
# u_0 within NEAR_BOUND * tau_max of a torque bound counts as (nearly) at the bound
NEAR_BOUND = 1e-3
# a predicted constraint violation / multiplier sign change below this is ignored (full check)
CHECK_TOL = 1e-9
CHECKS = ('u0', 'full')


@dataclass
class Prepared:
    """What feedback() needs: u0*, K, the active-set data and the QP of the linearisation."""

    x_pred: np.ndarray                  # (4,) the solution's x_init
    u0: np.ndarray                      # (2,) u_0 of the solution (within the bounds)
    K: np.ndarray                       # (2, 4) d u_0 / d x_init
    ok: bool                            # K computed (KKT matrix regular, finite)
    u0_at_bound: np.ndarray             # (2,) bool: a torque bound of u_0 active or near
    n_active_rows: int = 0              # active inequality rows in K
    n_fixed: int = 0                    # variables fixed by bounds in K
    n_weak: int = 0                     # weakly active bounds / rows (dropped in K)
    kkt_size: int = 0
    t_sens_s: float = 0.0               # [s] Hessian, Jacobian, KKT solve
    t_qp_data_s: float = 0.0            # [s] QP linearisation
    t_s: float = 0.0                    # [s] whole prepare
    # ---- full active-set check (check='full') ----
    S: np.ndarray | None = field(default=None, repr=False)        # (nw, 4) dw / dx_init
    chk_A: np.ndarray | None = field(default=None, repr=False)    # (m, 4) must stay <= b
    chk_b: np.ndarray | None = field(default=None, repr=False)    # (m,)
    # ---- QP data (stage-wise, numpy, kept alive for the solver buffer) ----
    qp: _StageQp | None = field(default=None, repr=False)
    h_nz: np.ndarray | None = field(default=None, repr=False)
    h_gn_nz: np.ndarray | None = field(default=None, repr=False)  # cost Hessian (fallback)
    H_gn: np.ndarray | None = field(default=None, repr=False)
    g: np.ndarray | None = field(default=None, repr=False)
    a_nz: np.ndarray | None = field(default=None, repr=False)
    lba: np.ndarray | None = field(default=None, repr=False)
    uba: np.ndarray | None = field(default=None, repr=False)
    lbx: np.ndarray | None = field(default=None, repr=False)
    ubx: np.ndarray | None = field(default=None, repr=False)
    H: np.ndarray | None = field(default=None, repr=False)        # dense, for the KKT check
    J: np.ndarray | None = field(default=None, repr=False)


@dataclass
class _ActiveSet:
    """The active set at a solution: fixed variables, active rows, weak constraints."""

    act_w: np.ndarray    # (nw,) bool: variable at an active bound (or fixed, lbw = ubw)
    weak_w: np.ndarray   # (nw,) bool: weakly active bound (dropped from K)
    act_g: np.ndarray    # (n_ineq,) bool: active inequality row
    weak_g: np.ndarray   # (n_ineq,) bool: weakly active row
    A: np.ndarray        # rows held as equalities: every equality row, then the active ones
    F: np.ndarray        # free variables
    B: np.ndarray        # variables fixed by a bound

    @property
    def n_weak(self) -> int:
        return int(self.weak_w.sum() + self.weak_g.sum())

    @property
    def size(self) -> int:
        return int(self.F.size + self.A.size)

    @classmethod
    def of(cls, law: FeedbackLaw, w, lam_x, lam_g, g) -> _ActiveSet:
        """Active when |multiplier| > distance; weakly active when both are below weak_tol."""
        ocp, tol = law.ocp, law.weak_tol
        lbw, ubw = ocp.lbw, ocp.ubw
        # ---- bounds (CasADi's signs: lam > 0 upper, lam < 0 lower) ----
        dist_w = np.where(lam_x > 0, ubw - w, w - lbw)          # to the bound lam points at
        lam_abs = np.abs(lam_x)
        weak_w = (np.minimum(ubw - w, w - lbw) < tol) & (lam_abs < tol)
        act_w = (lam_abs > dist_w) & ~weak_w & (lam_x != 0)
        act_w[law.fixed_w] = True
        weak_w[law.fixed_w] = False
        # ---- inequality rows g >= lbg (lam_g <= 0 when active) ----
        ri = law.ineq_rows
        dist_g = g[ri] - ocp.lbg[ri]
        lam_i = lam_g[ri]
        weak_g = (dist_g < tol) & (np.abs(lam_i) < tol)
        act_g = (-lam_i > dist_g) & ~weak_g
        return cls(act_w, weak_w, act_g, weak_g, np.concatenate([law.eq_rows, ri[act_g]]),
                   np.flatnonzero(~act_w), np.flatnonzero(act_w))


class _QpCall:
    """One stage-wise QP solver with a FunctionBuffer: numpy in, numpy out, no DM objects."""

    def __init__(self, qp: _StageQp) -> None:
        self.qp = qp
        f = qp.qp
        self.buf, self.trigger = f.buffer()
        self.i = {n: f.index_in(n) for n in ('h', 'g', 'a', 'lba', 'uba', 'lbx', 'ubx')}
        self.i_x0 = f.index_in('x0')
        self.dz = np.zeros(qp.nz)
        self.lam_a = np.zeros(qp.nc)
        self.lam_x = np.zeros(qp.nz)
        self.cost = np.zeros(1)
        # every input and output gets a buffer (a null input pointer crashed the conic), and
        # all are bound again before each call: the conic's evaluation overwrites the
        # buffer's pointer table (a second call with the same binding returned zeros)
        self._fixed_args = [(f.index_in(n), np.zeros(f.sparsity_in(n).nnz()))
                            for n in ('x0', 'lam_x0', 'lam_a0', 'q', 'p')]
        self._res = [(f.index_out(n), arr) for n, arr in (
            ('x', self.dz), ('cost', self.cost), ('lam_a', self.lam_a), ('lam_x', self.lam_x))]

    def linearise(self, z, p, lam_c):
        """QP data (H and J nonzeros, gradient, constraint values) at z: fresh arrays."""
        if not hasattr(self, '_lin'):
            lin = self.qp.lin
            self._lin = lin.buffer()
            self._lin_out = [np.zeros(lin.sparsity_out(k).nnz()) for k in range(lin.n_out())]
        buf, trigger = self._lin
        z, p, lam_c = (np.ascontiguousarray(a, float) for a in (z, p, lam_c))
        for k, a in enumerate((z, p, lam_c)):
            buf.set_arg(k, memoryview(a))
        for k, a in enumerate(self._lin_out):
            buf.set_res(k, memoryview(a))
        trigger()
        H, grad, J, c, _ = self._lin_out
        return H.copy(), grad.copy(), J.copy(), c.copy()

    def __call__(self, prep: Prepared, lbx: np.ndarray, ubx: np.ndarray, h_nz: np.ndarray,
                 x0: np.ndarray | None = None):
        b, i = self.buf, self.i
        b.set_arg(i['h'], memoryview(h_nz))
        b.set_arg(i['g'], memoryview(prep.g))
        b.set_arg(i['a'], memoryview(prep.a_nz))
        b.set_arg(i['lba'], memoryview(prep.lba))
        b.set_arg(i['uba'], memoryview(prep.uba))
        b.set_arg(i['lbx'], memoryview(lbx))
        b.set_arg(i['ubx'], memoryview(ubx))
        for k, arr in self._fixed_args:
            b.set_arg(k, memoryview(arr))
        if x0 is not None:   # primal guess (used by HPIPM with its warm_start option)
            b.set_arg(self.i_x0, memoryview(x0))
        for k, arr in self._res:
            arr[:] = np.nan
            b.set_res(k, memoryview(arr))
        self.trigger()
        return self.dz, self.lam_a, self.lam_x


class FeedbackLaw:
    """
    Advanced-step feedback for one MultipleShooting problem (built once, used every sample).

    qp_hessian: 'exact' (Lagrangian Hessian, reproduces K) or 'gauss-newton' (cost Hessian).
    check: 'u0' -- QP when a torque bound of u_0 is active or near at x_pred, or the linear
    law reaches a bound; 'full' -- also when the linear prediction changes any other part of
    the active set (a bound of u_k, k >= 1, a speed or clearance row, a multiplier sign).
    """

    def __init__(self, ocp: MultipleShooting, tau_max: float | None = None, *,
                 qp_hessian: str = 'gauss-newton', check: str = 'full',
                 qp_options: dict | None = None, weak_tol: float = WEAK_TOL,
                 near_bound: float = NEAR_BOUND, qp_fallback: bool = True,
                 verify_qp: bool = False, jit: bool = False, qp_guess: bool = False) -> None:
        if check not in CHECKS:
            raise ValueError(f'check = {check!r}: allowed {CHECKS}')
        self.ocp = ocp
        self.tau_max = float(ocp.tau_max if tau_max is None else tau_max)
        self.qp_hessian = qp_hessian
        self.check = check
        self.weak_tol = float(weak_tol)
        self.near = float(near_bound) * self.tau_max
        self._qp_options = dict(qp_options or {})
        nw, ng = ocp.nw, ocp.ng
        # ---- sensitivity: dense exact Hessian of the Lagrangian, constraint Jacobian ----
        lam = ca.SX.sym('lam_g', ng)
        H = ca.hessian(ocp.f + ca.dot(lam, ocp.g), ocp.w)[0]
        J = ca.jacobian(ocp.g, ocp.w)
        self._kkt_fun = ca.Function('as_kkt', [ocp.w, ocp.p, lam],
                                    [ca.densify(H), ca.densify(J), ocp.g])
        self.jit = bool(jit)
        if self.jit:   # compiled once per problem and cached on disk (jit_cache)
            self._kkt_fun = jit_cache.function(self._kkt_fun)
        self._kkt_buf, self._kkt_trig = self._kkt_fun.buffer()
        self._H = np.zeros(nw * nw)
        self._J = np.zeros(ng * nw)
        self._g = np.zeros(ng)
        self.eq_rows = np.flatnonzero(ocp.lbg == ocp.ubg)
        self.ineq_rows = np.flatnonzero(ocp.lbg != ocp.ubg)
        if np.any(np.isfinite(ocp.ubg[self.ineq_rows])):
            raise ValueError('advanced_step expects inequality rows of the form g >= lbg')
        self.init_rows = np.arange(ocp.g_blocks[0]['init'].start, ocp.g_blocks[0]['init'].stop)
        self.fixed_w = np.flatnonzero(ocp.lbw == ocp.ubw)
        self.u0_idx = np.arange(ocp.u_index[0].start, ocp.u_index[0].stop)
        self.x0_idx = np.arange(ocp.x_index[0].start, ocp.x_index[0].stop)
        self._rate_slice = ocp.p_index['r_rate']
        self._x_init = ocp.p_index['x_init']
        # the cost Hessian depends on everything but the initial state and u_prev
        keep = np.ones(ocp.p.numel(), bool)
        keep[ocp.p_index['x_init']] = keep[ocp.p_index['u_prev']] = False
        self._hess_key = np.flatnonzero(keep)
        self.qp_fallback = bool(qp_fallback)
        self.verify_qp = bool(verify_qp)
        self.qp_guess = bool(qp_guess)
        if qp_hessian not in ('exact', 'gauss-newton'):
            raise ValueError(f'qp_hessian = {qp_hessian!r}: allowed exact, gauss-newton')
        self.last_qp_note = ''     # '' / 'gauss-newton fallback' / 'failed' (last QP call)
        self._gn_cache: dict = {}
        self._qps: dict[bool, _QpCall] = {}
        self._qp(False)

    # ------------------------------------------------------------------
    def _qp(self, rate: bool) -> _QpCall:
        if rate not in self._qps:
            opts = dict(HPIPM_OPTIONS)
            opts.update(self._qp_options)
            self._qps[rate] = _QpCall(_StageQp(self.ocp, rate, self.qp_hessian, 'hpipm',
                                               opts, self.jit))
        return self._qps[rate]

    # ------------------------------------------------------------------
    def prepare(self, w, lam_x, lam_g, p) -> Prepared:
        """Sensitivity and QP data at a converged solution (w, lam_x, lam_g) for parameters p."""
        t0 = time.perf_counter()
        w = np.ascontiguousarray(w, float).ravel()
        lam_x = np.asarray(lam_x, float).ravel()
        lam_g = np.ascontiguousarray(lam_g, float).ravel()
        p = np.ascontiguousarray(p, float).ravel()
        H, J, g = self._kkt_data(w, p, lam_g)
        act = _ActiveSet.of(self, w, lam_x, lam_g, g)
        ok, sol, S = self._sensitivity(H, J, act)
        u0 = np.clip(w[self.u0_idx], -self.tau_max, self.tau_max)
        u0_at = ((np.abs(u0) >= self.tau_max - self.near) | act.act_w[self.u0_idx]
                 | act.weak_w[self.u0_idx])
        prep = Prepared(p[self._x_init].copy(), u0, S[self.u0_idx].copy(), ok, u0_at,
                        int(act.act_g.sum()), int(act.B.size), act.n_weak, act.size)
        if self.check == 'full' and ok:
            prep.S = S
            prep.chk_A, prep.chk_b = self._check_rows(H, J, g, w, lam_x, lam_g, act, sol, S)
        t1 = time.perf_counter()
        self._prepare_qp(prep, w, lam_g, p)
        t2 = time.perf_counter()
        prep.t_sens_s, prep.t_qp_data_s, prep.t_s = t1 - t0, t2 - t1, t2 - t0
        return prep

    # ---- Hessian, Jacobian, constraint values ----
    def _kkt_data(self, w, p, lam_g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact Hessian of the Lagrangian, constraint Jacobian (dense) and g at w."""
        nw, ng = self.ocp.nw, self.ocp.ng
        b = self._kkt_buf
        b.set_arg(0, memoryview(w))
        b.set_arg(1, memoryview(p))
        b.set_arg(2, memoryview(lam_g))
        for k, arr in enumerate((self._H, self._J, self._g)):
            b.set_res(k, memoryview(arr))
        self._kkt_trig()
        return (self._H.reshape(nw, nw, order='F'), self._J.reshape(ng, nw, order='F'),
                self._g)

    # ---- parametric KKT solve ----
    def _sensitivity(self, H, J, act: _ActiveSet) -> tuple[bool, np.ndarray, np.ndarray]:
        """(ok, KKT solution, S = dw / dx_init) with the active set held fixed."""
        F, A = act.F, act.A
        nF, nA = F.size, A.size
        M = np.zeros((nF + nA, nF + nA))
        M[:nF, :nF] = H[np.ix_(F, F)]
        JAF = J[np.ix_(A, F)]
        M[nF:, :nF] = JAF
        M[:nF, nF:] = JAF.T
        rhs = np.zeros((nF + nA, NX))
        pos = np.searchsorted(A[:self.eq_rows.size], self.init_rows)  # eq rows come first
        rhs[nF + pos, np.arange(NX)] = 1.0
        ok = True
        sol = np.zeros_like(rhs)
        try:
            sol = np.linalg.solve(M, rhs)
            ok = bool(np.all(np.isfinite(sol)))
        except np.linalg.LinAlgError:
            ok = False
        S = np.zeros((self.ocp.nw, NX))
        if ok:
            S[F] = sol[:nF]
        return ok, sol, S

    # ---- full active-set check: one matrix test per sample ----
    def _check_rows(self, H, J, g, w, lam_x, lam_g, act: _ActiveSet, sol, S):
        """(chk_A, chk_b): the linear prediction keeps the active set iff chk_A dx <= chk_b."""
        ocp = self.ocp
        F, A, B, ri = act.F, act.A, act.B, self.ineq_rows
        dlam_A = sol[F.size:]
        # stationarity rows of the fixed variables give their multipliers' sensitivity
        dlam_B = -(H[np.ix_(B, F)] @ sol[:F.size] + J[np.ix_(A, B)].T @ dlam_A)
        rows_A, rows_b = [], []
        # inactive (or weak) bounds stay feasible: lbw <= w + S dx <= ubw
        for sgn, lim in ((1.0, ocp.ubw), (-1.0, ocp.lbw)):
            fin = F[np.isfinite(lim[F])]
            rows_A.append(sgn * S[fin])
            rows_b.append(sgn * (lim[fin] - w[fin]))
        # inactive (or weak) inequality rows stay feasible: g + J S dx >= lbg
        inact = ri[~act.act_g]
        rows_A.append(-J[inact] @ S)
        rows_b.append(g[inact] - ocp.lbg[inact])
        # active inequality rows keep lam <= 0, active bounds keep their sign
        rows_A.append(dlam_A[self.eq_rows.size:])
        rows_b.append(-lam_g[ri][act.act_g])
        Bv = np.setdiff1d(B, self.fixed_w)
        pos_B = np.searchsorted(B, Bv)
        sgn = np.where(lam_x[Bv] >= 0, -1.0, 1.0)    # need sgn * (lam + dlam) <= 0
        rows_A.append(sgn[:, None] * dlam_B[pos_B])
        rows_b.append(-sgn * lam_x[Bv])
        return np.vstack(rows_A), np.concatenate(rows_b)

    def _prepare_qp(self, prep: Prepared, w, lam_g, p) -> None:
        """Fill in the stage-wise QP of the linearisation at the solution (numpy arrays)."""
        call = self._qp(bool(np.any(p[self._rate_slice] != 0)))
        qp = call.qp
        z = qp.to_z(w)
        lam_c = np.zeros(qp.nc)
        lam_c[qp.c_orig] = lam_g[qp.g_of_c]
        prep.qp = qp
        prep.h_nz, prep.g, prep.a_nz, c = call.linearise(z, p, lam_c)
        prep.lba = np.ascontiguousarray(qp.lbc - c)
        prep.uba = np.ascontiguousarray(qp.ubc - c)
        lbz, ubz = qp.lbz.copy(), qp.ubz.copy()
        lbz[qp.zx0] = ubz[qp.zx0] = z[qp.zx0]
        if qp.terminal_z.size:
            xf = np.tile(p[self.ocp.p_index['x_target']], qp.terminal_z.size // NX)
            lbz[qp.terminal_z] = ubz[qp.terminal_z] = xf
        prep.lbx = np.maximum(lbz - z, -QP_INF)
        prep.ubx = np.minimum(ubz - z, QP_INF)
        if self.verify_qp:
            prep.H = _dense(qp.H_sp, prep.h_nz)
            prep.J = _dense(qp.J_sp, prep.a_nz)
        if self.qp_hessian == 'exact' and self.qp_fallback:
            # the cost Hessian in the exact Hessian's pattern, for a second attempt when the
            # exact one fails (nonconvex QP after an active-set change): constant for given
            # weights (the cost is quadratic), so computed once per weight set
            key = (qp.rate, p[self._hess_key].tobytes())
            if key not in self._gn_cache:
                h_gn = call.linearise(z, p, np.zeros(qp.nc))[0]
                self._gn_cache = {key: (h_gn, _dense(qp.H_sp, h_gn))}
            prep.h_gn_nz, prep.H_gn = self._gn_cache[key]

    # ------------------------------------------------------------------
    def feedback(self, prep: Prepared, x_hat) -> tuple[np.ndarray, dict]:
        """Torque for the estimate x_hat: linear law, QP, or the clipped linear law."""
        t0 = time.perf_counter()
        dx = np.asarray(x_hat, float).reshape(NX) - prep.x_pred
        tmax = self.tau_max
        if not np.all(np.isfinite(dx)):
            u = prep.u0.copy()
            return u, {'path': 'clip', 'reason': 'non-finite x_hat', 't_s': _since(t0),
                       't_qp_s': 0.0}
        u_lin = prep.u0 + prep.K @ dx
        reason = ''
        if not prep.ok:
            reason = 'no sensitivity'
        elif np.any(prep.u0_at_bound):
            reason = 'bound at x_pred'
        elif np.any(np.abs(u_lin) >= tmax - self.near):
            reason = 'linear law reaches a bound'
        elif prep.chk_A is not None and np.any(prep.chk_A @ dx > prep.chk_b + CHECK_TOL):
            reason = 'active-set change predicted'
        if not reason:
            return u_lin, {'path': 'linear', 'reason': '', 't_s': _since(t0), 't_qp_s': 0.0,
                           'u_lin': u_lin}
        t1 = time.perf_counter()
        du0, why = self._solve_qp(prep, dx)
        t_qp = time.perf_counter() - t1
        if du0 is not None:
            u = np.clip(prep.u0 + du0, -tmax, tmax)
            return u, {'path': 'qp', 'reason': reason, 't_s': _since(t0), 't_qp_s': t_qp,
                       'u_lin': u_lin, 'qp_note': self.last_qp_note}
        u = np.clip(np.where(np.isfinite(u_lin), u_lin, prep.u0), -tmax, tmax)
        return u, {'path': 'clip', 'reason': f'{reason}; QP failed: {why}',
                   't_s': _since(t0), 't_qp_s': t_qp, 'u_lin': u_lin}

    def _solve_qp(self, prep: Prepared, dx: np.ndarray):
        """du_0 of the QP with dz_0 = dx, or (None, why) when HPIPM did not converge."""
        qp = prep.qp
        call = self._qps[qp.rate]
        lbx = prep.lbx.copy()
        ubx = prep.ubx.copy()
        lbx[qp.zx0] = ubx[qp.zx0] = dx
        x0 = None
        if self.qp_guess and prep.S is not None:
            # the linear prediction dw = S dx as the QP's primal guess (z order, copies)
            dw = prep.S @ dx
            x0 = np.empty(qp.nz)
            x0[qp.z_orig] = dw[qp.w_of_z]
            x0[qp.copy_dst] = x0[qp.copy_src]
            x0 = np.clip(x0, lbx, ubx)
        attempts = [(prep.h_nz, prep.H, '')]
        if prep.h_gn_nz is not None:
            attempts.append((prep.h_gn_nz, prep.H_gn, 'gauss-newton fallback'))
        whys = []
        for h_nz, H, note in attempts:
            try:
                dz, lam_a, lam_x = call(prep, lbx, ubx, h_nz, x0)
            except RuntimeError as exc:
                whys.append(f'error {exc}')
                continue
            if not np.all(np.isfinite(dz)):
                whys.append('non-finite')
                continue
            # HPIPM's own status (0: converged to its residual tolerances), readable through
            # the buffer in 6 us; the numpy KKT check (as rti.py does) costs 60-200 us
            status = call.buf.stats().get('return_status', -1)
            if status != 0:
                whys.append(f'HPIPM status {status}')
                continue
            if self.verify_qp:
                kkt = self.qp_residuals(prep, dz, lam_a, lam_x, lbx, ubx, H)
                if not np.all(kkt <= QP_KKT_TOL):
                    whys.append('KKT residuals ' + ', '.join(f'{v:.1e}' for v in kkt))
                    continue
            self.last_qp_note = note
            return dz[qp.z_of_w[self.u0_idx]].copy(), '; '.join(whys)
        self.last_qp_note = 'failed'
        return None, '; '.join(whys)

    @staticmethod
    def qp_residuals(prep: Prepared, dz, lam_a, lam_x, lbx, ubx, H=None) -> np.ndarray:
        """(primal, dual, complementarity) residuals of a QP solution, as rti.py checks them."""
        if prep.H is None:
            prep.H = _dense(prep.qp.H_sp, prep.h_nz)
            prep.J = _dense(prep.qp.J_sp, prep.a_nz)
        H = prep.H if H is None else H
        Jdz = prep.J @ dz
        lba = np.maximum(prep.lba, -QP_INF)
        uba = np.minimum(prep.uba, QP_INF)
        prim = max(np.max(lba - Jdz, initial=0.0), np.max(Jdz - uba, initial=0.0),
                   np.max(lbx - dz, initial=0.0), np.max(dz - ubx, initial=0.0))
        dual = np.max(np.abs(H @ dz + prep.g + prep.J.T @ lam_a + lam_x))
        far = QP_INF
        comp = max(np.max(np.maximum(lam_a, 0) * np.minimum(uba - Jdz, far)
                          + np.maximum(-lam_a, 0) * np.minimum(Jdz - lba, far), initial=0.0),
                   np.max(np.maximum(lam_x, 0) * np.minimum(ubx - dz, far)
                          + np.maximum(-lam_x, 0) * np.minimum(dz - lbx, far), initial=0.0))
        return np.array([prim, dual, comp])

    def solve_qp(self, prep: Prepared, x_hat) -> np.ndarray | None:
        """Return u_0* + du_0 of the QP at x_hat (whatever the path rule says), None on failure."""
        du0, _ = self._solve_qp(prep, np.asarray(x_hat, float).reshape(NX) - prep.x_pred)
        return None if du0 is None else np.clip(prep.u0 + du0, -self.tau_max, self.tau_max)


def _dense(sp: ca.Sparsity, nz: np.ndarray) -> np.ndarray:
    return ca.DM(sp, nz).full()


def _since(t0: float) -> float:
    return time.perf_counter() - t0
