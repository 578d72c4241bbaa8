# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The feedback law's sensitivity from stage data: S = dw / dx_init, the check rows, u_0's QP.

At a converged solution with its active set (advanced_step.ActiveSet: active bounds and rows
held as equalities, weakly active ones dropped) the KKT system of control/solvers/stage_kkt.py is
solved once for 6 right-hand sides:

    4 directions of x_init (the init rows' right-hand side), and
    2 unit forces on u_0's torques (a change f of their bound multipliers),

with u_0's torque bounds left free. Every solution of the linearisation with the rest of the
active set held is then affine in (dx, f): dw = S_x dx + S_f f, and so are the multipliers.

- The base sensitivity (u_0's active bounds held, as the dense reference in the tests,
  test/dense_sensitivity.py) follows by fixing those torques:
  f_F = -(S_f[u0_F, F])^-1 S_x[u0_F] dx.
- The full active-set check ("inactive bounds and rows stay feasible, active multipliers
  keep their sign", u_0's bounds excluded) is one matrix in (dx, f): chk_x dx + chk_f f <=
  chk_b, built stage-wise (the path rows' Jacobian per node times the node's sensitivity).
- The QP in u_0 alone (`box_qp`): u_0's torque bounds switching, the rest of the active set
  held, is a 2-variable box QP in f (du_0 = K dx + K_f f, K_f = S_f[u0] symmetric negative
  semi-definite for a minimum): its active bounds are enumerated (at most 9 tiny solves,
  microseconds). Its answer is exact for the linearisation when the check in (dx, f) holds;
  otherwise more of the active set changes and the HPIPM QP over the horizon decides.

From the converged SQP's last QP (`solve_factorised`, solver `sqp`): HPIPM's forward
sensitivity on the factorisation that QP left (4 backward-forward Riccati passes, no KKT
system of its own): the Gauss-Newton Hessian, the inequalities held through their barrier
terms, u_0's bounds among them; S, the multipliers' sensitivities and the check rows in the
same form, no box QP: FeedbackLaw takes this way where u_0 is inside its torque bounds, the
KKT way (with the box QP) where it is at one. Measured on closed-loop 50 Hz solutions
against the exact-Hessian way: K within 2e-4 (median, u_0 inside its bounds), the same
closed loop (doc/performance.md).

Pure numpy + casadi; no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass
import itertools

from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers.stage_kkt import StageData, StageKkt
import numpy as np

__all__ = ['StageSensitivity', 'StageSolution', 'box_qp', 'RESIDUAL_TOL', 'BOX_TOL']

# a KKT solution with a relative residual above this counts as failed (singular matrix)
RESIDUAL_TOL = 1e-9
# box QP: bounds and multiplier signs met to this (relative to the torque limit / forces)
BOX_TOL = 1e-9
N_RHS = NX + NU


@dataclass
class StageSolution:
    """The sensitivities at one solution (NLP order, CasADi's signs)."""

    ok: bool
    why: str = ''
    residual: float = float('nan')
    S: np.ndarray | None = None        # (nw, 4) dw / dx_init, u_0's active bounds held
    dlam_g: np.ndarray | None = None   # (ng, 4) d lam_g / dx_init (0 where not held)
    dlam_w: np.ndarray | None = None   # (nw, 4) d lam_x / dx_init (0 where not held)
    chk_x: np.ndarray | None = None    # (m, 4) the check: chk_x dx + chk_f f <= chk_b
    chk_f: np.ndarray | None = None    # (m, 2)
    chk_b: np.ndarray | None = None    # (m,)
    K_free: np.ndarray | None = None   # (2, 4) du_0 / dx, u_0's bounds free
    K_f: np.ndarray | None = None      # (2, 2) du_0 / df
    convex: bool = False               # -K_f positive semi-definite (u_0's QP is convex)


class StageSensitivity:
    """The stage-wise sensitivity of one MultipleShooting problem (built once)."""

    def __init__(self, ocp: MultipleShooting, jit: bool = False) -> None:
        self.ocp = ocp
        self.data = StageData(ocp, jit)
        self.kkt = StageKkt(self.data, N_RHS)
        idx = self.data.idx
        # the rows ActiveSet reads
        self.eq_rows = np.flatnonzero(ocp.lbg == ocp.ubg)
        self.ineq_rows = np.flatnonzero(ocp.lbg != ocp.ubg)
        self.init_rows = idx.init
        self.fixed_w = np.flatnonzero(ocp.lbw == ocp.ubw)
        self.path_rows = idx.path[idx.path_nodes].ravel()       # node-major = NLP order
        if not np.array_equal(self.path_rows, self.ineq_rows) or np.any(
                np.isfinite(ocp.ubg[self.ineq_rows])):
            raise ValueError('the stage-wise sensitivity expects the path rows g >= lbg as '
                             'the only inequality rows')
        self.u0 = idx.u[0]
        self.zp = np.concatenate([idx.x[idx.path_nodes], idx.s[idx.path_nodes]], 1)
        nw, ng, kkt = ocp.nw, ocp.ng, self.kkt
        self.rhs = np.zeros((kkt.n, N_RHS))
        self.rhs[nw + idx.init, np.arange(NX)] = 1.0
        self.rhs[self.u0, NX + np.arange(NU)] = -1.0           # unit forces on u_0
        self.bounded = kkt.bounded
        self.b_u0 = np.searchsorted(self.bounded, self.u0)
        self.g = np.zeros(ng)
        self._qp_maps: dict[int, dict] = {}

    def evaluate(self, w, p, lam_g) -> np.ndarray:
        """Evaluate the stage data at a solution; return g (the path rows; 0 elsewhere)."""
        view = self.data.evaluate(w, p, lam_g)
        self.g[self.path_rows] = view['c'].ravel()
        return self.g

    # ------------------------------------------------------------------
    def solve(self, w, lam_x, lam_g, act) -> StageSolution:
        """Sensitivities with the active set `act` held (evaluate() at the same point first)."""
        ocp, kkt = self.ocp, self.kkt
        nw, ng = ocp.nw, ocp.ng
        a_g = np.zeros(ng)
        a_g[self.eq_rows] = 1.0
        a_g[self.ineq_rows[act.act_g]] = 1.0
        a_b = act.act_w[self.bounded].astype(float)
        a_b[self.b_u0] = 0.0                          # u_0's torques free (forces instead)
        kkt.assemble(self.data.out, a_g, a_b)
        X, residual = kkt.solve(self.rhs)
        if X is None:
            return StageSolution(False, 'KKT matrix singular (no LICQ: held rows that depend '
                                        'on each other)', residual)
        if not (np.all(np.isfinite(X)) and residual <= RESIDUAL_TOL):
            return StageSolution(False, f'KKT solve inaccurate (relative residual '
                                        f'{residual:.1e})', residual)
        dw, dlg, dlb = X[:nw], X[nw:nw + ng], X[nw + ng:]
        sol = StageSolution(True, '', residual)
        if not self._base(sol, dw, dlg, dlb, act):
            return StageSolution(False, "u_0's active bounds and the rows held depend on each "
                                        'other (no LICQ)', residual)
        # the path rows' change J dw, node by node
        Jdw = np.matmul(self.data.view['Jp'], dw[self.zp]).reshape(-1, N_RHS)
        return self._finish(sol, w, lam_x, lam_g, act, dw, dlg, dlb, Jdw, self.g)

    # ------------------------------------------------------------------
    def rows_of(self, fac) -> np.ndarray:
        """Return g (the path rows at the solution, 0 elsewhere) from a factorisation's rows."""
        qp = fac.qp
        self.g[qp.g_of_c] = fac.c[qp.c_orig]
        return self.g

    def solve_factorised(self, w, lam_x, lam_g, act, fac) -> StageSolution:
        """
        S, the multipliers' sensitivities and the check rows from the SQP's last QP.

        HPIPM's forward sensitivity on the factorisation of the converged SQP's last QP
        (rti.QpFactorisation, hpipm.HpipmQp.sensitivity) for the 4 directions of x_init:
        the Gauss-Newton Hessian, every inequality in it through its barrier term (an active
        one held as an equality, an inactive one free), u_0's bounds included; so S is the
        base sensitivity with u_0's active bounds held, and the check rows have no force
        part. No box QP in u_0: its data (K_free, K_f: u_0 free) would come from the
        barrier terms' differences, which lose their digits when a row of node 1 is active
        (its barrier term ~1e15 in the cost-to-go Hessian); the law takes the KKT way
        where u_0 is at a torque bound (FeedbackLaw.prepare).
        """
        qp, hp = fac.qp, fac.qp.hpipm
        m = self._maps(qp)
        dZ, dLc, dLz = hp.sensitivity(m['dx0'])
        if not (np.all(np.isfinite(dZ)) and np.all(np.isfinite(dLc))
                and np.all(np.isfinite(dLz))):
            return StageSolution(False, 'HPIPM sensitivity not finite')
        ocp = self.ocp
        dw = np.zeros((ocp.nw, N_RHS))          # the force columns stay 0
        dw[qp.w_of_z, :NX] = dZ[qp.z_orig]
        # the init rows' multipliers stay 0: HPIPM takes x_0's fixed bounds out as
        # equalities, and its sensitivity has no multipliers for them (nothing reads them)
        dlg = np.zeros((ocp.ng, N_RHS))
        dlg[qp.g_of_c, :NX] = dLc[qp.c_orig]
        dlw = np.zeros((ocp.nw, NX))
        dlw[qp.w_of_z] = dLz[qp.z_orig]
        dlw[qp.w_fixed] = 0.0
        sol = StageSolution(True, '', 0.0)
        sol.S, sol.dlam_g, sol.dlam_w = dw[:, :NX], dlg[:, :NX], dlw
        dlb = np.zeros((self.bounded.size, N_RHS))
        dlb[:, :NX] = dlw[self.bounded]
        # the path rows' change J dz from the QP's Jacobian at the solution
        prod = qp.qp_data['a'][m['path_nz'], None] * dZ[m['path_col']]
        Jdc = np.zeros((qp.nc, N_RHS))
        Jdc[m['path_row_u'], :NX] = np.add.reduceat(prod, m['path_start'], axis=0)
        sol.chk_x, sol.chk_f, sol.chk_b = self._check_rows(
            w, lam_x, lam_g, act, dw, dlg, dlb, Jdc[m['c_of_ineq']], self.rows_of(fac))
        return sol

    def _maps(self, qp) -> dict:
        """Index maps between one StageQp and this problem (built once per QP)."""
        key = id(qp)
        if key not in self._qp_maps:
            ocp = self.ocp
            zx0 = np.asarray(qp.zx0, int)
            nx0 = int(qp.nx_stage[0])
            c_of_g = np.full(ocp.ng, -1)
            c_of_g[qp.g_of_c] = qp.c_orig
            c_of_ineq = c_of_g[self.ineq_rows]
            rows, cols = (np.asarray(a, int) for a in qp.J_sp.get_triplet())
            is_path = np.zeros(qp.nc, bool)
            is_path[c_of_ineq] = True
            nz = np.flatnonzero(is_path[rows])
            nz = nz[np.argsort(rows[nz], kind='stable')]
            r = rows[nz]
            starts = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
            self._qp_maps[key] = {
                'dx0': np.eye(nx0)[:, zx0],                  # x_init's directions in x'_0
                'c_of_ineq': c_of_ineq, 'path_nz': nz, 'path_col': cols[nz],
                'path_start': starts, 'path_row_u': r[starts], 'qp': qp}
        return self._qp_maps[key]

    def _finish(self, sol: StageSolution, w, lam_x, lam_g, act, dw, dlg, dlb, Jdw, g
                ) -> StageSolution:
        """Add the check rows, u_0's free gains and its QP from the solution in (dx, f)."""
        sol.chk_x, sol.chk_f, sol.chk_b = self._check_rows(w, lam_x, lam_g, act, dw, dlg, dlb,
                                                           Jdw, g)
        sol.K_free = dw[self.u0, :NX].copy()
        sol.K_f = 0.5 * (dw[self.u0, NX:] + dw[self.u0, NX:].T)
        (a, b), (_, d) = sol.K_f.tolist()       # the larger eigenvalue of the 2 x 2 <= 0
        top = 0.5 * (a + d) + ((0.5 * (a - d)) ** 2 + b * b) ** 0.5
        sol.convex = top <= BOX_TOL * max(1.0, abs(a), abs(b), abs(d))
        return sol

    def _base(self, sol: StageSolution, dw, dlg, dlb, act) -> bool:
        """S, dlam_g, dlam_w with u_0's active bounds held: the forces that keep them."""
        F = np.flatnonzero(act.act_w[self.u0])
        T = np.zeros((0, NX))
        if F.size:
            Kff = dw[self.u0[F]][:, NX + F]
            sv = np.linalg.svd(Kff, compute_uv=False)
            if sv[-1] <= 1e-10 * max(1.0, float(sv[0])):
                return False
            T = np.linalg.solve(Kff, dw[self.u0[F], :NX])      # f_F = -T dx
        cols = NX + F
        sol.S = dw[:, :NX] - dw[:, cols] @ T
        sol.dlam_g = dlg[:, :NX] - dlg[:, cols] @ T
        dlam_w = np.zeros((self.ocp.nw, NX))
        dlam_w[self.bounded] = dlb[:, :NX] - dlb[:, cols] @ T
        dlam_w[self.u0[F]] = -T
        sol.dlam_w = dlam_w
        return True

    def _check_rows(self, w, lam_x, lam_g, act, dw, dlg, dlb, Jdw, g):
        """
        (chk_x, chk_f, chk_b): the active set of all but u_0's bounds holds iff <= b.

        Jdw: the path rows' change (NLP order, one column per direction), g their values.
        """
        ocp = self.ocp
        rows, rhs = [], []
        # inactive (or weak) bounds stay feasible: lbw <= w + dw <= ubw (u_0: the box QP)
        keep = ~act.act_w[self.bounded]
        keep[self.b_u0] = False
        bv = self.bounded[keep]
        for sgn, lim in ((1.0, ocp.ubw), (-1.0, ocp.lbw)):
            fin = bv[np.isfinite(lim[bv])]
            rows.append(sgn * dw[fin])
            rhs.append(sgn * (lim[fin] - w[fin]))
        # inactive (or weak) path rows stay feasible: g + J dw >= lbg
        ri = self.ineq_rows
        inact = ~act.act_g
        rows.append(-Jdw[inact])
        rhs.append(g[ri[inact]] - ocp.lbg[ri[inact]])
        # active path rows keep lam <= 0; active bounds (not fixed, not u_0) their sign
        rows.append(dlg[ri[act.act_g]])
        rhs.append(-lam_g[ri[act.act_g]])
        held = act.act_w[self.bounded].copy()
        held[self.b_u0] = False
        held &= ocp.lbw[self.bounded] != ocp.ubw[self.bounded]
        bv = self.bounded[held]
        sgn = np.where(lam_x[bv] >= 0, -1.0, 1.0)     # need sgn * (lam + dlam) <= 0
        rows.append(sgn[:, None] * dlb[held])
        rhs.append(-sgn * lam_x[bv])
        A = np.vstack(rows)
        return A[:, :NX].copy(), A[:, NX:].copy(), np.concatenate(rhs)


def box_qp(Kdx: np.ndarray, K_f: np.ndarray, lam: np.ndarray, lo: np.ndarray,
           hi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """
    Solve u_0's box QP (two torques) in the forces: (du_0, f), or None when nothing fits.

    du_0 = Kdx + K_f f with f = nu - lam (lam: the bound multipliers at the solution, nu the
    new ones: nu_i >= 0 at the upper bound hi_i, <= 0 at the lower lo_i, 0 in between).
    K_f must be symmetric negative semi-definite (the QP convex): the first combination of
    bounds that meets the KKT conditions is the solution. The combination of the step with
    the multipliers at 0 comes first, then the others with the fewest bounds first (plain
    floats: a few microseconds).
    """
    (k00, k01), (k10, k11) = K_f.tolist()
    l0, l1 = lam.tolist()
    a0, a1 = Kdx.tolist()
    a0 -= k00 * l0 + k01 * l1                    # du_0 with nu = 0
    a1 -= k10 * l0 + k11 * l1
    lo0, lo1 = lo.tolist()
    hi0, hi1 = hi.tolist()
    tol_u = BOX_TOL * max(1.0, hi0 - lo0, hi1 - lo1)
    tol_nu = BOX_TOL * max(1.0, abs(l0), abs(l1))
    eps = 1e-12 * max(1.0, abs(k00), abs(k11), abs(k01))
    first = (1 if a0 > hi0 else (-1 if a0 < lo0 else 0), 1 if a1 > hi1 else (
        -1 if a1 < lo1 else 0))
    for c0, c1 in (first,) + _COMBOS:
        t0 = hi0 if c0 > 0 else lo0
        t1 = hi1 if c1 > 0 else lo1
        n0 = n1 = 0.0
        if c0 and c1:
            det = k00 * k11 - k01 * k10
            if abs(det) <= eps * eps:
                continue
            r0, r1 = t0 - a0, t1 - a1
            n0, n1 = (k11 * r0 - k01 * r1) / det, (k00 * r1 - k10 * r0) / det
        elif c0:
            if abs(k00) <= eps:
                continue
            n0 = (t0 - a0) / k00
        elif c1:
            if abs(k11) <= eps:
                continue
            n1 = (t1 - a1) / k11
        if c0 * n0 < -tol_nu or c1 * n1 < -tol_nu:
            continue                             # a multiplier of the wrong sign
        d0, d1 = a0 + k00 * n0 + k01 * n1, a1 + k10 * n0 + k11 * n1
        if not c0 and not lo0 - tol_u <= d0 <= hi0 + tol_u:
            continue
        if not c1 and not lo1 - tol_u <= d1 <= hi1 + tol_u:
            continue
        du = np.array([t0 if c0 else d0, t1 if c1 else d1])
        return np.clip(du, lo, hi), np.array([n0 - l0, n1 - l1])
    return None


# every combination of u_0's torque bounds (0 free, -1 lower, 1 upper), fewest first
_COMBOS = tuple(sorted(itertools.product((0, -1, 1), repeat=NU),
                       key=lambda c: sum(v != 0 for v in c)))
