# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The paper's open-loop optimal control problem (section III-A): transcription, guesses, solve.

The problem is the shared multiple-shooting transcription of `control/problem/transcription.py`
with the open-loop settings: N = `open_loop_steps` intervals of `dt`, unweighted cost, hard state
constraints on every node, x_k = target for the last `terminal_nodes` + 1 nodes.

The NLP is non-convex (two local optima for the paper's setting: link 2 folded back, cost
700.74, and folded forward, 783.06), and IPOPT started from a linear interpolation of the
state reports local infeasibility on the near objects. `solve_open_loop` therefore tries the
initial guesses of `GUESSES` in order and keeps the first converged solution that passes an
independent check (`check_solution`):

1. `fold-back`     theta1 follows a smoothstep (3 s^2 - 2 s^3) from x0 to the target in 3 s;
                   theta2 = -2 sin(pi s) (folded against the swing direction, away from the
                   objects); velocities are the time derivatives of those angles; torques by
                   inverse dynamics M(q) qdd + C + G, clipped to tau_max. Packed as states at
                   every node (multiple shooting), NOT rolled out: a rollout of those torques
                   drifts far from the path and is a much worse guess.
2. `fold-forward`  the same with link 2 folded the other way (the other local optimum).
3. `fold-back-2s`, `fold-back-5s`  the fold-back path with a faster / slower swing.
4. `linear`        a linear interpolation of the state from x0 to the target, zero torque.
5. `homotopy`      objects moved radially out of reach of the arm, solved from `linear`,
                   then moved back in to their true place in `HOMOTOPY_STEPS` steps, each solve
                   started from the previous solution.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time
from typing import Any, Callable, Sequence

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params, ArmParams, NU, NX
from arm2dof_mpc.control.problem.parameters import ProblemParameters
from arm2dof_mpc.control.problem.transcription import MultipleShooting, OcpDims, reachable_points
from arm2dof_mpc.control.solvers.factory import NlpSolver, SolveResult
from arm2dof_mpc.errors import ConfigError
import numpy as np

__all__ = ['Guess', 'GUESSES', 'GUESS_NAMES', 'OpenLoopProblem', 'Attempt', 'OpenLoopResult',
           'build_problem', 'solve_open_loop', 'check_solution', 'final_errors',
           'CHECK_TOL', 'DEFAULT_MAX_ITER', 'HOMOTOPY_STEPS', 'INFEASIBLE_ENDPOINT',
           'REPLAY_SEEDS']

CHECK_TOL = 1e-6          # accepted violation of any constraint of the checked solution
DEFAULT_MAX_ITER = 500    # IPOPT iteration limit of one attempt
HOMOTOPY_STEPS = 4        # solves after the out-of-reach one while the objects move in
INFEASIBLE_ENDPOINT = 'Infeasible_Endpoint'  # status when x0 or the target breaks a constraint
SWING_TIME = 3.0          # [s] duration of the guessed swing
FOLD = 2.0                # [rad] amplitude of the guessed fold of link 2
REPLAY_SEEDS = 10         # noisy replays: seeds seed .. seed + REPLAY_SEEDS - 1


# ---------------------------------------------------------------------------
# the problem
# ---------------------------------------------------------------------------

@dataclass
class OpenLoopProblem:
    """The open-loop NLP of one parameter set, built once, solvable from any guess."""

    settings: Settings
    arm: ArmParams
    ocp: MultipleShooting
    solver: NlpSolver
    build_s: float                 # [s] wall time of building the transcription and solver

    @property
    def t(self) -> np.ndarray:
        """Node times [s], shape (N + 1,)."""
        return np.arange(self.ocp.dims.N + 1) * self.ocp.dims.dt

    def parameters(self, obstacles: np.ndarray | None = None) -> np.ndarray:
        """NLP parameters: the paper's unweighted cost, hard limits (objects replaceable)."""
        s = self.settings
        obs = s.obstacles if obstacles is None else obstacles
        return self.ocp.parameters(ProblemParameters(
            x_init=s.x0, x_target=s.xf, obstacles=obs, Q=np.ones(NX), R=np.ones(NU),
            obstacle_margin=0.0, omega_limit=s.problem.omega_max, slack_weight=0.0))


def open_loop_dims(settings: Settings) -> OcpDims:
    """Return the open-loop transcription: hard constraints on nodes 0..N, terminal nodes."""
    s = settings
    return OcpDims(N=s.open_loop.open_loop_steps, dt=s.problem.dt,
                   n_obstacles=len(s.problem.obstacle_r),
                   link_points=s.problem.link_points, rk4_steps=1,  # the paper's RK4 step
                   soft=False, first_constrained_node=0,
                   terminal_nodes=s.open_loop.terminal_nodes,
                   checked_points=reachable_points(arm_params(s.arm), s.obstacles, 0.0,
                                                   s.problem.link_points))


def build_problem(settings: Settings, max_iter: int = DEFAULT_MAX_ITER) -> OpenLoopProblem:
    """Transcribe the open-loop OCP of `settings` and build its IPOPT solver."""
    t0 = time.perf_counter()
    arm = arm_params(settings.arm)
    ocp = MultipleShooting(arm, open_loop_dims(settings), settings.problem.tau_max)
    solver = NlpSolver(ocp, 'ipopt', max_iter=max_iter, warm=False)
    return OpenLoopProblem(settings, arm, ocp, solver, time.perf_counter() - t0)


# ---------------------------------------------------------------------------
# initial guesses
# ---------------------------------------------------------------------------

def inverse_dynamics(X: np.ndarray, qdd: np.ndarray, arm: ArmParams) -> np.ndarray:
    """Torques M(q) qdd + C(q, qd) + G(q) for states X (n, 4) and accelerations qdd (n, 2)."""
    m11, m12, m22 = model.mass_matrix(X[:, 1], arm, np)
    b1, b2 = model.bias_forces(X.T, arm, np)
    return np.stack([m11 * qdd[:, 0] + m12 * qdd[:, 1] + b1,
                     m12 * qdd[:, 0] + m22 * qdd[:, 1] + b2], axis=1)


def _swing_time(prob: OpenLoopProblem, swing: float) -> float:
    """Return the guessed swing time, shortened to end before the terminal hold."""
    d = prob.ocp.dims
    free = (d.N - d.terminal_nodes) * d.dt
    return max(min(swing, free), 2 * d.dt)


def folded_guess(prob: OpenLoopProblem, fold: float, swing: float) -> np.ndarray:
    """Smoothstep swing of theta1 with link 2 folded by fold * sin(pi s), states + torques."""
    s = prob.settings
    t = prob.t
    T = _swing_time(prob, swing)
    x0, xf = s.x0, s.xf
    r = np.clip(t / T, 0.0, 1.0)
    on = (t < T).astype(float)
    sm = 3 * r ** 2 - 2 * r ** 3                 # smoothstep, 0 -> 1
    dsm = (6 * r - 6 * r ** 2) / T * on          # [1/s]
    ddsm = (6 - 12 * r) / T ** 2 * on            # [1/s^2]
    d1, d2 = xf[0] - x0[0], xf[1] - x0[1]
    ph = np.pi * sm
    th1 = x0[0] + d1 * sm
    th2 = x0[1] + d2 * sm + fold * np.sin(ph)
    w1 = d1 * dsm
    w2 = d2 * dsm + fold * np.cos(ph) * np.pi * dsm
    a1 = d1 * ddsm
    a2 = d2 * ddsm + fold * (np.cos(ph) * np.pi * ddsm - np.sin(ph) * (np.pi * dsm) ** 2)
    X = np.stack([th1, th2, w1, w2], axis=1)
    X[t >= T] = xf
    X[0] = x0
    U = inverse_dynamics(X, np.stack([a1, a2], axis=1), prob.arm)[:-1]
    U = np.clip(U, -s.problem.tau_max, s.problem.tau_max)
    return prob.ocp.pack(X, U)


def linear_guess(prob: OpenLoopProblem) -> np.ndarray:
    """States linearly interpolated from x0 to the target, zero torque."""
    s = prob.settings
    r = (prob.t / prob.t[-1])[:, None]
    X = (1 - r) * s.x0 + r * s.xf
    return prob.ocp.pack(X, np.zeros((prob.ocp.dims.N, NU)))


def _fold_sign(prob: OpenLoopProblem) -> float:
    """-1 when theta1 increases: link 2 trails the swing (folded back)."""
    d1 = prob.settings.xf[0] - prob.settings.x0[0]
    return -1.0 if d1 >= 0 else 1.0


def out_of_reach_scale(prob: OpenLoopProblem, clearance: float = 0.25) -> float:
    """Factor on the object centres that puts every object beyond the arm's reach."""
    obs = prob.settings.obstacles
    reach = prob.arm.l1 + prob.arm.l2
    scale = 1.0
    for cx, cy, r in obs:
        d = math.hypot(cx, cy)
        need = reach + r + clearance
        if d < need:
            scale = max(scale, need / d if d > 1e-9 else math.inf)
    return scale


@dataclass(frozen=True)
class Guess:
    """One initial-guess strategy: a name, a one-line description, and its construction."""

    name: str
    doc: str
    make: Callable[[OpenLoopProblem], np.ndarray]
    homotopy: bool = False   # solve a sequence of problems with the objects moving in


GUESSES: tuple[Guess, ...] = (
    Guess('fold-back', 'smoothstep swing in 3 s, link 2 folded against the swing',
          lambda p: folded_guess(p, FOLD * _fold_sign(p), SWING_TIME)),
    Guess('fold-forward', 'smoothstep swing in 3 s, link 2 folded with the swing',
          lambda p: folded_guess(p, -FOLD * _fold_sign(p), SWING_TIME)),
    Guess('fold-back-2s', 'fold-back with a 2 s swing',
          lambda p: folded_guess(p, FOLD * _fold_sign(p), 2.0)),
    Guess('fold-back-5s', 'fold-back with a 5 s swing',
          lambda p: folded_guess(p, FOLD * _fold_sign(p), 5.0)),
    Guess('linear', 'linear interpolation of the state, zero torque', linear_guess),
    Guess('homotopy', 'objects moved in from out of reach, each solve from the previous one',
          linear_guess, homotopy=True),
)
GUESS_NAMES = tuple(g.name for g in GUESSES)


# ---------------------------------------------------------------------------
# solving
# ---------------------------------------------------------------------------

@dataclass
class Attempt:
    """One initial guess tried (a homotopy counts as one attempt of several solves)."""

    guess: str
    status: str
    converged: bool
    accepted: bool
    iterations: int
    solve_s: float
    cost: float
    problems: list[str] = field(default_factory=list)
    detail: str = ''             # e.g. where a homotopy stopped

    def as_dict(self) -> dict[str, Any]:
        return {'guess': self.guess, 'status': self.status, 'detail': self.detail or None,
                'accepted': self.accepted,
                'iterations': self.iterations, 'solve_time_s': self.solve_s,
                'cost': self.cost if math.isfinite(self.cost) else None,
                'problems': self.problems[:3]}


@dataclass
class OpenLoopResult:
    """The outcome of `solve_open_loop`."""

    success: bool
    status: str                  # IPOPT status of the accepted (or last) attempt
    message: str                 # one line for the user
    guess: str | None            # name of the accepted guess
    t: np.ndarray                # [s] (N + 1,)
    X: np.ndarray                # (N + 1, 4) states of the accepted (or last) attempt
    U: np.ndarray                # (N, 2) torques
    cost: float
    iterations: int              # IPOPT iterations over all attempts
    solve_s: float               # [s] solver wall time over all attempts
    build_s: float               # [s] building the transcription and solver
    attempts: list[Attempt]
    problems: list[str]          # what check_solution found wrong (empty when accepted)


def check_solution(settings: Settings, X: np.ndarray, U: np.ndarray,
                   tol: float = CHECK_TOL) -> list[str]:
    """
    Independent check of a solution; returns what is wrong (empty = valid).

    Initial state, terminal hold, torque and speed limits, object clearance of every node,
    and each node following from the previous one by one RK4 step of the model.
    """
    arm = arm_params(settings.arm)
    X = np.asarray(X, float)
    U = np.asarray(U, float)
    N = settings.open_loop.open_loop_steps
    if X.shape != (N + 1, NX) or U.shape != (N, NU):
        return [f'shape X {X.shape}, U {U.shape}; expected ({N + 1}, 4), ({N}, 2)']
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        return ['non-finite numbers in the solution']
    out = []
    e0 = np.max(np.abs(X[0] - settings.x0))
    if e0 > tol:
        out.append(f'x_0 differs from initial_state by {e0:.2e}')
    first = N - settings.open_loop.terminal_nodes
    ef = np.max(np.abs(X[first:] - settings.xf)) if settings.open_loop.terminal_nodes else 0.0
    if ef > tol:
        out.append(f'terminal nodes differ from target by {ef:.2e}')
    et = np.max(np.abs(U)) - settings.problem.tau_max
    if et > tol:
        out.append(f'torque exceeds tau_max by {et:.2e} N m')
    ew = np.max(np.abs(X[:, 2:])) - settings.problem.omega_max
    if ew > tol:
        out.append(f'speed exceeds omega_max by {ew:.2e} rad/s')
    c = model.min_clearance(X, arm, settings.obstacles, settings.problem.link_points)
    if c < -tol:
        out.append(f'link 2 inside an object by {-c:.2e} m')
    gap = max(float(np.max(np.abs(model.rk4_step(X[k], U[k], settings.problem.dt,
                                                 arm) - X[k + 1])))
              for k in range(N))
    if gap > tol:
        out.append(f'dynamics violated by {gap:.2e} (RK4 gap)')
    return out


def _pre_check(settings: Settings) -> str | None:
    """Reason why the problem is infeasible on its face (start or target pose), or None."""
    arm = arm_params(settings.arm)
    for what, x in (('initial_state', settings.x0), ('target', settings.xf)):
        c = model.min_clearance(x[None, :], arm, settings.obstacles, settings.problem.link_points)
        if c < 0:
            return f'{what} puts link 2 {-c:.3g} m inside an object (obstacle_x/_y/_r)'
        if np.max(np.abs(x[2:])) > settings.problem.omega_max:
            return (f'{what} has a joint speed above omega_max = '
                    f'{settings.problem.omega_max:g} rad/s')
    return None


def _solve_guess(prob: OpenLoopProblem, guess: Guess) -> tuple[SolveResult, Attempt]:
    """Run one strategy; the SolveResult is that of the last solve it made."""
    w0 = guess.make(prob)
    if not guess.homotopy:
        res = prob.solver.solve(w0, prob.parameters())
        return res, Attempt(guess.name, res.status, res.success, False, res.iterations,
                            res.wall_s, res.cost)
    obs = prob.settings.obstacles
    scale0 = out_of_reach_scale(prob)
    scales = np.linspace(scale0, 1.0, HOMOTOPY_STEPS + 1) if scale0 > 1.0 else [1.0]
    iters, wall = 0, 0.0
    res = None
    for scale in scales:
        moved = obs.copy()
        moved[:, :2] *= scale
        res = prob.solver.solve(w0, prob.parameters(moved))
        iters += res.iterations
        wall += res.wall_s
        if not res.success:
            return res, Attempt(guess.name, res.status, False, False, iters, wall, res.cost,
                                detail=f'objects at {scale:.3g} x their distance')
        w0 = res.w
    return res, Attempt(guess.name, res.status, True, False, iters, wall, res.cost)


def solve_open_loop(settings: Settings, guesses: Sequence[str] | None = None,
                    max_iter: int = DEFAULT_MAX_ITER,
                    problem: OpenLoopProblem | None = None) -> OpenLoopResult:
    """
    Solve the open-loop OCP, trying the initial guesses in order (all of GUESSES: None).

    Returns at the first converged solution that passes `check_solution`; when none does,
    the result has success False, the last status and a one-line message.
    """
    names = list(GUESS_NAMES if guesses is None else guesses)
    unknown = [n for n in names if n not in GUESS_NAMES]
    if unknown or not names:
        raise ConfigError(f'guess {unknown[0] if unknown else ""!r}: unknown initial guess; '
                          f'allowed: {", ".join(GUESS_NAMES)}')
    reason = _pre_check(settings)
    if reason is not None:  # no solver needed to see it
        N = settings.open_loop.open_loop_steps
        return OpenLoopResult(False, INFEASIBLE_ENDPOINT, f'infeasible: {reason}', None,
                              np.arange(N + 1) * settings.problem.dt, np.full((N + 1, NX), np.nan),
                              np.full((N, NU), np.nan), math.nan, 0, 0.0, 0.0, [], [reason])
    prob = problem if problem is not None else build_problem(settings, max_iter)
    attempts: list[Attempt] = []

    last: tuple[SolveResult, Attempt] | None = None
    for name in names:
        guess = GUESSES[GUESS_NAMES.index(name)]
        res, att = _solve_guess(prob, guess)
        X, U, _ = prob.ocp.unpack(res.w)
        if att.converged:
            att.problems = check_solution(settings, X, U)
            att.accepted = not att.problems
        attempts.append(att)
        last = (res, att)
        if att.accepted:
            return OpenLoopResult(
                True, res.status, f'solved from the {name!r} guess: cost {res.cost:.2f}, '
                f'{sum(a.iterations for a in attempts)} iterations, '
                f'{sum(a.solve_s for a in attempts):.3f} s', name, prob.t, X, U, res.cost,
                sum(a.iterations for a in attempts), sum(a.solve_s for a in attempts),
                prob.build_s, attempts, [])

    res, att = last
    X, U, _ = prob.ocp.unpack(res.w)
    tried = ', '.join(f'{a.guess}: {a.status}' + (f' with {a.detail}' if a.detail else '')
                      + (f' but {a.problems[0]}' if a.problems else '') for a in attempts)
    return OpenLoopResult(False, att.status, f'no initial guess gave a valid solution ({tried})',
                          None, prob.t, X, U, res.cost, sum(a.iterations for a in attempts),
                          sum(a.solve_s for a in attempts), prob.build_s, attempts,
                          att.problems)


# ---------------------------------------------------------------------------
# the goal's errors of a state (the replay of runs/open_loop_run.py)
# ---------------------------------------------------------------------------

def final_errors(x: np.ndarray, settings: Settings) -> tuple[float, float]:
    """(angle error norm [rad], tip distance to the target tip [m]) of state x."""
    arm = arm_params(settings.arm)
    e = model.wrap_angle(x[:2] - settings.xf[:2])
    tip = np.array(model.tip(x[0], x[1], arm), float)
    goal = np.array(model.tip(settings.xf[0], settings.xf[1], arm), float)
    return float(np.linalg.norm(e)), float(np.linalg.norm(tip - goal))
