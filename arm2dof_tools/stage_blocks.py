# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The stage blocks of a MultipleShooting NLP for arm2dof_tools/riccati.py (test and benchmark glue).

- `dense_reference`: FeedbackLaw's dense KKT data, active set, S = dw/dx_init and the
  multiplier sensitivities its active-set check uses; the ONE function that reads
  FeedbackLaw's dense parts (`kkt.evaluate`, `ActiveSet`, `kkt.solve`).
- `stage_reference`: the same from the feedback law's stage-wise path (its `stage` part:
  control/feedback/sensitivity.py), for the comparison.
- `stage_problem`: a riccati.StageProblem from the dense Hessian and Jacobian in the NLP's
  ordering (every entry checked to lie in a stage block); `to_nlp` maps the Riccati
  solution back to the NLP's ordering and CasADi's multiplier signs.

Stage layout: the state of stage k is x_k (with a torque-rate weight [x_k, u_{k-1}]: the
stage-local copy of u_{k-1}, as rti._StageQp carries it), the inputs are [u_k, s_k] (stage N:
[-, -, s_N], the missing torques padded and fixed), the rows are the node's path rows (all
of them, `active` marks the held ones).
"""

from __future__ import annotations

from arm2dof_mpc.control.model import NU, NX
from arm2dof_tools import riccati
import numpy as np

__all__ = ['dense_reference', 'stage_reference', 'stage_layout', 'stage_problem',
           'x0_directions', 'to_nlp']


def dense_reference(law, w, lam_x, lam_g, p) -> dict:
    """Return the dense KKT data, active set, S and multiplier sensitivities of FeedbackLaw."""
    from arm2dof_mpc.control.feedback.feedback_law import ActiveSet

    H, J, g = (np.array(a) for a in law.kkt.evaluate(w, p, lam_g))
    act = ActiveSet.of(law.kkt, w, lam_x, lam_g, g, law.weak_tol)
    ok, sol, S = law.kkt.solve(H, J, act)
    F, A, B = act.F, act.A, act.B
    # as _check_rows: the held rows' multipliers, and the fixed variables' ones from their
    # stationarity rows
    dlam_A = sol[F.size:]
    dlam_B = -(H[np.ix_(B, F)] @ sol[:F.size] + J[np.ix_(A, B)].T @ dlam_A)
    dlam_g = np.zeros((J.shape[0], NX))
    dlam_g[A] = dlam_A
    dlam_w = np.zeros((H.shape[0], NX))
    dlam_w[B] = dlam_B
    active_g = np.zeros(J.shape[0], bool)
    active_g[law.kkt.ineq_rows[act.act_g]] = True
    return {'H': H, 'J': J, 'g': g, 'fixed_w': act.act_w.copy(), 'active_g': active_g,
            'ok': ok, 'S': S, 'dlam_g': dlam_g, 'dlam_w': dlam_w, 'F': F, 'A': A,
            'init_rows': law.kkt.init_rows}


def stage_reference(law, w, lam_x, lam_g, p) -> dict:
    """Return the stage-wise path's active set, verdict, S and multiplier sensitivities."""
    from arm2dof_mpc.control.feedback.feedback_law import ActiveSet

    g = law.stage.evaluate(w, p, lam_g)
    act = ActiveSet.of(law.stage, w, lam_x, lam_g, g, law.weak_tol)
    sol = law.stage.solve(w, lam_x, lam_g, act)
    return {'ok': sol.ok, 'why': sol.why, 'S': sol.S, 'dlam_g': sol.dlam_g,
            'dlam_w': sol.dlam_w, 'residual': sol.residual, 'act': act}


def stage_layout(ocp, rate: bool = False) -> dict:
    """NLP indices per stage (-1: padding): states, inputs [u_k, s_k], gap and path rows."""
    N = ocp.dims.N
    if not ocp.ns:
        raise ValueError('stage_layout expects the softened problem (slacks on the path rows)')
    u_prev = [-1] * NU
    x = -np.ones((N + 1, NX + (NU if rate else 0)), int)
    ins = -np.ones((N + 1, NU + ocp.ns), int)
    for k in range(N + 1):
        x[k, :NX] = np.arange(ocp.x_index[k].start, ocp.x_index[k].stop)
        if rate:
            x[k, NX:] = u_prev
        if k < N:
            ins[k, :NU] = np.arange(ocp.u_index[k].start, ocp.u_index[k].stop)
            u_prev = ins[k, :NU]
        ins[k, NU:] = np.arange(ocp.s_index[k].start, ocp.s_index[k].stop)
    gap = np.array([np.arange(b['gap'].start, b['gap'].stop) for b in ocp.g_blocks[:N]])
    path = -np.ones((N + 1, ocp.n_path), int)
    for k, b in enumerate(ocp.g_blocks):
        if 'path' in b:
            path[k] = np.arange(b['path'].start, b['path'].stop)
    return {'x': x, 'u': ins, 'gap': gap, 'path': path, 'rate': rate}


def _masks(lay, fixed_w, active_g):
    return np.append(active_g, False)[lay['path']], np.append(fixed_w, True)[lay['u']]


def stage_problem(ocp, H, J, fixed_w, active_g, rate: bool = False):
    """
    Build the StageProblem of dense KKT data (in the NLP's ordering) and its layout.

    rate: the torque-rate weight couples u_{k-1} and u_k; stage k then carries the copy of
    u_{k-1} in its state, so that every Hessian entry lies in one stage block. Checks that
    the blocks hold all of H and that the gap rows are F(x_k, u_k) - x_{k+1}.
    """
    lay = stage_layout(ocp, rate)
    xs, us, gap, path = lay['x'], lay['u'], lay['gap'], lay['path']
    N = ocp.dims.N
    Hp = np.zeros((H.shape[0] + 1, H.shape[1] + 1))   # index -1: the zero padding
    Hp[:-1, :-1] = H
    Jp = np.zeros((J.shape[0] + 1, J.shape[1] + 1))
    Jp[:-1, :-1] = J
    nxa, nu = xs.shape[1], us.shape[1]
    Q = Hp[xs[:, :, None], xs[:, None, :]]
    if rate:
        Q[:, NX:, :] = 0.0   # the u_{k-1} rows belong to stage k-1's R and S
        Q[:, :, NX:] = 0.0
    S = Hp[us[:, :, None], xs[:, None, :]]
    R = Hp[us[:, :, None], us[:, None, :]]
    A = np.zeros((N, nxa, nxa))
    A[:, :NX] = Jp[gap[:, :, None], xs[:-1, None, :]]
    B = np.zeros((N, nxa, nu))
    B[:, :NX] = Jp[gap[:, :, None], us[:-1, None, :]]
    if rate:
        B[:, NX:, :NU] = np.eye(NU)     # the copy: u_{k-1} of stage k+1 is u_k
    C = Jp[path[:, :, None], xs[:, None, :]]
    D = Jp[path[:, :, None], us[:, None, :]]
    active, fixed = _masks(lay, fixed_w, active_g)
    # ---- the blocks hold everything ----
    Hb = np.zeros_like(Hp)
    for k in range(N + 1):
        for rows, cols, blk in ((xs[k], xs[k], Q[k]), (us[k], xs[k], S[k]),
                                (xs[k], us[k], S[k].T), (us[k], us[k], R[k])):
            Hb[np.ix_(rows, cols)] += blk
    Hb[-1, :] = Hb[:, -1] = 0.0
    if not np.array_equal(Hb[:-1, :-1], H):
        raise ValueError('Hessian entries outside the stage blocks')
    for k in range(N):
        if not np.array_equal(Jp[np.ix_(gap[k], xs[k + 1, :NX])], -np.eye(NX)):
            raise ValueError(f'gap rows of stage {k} are not F(x_k, u_k) - x_(k+1)')
    return riccati.StageProblem(Q, S, R, A, B, C, D, active, fixed), lay


def x0_directions(lay) -> np.ndarray:
    """Return the 4 directions of x_init on the stage-0 state (u_prev's copy stays)."""
    x0 = np.zeros((lay['x'].shape[1], NX))
    x0[:NX] = np.eye(NX)
    return x0


def to_nlp(ocp, lay, sol: riccati.Solution, init_rows) -> dict:
    """S = dw/dx_init and the multiplier sensitivities in the NLP's ordering (CasADi signs)."""
    S = np.zeros((ocp.nw + 1, NX))
    S[lay['x'][:, :NX]] = sol.x[:, :NX]
    S[lay['u']] = sol.u
    dlam_g = np.zeros((ocp.ng + 1, NX))
    dlam_g[lay['gap']] = sol.lam[1:, :NX]
    dlam_g[init_rows] = -sol.lam[0, :NX]
    dlam_g[lay['path']] += sol.mu
    dlam_w = np.zeros((ocp.nw + 1, NX))
    dlam_w[lay['u']] = sol.nu
    return {'S': S[:-1], 'dlam_g': dlam_g[:-1], 'dlam_w': dlam_w[:-1]}
