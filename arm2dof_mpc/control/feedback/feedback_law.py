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
        the active-set check and of the QP in u_0 alone
    feedback(prepared, x_hat):  dx = x_hat - x_pred
        linear path:  u = u0* + K dx             no torque bound of u_0 active or near at
                                                 x_pred, u strictly inside the bounds, and
                                                 (check='full') no other predicted change of
                                                 the active set
        QP path:      u = clip(u0* + du0)        otherwise: du0 from the QP in u_0 alone when
                                                 only u_0's torque bounds switch (the check
                                                 tells), else from HPIPM with dz_0 = dx
        clip path:    u = clip(u0* + K dx)       the QP failed (never without a torque)

Sensitivity (K). The NLP is min f(w) s.t. g(w, p) in [lbg, ubg], w in [lbw, ubw]; x_init
enters only through the init rows g_init = x_0 - x_init, so the parametric KKT system has
the right-hand side "dx_0 = dx_init" and no Lagrangian cross term (d/dp grad_w L = 0):

    [ H_FF   J_AF' ] [ dw_F ]   [ 0 ]
    [ J_AF   0     ] [ dlam ] = [ E ]      E: identity in the init rows, 0 elsewhere

H = exact Hessian of the Lagrangian f + lam_g' g (bound terms are linear), F = variables not
fixed by a bound, A = active rows. sensitivity='stage' (the default,
control/feedback/sensitivity.py) solves it from node data by a sparse factorisation, linear in
N; sensitivity='dense' in NLP order with numpy (`DenseSensitivity`: cubic in N, 60-120 ms at
N = 100; the reference in tests). The two agree to 1e-11 on closed-loop solutions
(test/test_stage_sensitivity.py). The active set comes from
the multipliers and the distances to the bounds (CasADi's signs: lam > 0 upper, lam < 0
lower): a bound or inequality row is active when |lam| > its distance (where an interior
point's lam * distance = mu splits), *weakly* active when both are below WEAK_TOL; weakly
active constraints are dropped from K (K is then the one-sided derivative in the direction
that leaves the constraint) and left to the checks: a weak bound of u_0 sends the sample to
the QP, any other is checked like an inactive one (check='full'). Equality rows (init, gaps,
terminal) are always in A; variables with lbw = ubw (s_0) are always fixed. A singular KKT
matrix (no LICQ: held rows that depend on each other; 2 of 200 closed-loop solutions) leaves
ok = False and every sample to the QP ('stage' detects it from the factorisation; 'dense'
only when the LU breaks down).

Active-set check (check='full', the default). The whole primal sensitivity S = dw/dx_init and
the active multipliers' sensitivities give, for the linear prediction w + S dx, the rows
"inactive bounds and rows stay feasible, active multipliers keep their sign" as one matrix
test chk_A dx <= chk_b (one 4-column product per sample). check='u0' looks at u_0's torque
bounds only; it misses active-set changes further down the horizon (doc/design.md).

QP in u_0 alone ('stage', first_stage=True). A torque bound of u_0 that switches is the
common reason for a QP (a swing-up saturates). With the rest of the active set held the
linearisation's solution is affine in dx and in the forces f on u_0's torques (their bound
multipliers' change): a 2-variable box QP whose active bounds are enumerated (microseconds,
`stage_sensitivity.box_qp`), checked by the same rows in (dx, f). It is the exact-Hessian QP
of the horizon wherever the rest of the active set holds (test/test_advanced_step.py);
otherwise, and where it is not convex, HPIPM decides.

HPIPM QP. The stage-wise QP of rti.StageQp (layout: problem/stage_layout.py) linearised at
the prepared solution:

    min 1/2 dz' H dz + grad_f' dz   s.t.  lbc - c <= J dz <= ubc - c,  lbz - z <= dz <= ubz - z

At dx = 0 its solution is dz = 0 with the NLP's multipliers, for either Hessian. With the
exact Lagrangian Hessian its du0 equals K dx while the active set stays, but it may be
nonconvex after an active-set change (HPIPM then runs to its iteration limit). The default is
the Gauss-Newton (cost) Hessian: PSD, bounded iterations, no failures measured, accuracy on
the QP path within about 10 % of the exact one; qp_hessian='exact' retries a failed QP with
the cost Hessian (qp_fallback). HPIPM is called through a prebuilt FunctionBuffer on numpy
arrays (no DM conversions) and judged by its own return status (readable through the buffer;
verify_qp=True adds rti.py's numpy KKT residual check). Its data are built on the first
HPIPM call for a prepared solution (most preparations never need them).

Parts: `ActiveSet` (the active set at a solution), `StageSensitivity`
(control/feedback/sensitivity.py) or `DenseSensitivity` (the KKT data and its solve, and the
rows of the full check), `FeedbackQp` (the QP of the linearisation and its HPIPM call), and
`FeedbackLaw`, which prepares a `Sensitivity` from them and feeds back.

Use (loop/advanced_step.py runs it in the loop): one FeedbackLaw per MultipleShooting problem
(per problem variant of the MPC, control/mpc/variants.py); after a torque is applied, predict
the estimate to the next sample, solve the NLP there, prepare(); at the measurement,
feedback(prep, x_hat) with x_hat in the solve's (centred) angles. prepare() and feedback()
use separate CasADi buffers (the KKT functions; the linearisation and the QP), so one thread
may prepare while another feeds back; two prepares or two feedbacks must not run at once.

Pure numpy + casadi; no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import time

from arm2dof_mpc.control.feedback.sensitivity import box_qp, StageSensitivity
from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers import jit_cache
from arm2dof_mpc.control.solvers.rti import (HPIPM_OPTIONS, QP_INF, QP_KKT_TOL, qp_residuals,
                                             StageQp)
import casadi as ca
import numpy as np

__all__ = ['FeedbackLaw', 'Sensitivity', 'ActiveSet', 'DenseSensitivity', 'FeedbackQp',
           'WEAK_TOL', 'NEAR_BOUND', 'SENSITIVITIES']

# a bound / inequality row with both |multiplier| and distance below this is weakly active
WEAK_TOL = 1e-3
# u_0 within NEAR_BOUND * tau_max of a torque bound counts as (nearly) at the bound
NEAR_BOUND = 1e-3
# a predicted constraint violation / multiplier sign change below this is ignored (full check)
CHECK_TOL = 1e-9
CHECKS = ('u0', 'full')
# 'stage': stage data and a sparse KKT solve (control/feedback/sensitivity.py), linear in N, the
# default; 'dense': the KKT matrix in NLP order (DenseSensitivity), the reference in tests
SENSITIVITIES = ('stage', 'dense')
# the QP reasons the QP in u_0 alone may answer (u_0's torque bounds switching)
FIRST_STAGE_REASONS = ('bound at x_pred', 'linear law reaches a bound')


@dataclass
class Sensitivity:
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
    # ---- the QP in u_0 alone (stage-wise sensitivity; control/feedback/sensitivity.py) ----
    chk_f: np.ndarray | None = field(default=None, repr=False)    # (m, 2) the forces' part
    box: tuple | None = field(default=None, repr=False)           # (K_free, K_f, lam_u0)
    # ---- the solution, for the QP data (built on the first HPIPM call) ----
    w: np.ndarray | None = field(default=None, repr=False)
    lam_g: np.ndarray | None = field(default=None, repr=False)
    p: np.ndarray | None = field(default=None, repr=False)
    # ---- QP data (stage-wise, numpy, kept alive for the solver buffer) ----
    stage_qp: StageQp | None = field(default=None, repr=False)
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
class ActiveSet:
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
    def of(cls, kkt: DenseSensitivity, w, lam_x, lam_g, g, tol: float) -> ActiveSet:
        """Active when |multiplier| > distance; weakly active when both are below tol."""
        ocp = kkt.ocp
        lbw, ubw = ocp.lbw, ocp.ubw
        # ---- bounds (CasADi's signs: lam > 0 upper, lam < 0 lower) ----
        dist_w = np.where(lam_x > 0, ubw - w, w - lbw)          # to the bound lam points at
        lam_abs = np.abs(lam_x)
        weak_w = (np.minimum(ubw - w, w - lbw) < tol) & (lam_abs < tol)
        act_w = (lam_abs > dist_w) & ~weak_w & (lam_x != 0)
        act_w[kkt.fixed_w] = True
        weak_w[kkt.fixed_w] = False
        # ---- inequality rows g >= lbg (lam_g <= 0 when active) ----
        ri = kkt.ineq_rows
        dist_g = g[ri] - ocp.lbg[ri]
        lam_i = lam_g[ri]
        weak_g = (dist_g < tol) & (np.abs(lam_i) < tol)
        act_g = (-lam_i > dist_g) & ~weak_g
        return cls(act_w, weak_w, act_g, weak_g, np.concatenate([kkt.eq_rows, ri[act_g]]),
                   np.flatnonzero(~act_w), np.flatnonzero(act_w))


class DenseSensitivity:
    """The parametric KKT system at a solution, dense in NLP order: S = dw / dx_init."""

    def __init__(self, ocp: MultipleShooting, jit: bool = False) -> None:
        self.ocp = ocp
        nw, ng = ocp.nw, ocp.ng
        # ---- exact Hessian of the Lagrangian, constraint Jacobian ----
        lam = ca.SX.sym('lam_g', ng)
        H = ca.hessian(ocp.f + ca.dot(lam, ocp.g), ocp.w)[0]
        J = ca.jacobian(ocp.g, ocp.w)
        self._kkt_fun = ca.Function('as_kkt', [ocp.w, ocp.p, lam],
                                    [ca.densify(H), ca.densify(J), ocp.g])
        if jit:   # compiled once per problem and cached on disk (jit_cache)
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

    def evaluate(self, w, p, lam_g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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

    def solve(self, H, J, act: ActiveSet) -> tuple[bool, np.ndarray, np.ndarray]:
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

    def check_rows(self, H, J, g, w, lam_x, lam_g, act: ActiveSet, sol, S):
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


class FeedbackQp:
    """
    The stage-wise QP of the linearisation at a prepared solution, through HPIPM.

    One solver with a FunctionBuffer: numpy in, numpy out, no DM objects. `prepare` fills a
    Sensitivity with the QP data; `solve` gives du_0 for a new initial state.
    """

    def __init__(self, stage_qp: StageQp, hessian: str, qp_fallback: bool,
                 verify: bool, guess: bool) -> None:
        self.stage_qp = stage_qp
        self.hessian = hessian
        self.fallback = qp_fallback
        self.verify = verify
        self.guess = guess
        self.last_note = ''     # '' / 'gauss-newton fallback' / 'failed' (last QP call)
        self._gn_cache: dict = {}
        ocp = stage_qp.ocp
        self._hess_mask = ocp.hessian_mask  # the cost Hessian depends on these
        f = stage_qp.conic
        self.buf, self.trigger = f.buffer()
        self.i = {n: f.index_in(n) for n in ('h', 'g', 'a', 'lba', 'uba', 'lbx', 'ubx')}
        self.i_x0 = f.index_in('x0')
        self.dz = np.zeros(stage_qp.nz)
        self.lam_a = np.zeros(stage_qp.nc)
        self.lam_x = np.zeros(stage_qp.nz)
        self.cost = np.zeros(1)
        # every input and output gets a buffer (a null input pointer crashed the conic), and
        # all are bound again before each call: the conic's evaluation overwrites the
        # buffer's pointer table (a second call with the same binding returned zeros)
        self._fixed_args = [(f.index_in(n), np.zeros(f.sparsity_in(n).nnz()))
                            for n in ('x0', 'lam_x0', 'lam_a0', 'q', 'p')]
        self._res = [(f.index_out(n), arr) for n, arr in (
            ('x', self.dz), ('cost', self.cost), ('lam_a', self.lam_a), ('lam_x', self.lam_x))]
        lin = stage_qp.lin
        self._lin = lin.buffer()
        self._lin_out = [np.zeros(lin.sparsity_out(k).nnz()) for k in range(lin.n_out())]

    def linearise(self, z, p, lam_c):
        """QP data (H and J nonzeros, gradient, constraint values) at z: fresh arrays."""
        buf, trigger = self._lin
        z, p, lam_c = (np.ascontiguousarray(a, float) for a in (z, p, lam_c))
        for k, a in enumerate((z, p, lam_c)):
            buf.set_arg(k, memoryview(a))
        for k, a in enumerate(self._lin_out):
            buf.set_res(k, memoryview(a))
        trigger()
        H, grad, J, c, _ = self._lin_out
        return H.copy(), grad.copy(), J.copy(), c.copy()

    def prepare(self, sens: Sensitivity, w, lam_g, p) -> None:
        """Fill in the stage-wise QP of the linearisation at the solution (numpy arrays)."""
        qp = self.stage_qp
        z = qp.to_z(w)
        lam_c = np.zeros(qp.nc)
        lam_c[qp.c_orig] = lam_g[qp.g_of_c]
        sens.stage_qp = qp
        sens.h_nz, sens.g, sens.a_nz, c = self.linearise(z, p, lam_c)
        sens.lba = np.ascontiguousarray(qp.lbc - c)
        sens.uba = np.ascontiguousarray(qp.ubc - c)
        lbz, ubz = qp.bounds(p)
        lbz[qp.zx0] = ubz[qp.zx0] = z[qp.zx0]
        sens.lbx = np.maximum(lbz - z, -QP_INF)
        sens.ubx = np.minimum(ubz - z, QP_INF)
        if self.verify:
            sens.H = _dense(qp.H_sp, sens.h_nz)
            sens.J = _dense(qp.J_sp, sens.a_nz)
        if self.hessian == 'exact' and self.fallback:
            # the cost Hessian in the exact Hessian's pattern, for a second attempt when the
            # exact one fails (nonconvex QP after an active-set change): constant for given
            # weights (the cost is quadratic), so computed once per weight set
            key = p[self._hess_mask].tobytes()
            if key not in self._gn_cache:
                h_gn = self.linearise(z, p, np.zeros(qp.nc))[0]
                self._gn_cache = {key: (h_gn, _dense(qp.H_sp, h_gn))}
            sens.h_gn_nz, sens.H_gn = self._gn_cache[key]

    def _call(self, sens: Sensitivity, lbx: np.ndarray, ubx: np.ndarray, h_nz: np.ndarray,
              x0: np.ndarray | None = None):
        b, i = self.buf, self.i
        b.set_arg(i['h'], memoryview(h_nz))
        b.set_arg(i['g'], memoryview(sens.g))
        b.set_arg(i['a'], memoryview(sens.a_nz))
        b.set_arg(i['lba'], memoryview(sens.lba))
        b.set_arg(i['uba'], memoryview(sens.uba))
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

    def solve(self, sens: Sensitivity, dx: np.ndarray, u0_idx: np.ndarray):
        """du_0 of the QP with dz_0 = dx, or (None, why) when HPIPM did not converge."""
        qp = self.stage_qp
        lbx = sens.lbx.copy()
        ubx = sens.ubx.copy()
        lbx[qp.zx0] = ubx[qp.zx0] = dx
        x0 = None
        if self.guess and sens.S is not None:
            # the linear prediction dw = S dx as the QP's primal guess (z order, copies)
            x0 = np.clip(qp.to_z(sens.S @ dx), lbx, ubx)
        attempts = [(sens.h_nz, sens.H, '')]
        if sens.h_gn_nz is not None:
            attempts.append((sens.h_gn_nz, sens.H_gn, 'gauss-newton fallback'))
        whys = []
        for h_nz, H, note in attempts:
            try:
                dz, lam_a, lam_x = self._call(sens, lbx, ubx, h_nz, x0)
            except RuntimeError as exc:
                whys.append(f'error {exc}')
                continue
            if not np.all(np.isfinite(dz)):
                whys.append('non-finite')
                continue
            # HPIPM's own status (0: converged to its residual tolerances), readable through
            # the buffer in 6 us; the numpy KKT check (as rti.py does) costs 60-200 us
            status = self.buf.stats().get('return_status', -1)
            if status != 0:
                whys.append(f'HPIPM status {status}')
                continue
            if self.verify:
                kkt = self.residuals(sens, dz, lam_a, lam_x, lbx, ubx, H)
                if not np.all(kkt <= QP_KKT_TOL):
                    whys.append('KKT residuals ' + ', '.join(f'{v:.1e}' for v in kkt))
                    continue
            self.last_note = note
            return dz[qp.z_of_w[u0_idx]].copy(), '; '.join(whys)
        self.last_note = 'failed'
        return None, '; '.join(whys)

    @staticmethod
    def residuals(sens: Sensitivity, dz, lam_a, lam_x, lbx, ubx, H=None) -> np.ndarray:
        """(primal, dual, complementarity) residuals of a QP solution (rti.qp_residuals)."""
        if sens.H is None:
            sens.H = _dense(sens.stage_qp.H_sp, sens.h_nz)
            sens.J = _dense(sens.stage_qp.J_sp, sens.a_nz)
        H = sens.H if H is None else H
        lba = np.maximum(sens.lba, -QP_INF)
        uba = np.minimum(sens.uba, QP_INF)
        return qp_residuals(H, sens.g, sens.J, lba, uba, lbx, ubx, dz, lam_a, lam_x, np)


class FeedbackLaw:
    """
    Advanced-step feedback for one MultipleShooting problem (built once, used every sample).

    sensitivity: 'stage' (stage data and a sparse KKT solve, linear in N) or 'dense' (the
    KKT matrix in NLP order: the reference). qp_hessian: 'exact' (Lagrangian Hessian,
    reproduces K) or 'gauss-newton' (cost Hessian) for the HPIPM QP. check: 'u0' -- QP when a
    torque bound of u_0 is active or near at x_pred, or the linear law reaches a bound;
    'full' -- also when the linear prediction changes any other part of the active set (a
    bound of u_k, k >= 1, a speed or clearance row, a multiplier sign). first_stage: a
    switching torque bound of u_0 is answered by the QP in u_0 alone when the rest of the
    active set holds ('stage' only); HPIPM otherwise.
    """

    def __init__(self, ocp: MultipleShooting, tau_max: float | None = None, *,
                 qp_hessian: str = 'gauss-newton', check: str = 'full',
                 qp_options: dict | None = None, weak_tol: float = WEAK_TOL,
                 near_bound: float = NEAR_BOUND, qp_fallback: bool = True,
                 verify_qp: bool = False, jit: bool = False, qp_guess: bool = False,
                 sensitivity: str = 'stage', first_stage: bool = True) -> None:
        if check not in CHECKS:
            raise ValueError(f'check = {check!r}: allowed {CHECKS}')
        if qp_hessian not in ('exact', 'gauss-newton'):
            raise ValueError(f'qp_hessian = {qp_hessian!r}: allowed exact, gauss-newton')
        if sensitivity not in SENSITIVITIES:
            raise ValueError(f'sensitivity = {sensitivity!r}: allowed {SENSITIVITIES}')
        self.ocp = ocp
        self.tau_max = float(ocp.tau_max if tau_max is None else tau_max)
        self.qp_hessian = qp_hessian
        self.check = check
        self.weak_tol = float(weak_tol)
        self.near_bound = float(near_bound) * self.tau_max  # [N m] "at the bound" within this
        self.jit = bool(jit)
        self.sensitivity = sensitivity
        self.first_stage = bool(first_stage) and sensitivity == 'stage'
        self._kkt: DenseSensitivity | None = None
        self.stage = StageSensitivity(ocp, self.jit) if sensitivity == 'stage' else None
        self.u0_idx = np.arange(ocp.u_index[0].start, ocp.u_index[0].stop)
        self.x0_idx = np.arange(ocp.x_index[0].start, ocp.x_index[0].stop)
        self._qp_args = {'hessian': qp_hessian, 'qp_fallback': bool(qp_fallback),
                         'verify': bool(verify_qp), 'guess': bool(qp_guess)}
        self._qp_options = dict(qp_options or {})
        self._qps: dict[bool, FeedbackQp] = {}
        self.qp(False)

    @property
    def kkt(self) -> DenseSensitivity:
        """Return the dense KKT data of the problem (built on first use: the reference)."""
        if self._kkt is None:
            self._kkt = DenseSensitivity(self.ocp, self.jit and self.sensitivity == 'dense')
        return self._kkt

    def qp(self, rate: bool) -> FeedbackQp:
        """Return the QP of the problem with (rate) or without the torque-rate weight."""
        if rate not in self._qps:
            opts = dict(HPIPM_OPTIONS)
            opts.update(self._qp_options)
            stage_qp = StageQp(self.ocp, rate, self.qp_hessian, 'hpipm', opts, self.jit)
            self._qps[rate] = FeedbackQp(stage_qp, **self._qp_args)
        return self._qps[rate]

    @property
    def last_qp_note(self) -> str:
        """How the last QP call ended: '', 'gauss-newton fallback' or 'failed'."""
        notes = [q.last_note for q in self._qps.values()]
        return notes[-1] if notes else ''

    # ------------------------------------------------------------------
    def prepare(self, w, lam_x, lam_g, p) -> Sensitivity:
        """Sensitivity at a converged solution (w, lam_x, lam_g) for parameters p."""
        t0 = time.perf_counter()
        w = np.ascontiguousarray(w, float).ravel()
        lam_x = np.asarray(lam_x, float).ravel()
        lam_g = np.ascontiguousarray(lam_g, float).ravel()
        p = np.ascontiguousarray(p, float).ravel()
        if self.stage is not None:
            sens = self._prepare_stage(w, lam_x, lam_g, p)
        else:
            sens = self._prepare_dense(w, lam_x, lam_g, p)
        sens.w, sens.lam_g, sens.p = w, lam_g, p     # the QP data come from these
        sens.t_sens_s = sens.t_s = time.perf_counter() - t0
        return sens

    def _base(self, w, p, act: ActiveSet, ok: bool, K: np.ndarray) -> Sensitivity:
        """Return a Sensitivity with the parts both methods fill in the same way."""
        u0 = np.clip(w[self.u0_idx], -self.tau_max, self.tau_max)
        u0_at = ((np.abs(u0) >= self.tau_max - self.near_bound) | act.act_w[self.u0_idx]
                 | act.weak_w[self.u0_idx])
        return Sensitivity(self.ocp.layout.get(p, 'x_init').copy(), u0, K, ok, u0_at,
                           int(act.act_g.sum()), int(act.B.size), act.n_weak, act.size)

    def _prepare_dense(self, w, lam_x, lam_g, p) -> Sensitivity:
        """K from the dense KKT matrix in NLP order, the check rows from it."""
        H, J, g = self.kkt.evaluate(w, p, lam_g)
        act = ActiveSet.of(self.kkt, w, lam_x, lam_g, g, self.weak_tol)
        ok, sol, S = self.kkt.solve(H, J, act)
        sens = self._base(w, p, act, ok, S[self.u0_idx].copy())
        if ok:
            sens.S = S
        if self.check == 'full' and ok:
            sens.chk_A, sens.chk_b = self.kkt.check_rows(H, J, g, w, lam_x, lam_g, act, sol, S)
        return sens

    def _prepare_stage(self, w, lam_x, lam_g, p) -> Sensitivity:
        """K, the check rows and u_0's QP from the stage data (control/feedback/sensitivity.py)."""
        g = self.stage.evaluate(w, p, lam_g)
        act = ActiveSet.of(self.stage, w, lam_x, lam_g, g, self.weak_tol)
        sol = self.stage.solve(w, lam_x, lam_g, act)
        K = sol.S[self.u0_idx].copy() if sol.ok else np.zeros((NU, NX))
        sens = self._base(w, p, act, sol.ok, K)
        if not sol.ok:
            return sens
        sens.S = sol.S
        if self.check == 'full':
            # valid for the linear path, which runs only with u_0 inside its bounds (there
            # K = K_free and the forces are 0)
            sens.chk_A, sens.chk_f, sens.chk_b = sol.chk_x, sol.chk_f, sol.chk_b
        if self.first_stage and sol.convex:
            sens.box = (sol.K_free, sol.K_f, lam_x[self.u0_idx].copy())
        return sens

    # ------------------------------------------------------------------
    def feedback(self, sens: Sensitivity, x_hat) -> tuple[np.ndarray, dict]:
        """Torque for the estimate x_hat: linear law, QP, or the clipped linear law."""
        t0 = time.perf_counter()
        dx = np.asarray(x_hat, float).reshape(NX) - sens.x_pred
        tmax = self.tau_max
        if not np.all(np.isfinite(dx)):
            u = sens.u0.copy()
            return u, {'path': 'clip', 'reason': 'non-finite x_hat', 't_s': _since(t0),
                       't_qp_s': 0.0}
        u_lin = sens.u0 + sens.K @ dx
        reason = self._qp_reason(sens, dx, u_lin)
        if not reason:
            return u_lin, {'path': 'linear', 'reason': '', 't_s': _since(t0), 't_qp_s': 0.0,
                           'u_lin': u_lin}
        t1 = time.perf_counter()
        if sens.box is not None and reason in FIRST_STAGE_REASONS:
            u = self._first_stage_qp(sens, dx)
            if u is not None:
                return u, {'path': 'qp', 'reason': reason, 't_s': _since(t0),
                           't_qp_s': _since(t1), 'u_lin': u_lin, 'qp_method': 'first stage',
                           'qp_note': ''}
        du0, why = self._solve_qp(sens, dx)
        t_qp = time.perf_counter() - t1
        if du0 is not None:
            u = np.clip(sens.u0 + du0, -tmax, tmax)
            return u, {'path': 'qp', 'reason': reason, 't_s': _since(t0), 't_qp_s': t_qp,
                       'u_lin': u_lin, 'qp_method': 'hpipm', 'qp_note': self.last_qp_note}
        u = np.clip(np.where(np.isfinite(u_lin), u_lin, sens.u0), -tmax, tmax)
        return u, {'path': 'clip', 'reason': f'{reason}; QP failed: {why}',
                   't_s': _since(t0), 't_qp_s': t_qp, 'u_lin': u_lin}

    def _qp_reason(self, sens: Sensitivity, dx: np.ndarray, u_lin: np.ndarray) -> str:
        """Why the linear law may not hold for dx ('' when it does)."""
        if not sens.ok:
            return 'no sensitivity'
        if np.any(sens.u0_at_bound):
            return 'bound at x_pred'
        if np.any(np.abs(u_lin) >= self.tau_max - self.near_bound):
            return 'linear law reaches a bound'
        if sens.chk_A is not None and np.any(sens.chk_A @ dx > sens.chk_b + CHECK_TOL):
            return 'active-set change predicted'
        return ''

    def _first_stage_qp(self, sens: Sensitivity, dx: np.ndarray) -> np.ndarray | None:
        """u_0 of the QP in u_0 alone, None when more of the active set changes with it."""
        K_free, K_f, lam = sens.box
        tmax = self.tau_max
        out = box_qp(K_free @ dx, K_f, lam, -tmax - sens.u0, tmax - sens.u0)
        if out is None:
            return None
        du0, f = out
        if sens.chk_A is not None and np.any(sens.chk_A @ dx + sens.chk_f @ f
                                             > sens.chk_b + CHECK_TOL):
            return None
        return np.clip(sens.u0 + du0, -tmax, tmax)

    def _solve_qp(self, sens: Sensitivity, dx: np.ndarray):
        """du_0 of the HPIPM QP with dz_0 = dx, or (None, why) when it did not converge."""
        if sens.stage_qp is None:        # the QP data, on the first call for this solution
            t0 = time.perf_counter()
            rate = bool(np.any(self.ocp.layout.get(sens.p, 'r_rate') != 0))
            self.qp(rate).prepare(sens, sens.w, sens.lam_g, sens.p)
            sens.t_qp_data_s = time.perf_counter() - t0
        return self._qps[sens.stage_qp.rate].solve(sens, dx, self.u0_idx)

    def qp_residuals(self, sens: Sensitivity, dz, lam_a, lam_x, lbx, ubx, H=None):
        """(primal, dual, complementarity) residuals of a QP solution of this law."""
        return FeedbackQp.residuals(sens, dz, lam_a, lam_x, lbx, ubx, H)

    def solve_qp(self, sens: Sensitivity, x_hat) -> np.ndarray | None:
        """Return u_0* + du_0 of the QP at x_hat (whatever the path rule says), None on failure."""
        du0, _ = self._solve_qp(sens, np.asarray(x_hat, float).reshape(NX) - sens.x_pred)
        return None if du0 is None else np.clip(sens.u0 + du0, -self.tau_max, self.tau_max)


def _dense(sp: ca.Sparsity, nz: np.ndarray) -> np.ndarray:
    return ca.DM(sp, nz).full()


def _since(t0: float) -> float:
    return time.perf_counter() - t0
