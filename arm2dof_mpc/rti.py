# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Real-time iteration: one Gauss-Newton SQP step per sample with a structure-exploiting QP.

The QP of one SQP step is posed in the stage-wise form HPIPM (and FATROP's QP interface)
expect: stage k holds the state x'_k = [x_k, s_k] and the control u'_k = [u_k, v_k], where
v_k is a copy of the next slack s_{k+1} (the extra gap row v_k - s_{k+1} = 0 keeps every
path constraint of node k a function of stage k alone: C_k x'_k). The initial-state
constraint x_0 = x_init becomes a simple bound on x_0. Everything else is the shared
`MultipleShooting` transcription, linearised with CasADi at the current iterate:

    min  1/2 dz' H dz + grad_f' dz
    s.t. lbg - g(z) <= J dz <= ubg - g(z),   lbz - z <= dz <= ubz - z

with H the Hessian of the cost (Gauss-Newton: the cost is quadratic, so this is exact for
the cost and drops only the constraint curvature) or of the Lagrangian (exact, regularised).
A warm call (multipliers given) takes one full step from the shifted previous solution; a
cold call (no multipliers, or a `warm=False` solver) iterates SQP with an L1-merit line
search until the KKT residual is below `tol`.
"""

from __future__ import annotations

import math
import time

from arm2dof_mpc.errors import ConfigError, SolverError
from arm2dof_mpc.model import NU, NX
from arm2dof_mpc.ocp import MultipleShooting
from arm2dof_mpc.solvers import jit_options, SolveResult
import casadi as ca
import numpy as np

__all__ = ['RtiSolver', 'QP_SOLVERS', 'HESSIANS']

QP_SOLVERS = ('hpipm', 'qrqp', 'osqp', 'daqp', 'fatrop')
HESSIANS = ('gauss-newton', 'exact')
QP_INF = 1e4         # replaces infinite bounds in HPIPM (1e8, the default, stalls it)
HPIPM_STATUS = {0: 'success', 1: 'max_iter', 2: 'min_step', 3: 'nan', 4: 'inconsistent'}


class RtiSolver:
    """SQP on a MultipleShooting problem: one step per warm call, iterated when cold."""

    def __init__(self, ocp: MultipleShooting, *, warm: bool = True, max_iter: int = 100,
                 max_wall_time: float | None = None, tol: float = 1e-6, jit: bool = False,
                 print_level: int = 0, qp_solver: str = 'hpipm',
                 hessian: str = 'gauss-newton', regularisation: float = 1e-6) -> None:
        if qp_solver not in QP_SOLVERS:
            raise ConfigError(f'rti qp_solver = {qp_solver!r}: allowed: {", ".join(QP_SOLVERS)}')
        if hessian not in HESSIANS:
            raise ConfigError(f'rti hessian = {hessian!r}: allowed: {", ".join(HESSIANS)}')
        self.ocp = ocp
        self.warm = warm
        self.max_iter = int(max_iter)
        self.max_wall_time = max_wall_time
        self.tol = float(tol)
        self.qp_solver = qp_solver
        self.hessian = hessian
        self.print_level = print_level
        self._layout()
        self._build_functions(jit, regularisation)
        self._build_qp(print_level)

    # ------------------------------------------------------------------
    def _layout(self) -> None:
        """Index maps between the NLP vectors (w, g) and the stage-wise QP vectors (z, c)."""
        ocp = self.ocp
        N = ocp.dims.N
        ns = ocp.ns
        zi = 0

        def take(n: int) -> np.ndarray:
            nonlocal zi
            idx = np.arange(zi, zi + n)
            zi += n
            return idx

        self.zx, self.zs, self.zup, self.zu, self.zv = [], [], [], [], []
        nx, nu = [], []
        for k in range(N + 1):
            # ---- stage state x'_k = [x_k, s_k, u_{k-1} (k >= 1)] ----
            self.zx.append(take(NX))
            self.zs.append(take(ns))
            self.zup.append(take(NU) if k >= 1 else np.zeros(0, int))
            nx.append(NX + ns + (NU if k >= 1 else 0))
            # ---- stage control u'_k = [u_k, v_k = s_{k+1}] ----
            if k < N:
                self.zu.append(take(NU))
                self.zv.append(take(ns))
                nu.append(NU + ns)
        self.nz = zi
        w_of_z = np.full(ocp.nw, -1)        # z index of every NLP variable
        for k in range(N + 1):
            w_of_z[ocp.x_index[k]] = self.zx[k]
            if ns:
                w_of_z[ocp.s_index[k]] = self.zs[k]
            if k < N:
                w_of_z[ocp.u_index[k]] = self.zu[k]
        assert np.all(w_of_z >= 0)
        self.w_of_z = w_of_z
        self.N, self.nx_stage, self.nu_stage = N, nx, nu

        # ---- constraint rows: per stage [gap_k, copy rows], [path_k, terminal_k] ----
        rows = []          # NLP g row of every QP row, -1 for the copy rows
        ng = []
        for k in range(N + 1):
            blk = ocp.g_blocks[k]
            if k < N:
                rows.extend(range(blk['gap'].start, blk['gap'].stop))
                rows.extend([-1] * (ns + NU))
            n = 0
            for key in ('path', 'terminal'):
                if key in blk:
                    rows.extend(range(blk[key].start, blk[key].stop))
                    n += blk[key].stop - blk[key].start
            ng.append(n)
        self.ng_stage = ng
        self.c_rows = np.array(rows, int)
        self.nc = len(rows)
        self.c_nlp = np.flatnonzero(self.c_rows >= 0)     # QP rows that are NLP rows
        self.g_of_c = self.c_rows[self.c_nlp]              # ... and their NLP rows
        init = ocp.g_blocks[0]['init']
        self.init_rows = np.arange(init.start, init.stop)
        # ---- z bounds: the NLP's; x_0 fixed by the initial-state constraint per call ----
        self.lbz = np.full(self.nz, -math.inf)
        self.ubz = np.full(self.nz, math.inf)
        self.lbz[w_of_z] = ocp.lbw
        self.ubz[w_of_z] = ocp.ubw
        self.x0_z = self.zx[0]
        lbc = np.zeros(self.nc)
        ubc = np.zeros(self.nc)
        lbc[self.c_nlp] = ocp.lbg[self.g_of_c]
        ubc[self.c_nlp] = ocp.ubg[self.g_of_c]
        self.lbc, self.ubc = lbc, ubc

    def _build_functions(self, jit: bool, regularisation: float) -> None:
        """Build the CasADi functions: QP data at z, cost and constraints for the merit."""
        ocp = self.ocp
        N = self.N
        z = ca.SX.sym('z', self.nz)
        p = ocp.p
        n_p = p.numel()
        r_rate = p[n_p - 2 * NU:n_p - NU]      # weight on torque changes (see ocp.parameters)
        u_prev = p[n_p - NU:]                  # [N m] torque applied before u_0
        # the cost without the torque-rate term, which couples neighbouring stages in w ...
        f_stage = ca.substitute(ocp.f, r_rate, ca.DM.zeros(NU))
        nlp = ca.Function('nlp', [ocp.w, p], [f_stage, ocp.g])
        f, g = nlp(z[self.w_of_z.tolist()], p)
        # ... and with it on the stage-local copy u_{k-1} of x'_k
        for k in range(N):
            before = u_prev if k == 0 else z[self.zup[k].tolist()]
            du = z[self.zu[k].tolist()] - before
            f += 0.5 * ca.dot(r_rate, du * du)
        c_list = []
        for k in range(N + 1):
            blk = ocp.g_blocks[k]
            if k < N:
                c_list.append(g[blk['gap']])
                # ---- copy rows: v_k = s_{k+1}, u_k = u_{k+1}^prev ----
                if ocp.ns:
                    c_list.append(z[self.zv[k].tolist()] - z[self.zs[k + 1].tolist()])
                c_list.append(z[self.zu[k].tolist()] - z[self.zup[k + 1].tolist()])
            for key in ('path', 'terminal'):
                if key in blk:
                    c_list.append(g[blk[key]])
        c = ca.vertcat(*c_list)
        assert c.numel() == self.nc
        lam_c = ca.SX.sym('lam_c', self.nc)
        J = ca.jacobian(c, z)
        grad_f = ca.gradient(f, z)
        if self.hessian == 'gauss-newton':
            H = ca.hessian(f, z)[0]
        else:
            H = ca.hessian(f + ca.dot(lam_c, c), z)[0]
        # a small diagonal keeps the slack and copy directions (no curvature) regular
        H = H + regularisation * ca.DM.eye(self.nz)
        opts = {}
        if jit:
            opts.update(jit_options())
        self.lin = ca.Function('rti_lin', [z, p, lam_c], [H, grad_f, J, c, f],
                               ['z', 'p', 'lam_c'], ['H', 'grad_f', 'J', 'c', 'f'], opts)
        self.fc = ca.Function('rti_fc', [z, p], [f, c], opts)
        self.H_sp = H.sparsity()
        self.J_sp = J.sparsity()

    def _build_qp(self, print_level: int) -> None:
        """Build the QP solver on the stage-wise sparsity."""
        qp = {'h': self.H_sp, 'a': self.J_sp}
        opts: dict = {'error_on_fail': False, 'print_time': False}
        name = self.qp_solver
        if name == 'hpipm':
            opts.update({'N': self.N, 'nx': self.nx_stage, 'nu': self.nu_stage + [0],
                         'ng': self.ng_stage, 'inf': QP_INF,
                         'hpipm': {'mode': 'robust', 'iter_max': 100}})
        elif name == 'fatrop':
            opts.update({'N': self.N, 'nx': self.nx_stage, 'nu': self.nu_stage + [0],
                         'ng': self.ng_stage, 'structure_detection': 'manual',
                         'fatrop': {'print_level': print_level}})
        elif name == 'qrqp':
            opts.update({'print_iter': False, 'print_header': False, 'print_info': False})
        elif name == 'osqp':
            opts.update({'osqp': {'verbose': False, 'eps_abs': 1e-7, 'eps_rel': 1e-7,
                                  'max_iter': 20000, 'polish': True}})
        try:
            self.qp = ca.conic('rti_qp', name, qp, opts)
        except RuntimeError as exc:
            raise SolverError(f'cannot build the {name} QP solver: {exc}') from None

    # ------------------------------------------------------------------
    def to_z(self, w: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Stage-wise QP vector from the NLP decision vector (copies filled in)."""
        z = np.empty(self.nz)
        z[self.w_of_z] = w
        for k in range(self.N):
            if self.ocp.ns:
                z[self.zv[k]] = z[self.zs[k + 1]]
            z[self.zup[k + 1]] = z[self.zu[k]]
        return z

    def solve(self, w0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None = None,
              lam_g0: np.ndarray | None = None) -> SolveResult:
        """One SQP step when warm (multipliers given), SQP iterations to tol when cold."""
        t0 = time.perf_counter()
        p = np.asarray(p, float)
        z = self.to_z(np.asarray(w0, float), p[-NU:])
        lam_c = np.zeros(self.nc)
        if lam_g0 is not None:
            lam_c[self.c_nlp] = np.asarray(lam_g0, float)[self.g_of_c]
        lbz = self.lbz.copy()
        ubz = self.ubz.copy()
        lbz[self.x0_z] = p[:NX]
        ubz[self.x0_z] = p[:NX]
        one_step = self.warm and lam_g0 is not None
        iters = 0
        status = 'unknown'
        ok = False
        lam_z = np.zeros(self.nz)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(p))):
            return self._result(z, lam_z, lam_c, math.nan, 'non-finite input', False, 0, t0,
                                None)
        while True:
            try:
                H, gf, J, c, f = self.lin(z, p, lam_c)
                sol = self.qp(h=H, g=gf, a=J, lba=self.lbc - c, uba=self.ubc - c,
                              lbx=lbz - z, ubx=ubz - z)
                st = self.qp.stats()
            except RuntimeError as exc:
                status = f'QP error: {str(exc).strip().splitlines()[-1]}'
                ok = False
                break
            iters += 1
            dz = np.asarray(sol['x']).ravel()
            qp_ok = bool(st.get('success', False)) and np.all(np.isfinite(dz))
            if not qp_ok:
                status = f'QP failed: {self._qp_status(st)}'
                ok = False
                break
            lam_c_qp = np.asarray(sol['lam_a']).ravel()
            lam_z_qp = np.asarray(sol['lam_x']).ravel()
            if one_step:
                z = np.clip(z + dz, lbz, ubz)
                lam_c, lam_z = lam_c_qp, lam_z_qp
                status, ok = 'rti_step', True
                break
            alpha = self._line_search(z, dz, p, float(f), np.asarray(c).ravel(), gf, lam_c_qp)
            z = np.clip(z + alpha * dz, lbz, ubz)
            lam_c = lam_c + alpha * (lam_c_qp - lam_c)
            lam_z = lam_z + alpha * (lam_z_qp - lam_z)
            step = float(np.max(np.abs(dz))) if dz.size else 0.0
            if step * alpha < self.tol and self._infeasibility(z, p) < self.tol * 10:
                status, ok = 'Solve_Succeeded', True
                break
            if iters >= self.max_iter:
                status, ok = 'Maximum_Iterations_Exceeded', False
                break
            if (self.max_wall_time is not None
                    and time.perf_counter() - t0 > self.max_wall_time):
                status, ok = 'Maximum_WallTime_Exceeded', False
                break
        f_val, _ = self.fc(z, p)
        return self._result(z, lam_z, lam_c, float(f_val), status, ok, iters, t0, p)

    def _line_search(self, z, dz, p, f0, c0, gf, lam_c_qp) -> float:
        """Backtracking on the L1 merit f + sigma * violation (Armijo on the QP model)."""
        sigma = max(1.0, 1.1 * float(np.max(np.abs(lam_c_qp)))) if lam_c_qp.size else 1.0
        phi0 = f0 + sigma * self._viol(c0)
        dphi = float(np.dot(np.asarray(gf).ravel(), dz)) - sigma * self._viol(c0)
        alpha = 1.0
        for _ in range(20):
            f1, c1 = self.fc(z + alpha * dz, p)
            phi1 = float(f1) + sigma * self._viol(np.asarray(c1).ravel())
            if phi1 <= phi0 + 1e-4 * alpha * min(dphi, 0.0) or alpha < 1e-3:
                return alpha
            alpha *= 0.5
        return alpha

    def _viol(self, c: np.ndarray) -> float:
        return float(np.sum(np.maximum(self.lbc - c, 0) + np.maximum(c - self.ubc, 0)))

    def _infeasibility(self, z: np.ndarray, p: np.ndarray) -> float:
        _, c = self.fc(z, p)
        c = np.asarray(c).ravel()
        v = np.maximum(self.lbc - c, 0) + np.maximum(c - self.ubc, 0)
        return float(v.max()) if v.size else 0.0

    def _qp_status(self, st: dict) -> str:
        rs = st.get('return_status', 'unknown')
        if self.qp_solver == 'hpipm' and isinstance(rs, (int, float)):
            return HPIPM_STATUS.get(int(rs), str(rs))
        return str(rs)

    def _result(self, z, lam_z, lam_c, f, status, ok, iters, t0, p) -> SolveResult:
        """Map the stage-wise vectors back to the NLP ordering."""
        ocp = self.ocp
        w = z[self.w_of_z]
        lam_x = lam_z[self.w_of_z].copy()
        lam_g = np.zeros(ocp.ng)
        lam_g[self.g_of_c] = lam_c[self.c_nlp]
        lam_g[self.init_rows] = lam_z[self.x0_z]
        lam_x[ocp.x_index[0]] = 0.0
        finite = bool(np.all(np.isfinite(w)))
        viol = self._infeasibility(z, p) if p is not None and finite else math.nan
        return SolveResult(w, lam_x, lam_g, f, status, ok and finite, iters,
                           time.perf_counter() - t0, viol)
