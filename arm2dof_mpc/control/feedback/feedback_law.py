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
                                                 no other predicted change of the active set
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
fixed by a bound, A = active rows. control/feedback/sensitivity.py solves it from node data by a
sparse factorisation, linear in N (after a converged `sqp` solve, with u_0 inside its torque
bounds, it takes S from HPIPM's factorisation of the SQP's last QP instead: the Gauss-Newton
Hessian, no factorisation of its own, `StageSensitivity.solve_factorised`); the dense solve
in NLP order with numpy (cubic in N, 60-120 ms at N = 100) is the reference in tests
(test/dense_sensitivity.py): the two agree to 1e-11 on closed-loop solutions
(test/test_stage_sensitivity.py). The active set comes from
the multipliers and the distances to the bounds (CasADi's signs: lam > 0 upper, lam < 0
lower): a bound or inequality row is active when |lam| > its distance (where an interior
point's lam * distance = mu splits), *weakly* active when both are below WEAK_TOL; weakly
active constraints are dropped from K (K is then the one-sided derivative in the direction
that leaves the constraint) and left to the checks: a weak bound of u_0 sends the sample to
the QP, any other is checked like an inactive one. Equality rows (init, gaps, terminal) are
always in A; variables with lbw = ubw (s_0) are always fixed. A singular KKT matrix (no
LICQ: held rows that depend on each other; 2 of 200 closed-loop solutions) leaves ok = False
and every sample to the QP (detected from the factorisation).

Active-set check. The whole primal sensitivity S = dw/dx_init and the active multipliers'
sensitivities give, for the linear prediction w + S dx, the rows "inactive bounds and rows
stay feasible, active multipliers keep their sign" as one matrix test chk_A dx <= chk_b (one
4-column product per sample).

QP in u_0 alone. A torque bound of u_0 that switches is the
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
nonconvex after an active-set change (HPIPM then runs to its iteration limit). The law uses
the Gauss-Newton (cost) Hessian: PSD, bounded iterations, no failures measured, accuracy on
the QP path within about 10 % of the exact one. HPIPM is called directly on numpy arrays
(control/solvers/hpipm.py) and judged by its own return status. Its data (the linearisation,
0.1-0.4 ms at N = 20) are built in prepare(), off the path from measurement to torque, so
that a feedback costs at most one HPIPM call.

Parts: `ActiveSet` (the active set at a solution), `StageSensitivity`
(control/feedback/sensitivity.py: the KKT data and its solve, and the rows of the check),
`FeedbackQp` (the QP of the linearisation and its HPIPM call), and `FeedbackLaw`, which
prepares a `Sensitivity` from them and feeds back.

Use (loop/advanced_step.py runs it in the loop): one FeedbackLaw per MultipleShooting problem
(per problem variant of the MPC, control/mpc/variants.py); after a torque is applied, predict
the estimate to the next sample, solve the NLP there, prepare(); at the measurement,
feedback(prep, x_hat) with x_hat in the solve's (centred) angles. prepare() and feedback()
share the QP's buffers (prepare linearises into them, feedback loads the prepared data and
solves): call them from one thread.

Pure numpy + casadi; no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

from arm2dof_mpc.control.feedback.sensitivity import box_qp, StageSensitivity
from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers.rti import HPIPM_OPTIONS, QP_INF, StageQp
import numpy as np

__all__ = ['FeedbackLaw', 'Sensitivity', 'ActiveSet', 'FeedbackQp', 'WEAK_TOL', 'NEAR_BOUND']

# a bound / inequality row with both |multiplier| and distance below this is weakly active
WEAK_TOL = 1e-3
# u_0 within NEAR_BOUND * tau_max of a torque bound counts as (nearly) at the bound
NEAR_BOUND = 1e-3
# a predicted constraint violation / multiplier sign change below this is ignored (the check)
CHECK_TOL = 1e-9
# the QP reasons the QP in u_0 alone may answer (u_0's torque bounds switching)
FIRST_STAGE_REASONS = ('bound at x_pred', 'linear law reaches a bound')
# HPIPM for the feedback QP: its mode 'speed_abs' (no scaled residuals, fewer safeguards)
# took 7 IPM iterations (median, max 12) on 155 closed-loop feedback QPs (far and near
# objects, 10 Hz) against 8 (max 15) in 'robust', 0.23 against 0.33 ms, du_0 within 1.4e-4
# N m of robust's (p95; max 0.03 N m, well inside the Gauss-Newton QP's own error); the
# iteration limit bounds the time, a QP stopped there counts as failed (the clipped law)
FEEDBACK_QP_OPTIONS = {**HPIPM_OPTIONS, 'mode': 'speed_abs', 'iter_max': 30}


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
    # K from: 'kkt' (the stage-wise KKT system, exact Hessian) or 'hpipm' (the SQP's last
    # QP factorisation)
    source: str = 'kkt'
    t_sens_s: float = 0.0               # [s] Hessian, Jacobian, KKT solve
    t_qp_data_s: float = 0.0            # [s] QP linearisation
    t_s: float = 0.0                    # [s] whole prepare
    # ---- the active-set check ----
    S: np.ndarray | None = field(default=None, repr=False)        # (nw, 4) dw / dx_init
    chk_A: np.ndarray | None = field(default=None, repr=False)    # (m, 4) must stay <= b
    chk_b: np.ndarray | None = field(default=None, repr=False)    # (m,)
    # ---- the QP in u_0 alone (control/feedback/sensitivity.py) ----
    chk_f: np.ndarray | None = field(default=None, repr=False)    # (m, 2) the forces' part
    box: tuple | None = field(default=None, repr=False)           # (K_free, K_f, lam_u0)
    # ---- the solution, for the QP data (built on the first HPIPM call) ----
    w: np.ndarray | None = field(default=None, repr=False)
    lam_g: np.ndarray | None = field(default=None, repr=False)
    p: np.ndarray | None = field(default=None, repr=False)
    # ---- QP data (stage-wise, numpy, kept alive for the solver buffer) ----
    stage_qp: StageQp | None = field(default=None, repr=False)
    h_nz: np.ndarray | None = field(default=None, repr=False)
    g: np.ndarray | None = field(default=None, repr=False)
    a_nz: np.ndarray | None = field(default=None, repr=False)
    lba: np.ndarray | None = field(default=None, repr=False)
    uba: np.ndarray | None = field(default=None, repr=False)
    lbx: np.ndarray | None = field(default=None, repr=False)
    ubx: np.ndarray | None = field(default=None, repr=False)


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
    def of(cls, kkt: StageSensitivity, w, lam_x, lam_g, g, tol: float) -> ActiveSet:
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


class FeedbackQp:
    """
    The stage-wise QP of the linearisation at a prepared solution, through HPIPM.

    HPIPM called directly on the StageQp's data vector (control/solvers/hpipm.py): numpy
    in, numpy out. `prepare` fills a Sensitivity with the QP data; `solve` gives du_0 for a
    new initial state.
    """

    def __init__(self, stage_qp: StageQp) -> None:
        self.stage_qp = stage_qp
        self.hpipm = stage_qp.hpipm
        # the Sensitivity whose H, g, J and row bounds are in HPIPM's data now (the latest
        # prepared one, until another Sensitivity's QP is solved)
        self.loaded: Sensitivity | None = None
        # where u_0 sits in HPIPM's stage-0 control u'_0 (what a feedback reads)
        u0 = stage_qp.ocp.u_index[0]
        self.u0_pos = np.searchsorted(self.hpipm.zu0, stage_qp.z_of_w[u0.start:u0.stop])

    def linearise(self, z, p, lam_c):
        """QP data (H and J nonzeros, gradient, constraint values) at z: fresh arrays."""
        _, c = self.stage_qp.linearise(z, p, lam_c, residuals=False)
        d = self.stage_qp.qp_data
        return d['h'].copy(), d['g'].copy(), d['a'].copy(), c.copy()

    def prepare(self, sens: Sensitivity, w, lam_g, p, fac=None) -> None:
        """
        Fill in the stage-wise QP of the linearisation at the solution (numpy arrays).

        With a valid factorisation of a Gauss-Newton SQP on this layout (rti.QpFactorisation)
        its QP's data, the same linearisation at the same solution, are taken instead of
        linearising again.
        """
        qp = self.stage_qp
        z = qp.to_z(w)
        sens.stage_qp = qp
        d = qp.qp_data
        if (fac is not None and fac.qp.rate == qp.rate and fac.qp.hessian == qp.hessian
                and fac.valid()):
            src = fac.qp.qp_data
            for name in ('h', 'g', 'a'):
                d[name][:] = src[name]
            sens.h_nz, sens.g, sens.a_nz, c = (d['h'].copy(), d['g'].copy(), d['a'].copy(),
                                               fac.c.copy())
        else:
            lam_c = qp.to_stage_multipliers(None, lam_g)[0]
            sens.h_nz, sens.g, sens.a_nz, c = self.linearise(z, p, lam_c)
        sens.lba = np.ascontiguousarray(qp.lbc - c)
        sens.uba = np.ascontiguousarray(qp.ubc - c)
        lbz, ubz = qp.bounds(p)
        lbz[qp.zx0] = ubz[qp.zx0] = z[qp.zx0]
        sens.lbx = np.maximum(lbz - z, -QP_INF)
        sens.ubx = np.minimum(ubz - z, QP_INF)
        # (H, g and J are in d: from the linearisation or the factorisation's QP)
        self._load(sens)

    def _load(self, sens: Sensitivity) -> None:
        """
        Put the QP of sens (H, g, J in the data vector already) into HPIPM's QP.

        Done while the sample is prepared: a feedback then only sets x'_0 and solves.
        """
        d = self.stage_qp.qp_data
        np.maximum(sens.lba, -QP_INF, out=d['lba'])
        np.minimum(sens.uba, QP_INF, out=d['uba'])
        d['lbx'][:] = sens.lbx
        d['ubx'][:] = sens.ubx
        self.hpipm.load()
        self.loaded = sens

    def solve(self, sens: Sensitivity, dx: np.ndarray):
        """du_0 of the QP with dz_0 = dx, or (None, why) when HPIPM did not converge."""
        if self.loaded is not sens:      # another Sensitivity's QP was loaded since
            d = self.stage_qp.qp_data
            d['h'][:] = sens.h_nz
            d['g'][:] = sens.g
            d['a'][:] = sens.a_nz
            self._load(sens)
        status, _ = self.hpipm.solve_x0(dx)
        du0 = self.hpipm.u0[self.u0_pos]
        if not np.all(np.isfinite(du0)):
            return None, 'non-finite'
        if status != 0:
            return None, f'HPIPM status {status}'
        return du0, ''


class FeedbackLaw:
    """
    Advanced-step feedback for one MultipleShooting problem (built once, used every sample).

    The sensitivity from stage data and a sparse KKT solve (linear in N), or from the
    converged SQP's last HPIPM factorisation where u_0 is inside its bounds; the QP when a
    torque bound of u_0 is active or near at x_pred, when the linear law reaches a bound, or
    when the linear prediction changes any other part of the active set (a bound of u_k,
    k >= 1, a speed or clearance row, a multiplier sign). A switching torque bound of u_0 is
    answered by the QP in u_0 alone when the rest of the active set holds; HPIPM (the
    Gauss-Newton Hessian) otherwise.
    """

    def __init__(self, ocp: MultipleShooting, tau_max: float | None = None, *,
                 jit: bool = False) -> None:
        self.ocp = ocp
        self.tau_max = float(ocp.tau_max if tau_max is None else tau_max)
        self.near_bound = NEAR_BOUND * self.tau_max  # [N m] "at the bound" within this
        self.jit = bool(jit)
        self.stage = StageSensitivity(ocp, self.jit)
        self.u0_idx = np.arange(ocp.u_index[0].start, ocp.u_index[0].stop)
        self._qps: dict[bool, FeedbackQp] = {}
        self.qp(False)

    def qp(self, rate: bool) -> FeedbackQp:
        """Return the QP of the problem with (rate) or without the torque-rate weight."""
        if rate not in self._qps:
            stage_qp = StageQp(self.ocp, rate, 'gauss-newton', 'hpipm',
                               dict(FEEDBACK_QP_OPTIONS), self.jit)
            self._qps[rate] = FeedbackQp(stage_qp)
        return self._qps[rate]

    # ------------------------------------------------------------------
    def prepare(self, w, lam_x, lam_g, p, factorisation=None) -> Sensitivity:
        """
        Sensitivity at a converged solution (w, lam_x, lam_g) for parameters p.

        With the solver's `factorisation` (rti.QpFactorisation of a converged `sqp` solve,
        still valid) and u_0 inside its torque bounds the sensitivities come from HPIPM's
        factorisation of its last QP; otherwise from the stage-wise KKT system of the exact
        Hessian (which also gives the QP in u_0 alone).
        """
        t0 = time.perf_counter()
        w = np.ascontiguousarray(w, float).ravel()
        lam_x = np.asarray(lam_x, float).ravel()
        lam_g = np.ascontiguousarray(lam_g, float).ravel()
        p = np.ascontiguousarray(p, float).ravel()
        fac = factorisation if factorisation is not None and factorisation.valid() else None
        sens = self._prepare_stage(w, lam_x, lam_g, p, fac)
        sens.w, sens.lam_g, sens.p = w, lam_g, p     # the QP data come from these
        sens.t_sens_s = time.perf_counter() - t0
        self._qp_data(sens, fac)   # here, not in the feedback: its time stays bounded
        sens.t_s = time.perf_counter() - t0
        return sens

    def _u0_at_bound(self, w, act: ActiveSet) -> np.ndarray:
        """(2,) bool: u_0's torque at a bound, near one, or its bound (weakly) active."""
        u0 = np.clip(w[self.u0_idx], -self.tau_max, self.tau_max)
        return ((np.abs(u0) >= self.tau_max - self.near_bound) | act.act_w[self.u0_idx]
                | act.weak_w[self.u0_idx])

    def base(self, w, p, act: ActiveSet, ok: bool, K: np.ndarray) -> Sensitivity:
        """Return a Sensitivity with u0*, K and the active set's figures (no check data)."""
        u0 = np.clip(w[self.u0_idx], -self.tau_max, self.tau_max)
        return Sensitivity(self.ocp.layout.get(p, 'x_init').copy(), u0, K, ok,
                           self._u0_at_bound(w, act), int(act.act_g.sum()), int(act.B.size),
                           act.n_weak, act.size)

    def _prepare_stage(self, w, lam_x, lam_g, p, fac=None) -> Sensitivity:
        """K, the check rows and u_0's QP (control/feedback/sensitivity.py)."""
        sol = None
        if fac is not None:
            g = self.stage.rows_of(fac)
            act = ActiveSet.of(self.stage, w, lam_x, lam_g, g, WEAK_TOL)
            # with u_0 at (or near) a torque bound the sample may need the QP in u_0 alone,
            # whose data only the KKT way has (sensitivity.py): the factorisation serves the
            # rest (the linear law's samples)
            if not self._u0_at_bound(w, act).any():
                sol = self.stage.solve_factorised(w, lam_x, lam_g, act, fac)
        if sol is None or not sol.ok:       # (a non-finite HPIPM sensitivity: the KKT way)
            g = self.stage.evaluate(w, p, lam_g)
            act = ActiveSet.of(self.stage, w, lam_x, lam_g, g, WEAK_TOL)
            sol = self.stage.solve(w, lam_x, lam_g, act)
            fac = None
        K = sol.S[self.u0_idx].copy() if sol.ok else np.zeros((NU, NX))
        sens = self.base(w, p, act, sol.ok, K)
        sens.source = 'kkt' if fac is None else 'hpipm'
        if not sol.ok:
            return sens
        sens.S = sol.S
        # valid for the linear path, which runs only with u_0 inside its bounds (there
        # K = K_free and the forces are 0)
        sens.chk_A, sens.chk_f, sens.chk_b = sol.chk_x, sol.chk_f, sol.chk_b
        if sol.convex:
            sens.box = (sol.K_free, sol.K_f, lam_x[self.u0_idx].copy())
        return sens

    # ------------------------------------------------------------------
    def feedback(self, sens: Sensitivity, x_hat) -> tuple[np.ndarray, dict]:
        """Torque for the estimate x_hat: linear law, QP, or the clipped linear law."""
        t0 = time.perf_counter()
        dx = np.asarray(x_hat, float).reshape(NX) - sens.x_pred
        tmax = self.tau_max
        if not np.isfinite(dx).all():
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
                           't_qp_s': _since(t1), 'u_lin': u_lin, 'qp_method': 'first stage'}
        du0, why = self._solve_qp(sens, dx)
        t_qp = time.perf_counter() - t1
        if du0 is not None:
            u = np.clip(sens.u0 + du0, -tmax, tmax)
            return u, {'path': 'qp', 'reason': reason, 't_s': _since(t0), 't_qp_s': t_qp,
                       'u_lin': u_lin, 'qp_method': 'hpipm'}
        u = np.clip(np.where(np.isfinite(u_lin), u_lin, sens.u0), -tmax, tmax)
        return u, {'path': 'clip', 'reason': f'{reason}; QP failed: {why}',
                   't_s': _since(t0), 't_qp_s': t_qp, 'u_lin': u_lin}

    def _qp_reason(self, sens: Sensitivity, dx: np.ndarray, u_lin: np.ndarray) -> str:
        """Why the linear law may not hold for dx ('' when it does)."""
        if not sens.ok:
            return 'no sensitivity'
        if sens.u0_at_bound.any():
            return 'bound at x_pred'
        if np.abs(u_lin).max() >= self.tau_max - self.near_bound:
            return 'linear law reaches a bound'
        if sens.chk_A is not None and (sens.chk_A @ dx - sens.chk_b).max(
                initial=-math.inf) > CHECK_TOL:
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

    def _qp_data(self, sens: Sensitivity, fac=None) -> None:
        """Linearise the HPIPM QP at the prepared solution (once per Sensitivity)."""
        if sens.stage_qp is None:
            t0 = time.perf_counter()
            rate = bool(np.any(self.ocp.layout.get(sens.p, 'r_rate') != 0))
            self.qp(rate).prepare(sens, sens.w, sens.lam_g, sens.p, fac)
            sens.t_qp_data_s = time.perf_counter() - t0

    def _solve_qp(self, sens: Sensitivity, dx: np.ndarray):
        """du_0 of the HPIPM QP with dz_0 = dx, or (None, why) when it did not converge."""
        self._qp_data(sens)   # (prepared already by prepare(); a Sensitivity made elsewhere)
        return self._qps[sens.stage_qp.rate].solve(sens, dx)

    def solve_qp(self, sens: Sensitivity, x_hat) -> np.ndarray | None:
        """Return u_0* + du_0 of the QP at x_hat (whatever the path rule says), None on failure."""
        du0, _ = self._solve_qp(sens, np.asarray(x_hat, float).reshape(NX) - sens.x_pred)
        return None if du0 is None else np.clip(sens.u0 + du0, -self.tau_max, self.tau_max)


def _since(t0: float) -> float:
    return time.perf_counter() - t0
