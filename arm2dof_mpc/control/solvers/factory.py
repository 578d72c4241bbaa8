# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The one place that builds solvers: a back-end by name, and the MPC's recipe of solvers.

Every back-end implements `solve_result.Solver` (`solve(w0, p, lam_x0, lam_g0) ->
SolveResult`). Adding one touches `make_solver`, the `solver` choices in `config.SOLVERS`
and its tests. `mpc_solvers` is the MPC's recipe: which solver serves warm starts, which
cold starts, how they share the time budget, and the test hook that reports failures.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import os
import time
from typing import Any, Mapping

from arm2dof_mpc.config import Settings, SOLVERS
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers.nlp import NlpSolver, RescuedSolver
from arm2dof_mpc.control.solvers.result import Solver, SolveResult
from arm2dof_mpc.control.solvers.rti import RtiSolver
from arm2dof_mpc.errors import ConfigError

__all__ = ['make_solver', 'MpcSolvers', 'mpc_solvers', 'setup_solver', 'FailureInjector',
           'MPC_TOL', 'GAUSS_NEWTON_ITER', 'FAST_SHARE']

MPC_TOL = 1e-4  # optimality tolerance of each MPC solve (2 instead of 3 median iterations)
# iterations of a Gauss-Newton warm solve before the exact Hessian takes over (RescuedSolver)
GAUSS_NEWTON_ITER = 15
FAST_SHARE = 0.3  # part of solve_budget the Gauss-Newton attempt may use
SETUP_MAX_ITER = 500  # the unbudgeted solve that prepares the first warm start
# advanced-step: the share of the preparation budget its solve may take; the rest of the
# preparation (the feedback law's sensitivity and QP data, the EKF prediction) took 2.4 ms
# median, 4.4 ms p99 and 6.8 ms at most of the 12 ms at 50 Hz, N = 100 (60 s, sqp): with the
# whole budget for the solve 14 of 3000 preparations overran it, with 75 % 1-2
PREPARATION_SOLVE_SHARE = 0.65


def make_solver(ocp: MultipleShooting, backend: str, **kw: Any) -> Solver:
    """Build the back-end named by the `solver` parameter on a problem."""
    if backend not in SOLVERS:
        raise ConfigError(f'solver = {backend!r}: unknown back-end; allowed: {", ".join(SOLVERS)}')
    if backend in ('rti', 'sqp'):   # the stage-wise HPIPM QP: one step, or to convergence
        return RtiSolver(ocp, converge=backend == 'sqp', **kw)
    return NlpSolver(ocp, backend, **kw)


@dataclass
class MpcSolvers:
    """The solvers of one MPC problem."""

    warm: Solver   # every sample, from the shifted previous solution
    cold: Solver   # from a cold guess: the first solve, after a jump or repeated failures


def mpc_solvers(ocp: MultipleShooting, settings: Settings,
                injector: FailureInjector | None = None) -> MpcSolvers:
    """
    Build the MPC's solvers for `settings` (back-end, Hessian, budget) on a problem.

    IPOPT with the Gauss-Newton Hessian: a few GN iterations, then the exact Hessian from
    where they stopped (RescuedSolver), the two sharing the budget (FAST_SHARE for the
    first). Cold starts keep IPOPT's exact Hessian: from a state inside an object the
    Gauss-Newton one ran into the iteration limit (1000) where exact converges. With
    `deterministic` the solves have no wall-time limit, only their iteration limits. With an
    active `injector` both are wrapped so that the injected failures count across every
    solver (and every problem variant) of the controller.
    """
    s = settings
    # [s] wall time (advanced-step: also within the preparation's), or iterations only
    budget = None if s.timing.deterministic else (
        min(s.optimiser.solve_budget, PREPARATION_SOLVE_SHARE * s.preparation_time)
        if s.timing.scheme == 'advanced-step' else s.optimiser.solve_budget)
    kw = {'max_iter': s.optimiser.max_iter, 'max_wall_time': budget, 'jit': s.optimiser.jit,
          'tol': MPC_TOL}
    if s.optimiser.solver == 'ipopt' and s.warm_hessian == 'gauss-newton':
        fast = make_solver(ocp, 'ipopt', warm=True, hessian='gauss-newton', **dict(
            kw, max_iter=min(s.optimiser.max_iter, GAUSS_NEWTON_ITER),
            max_wall_time=None if budget is None else FAST_SHARE * budget))
        robust = make_solver(ocp, 'ipopt', warm=True, **dict(
            kw, max_wall_time=None if budget is None else (1 - FAST_SHARE) * budget))
        warm: Solver = RescuedSolver(fast, robust)
    else:
        warm = make_solver(ocp, s.optimiser.solver, warm=True, **kw)
    solver = s.optimiser.solver
    cold = warm if solver in ('rti', 'sqp') else make_solver(ocp, solver, warm=False, **kw)
    if injector is not None and injector.active:
        same = cold is warm
        warm = _HookedSolver(warm, injector)
        cold = warm if same else _HookedSolver(cold, injector)
    return MpcSolvers(warm, cold)


def setup_solver(ocp: MultipleShooting, settings: Settings) -> Solver:
    """
    Build the unbudgeted solver whose solve from initial_state warm-starts the first sample.

    IPOPT whatever the back-end: RTI's and FATROP's own cold starts fail on long horizons
    (measured at N >= 80). Never compiled: it runs once per start, and compiling the
    unrolled NLP takes minutes (about 30 at N = 100) for a solve of a second or less.
    """
    return make_solver(ocp, 'ipopt', warm=False, max_iter=max(settings.optimiser.max_iter,
                                                              SETUP_MAX_ITER),
                       max_wall_time=None, jit=False)


# ---------------------------------------------------------------------------
# test hook: solver failures on demand
# ---------------------------------------------------------------------------

class FailureInjector:
    """
    TEST HOOK: make solves after+1 .. after+count report failure, or every solve slower.

    Set by the environment variable ARM2DOF_MPC_TEST_HOOKS of the process that builds the
    controller (the fault suite sets it for the mpc_node it starts), e.g.
    `failures=10,after=40` or `delay=0.03` ([s]); unset: off. It is no parameter: nothing a
    user configures. The real solve still runs (its time counts), only its result is marked
    failed, so the controller takes its fallback path exactly as on a real IPOPT failure;
    with `delay` every solve also takes that much longer: overload made by the test,
    whatever the machine's speed.
    """

    STATUS = 'Injected_Failure (test hook)'
    ENV = 'ARM2DOF_MPC_TEST_HOOKS'

    def __init__(self, count: int = 0, after: int = 0, delay: float = 0.0) -> None:
        self.count = int(count)
        self.after = int(after)
        self.delay = float(delay)  # [s]
        self.calls = 0
        self.injected = 0

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> FailureInjector:
        """Return the injector ARM2DOF_MPC_TEST_HOOKS asks for (ConfigError if malformed)."""
        text = environ.get(cls.ENV, '').strip()
        values: dict[str, float] = {}
        for item in filter(None, (part.strip() for part in text.split(','))):
            key, sep, value = item.partition('=')
            key = key.strip()
            try:
                if not sep or key not in ('failures', 'after', 'delay'):
                    raise ValueError(item)
                number = float(value)
                if number < 0 or (key != 'delay' and number != int(number)):
                    raise ValueError(item)
            except ValueError:
                raise ConfigError(f'{cls.ENV}={text!r}: expected comma-separated failures=N, '
                                  f'after=M (whole numbers >= 0), delay=S (seconds >= 0); '
                                  f'bad item {item!r}') from None
            values[key] = number
        return cls(int(values.get('failures', 0)), int(values.get('after', 0)),
                   values.get('delay', 0.0))

    @property
    def active(self) -> bool:
        """Tell whether any failure or delay is configured."""
        return self.count > 0 or self.delay > 0.0

    def next_fails(self) -> bool:
        """Count one solve; tell whether it is to fail."""
        self.calls += 1
        fail = self.after < self.calls <= self.after + self.count
        self.injected += int(fail)
        return fail


class _HookedSolver:
    """A solver under the test hooks: each solve delayed (`delay`), maybe failed."""

    def __init__(self, inner: Solver, injector: FailureInjector) -> None:
        self.inner = inner
        self.injector = injector
        self.ocp = inner.ocp

    def solve(self, *args: Any, **kwargs: Any) -> SolveResult:
        """Solve with the real back-end, then maybe mark the result failed."""
        res = self.inner.solve(*args, **kwargs)
        if self.injector.delay > 0.0:
            time.sleep(self.injector.delay)
        if self.injector.next_fails():
            return replace(res, success=False, status=FailureInjector.STATUS)
        return res
