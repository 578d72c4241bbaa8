# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The advanced-step scheme around MpcController: prepare between samples, correct on arrival.

    ... publish u_k | prepare: solve the NLP from x_pred(t_k+1), K = du_0/dx | idle ... |
                  t_k+1: measurement -> EKF -> dx = x_hat - x_pred -> u = u_0* + K dx
                         (or the QP of the prepared linearisation) -> publish u_k+1 | ...

Right after a torque is published the loop predicts the state at the next sample under the
known torque schedule and calls `prepare` (Zavala & Biegler's advanced-step NMPC): the
configured back-end solves from that prediction, warm-started as on arrival, and the
FeedbackLaw computes the sensitivity there. When the measurement arrives, `feedback` costs a
matrix-vector product (the QP of the prepared linearisation where the active set changes):
the NLP solve is off the path from sensor to torque. A preparation that fails (or runs out
of its budget) leaves the shifted previous plan with the previous gain; a measurement far
from the prediction (a reset, a restart, a jump, the first sample) is solved on arrival as
the on-arrival scheme does; both are counted.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import time

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.estimation.estimate import as_estimate, Estimate
from arm2dof_mpc.control.feedback.feedback_law import Sensitivity
from arm2dof_mpc.control.mpc.controller import MpcController, MpcStep
from arm2dof_mpc.control.mpc.variants import Variant
from arm2dof_mpc.control.mpc.warm_start import JUMP_ANGLE, JUMP_SPEED
import numpy as np

__all__ = ['AdvancedStep', 'PreparedPlan']


@dataclass
class PreparedPlan:
    """The plan prepared for one sample time, and how to correct it."""

    t: float | None              # [s] the sample time it was prepared for (None: any)
    step: MpcStep                # the solve (or the fallback) for x_pred
    x_pred: np.ndarray           # (4,) the predicted state, in the controller's angles
    turns: np.ndarray            # (2,) [rad] the controller's turns when it was prepared
    variant: Variant             # the problem it was solved on (its feedback law)
    sensitivity: Sensitivity | None   # of the solution (None: the shifted previous plan)
    K: np.ndarray                # (2, 4) the gain in use
    u0: np.ndarray               # (2,) the planned torque for x_pred
    seconds: float = 0.0         # [s] wall time of the preparation
    estimate: Estimate | None = None     # the estimate it was planned from (its torque errors)

    @classmethod
    def solved(cls, t: float | None, step: MpcStep, turns: np.ndarray, variant: Variant,
               sens: Sensitivity) -> PreparedPlan:
        """Make the plan of a solution whose sensitivity was prepared."""
        return cls(t, step, sens.x_pred, turns, variant, sens, sens.K, sens.u0)


class AdvancedStep:
    """Preparation and feedback on one MpcController (its solvers, warm starts, fallbacks)."""

    def __init__(self, controller: MpcController, settings: Settings) -> None:
        self.controller = controller
        self.budget = settings.preparation_time        # [s]
        self.tolerance = 0.5 / settings.timing.rate_hz         # [s] sample times that match
        controller.variant.law()  # built now (0.1 s), not in the first preparation
        self.reset()

    def reset(self) -> None:
        """Forget the prepared plan and the counts (the controller was reset)."""
        self._prepared: PreparedPlan | None = None
        self._last_good: PreparedPlan | None = None
        self.preparations = 0
        self.preparation_failures = 0   # the solve failed: the shifted previous plan
        self.preparation_overruns = 0   # took longer than the budget
        self.arrival_solves = 0         # no matching preparation, or too far from it
        self.whip_qps = 0               # a whipping correction answered by the QP
        self.paths: dict[str, int] = {}
        self._fed: tuple | None = None  # (plan, x in its angles, estimate) of the last feedback
        # the plan solved from initial_state when the controller was built serves the first
        # measurement (at whatever time it comes) when the arm is where the prior says
        start = self.controller.start_plan()
        if start is not None:
            step, solution = start
            self._prepared = PreparedPlan.solved(None, step, np.zeros(2), solution.variant,
                                                 self._sensitivity(solution))
            self._last_good = self._prepared

    @staticmethod
    def _sensitivity(solution) -> Sensitivity:
        """Prepare the feedback law at a solution of the controller."""
        return solution.variant.law().prepare(solution.w, solution.lam_x, solution.lam_g,
                                              solution.p, solution.factorisation)

    def forget(self) -> None:
        """Drop the prepared plans (the controller restarted); the counts stay."""
        self._prepared = self._last_good = self._fed = None

    # ------------------------------------------------------------------
    def prepare(self, estimate: Estimate | np.ndarray, t: float) -> float:
        """Solve for the estimate predicted at sample time t [s]; the seconds it took."""
        t0 = time.perf_counter()
        mpc = self.controller
        est = as_estimate(estimate)
        step = mpc.solve(est)
        self.preparations += 1
        turns = mpc.turns
        if step.success and mpc.solution is not None:
            prep = PreparedPlan.solved(t, step, turns, mpc.solution.variant,
                                       self._sensitivity(mpc.solution))
            self._last_good = prep
        else:
            self.preparation_failures += 1
            prep = self._shifted(step, t, turns)
        seconds = time.perf_counter() - t0
        if seconds > self.budget:
            self.preparation_overruns += 1
        if prep is not None:
            prep.seconds = seconds
            prep.estimate = est
        self._prepared = prep  # None: the next measurement is solved on arrival
        return seconds

    def _shifted(self, step: MpcStep, t: float, turns: np.ndarray) -> PreparedPlan | None:
        """Return the fallback plan of a failed preparation, with the last good gain."""
        last = self._last_good
        age = self.controller.plan_age
        if (last is None or not step.fallback or age >= len(step.X)
                or not np.all(np.isfinite(step.X[age]))):
            return None
        x_plan = step.X[age].copy()
        x_plan[:2] -= turns
        return PreparedPlan(t, step, x_plan, turns, last.variant, None, last.K, step.u.copy())

    # ------------------------------------------------------------------
    def feedback(self, estimate: Estimate | np.ndarray, t: float) -> MpcStep:
        """Return the torque for the estimate at time t [s]: the prepared plan, corrected."""
        t0 = time.perf_counter()
        prep, self._prepared = self._prepared, None
        self._fed = None
        est = as_estimate(estimate)
        x = est.x
        if (prep is None or (prep.t is not None and abs(prep.t - t) > self.tolerance)
                or not np.all(np.isfinite(x))):
            return self.on_arrival(est)
        x_c = x.copy()
        x_c[:2] -= prep.turns
        dx = x_c - prep.x_pred
        if _jumped(dx):
            return self.on_arrival(est)
        mpc = self.controller
        method = ''
        if prep.sensitivity is not None:
            u, info = prep.variant.law().feedback(prep.sensitivity, x_c)
            path, method = info['path'], info.get('qp_method', '')
        else:
            u = np.clip(prep.u0 + prep.K @ dx, -mpc.tau_max, mpc.tau_max)
            path = 'fallback'
        self._fed = (prep, x_c, est, method)
        return self._step(prep, self._to_input(prep, est, u), path, math.sqrt(float(dx @ dx)),
                          t0)

    @property
    def prepared(self) -> PreparedPlan | None:
        """Return the plan prepared for the next sample (None: it is solved on arrival)."""
        return self._prepared

    def linear_step(self, prep: PreparedPlan, u: np.ndarray, error: float,
                    t0: float) -> MpcStep:
        """
        Return the step of `feedback` on its linear law, computed elsewhere (loop/arrival.py).

        u: the command (the linear law's torque, converted as `_to_input` does), error: |dx|
        of the correction; the prepared plan is used up and the path counted, as `feedback`.
        """
        self._prepared = self._fed = None
        self.controller.applied(u)
        return self._step(prep, u, 'linear', error, t0)

    def _step(self, prep: PreparedPlan, u: np.ndarray, path: str, error: float,
              t0: float) -> MpcStep:
        """Return the prepared plan's step with the command u of `path` (counted)."""
        self.paths[path] = self.paths.get(path, 0) + 1
        step = _copied(prep.step)
        step.u, step.path, step.preparation_s = u, path, prep.seconds
        step.prediction_error = error
        step.feedback_s = time.perf_counter() - t0
        return step

    def _to_input(self, prep: PreparedPlan, est: Estimate, u: np.ndarray) -> np.ndarray:
        """Return the torque to send for the plan's u (noted as applied)."""
        mpc = self.controller
        # torque errors estimated since the preparation are cancelled at the input: the arm
        # then gets the torque the plan was made for
        if prep.estimate is not None and mpc.settings.problem.plan_with_torque_error:
            u = np.clip(est.command_for(prep.estimate.torque_to_arm(u)), -mpc.tau_max,
                        mpc.tau_max)
        u = np.where(np.isfinite(u), u, prep.u0)
        mpc.applied(u)   # the torque-rate term of the next solve sees what acts
        return u

    def bounded_step(self, step: MpcStep) -> MpcStep | None:
        """
        Answer a feedback correction that would whip a link in bounded time (counted).

        The QP of the prepared linearisation over the horizon at the state of the last
        feedback (HPIPM, the speed rows in it), instead of a solve on arrival; None when
        there is none to solve (no prepared sensitivity, the correction was that QP
        already, it failed).
        """
        if self._fed is None:
            return None
        t0 = time.perf_counter()
        prep, x_c, est, method = self._fed
        if prep.sensitivity is None or method == 'hpipm':
            return None
        u = prep.variant.law().solve_qp(prep.sensitivity, x_c)
        if u is None:
            return None
        return self.with_torque(step, self._to_input(prep, est, u), t0)

    def with_torque(self, step: MpcStep, u: np.ndarray, t0: float) -> MpcStep:
        """Return the feedback step with the command u in place of its own ('whip-qp')."""
        self.controller.applied(u)
        if step.path != 'whip-qp':
            if self.paths.get(step.path):
                self.paths[step.path] -= 1      # the correction it replaces
            self.paths['whip-qp'] = self.paths.get('whip-qp', 0) + 1
            self.whip_qps += 1
        out = _copied(step)
        out.u, out.path = u, 'whip-qp'
        out.feedback_s = step.feedback_s + time.perf_counter() - t0
        return out

    def on_arrival(self, est: Estimate) -> MpcStep:
        """Solve for the estimate now, as without a prepared plan (counted)."""
        self.arrival_solves += 1
        self.paths['solve'] = self.paths.get('solve', 0) + 1
        return self.controller.solve(est)


def _copied(step: MpcStep) -> MpcStep:
    """Return a shallow copy of a step (dataclasses.replace, copy.copy: several times slower)."""
    out = object.__new__(MpcStep)
    out.__dict__.update(step.__dict__)
    return out


def _jumped(dx: np.ndarray) -> bool:
    """warm_start.is_jump of x = x_ref + dx, in plain floats (on the feedback path)."""
    a1, a2, w1, w2 = dx.tolist()
    turn = 2.0 * math.pi
    return (max(abs((a1 + math.pi) % turn - math.pi), abs((a2 + math.pi) % turn - math.pi))
            > JUMP_ANGLE or max(abs(w1), abs(w2)) > JUMP_SPEED)
