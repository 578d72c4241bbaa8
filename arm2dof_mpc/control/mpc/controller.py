# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The MPC of paper section III-B: built once, solved once per sample, never without a torque.

`MpcController` puts together the parts, each in its own module: the problem variants and
their solvers (`variants.py`), the problem description each solve takes (`problem.py`), the
weight schedule (`schedule.py`), where solves start (`warm_start.py`) and what a failed
sample gets (`fallback.py`). What is left here: one solve from an estimate, the turns taken
off wound-up angles, and the plan solved at build time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time
from typing import Any

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.estimation.estimate import as_estimate, Estimate
from arm2dof_mpc.control.estimation.estimator import prior_estimate
from arm2dof_mpc.control.model import NU
from arm2dof_mpc.control.mpc.fallback import PlanFallback
from arm2dof_mpc.control.mpc.schedule import WeightSchedule
from arm2dof_mpc.control.mpc.variants import ProblemVariants, Variant
from arm2dof_mpc.control.mpc.warm_start import cold_guess, WarmStarts
from arm2dof_mpc.control.problem.parameters import ProblemParameters
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers.factory import FailureInjector, MpcSolvers, setup_solver
from arm2dof_mpc.control.solvers.result import SolveResult
from arm2dof_mpc.errors import ConfigError
import numpy as np

__all__ = ['MpcController', 'MpcStep', 'Solution', 'nominal_problem', 'TURN_HYSTERESIS']

# whole turns are taken off an angle that gets this far from its target (an arm that fell and
# spun freely can have link 2 wound up by ten turns: unwinding them at the speed limit took
# 25 s, although the arm is upright at any multiple of 2 pi); hysteresis against flip-flop
TURN_HYSTERESIS = 1.5 * math.pi  # [rad]
# ProblemParameters fields that set_problem may change (the rest is set per solve)
PROBLEM_FIELDS = ('x_target', 'obstacles', 'obstacle_margin', 'omega_limit', 'slack_weight',
                  'r_rate')


@dataclass
class MpcStep:
    """The outcome of one controller call."""

    u: np.ndarray                 # [N m] torque to apply now (finite, within the limits)
    status: str                   # solver status, or why a fallback was used
    success: bool                 # the optimiser returned a usable solution
    fallback: bool                # u comes from the shifted previous plan
    iterations: int
    solve_s: float                # [s] wall time of the whole call
    optimizer_s: float            # [s] wall time inside the optimiser
    slack: float                  # largest slack of the softened state constraints
    cold: bool                    # solved from a cold guess
    X: np.ndarray = field(repr=False)   # (N+1, 4) predicted states of the plan in use
    U: np.ndarray = field(repr=False)   # (N, 2) predicted torques of the plan in use
    # advanced-step (scheme.py): how the torque was found: 'solve' (on arrival), 'linear',
    # 'qp', 'clip' (feedback on a prepared plan), 'fallback' (the shifted previous plan)
    path: str = 'solve'
    feedback_s: float = math.nan        # [s] the feedback call (nan: the solve was on arrival)
    preparation_s: float = math.nan     # [s] the preparation this feedback used
    prediction_error: float = math.nan  # |x - x_predicted| of the feedback


@dataclass
class Solution:
    """A usable solve: its primal-dual point, the parameters and the problem variant."""

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    p: np.ndarray
    variant: Variant
    factorisation: object = None     # the solver's (SolveResult.factorisation)


def nominal_problem(s: Settings) -> ProblemParameters:
    """Return the problem a parameter file describes (state and torques filled per solve)."""
    return ProblemParameters(
        x_init=s.x0, x_target=s.xf, obstacles=s.obstacles, Q=np.asarray(s.problem.q_diag, float),
        R=np.asarray(s.problem.r_diag, float), obstacle_margin=s.problem.obstacle_margin,
        omega_limit=s.problem.omega_max - s.problem.omega_margin,
        slack_weight=s.problem.slack_weight,
        r_rate=np.asarray(s.problem.r_rate, float))


class TurnUnwinder:
    """Whole turns taken off angles far from the target: a wound-up arm holds where it is."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """No turns taken off."""
        self.turns = np.zeros(2)   # [rad]

    def centre(self, x: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, bool]:
        """(x with the turns taken off, whether the turns changed) (hysteresis)."""
        changed = bool(np.any(np.abs(x[:2] - self.turns - target[:2]) > TURN_HYSTERESIS))
        if changed:
            self.turns = 2 * math.pi * np.round((x[:2] - target[:2]) / (2 * math.pi))
        x = x.copy()
        x[:2] -= self.turns
        return x, changed


class MpcController:
    """
    Nonlinear MPC on the shared multiple-shooting transcription.

    Torque bounds are hard; the speed bounds and the object clearances on nodes 1..N are
    softened under an L1 penalty (`slack_weight`), a slack per node for the speed rows and one
    for the clearances, so a measured state beyond a limit or inside an object never makes the
    problem infeasible. The objects are kept `obstacle_margin` further out than their radius
    to cover the estimation error.
    """

    def __init__(self, settings: Settings) -> None:
        s = settings
        self.settings = s
        self.N = s.problem.horizon
        self.tau_max = s.problem.tau_max
        # TEST HOOK (ARM2DOF_MPC_TEST_HOOKS): one count across every solver of every variant
        self.injector = FailureInjector.from_env()
        self.variants = ProblemVariants(s, self.injector)
        self.schedule = WeightSchedule.from_settings(s)
        self.problem = nominal_problem(s)
        self.variant = self.variants.for_objects(self.problem.obstacles,
                                                 self.problem.obstacle_margin)
        self.starts = WarmStarts(s.optimiser.fallback_cold_start)
        self.fallback = PlanFallback(s.problem.horizon, s.problem.tau_max, s.problem.omega_max)
        self.unwinder = TurnUnwinder()
        self.reset()
        # the plan before the first measurement backs off by the prior's covariance
        prior = prior_estimate(s)
        self.prior: Estimate = prior if prior is not None else as_estimate(s.x0)
        self.starts.initial, self._initial_status = self._warm_up(self.prior)
        self.reset()

    # ---- the problem ----
    @property
    def ocp(self) -> MultipleShooting:
        """Return the transcription in use."""
        return self.variant.ocp

    @property
    def solvers(self) -> MpcSolvers:
        """Return the solvers of the transcription in use."""
        return self.variant.solvers

    def set_problem(self, **changes: Any) -> None:
        """
        Change the target, objects, margins or limits without rebuilding the solver.

        Keys: the ProblemParameters fields x_target, obstacles ((n, 3) rows [x, y, r], the
        same n), obstacle_margin, omega_limit, slack_weight, r_rate. Raises ConfigError.
        """
        unknown = set(changes) - set(PROBLEM_FIELDS)
        if unknown:
            raise ConfigError(f'unknown MPC problem field {sorted(unknown)[0]!r} '
                              f'(known: {", ".join(PROBLEM_FIELDS)})')
        problem = self.problem.replace(**changes)
        self.ocp.parameters(problem)   # validated by packing it once (ConfigError)
        variant = self.variants.for_objects(problem.obstacles, problem.obstacle_margin)
        self.starts.moved(self.ocp, variant.ocp)
        self.problem, self.variant = problem, variant

    def update(self, settings: Settings) -> None:
        """Follow a run-time change of the parameters (objects, target, weights, margins)."""
        fresh = nominal_problem(settings)
        self.schedule.set_weights(settings.problem.q_diag, settings.problem.r_diag,
                                  settings.schedule.hold_q_diag,
                                  settings.schedule.hold_r_diag)
        self.set_problem(**{name: getattr(fresh, name) for name in PROBLEM_FIELDS})

    def parameters(self, x: np.ndarray | Estimate, X_guess: np.ndarray | None = None
                   ) -> np.ndarray:
        """
        Return the NLP parameter vector of a solve from x (the weights in force).

        X_guess (N+1, 4): the states the solve starts from (its warm start), where the
        clearance back-offs are linearised; None: at x.
        """
        est = as_estimate(x)
        Q, R = self.schedule.weights()
        prob = self.problem.replace(x_init=est.x, u_prev=self.u_prev, Q=Q, R=R,
                                    backoff=self.backoffs(est, X_guess))
        if self.settings.problem.plan_with_torque_error:
            prob = prob.replace(tau_offset=est.tau_error, tau_gain=est.tau_gain)
        return self.ocp.parameters(prob)

    def backoffs(self, est: Estimate, X_guess: np.ndarray | None = None
                 ) -> np.ndarray | None:
        """
        Return per node and path row how far the plan keeps inside (None: nowhere).

        From the covariance one sample on (the one-step prediction's, else the estimate's),
        on nodes 1..N alike (every node becomes the next one of a later plan), so that the
        true arm, not only the plan, stays within the limits:
        - the speed rows by omega_backoff standard deviations of that speed;
        - each clearance row by obstacle_backoff standard deviations of that clearance,
          sqrt(J P_angles J') with J its gradient in the angles at the node's state of
          X_guess (at est.x without one).
        """
        s = self.settings
        P = est.P_next if est.P_next is not None else est.P
        if P is None or (s.problem.omega_backoff <= 0 and s.problem.obstacle_backoff <= 0):
            return None
        sd = np.sqrt(np.maximum(np.diag(P)[2:4], 0.0))     # [rad/s] omega1, omega2
        b = np.zeros((self.N + 1, self.ocp.n_path))
        # the rows of omega1 (upper, lower), then omega2
        b[1:, 0:2] = s.problem.omega_backoff * sd[0]
        b[1:, 2:4] = s.problem.omega_backoff * sd[1]
        if s.problem.obstacle_backoff > 0 and self.ocp.n_path > 4:
            theta = (np.asarray(X_guess, float)[1:, :2] if X_guess is not None
                     else np.tile(est.x[:2], (self.N, 1)))
            J = self.ocp.clearance_jacobian(theta, self.problem.obstacles)   # (N, n_c, 2)
            var = np.einsum('kij,jl,kil->ki', J, P[:2, :2], J)
            b[1:, 4:] = s.problem.obstacle_backoff * np.sqrt(np.maximum(var, 0.0))
        return b

    # ------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start and the plan (e.g. after the arm was reset)."""
        self.starts.reset()
        self._forget_plan()
        self.u_prev = np.zeros(NU)   # [N m] the torque acting before u_0 (torque-rate term)
        self.fallbacks = 0
        self.failures = 0
        self.solves = 0

    def restart(self) -> None:
        """Forget the warm start, the plan and the phase, keep the counts (after a safe stop)."""
        self.starts.forget()
        self._forget_plan()

    def _forget_plan(self) -> None:
        """Forget the plan, its fallback, the turns taken off and the weight phase."""
        self.fallback.reset()
        self.unwinder.reset()
        self.schedule.reset()
        self.consecutive_failures = 0
        self.solution: Solution | None = None

    def braking(self, u: np.ndarray, why: str, t0: float) -> MpcStep:
        """Return the step of a sample in which the arm is braked instead of driven."""
        u = np.asarray(u, float).reshape(NU)
        self.u_prev = u.copy()
        return MpcStep(u=u, status=f'safe stop: {why}', success=False, fallback=False,
                       iterations=0, solve_s=time.perf_counter() - t0, optimizer_s=0.0,
                       slack=math.nan, cold=False, X=np.full((self.N + 1, 4), math.nan),
                       U=np.zeros((self.N, NU)), path='brake')

    def applied(self, u: np.ndarray) -> None:
        """Note the torque that acts from now on (the torque-rate term of the next solve)."""
        self.u_prev = np.asarray(u, float).reshape(NU).copy()

    # ------------------------------------------------------------------
    def solve(self, x: np.ndarray | Estimate) -> MpcStep:
        """One MPC step from the (estimated) state x: a finite, bounded torque, always."""
        est = as_estimate(x)
        x = est.x
        if np.all(np.isfinite(x)):
            x, changed = self.unwinder.centre(x, self.problem.x_target)
            if changed:
                self.starts.forget()  # the guesses are in the old angles
        step = self._solve(est.with_state(x))
        turns = self.unwinder.turns
        if np.any(turns):  # the plan in the caller's angles
            step.X = step.X.copy()
            step.X[:, :2] += turns
        return step

    def _solve(self, est: Estimate) -> MpcStep:
        t0 = time.perf_counter()
        x = est.x
        self.solves += 1
        self.solution = None
        if not np.all(np.isfinite(x)):
            return self._fallback('non-finite state', t0, 0.0, 0)
        self.fallback.x_last = x
        self.schedule.update(x, self.problem.x_target)
        ocp = self.ocp
        w0, lam_x0, lam_g0, cold = self.starts.choose(ocp, x, self.consecutive_failures)
        solver = self.solvers.cold if cold else self.solvers.warm
        # the clearance back-off is linearised at the warm start's states (only when it is on)
        X_guess = ocp.unpack(w0)[0] if self.settings.problem.obstacle_backoff > 0 else None
        p = self.parameters(est, X_guess)
        try:
            res: SolveResult = solver.solve(w0, p, lam_x0, lam_g0)
        except Exception as exc:  # a solver must never take the controller down
            return self._fallback(f'solver error: {exc}', t0, 0.0, 0, cold)
        X, U, S = ocp.unpack(res.w)
        usable = (res.success and np.all(np.isfinite(res.w)) and np.all(np.isfinite(U))
                  and np.all(np.abs(U) <= self.tau_max * (1 + 1e-6)))
        if not usable:
            self.starts.failed(ocp, res)
            return self._fallback(res.status, t0, res.wall_s, res.iterations, cold)
        self.starts.accepted(ocp, res)
        return self._accept(Solution(res.w, res.lam_x, res.lam_g, p, self.variant,
                                     res.factorisation), X, U, S,
                            status=res.status, iterations=res.iterations,
                            solve_s=time.perf_counter() - t0, optimizer_s=res.wall_s, cold=cold)

    def _accept(self, solution: Solution, X: np.ndarray, U: np.ndarray, S: np.ndarray, *,
                status: str, iterations: int, solve_s: float, optimizer_s: float,
                cold: bool) -> MpcStep:
        """Take a usable solution as the plan in force; its first torque is applied."""
        self.consecutive_failures = 0
        self.solution = solution
        self.fallback.accept(X, U)
        u = np.clip(U[0], -self.tau_max, self.tau_max)
        self.u_prev = u
        return MpcStep(u=u, status=status, success=True, fallback=False, iterations=iterations,
                       solve_s=solve_s, optimizer_s=optimizer_s,
                       slack=float(np.max(S)) if S.size else 0.0, cold=cold, X=X, U=U)

    def _fallback(self, why: str, t0: float, opt_s: float, iters: int,
                  cold: bool = False) -> MpcStep:
        """Use the next control of the last good plan (shifted); brake() without one."""
        self.fallbacks += 1
        self.failures += 1
        self.consecutive_failures += 1
        had_plan = self.fallback.U is not None
        u, X, U = self.fallback.torque()
        if had_plan:
            self.starts.aged(self.ocp)
        self.u_prev = u
        return MpcStep(u=u, status=why, success=False, fallback=True, iterations=iters,
                       solve_s=time.perf_counter() - t0, optimizer_s=opt_s, slack=math.nan,
                       cold=cold, X=X, U=U)

    def brake(self, x: np.ndarray | None) -> np.ndarray:
        """Return the torque without a plan (fallback.PlanFallback.brake)."""
        return self.fallback.brake(x)

    def cold_guess(self, x: np.ndarray) -> np.ndarray:
        """Return the cold-start guess from x for the transcription in use."""
        return cold_guess(self.ocp, x)

    # ---- the plan solved when the controller was built ----
    def _warm_up(self, x0: Estimate) -> tuple[tuple | None, str]:
        """Solve once from x0 without the time budget so that the first real solve is warm."""
        solver = setup_solver(self.ocp, self.settings)
        res = solver.solve(self.cold_guess(x0.x), self.parameters(x0))
        if not res.success:
            return None, res.status
        # not shifted: the first measurement arrives at the time the plan starts
        return (res.w, res.lam_x, res.lam_g), res.status

    def start_plan(self) -> tuple[MpcStep, Solution] | None:
        """
        Take the plan solved from initial_state when the controller was built as the first solve.

        Returns (the step of that plan, its solution), the warm start moved on by one sample
        as after a solve; None without such a plan or after a solve.
        """
        x0 = self.settings.x0
        target = np.asarray(self.problem.x_target, float)[:2]
        if (not self.starts.at_initial
                or np.any(np.abs(x0[:2] - target) > TURN_HYSTERESIS)):  # (solved uncentred)
            return None
        guess = self.starts.initial
        w, lam_x, lam_g = guess
        p = self.parameters(self.prior)
        X, U, S = self.ocp.unpack(w)
        self.starts.taken(self.ocp, guess)
        self.fallback.x_last = x0
        step = self._accept(Solution(w, lam_x, lam_g, p, self.variant), X, U, S,
                            status=self._initial_status, iterations=0, solve_s=0.0,
                            optimizer_s=0.0, cold=False)
        return step, self.solution

    # ---- views ----
    @property
    def turns(self) -> np.ndarray:
        """[rad] the whole turns taken off the angles of the state solved from."""
        return self.unwinder.turns.copy()

    @property
    def plan_age(self) -> int:
        """Return the number of samples since the plan in use was computed."""
        return self.fallback.age

    @property
    def plan(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(X, U) of the last good plan."""
        return self.fallback.X, self.fallback.U
