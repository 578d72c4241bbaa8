# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The dense reference of the feedback law's sensitivity (test support, not in the package).

`DenseSensitivity`: the parametric KKT system at a solution, dense in NLP order, solved by
numpy (cubic in N: 60-120 ms at N = 100, against the stage-wise sparse solve the package
uses, control/feedback/sensitivity.py). `dense_prepare` gives the Sensitivity a FeedbackLaw
would prepare from it (K, S, the rows of the active-set check); `dense_reference` the KKT
data, active set and multiplier sensitivities the tests compare with; `exact_qp` the u_0 of
the horizon's QP with the exact Lagrangian Hessian (the law's HPIPM QP takes the Gauss-Newton
one), the reference of the QP paths. Benchmarks import this module with test/ on sys.path.
"""

from __future__ import annotations

import dataclasses

from arm2dof_mpc.control.feedback.feedback_law import (ActiveSet, FeedbackLaw, FeedbackQp,
                                                       Sensitivity, WEAK_TOL)
from arm2dof_mpc.control.model import NX
from arm2dof_mpc.control.solvers.rti import HPIPM_OPTIONS, StageQp
import casadi as ca
import numpy as np

__all__ = ['DenseSensitivity', 'dense_of', 'dense_prepare', 'dense_reference', 'exact_qp']

_DENSE: dict[int, tuple] = {}     # id(ocp) -> (ocp, DenseSensitivity): built once per problem
_EXACT: dict[tuple, tuple] = {}   # (id(ocp), rate) -> (ocp, FeedbackQp of the exact Hessian)


class DenseSensitivity:
    """The parametric KKT system at a solution, dense in NLP order: S = dw / dx_init."""

    def __init__(self, ocp) -> None:
        self.ocp = ocp
        nw, ng = ocp.nw, ocp.ng
        # ---- exact Hessian of the Lagrangian, constraint Jacobian ----
        lam = ca.SX.sym('lam_g', ng)
        H = ca.hessian(ocp.f + ca.dot(lam, ocp.g), ocp.w)[0]
        J = ca.jacobian(ocp.g, ocp.w)
        self._kkt_fun = ca.Function('as_kkt', [ocp.w, ocp.p, lam],
                                    [ca.densify(H), ca.densify(J), ocp.g])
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


def dense_of(ocp) -> DenseSensitivity:
    """Return the dense KKT data of a MultipleShooting problem (built on first use)."""
    if id(ocp) not in _DENSE:
        _DENSE[id(ocp)] = (ocp, DenseSensitivity(ocp))
    return _DENSE[id(ocp)][1]


def dense_prepare(law: FeedbackLaw, w, lam_x, lam_g, p) -> Sensitivity:
    """Return the Sensitivity of law at a solution from the dense KKT system (no u_0 QP)."""
    w, lam_x, lam_g, p = (np.ascontiguousarray(a, float).ravel() for a in (w, lam_x, lam_g, p))
    kkt = dense_of(law.ocp)
    H, J, g = kkt.evaluate(w, p, lam_g)
    act = ActiveSet.of(kkt, w, lam_x, lam_g, g, WEAK_TOL)
    ok, sol, S = kkt.solve(H, J, act)
    sens = law.base(w, p, act, ok, S[law.u0_idx].copy())
    if ok:
        sens.S = S
        sens.chk_A, sens.chk_b = kkt.check_rows(H, J, g, w, lam_x, lam_g, act, sol, S)
    sens.w, sens.lam_g, sens.p = w, lam_g, p
    return sens


def dense_reference(law: FeedbackLaw, w, lam_x, lam_g, p) -> dict:
    """Return the dense KKT data, active set, S and multiplier sensitivities at a solution."""
    kkt = dense_of(law.ocp)
    H, J, g = (np.array(a) for a in kkt.evaluate(w, p, lam_g))
    act = ActiveSet.of(kkt, w, lam_x, lam_g, g, WEAK_TOL)
    ok, sol, S = kkt.solve(H, J, act)
    F, A, B = act.F, act.A, act.B
    # as check_rows: the held rows' multipliers, and the fixed variables' ones from their
    # stationarity rows
    dlam_A = sol[F.size:]
    dlam_B = -(H[np.ix_(B, F)] @ sol[:F.size] + J[np.ix_(A, B)].T @ dlam_A)
    dlam_g = np.zeros((J.shape[0], NX))
    dlam_g[A] = dlam_A
    dlam_w = np.zeros((H.shape[0], NX))
    dlam_w[B] = dlam_B
    active_g = np.zeros(J.shape[0], bool)
    active_g[kkt.ineq_rows[act.act_g]] = True
    return {'H': H, 'J': J, 'g': g, 'fixed_w': act.act_w.copy(), 'active_g': active_g,
            'ok': ok, 'S': S, 'dlam_g': dlam_g, 'dlam_w': dlam_w, 'F': F, 'A': A,
            'init_rows': kkt.init_rows}


def exact_qp(law: FeedbackLaw, sens: Sensitivity, x_hat) -> np.ndarray | None:
    """Return u_0* + du_0 of the exact-Hessian QP over the horizon at x_hat (None: failed)."""
    ocp = law.ocp
    rate = bool(np.any(ocp.layout.get(sens.p, 'r_rate') != 0))
    key = (id(ocp), rate)
    if key not in _EXACT:
        _EXACT[key] = (ocp, FeedbackQp(StageQp(ocp, rate, 'exact', 'hpipm',
                                               dict(HPIPM_OPTIONS), False)))
    qp = _EXACT[key][1]
    mine = dataclasses.replace(sens, stage_qp=None)   # the law's own QP data stay as they are
    qp.prepare(mine, sens.w, sens.lam_g, sens.p)
    du0, _ = qp.solve(mine, np.asarray(x_hat, float).reshape(NX) - sens.x_pred)
    return None if du0 is None else np.clip(sens.u0 + du0, -law.tau_max, law.tau_max)
