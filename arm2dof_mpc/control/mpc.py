# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The MPC of paper section III-B: built once, solved once per sample, never without a torque."""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.ocp import MultipleShooting, OcpDims, reachable_points, weight_matrix
from arm2dof_mpc.control.solve_result import SolveResult
from arm2dof_mpc.control.solvers import FailureInjector, mpc_solvers, setup_solver
from arm2dof_mpc.errors import ConfigError
import numpy as np

__all__ = ['MpcController', 'MpcStep']

# a state this far from the start of the warm start (e.g. the arm was reset) is solved cold
JUMP_ANGLE = 0.5   # [rad]
JUMP_SPEED = 3.0   # [rad/s]
# without a usable plan: a torque against joint speeds beyond omega_max (tau . omega <= 0, so
# the arm's energy can only fall); zero within the limit
BRAKE_GAIN = 5.0   # [N m s/rad]
# whole turns are taken off an angle that gets this far from its target (an arm that fell and
# spun freely can have link 2 wound up by ten turns: unwinding them at the speed limit took
# 25 s, although the arm is upright at any multiple of 2 pi); hysteresis against flip-flop
TURN_HYSTERESIS = 1.5 * math.pi  # [rad]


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


class MpcController:
    """
    Nonlinear MPC on the shared multiple-shooting transcription.

    Torque bounds are hard; the speed bounds and the object clearances on nodes 1..N are
    softened by one slack per node under an L1 penalty (`slack_weight`), so a measured state
    beyond a limit or inside an object never makes the problem infeasible. The objects are
    kept `obstacle_margin` further out than their radius to cover the estimation error.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        s = settings
        self.N = s.horizon
        self.tau_max = s.tau_max
        # The clearance of a link-2 point that can never come near an object is left out of
        # the NLP (ocp.reachable_points; far objects: 2 of 12 rows per node remain). The
        # problem with every point is built too, when different, so that a run-time move of
        # an object within reach of a left-out point only switches problems (set_problem).
        self._variants: dict = {}  # checked points -> (ocp, MpcSolvers)
        # advanced-step: the FeedbackLaw of each problem variant (built by scheme.AdvancedStep)
        self.feedback_laws: dict = {}
        # TEST HOOK inject_solver_failures: one count across every solver of every variant
        self.injector = FailureInjector.from_settings(s)
        self._all_points = tuple(tuple(range(s.link_points + 1)) for _ in s.obstacle_r)
        self._pruned = reachable_points(s.arm(), s.obstacles, s.obstacle_margin,
                                        s.link_points)
        self._use(self._pruned)
        self._variant(self._all_points)
        self._values = {
            'x_target': s.xf, 'obstacles': s.obstacles, 'Q': np.asarray(s.q_diag, float),
            'R': np.asarray(s.r_diag, float), 'obstacle_margin': s.obstacle_margin,
            'omega_limit': s.omega_max - s.omega_margin, 'slack_weight': s.slack_weight,
            'r_rate': np.asarray(s.r_rate, float),
            'hold_Q': np.asarray(s.hold_q_diag, float), 'hold_R': np.asarray(s.hold_r_diag, float),
        }
        # weight schedule (swing-up weights far from the target, holding weights near it)
        self.schedule = s.hold_enter > 0
        self._ramp_steps = max(0, int(round(s.hold_ramp * s.rate_hz)))
        self.phase: str | None = None
        self.u_prev = np.zeros(NU)
        self.set_problem()
        self._initial_warm = None
        self.reset()
        self._initial_warm = self._warm_up(s.x0)
        self.reset()

    # ------------------------------------------------------------------
    def _variant(self, points: tuple) -> tuple:
        """(ocp, MpcSolvers) constraining the given link-2 points, built once."""
        if points not in self._variants:
            s = self.settings
            dims = OcpDims(N=s.horizon, dt=s.dt, n_obstacles=len(s.obstacle_r),
                           link_points=s.link_points, soft=True, first_constrained_node=1,
                           checked_points=points)
            ocp = MultipleShooting(s.arm(), dims, s.tau_max)
            self._variants[points] = (ocp, mpc_solvers(ocp, s, self.injector))
        return self._variants[points]

    def _use(self, points: tuple) -> None:
        """Switch to the problem constraining `points` (warm starts carried over)."""
        old = getattr(self, 'ocp', None)
        self.ocp, self.solvers = self._variant(points)
        if old is None or old is self.ocp:
            return
        for name in ('_warm', '_initial_warm'):
            guess = getattr(self, name, None)
            if guess is not None:
                w, lam_x, lam_g = guess
                setattr(self, name, (w, lam_x, self.ocp.map_lam_g(lam_g, old)))

    # ------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start and the plan (e.g. after the arm was reset)."""
        # (w, lam_x, lam_g) of the last good solve, shifted; at the start the plan solved
        # from initial_state when the controller was built
        self._warm: tuple | None = self._initial_warm
        self._plan_U: np.ndarray | None = None
        self._plan_X: np.ndarray | None = None
        self._plan_age = 0                   # samples since the plan was computed
        # the last iterate of a failed solve, shifted: the next cold start begins there, so
        # solves cut short by the budget still make progress from sample to sample
        self._resume: np.ndarray | None = None
        self._x_last: np.ndarray | None = None  # state of the last solve (for brake())
        self._turns = np.zeros(2)  # [rad] whole turns taken off the angles (see _centre)
        self.phase = None        # weight schedule: 'swing' or 'hold', decided by the next solve
        self._hold_age = 0       # solves since the holding weights were entered
        if hasattr(self, '_templates'):  # (built by set_problem)
            self._p_template = self._template(0.0)
        self.consecutive_failures = 0
        self.solution: tuple | None = None
        self.u_prev = np.zeros(NU)
        self.fallbacks = 0
        self.failures = 0
        self.solves = 0

    def set_problem(self, **changes) -> None:
        """
        Change the target, objects, weights or margins without rebuilding the solver.

        Keys: x_target, obstacles ((n, 3) rows [x, y, r], same n), Q, R (diagonals or
        matrices), obstacle_margin, omega_limit, slack_weight. Raises ConfigError.
        """
        unknown = set(changes) - set(self._values)
        if unknown:
            raise ConfigError(f'unknown MPC setting {sorted(unknown)[0]!r}')
        values = dict(self._values)
        values.update(changes)
        for key in ('Q', 'hold_Q'):
            if key in changes:
                weight_matrix(values[key], NX, key)
        for key in ('R', 'hold_R'):
            if key in changes:
                r = weight_matrix(values[key], NU, key)
                if np.linalg.eigvalsh(r).min() <= 0:
                    raise ConfigError(f'{key} must be positive definite')
        # validated by building the parameter vector once; kept as the template that
        # parameters() fills with the state and the previous torque (the rest is constant),
        # one per blend of the weight schedule
        self._templates: dict = {}
        self._values = values
        self._p_template = self._template(self._blend_now())
        need = reachable_points(self.settings.arm(), values['obstacles'],
                                values['obstacle_margin'], self.settings.link_points)
        covered = all(set(n) <= set(k) for n, k in zip(need, self._pruned))
        self._use(self._pruned if covered else self._all_points)

    def _template(self, w: float) -> np.ndarray:
        """
        Return the parameter vector (state and u_prev zero) with the weights at blend w.

        w = 0: the swing-up weights (Q, R), 1: the holding ones (hold_Q, hold_R), between:
        the geometric mean exp((1 - w) log a + w log b) of each entry.
        """
        key = round(float(w), 9)
        if key not in self._templates:
            v = dict(self._values)
            hq, hr = v.pop('hold_Q'), v.pop('hold_R')
            v['Q'] = _blend(weight_matrix(v['Q'], NX, 'Q'), weight_matrix(hq, NX, 'hold_Q'), w)
            v['R'] = _blend(weight_matrix(v['R'], NU, 'R'), weight_matrix(hr, NU, 'hold_R'), w)
            self._templates[key] = self.ocp.parameters(np.zeros(NX), **v)
        return self._templates[key]

    def _blend_now(self) -> float:
        """Return the schedule's blend of the weights in force (0 swing-up .. 1 holding)."""
        if self.phase != 'hold':
            return 0.0
        return 1.0 if self._ramp_steps == 0 else min(1.0, self._hold_age / self._ramp_steps)

    def _schedule(self, x: np.ndarray) -> None:
        """Pick the swing-up or holding weights for the state x (hysteresis on the errors)."""
        if not self.schedule:
            return
        s = self.settings
        target = np.asarray(self._values['x_target'], float)
        err = np.abs((x[:2] - target[:2] + np.pi) % (2 * np.pi) - np.pi).max()
        if self.phase != 'hold' and err < s.hold_enter:
            self.phase, self._hold_age = 'hold', 0
        elif self.phase == 'hold' and err > s.hold_exit:
            self.phase = 'swing'
        elif self.phase is None:
            self.phase = 'swing'
        if self.phase == 'hold':
            self._hold_age += 1
        self._p_template = self._template(self._blend_now())

    def parameters(self, x: np.ndarray) -> np.ndarray:
        """Return the NLP parameter vector for the initial state x."""
        p = self._p_template.copy()
        p[self.ocp.p_index['x_init']] = x
        p[self.ocp.p_index['u_prev']] = self.u_prev
        return p

    # ------------------------------------------------------------------
    def solve(self, x) -> MpcStep:
        """One MPC step from the (estimated) state x: a finite, bounded torque, always."""
        x = np.asarray(x, float).reshape(NX)
        if np.all(np.isfinite(x)):
            x = self._centre(x)
        step = self._solve(x)
        if np.any(self._turns):  # the plan in the caller's angles
            step.X = step.X.copy()
            step.X[:, :2] += self._turns
        return step

    def _centre(self, x: np.ndarray) -> np.ndarray:
        """Return x with whole turns taken off angles far from the target (hysteresis)."""
        target = np.asarray(self._values['x_target'], float)[:2]
        if np.any(np.abs(x[:2] - self._turns - target) > TURN_HYSTERESIS):
            self._turns = 2 * math.pi * np.round((x[:2] - target) / (2 * math.pi))
            self._warm = self._resume = None  # the guesses are in the old angles
        x = x.copy()
        x[:2] -= self._turns
        return x

    def _solve(self, x: np.ndarray) -> MpcStep:
        t0 = time.perf_counter()
        self.solves += 1
        self.solution = None  # (w, lam_x, lam_g, p) of the last usable solve
        if not np.all(np.isfinite(x)):
            return self._fallback('non-finite state', t0, 0.0, 0)
        self._x_last = x
        self._schedule(x)
        cold = (self._warm is None
                or self.consecutive_failures >= self.settings.fallback_cold_start
                or self._jumped(x))
        if cold:
            resume, self._resume = self._resume, None
            w0 = (resume if resume is not None and not self._far(x, resume)
                  else self.cold_guess(x))
            lam_x0 = lam_g0 = None
            solver = self.solvers.cold
        else:
            w0, lam_x0, lam_g0 = self._warm
            solver = self.solvers.warm
        w0 = w0.copy()
        w0[self.ocp.x_index[0]] = x
        p = self.parameters(x)
        try:
            res: SolveResult = solver.solve(w0, p, lam_x0, lam_g0)
        except Exception as exc:  # a solver must never take the controller down
            return self._fallback(f'solver error: {exc}', t0, 0.0, 0, cold)
        X, U, S = self.ocp.unpack(res.w)
        usable = (res.success and np.all(np.isfinite(res.w)) and np.all(np.isfinite(U))
                  and np.all(np.abs(U) <= self.tau_max * (1 + 1e-6)))
        if not usable:
            if np.all(np.isfinite(res.w)):
                self._resume = self.ocp.shift(res.w)[0]
            return self._fallback(res.status, t0, res.wall_s, res.iterations, cold)
        self._resume = None
        self.consecutive_failures = 0
        self.solution = (res.w, res.lam_x, res.lam_g, p)
        self._plan_U, self._plan_X, self._plan_age = U, X, 0
        self._warm = self.ocp.shift(res.w, res.lam_x, res.lam_g)
        u = np.clip(U[0], -self.tau_max, self.tau_max)
        self.u_prev = u
        return MpcStep(u, res.status, True, False, res.iterations, time.perf_counter() - t0,
                       res.wall_s, float(np.max(S)) if S.size else 0.0, cold, X, U)

    def _jumped(self, x: np.ndarray) -> bool:
        """Whether x is so far from where the warm start begins that a cold start is better."""
        return self._far(x, self._warm[0])

    def _far(self, x: np.ndarray, w: np.ndarray) -> bool:
        """Tell whether x is beyond JUMP_ANGLE / JUMP_SPEED from the first state of guess w."""
        x_w = w[self.ocp.x_index[0]]
        d_angle = np.abs((x[:2] - x_w[:2] + np.pi) % (2 * np.pi) - np.pi).max()
        return bool(d_angle > JUMP_ANGLE or np.abs(x[2:] - x_w[2:]).max() > JUMP_SPEED)

    def advance_plan(self) -> None:
        """Note that one sample passed without a solve (the plan ages by one step)."""
        self._plan_age += 1

    def _fallback(self, why: str, t0: float, opt_s: float, iters: int,
                  cold: bool = False) -> MpcStep:
        """Use the next control of the last good plan (shifted); brake() without one."""
        self.fallbacks += 1
        self.failures += 1
        self.consecutive_failures += 1
        if self._plan_U is not None:
            self._plan_age += 1
            # a used-up plan gives no torque: holding its last one for ever (every solve
            # failing) pumped energy into the arm until it spun at ~100 rad/s
            k = self._plan_age
            u = self._plan_U[k] if k < self.N else self.brake(self._x_last)
            X, U = self._plan_X, self._plan_U
            if self._warm is not None:  # keep the warm start moving with time
                w, lx, lg = self._warm
                self._warm = self.ocp.shift(w, lx, lg)
        else:
            u = self.brake(self._x_last)
            X = np.full((self.N + 1, NX), math.nan)
            U = np.zeros((self.N, NU))
        u = np.where(np.isfinite(u), u, 0.0)
        u = np.clip(u, -self.tau_max, self.tau_max)
        self.u_prev = u
        return MpcStep(u, why, False, True, iters, time.perf_counter() - t0, opt_s, math.nan,
                       cold, X, U)

    def brake(self, x: np.ndarray | None) -> np.ndarray:
        """
        Return the torque without a plan: zero within omega_max, against the excess beyond.

        A restarted controller on an arm that fell and spins freely (no friction) may fail
        every solve from there; braking the excess speed calms the arm until a solve works.
        """
        if x is None:
            return np.zeros(NU)
        w = np.asarray(x, float)[2:]
        excess = np.sign(w) * np.maximum(np.abs(w) - self.settings.omega_max, 0.0)
        return np.clip(-BRAKE_GAIN * excess, -self.tau_max, self.tau_max)

    def cold_guess(self, x: np.ndarray) -> np.ndarray:
        """
        Cold start: the state held at x over the horizon, zero torque.

        (A straight-line interpolation to the target converges faster from mid-swing states
        but drags the straight arm through near objects into a local minimum with slack.)
        """
        N = self.N
        X = np.tile(np.asarray(x, float), (N + 1, 1))
        return self.ocp.pack(X, np.zeros((N, NU)), np.zeros(N + 1))

    def _warm_up(self, x0: np.ndarray) -> tuple | None:
        """Solve once from x0 without the time budget so that the first real solve is warm."""
        res = setup_solver(self.ocp, self.settings).solve(self.cold_guess(x0), self.parameters(x0))
        self._initial_status = res.status
        if not res.success:
            return None
        # not shifted: the first measurement arrives at the time the plan starts
        return res.w, res.lam_x, res.lam_g

    def start_plan(self) -> tuple[MpcStep, tuple] | None:
        """
        Take the plan solved from initial_state when the controller was built as the first solve.

        Returns (the step of that plan, its solution (w, lam_x, lam_g, p)), the warm start
        moved on by one sample as after a solve; None without such a plan or after a solve.
        """
        x0 = self.settings.x0
        target = np.asarray(self._values['x_target'], float)[:2]
        if (self._initial_warm is None or self._warm is not self._initial_warm
                or np.any(np.abs(x0[:2] - target) > TURN_HYSTERESIS)):  # (solved uncentred)
            return None
        w, lam_x, lam_g = self._initial_warm
        p = self.parameters(x0)
        X, U, S = self.ocp.unpack(w)
        self._plan_U, self._plan_X, self._plan_age = U, X, 0
        self._warm = self.ocp.shift(w, lam_x, lam_g)
        self._x_last = x0
        self.solution = (w, lam_x, lam_g, p)
        u = np.clip(U[0], -self.tau_max, self.tau_max)
        self.u_prev = u
        step = MpcStep(u, self._initial_status, True, False, 0, 0.0, 0.0,
                       float(np.max(S)) if S.size else 0.0, False, X, U)
        return step, self.solution

    @property
    def turns(self) -> np.ndarray:
        """[rad] the whole turns taken off the angles of the state solved from (see _centre)."""
        return self._turns.copy()

    @property
    def plan_age(self) -> int:
        """Return the number of samples since the plan in use was computed."""
        return self._plan_age

    @property
    def plan(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(X, U) of the last good plan."""
        return self._plan_X, self._plan_U


def _blend(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """Interpolate entry-wise geometrically from a (w = 0) to b (w = 1); linearly where 0."""
    if w <= 0:
        return a
    if w >= 1:
        return b
    pos = (a > 0) & (b > 0)
    out = (1 - w) * a + w * b
    out[pos] = np.exp((1 - w) * np.log(a[pos]) + w * np.log(b[pos]))
    return out
