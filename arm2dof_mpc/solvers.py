# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""NLP back-ends on one transcription: build once, solve many times, report the same stats."""

from __future__ import annotations

from dataclasses import dataclass
import math
import time

from arm2dof_mpc.config import SOLVERS
from arm2dof_mpc.errors import ConfigError, SolverError
from arm2dof_mpc.ocp import MultipleShooting
import casadi as ca
import numpy as np

__all__ = ['SolveResult', 'NlpSolver', 'make_solver']


@dataclass
class SolveResult:
    """What one solve returned, whatever the back-end."""

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    cost: float
    status: str
    success: bool          # converged (or acceptable) with finite numbers
    iterations: int
    wall_s: float          # wall time of the solve call [s]
    max_infeasibility: float = math.nan


class NlpSolver:
    """IPOPT or FATROP through ca.nlpsol on a MultipleShooting problem."""

    def __init__(self, ocp: MultipleShooting, backend: str = 'ipopt', *, max_iter: int = 100,
                 max_wall_time: float | None = None, tol: float = 1e-6, warm: bool = True,
                 jit: bool = False, print_level: int = 0) -> None:
        if backend not in ('ipopt', 'fatrop'):
            raise ConfigError(f'solver = {backend!r}: unknown NLP back-end; allowed: ipopt, '
                              f'fatrop')
        self.ocp = ocp
        self.backend = backend
        opts: dict = {'print_time': False, 'error_on_fail': False}
        if jit:
            opts.update(jit_options())
        if backend == 'ipopt':
            ip = {
                'print_level': print_level, 'sb': 'yes', 'max_iter': int(max_iter),
                'tol': tol, 'acceptable_tol': max(tol * 100, 1e-4), 'acceptable_iter': 5,
                # an 'acceptable' point must still meet the constraints (default allows 1e-2)
                'acceptable_constr_viol_tol': 1e-5,
                'linear_solver': 'mumps', 'mu_strategy': 'adaptive',
                'nlp_scaling_method': 'gradient-based',
            }
            if warm:
                ip.update({'warm_start_init_point': 'yes', 'mu_init': 1e-3,
                           'warm_start_bound_push': 1e-6, 'warm_start_slack_bound_push': 1e-6,
                           'warm_start_mult_bound_push': 1e-6})
            if max_wall_time is not None:
                ip['max_wall_time'] = float(max_wall_time)
            opts['ipopt'] = ip
        else:
            opts.update({'structure_detection': 'auto', 'equality': ocp.equality,
                         'expand': True, 'fatrop': {'print_level': print_level,
                                                    'max_iter': int(max_iter), 'tol': tol}})
            if max_wall_time is not None:
                opts['fatrop']['max_wall_time'] = float(max_wall_time)
        try:
            self.solver = ca.nlpsol(f'{backend}_solver', backend, ocp.nlp, opts)
        except RuntimeError as exc:
            raise SolverError(f'cannot build the {backend} solver: {_first_line(exc)}') from None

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
            wall = time.perf_counter() - t0
            n = self.ocp.nw
            return SolveResult(np.full(n, np.nan), np.zeros(n), np.zeros(self.ocp.ng), math.nan,
                               f'Exception: {_first_line(exc)}', False, 0, wall)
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


def make_solver(ocp: MultipleShooting, backend: str, **kw) -> NlpSolver:
    """Build the back-end named by the `solver` parameter."""
    if backend not in SOLVERS:
        raise ConfigError(f'solver = {backend!r}: unknown back-end; allowed: {", ".join(SOLVERS)}')
    if backend == 'rti':
        from arm2dof_mpc.rti import RtiSolver
        return RtiSolver(ocp, **kw)
    return NlpSolver(ocp, backend, **kw)


def jit_options() -> dict:
    """Return CasADi just-in-time compilation options (a clear error without a C compiler)."""
    import shutil
    if shutil.which('gcc') is None and shutil.which('cc') is None:
        raise ConfigError('jit = true needs a C compiler (gcc or cc) on PATH; none found')
    return {'jit': True, 'compiler': 'shell',
            'jit_options': {'flags': ['-O2'], 'verbose': False}}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[-1] if text else type(exc).__name__
