# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""NLP back-ends through ca.nlpsol (IPOPT, FATROP), and the rescued pairing of two solves."""

from __future__ import annotations

from dataclasses import replace
import time

from arm2dof_mpc.config import HESSIANS
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers import jit_cache
from arm2dof_mpc.control.solvers.result import failed_result, Solver, SolveResult
from arm2dof_mpc.errors import ConfigError, last_line, SolverError
import casadi as ca
import numpy as np

__all__ = ['NlpSolver', 'RescuedSolver', 'FatropOrder', 'gauss_newton_hessian', 'ipopt_options']


def ipopt_options(max_iter: int, tol: float, warm: bool, max_wall_time: float | None,
                  print_level: int = 0) -> dict:
    """Return IPOPT's options for one MPC or open-loop solve."""
    ip = {
        'print_level': print_level, 'sb': 'yes', 'max_iter': int(max_iter),
        'tol': tol, 'acceptable_tol': max(tol * 100, 1e-4), 'acceptable_iter': 5,
        # an 'acceptable' point must still meet the constraints (default allows 1e-2)
        'acceptable_constr_viol_tol': 1e-5,
        'linear_solver': 'mumps', 'mu_strategy': 'adaptive',
        # no MUMPS scaling: faster per solve, the same iterations and result
        'mumps_scaling': 0, 'mumps_permuting_scaling': 0,
        'nlp_scaling_method': 'gradient-based',
    }
    if warm:
        ip.update({'warm_start_init_point': 'yes', 'mu_init': 1e-3,
                   'warm_start_bound_push': 1e-6, 'warm_start_slack_bound_push': 1e-6,
                   'warm_start_mult_bound_push': 1e-6})
    if max_wall_time is not None:
        ip['max_wall_time'] = float(max_wall_time)
    return ip


class NlpSolver:
    """IPOPT or FATROP through ca.nlpsol on a MultipleShooting problem."""

    def __init__(self, ocp: MultipleShooting, backend: str = 'ipopt', *, max_iter: int = 100,
                 max_wall_time: float | None = None, tol: float = 1e-6, warm: bool = True,
                 jit: bool = False, print_level: int = 0, hessian: str = 'exact') -> None:
        if hessian not in HESSIANS:
            raise ConfigError(f'hessian = {hessian!r}: unknown; allowed: {", ".join(HESSIANS)}')
        if backend not in ('ipopt', 'fatrop'):
            raise ConfigError(f'solver = {backend!r}: unknown NLP back-end; allowed: ipopt, '
                              f'fatrop')
        self.ocp = ocp
        self.backend = backend
        # calc_lam_p off: CasADi would otherwise evaluate the parameter sensitivities after
        # every solve, which nothing here reads
        opts: dict = {'print_time': False, 'error_on_fail': False, 'calc_lam_p': False}
        nlp = ocp.nlp
        if backend == 'ipopt':
            opts['ipopt'] = ipopt_options(max_iter, tol, warm, max_wall_time, print_level)
            if hessian == 'gauss-newton':
                # The Hessian of the cost alone (the constraints' curvature left out), as an
                # SQP-GN method uses it. The cost is quadratic, so it is constant for given
                # weights and IPOPT evaluates it once per solve. The converged point meets
                # the same KKT test (with the true gradients), only the steps differ.
                opts['hess_lag'] = gauss_newton_hessian(ocp)
                opts['ipopt']['hessian_constant'] = 'yes'
        else:
            # FATROP reads stage k as [x_{k+1} - F(x_k, u_k)], then every other constraint of
            # stage k: its automatic structure detection fails on the transcription's order
            # ([init], [path], [F - x_{k+1}] per stage), so it gets that order and sign
            order = FatropOrder(ocp)
            nlp = order.nlp
            # FATROP 1.1.8 knows neither max_wall_time nor warm_start_init_point (each makes
            # every solve raise 'option not supported'); max_iter bounds the time instead
            opts.update({'structure_detection': 'auto', 'equality': order.equality,
                         'expand': True, 'fatrop': {'print_level': print_level,
                                                    'max_iter': int(max_iter), 'tol': tol}})
            if warm:
                opts['fatrop'].update(FATROP_WARM)
        try:
            # jit: the derivative functions compiled once and cached on disk (jit_cache)
            build = jit_cache.nlpsol if jit else ca.nlpsol
            self.solver = build(f'{backend}_solver', backend, nlp, opts)
        except RuntimeError as exc:
            raise SolverError(f'cannot build the {backend} solver: {last_line(exc)}') from None
        if backend == 'fatrop':
            self.solver = _ReorderedNlpsol(self.solver, order)

    def solve(self, w0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None = None,
              lam_g0: np.ndarray | None = None) -> SolveResult:
        """One solve from the guess (w0, lam_x0, lam_g0) with parameters p."""
        args = {'x0': w0, 'p': p, 'lbx': self.ocp.lbw, 'ubx': self.ocp.ubw,
                'lbg': self.ocp.lbg, 'ubg': self.ocp.ubg}
        if lam_x0 is not None:
            args['lam_x0'] = lam_x0
        if lam_g0 is not None:
            args['lam_g0'] = lam_g0
        t0 = time.perf_counter()
        try:
            sol = self.solver(**args)
            stats = self.solver.stats()
        except RuntimeError as exc:  # evaluation errors, NaN in the problem data
            return failed_result(self.ocp, f'Exception: {last_line(exc)}',
                                 time.perf_counter() - t0)
        wall = time.perf_counter() - t0
        w = sol['x'].full().ravel()
        status = str(stats.get('return_status', 'unknown'))
        ok = bool(stats.get('success', False)) or status == 'Solved_To_Acceptable_Level'
        finite = bool(np.all(np.isfinite(w)))
        g = sol['g'].full().ravel()
        viol = np.maximum(self.ocp.lbg - g, 0) + np.maximum(g - self.ocp.ubg, 0)
        viol = np.where(np.isfinite(viol), viol, np.inf)
        iters = stats.get('iter_count', 0)
        return SolveResult(w, sol['lam_x'].full().ravel(), sol['lam_g'].full().ravel(),
                           float(sol['f']), status, ok and finite, int(iters), wall,
                           float(viol.max()) if viol.size else 0.0)


# FATROP options of the warm-started solver, by measurement (4 closed loops each, far/near,
# paper noise): defaults 8 iterations (median) and 2 fallbacks; mu_init 1e-3 alone 6
# fallbacks; mu_init = bound_push = 1e-3 7 iterations, none; 1e-4 (with bound_frac) 11
FATROP_WARM: dict = {'mu_init': 1e-3, 'bound_push': 1e-3}
FATROP_STATUS = {0: 'Solve_Succeeded', 1: 'Maximum_Iterations_Exceeded'}


class FatropOrder:
    """The transcription with each stage's constraints in FATROP's order and sign."""

    def __init__(self, ocp: MultipleShooting) -> None:
        perm = []
        sign = np.ones(ocp.ng)
        for blk in ocp.g_blocks:
            for key in ('gap', 'init', 'path', 'terminal'):
                if key in blk:
                    perm.extend(range(blk[key].start, blk[key].stop))
            if 'gap' in blk:
                sign[blk['gap']] = -1.0    # x_{k+1} - F(x_k, u_k)
        self.perm = np.array(perm, int)
        self.sign = sign[self.perm]
        self.equality = [ocp.equality[i] for i in self.perm]
        g = ca.DM(self.sign) * ocp.g[self.perm.tolist()]
        self.nlp = {'x': ocp.w, 'p': ocp.p, 'f': ocp.f, 'g': g}

    def bounds(self, lbg: np.ndarray, ubg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Constraint bounds in FATROP's order and sign."""
        lo, hi = np.asarray(lbg, float)[self.perm], np.asarray(ubg, float)[self.perm]
        flip = self.sign < 0
        return np.where(flip, -hi, lo), np.where(flip, -lo, hi)

    def to_fatrop(self, v: np.ndarray) -> np.ndarray:
        """Put a constraint vector (values or multipliers) in FATROP's order and sign."""
        return self.sign * np.asarray(v, float).ravel()[self.perm]

    def from_fatrop(self, v) -> np.ndarray:
        """Put a constraint vector from FATROP's order and sign back into the transcription's."""
        out = np.empty(self.perm.size)
        out[self.perm] = self.sign * np.asarray(v, float).ravel()
        return out


class _ReorderedNlpsol:
    """Call a FATROP nlpsol built on FatropOrder with the transcription's constraint order."""

    def __init__(self, solver: ca.Function, order: FatropOrder) -> None:
        self.solver = solver
        self.order = order

    def __call__(self, **args) -> dict:
        o = self.order
        args = dict(args)
        args['lbg'], args['ubg'] = o.bounds(args['lbg'], args['ubg'])
        if 'lam_g0' in args:
            args['lam_g0'] = o.to_fatrop(args['lam_g0'])
        sol = dict(self.solver(**args))
        sol['g'] = ca.DM(o.from_fatrop(sol['g']))
        sol['lam_g'] = ca.DM(o.from_fatrop(sol['lam_g']))
        return sol

    def stats(self) -> dict:
        """Return the inner solver's statistics with a readable return_status."""
        st = dict(self.solver.stats())
        flag = st.get('return_status')
        st['return_status'] = FATROP_STATUS.get(flag, f'fatrop_return_flag_{flag}')
        return st


class RescuedSolver:
    """
    A fast solver, and a robust one that continues where it stopped if it does not converge.

    The MPC's warm solves: IPOPT with the Gauss-Newton Hessian, capped at a few iterations,
    then IPOPT with the exact Hessian. Gauss-Newton converges in 1-9 iterations in 90 % of
    the solves but only linearly when the arm is far from its plan (p99 90 iterations on
    noisy runs with excursions, and budget overruns); the exact Hessian takes over there.
    """

    def __init__(self, fast: Solver, robust: Solver) -> None:
        self.fast = fast
        self.robust = robust
        self.ocp = fast.ocp
        self.rescues = 0

    def solve(self, w0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None = None,
              lam_g0: np.ndarray | None = None) -> SolveResult:
        """Solve with the fast solver; on failure go on from its last iterate, robustly."""
        first = self.fast.solve(w0, p, lam_x0, lam_g0)
        if first.success:
            return first
        self.rescues += 1
        # from where the fast solve stopped (faster than restarting from the guess)
        usable = (np.all(np.isfinite(first.w)) and np.all(np.isfinite(first.lam_x))
                  and np.all(np.isfinite(first.lam_g)))
        if usable:
            second = self.robust.solve(first.w, p, first.lam_x, first.lam_g)
        else:
            second = self.robust.solve(w0, p, lam_x0, lam_g0)
        return replace(second, iterations=first.iterations + second.iterations,
                       wall_s=first.wall_s + second.wall_s)


def gauss_newton_hessian(ocp: MultipleShooting) -> ca.Function:
    """Return IPOPT's Hessian of the Lagrangian with the constraint terms left out."""
    lam_f = ca.SX.sym('lam_f')
    lam_g = ca.SX.sym('lam_g', ocp.ng)
    H = lam_f * ocp.cost_hessian
    return ca.Function('nlp_hess_l', [ocp.w, ocp.p, lam_f, lam_g], [ca.triu(H)],
                       ['x', 'p', 'lam_f', 'lam_g'], ['triu_hess_gamma_x_x'])
