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

from dataclasses import dataclass, replace
import time

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.advanced_step import FeedbackLaw, Prepared
from arm2dof_mpc.control.model import NX
from arm2dof_mpc.control.mpc import JUMP_ANGLE, JUMP_SPEED, MpcController, MpcStep
import numpy as np

__all__ = ['AdvancedStep']


@dataclass
class _Preparation:
    """The plan prepared for one sample time, and how to correct it."""

    t: float | None              # [s] the sample time it was prepared for (None: any)
    step: MpcStep                # the solve (or the fallback) for x_pred
    x_pred: np.ndarray           # (4,) the predicted state, in the controller's angles
    turns: np.ndarray            # (2,) [rad] the controller's turns when it was prepared
    law: Prepared | None         # sensitivity and QP of the solution (None: shifted plan)
    K: np.ndarray                # (2, 4) the gain in use
    u0: np.ndarray               # (2,) the planned torque for x_pred
    seconds: float               # [s] wall time of the preparation


class AdvancedStep:
    """Preparation and feedback on one MpcController (its solvers, warm starts, fallbacks)."""

    def __init__(self, controller: MpcController, settings: Settings) -> None:
        self.controller = controller
        self.budget = settings.preparation_time        # [s]
        self.tolerance = 0.5 / settings.rate_hz         # [s] sample times that match
        self._laws = controller.feedback_laws  # id(ocp) -> law, kept with the controller
        self.law()  # built now (0.1 s), not in the first preparation
        self.reset()

    def reset(self) -> None:
        """Forget the prepared plan and the counts (the controller was reset)."""
        self._prepared: _Preparation | None = None
        self._last_good: _Preparation | None = None
        self.preparations = 0
        self.preparation_failures = 0   # the solve failed: the shifted previous plan
        self.preparation_overruns = 0   # took longer than the budget
        self.arrival_solves = 0         # no matching preparation, or too far from it
        self.paths: dict[str, int] = {}
        # the plan solved from initial_state when the controller was built serves the first
        # measurement (at whatever time it comes) when the arm is where the prior says
        start = self.controller.start_plan()
        if start is not None:
            step, solution = start
            law = self.law().prepare(*solution)
            self._prepared = _Preparation(None, step, law.x_pred, np.zeros(2), law, law.K,
                                          law.u0, 0.0)
            self._last_good = self._prepared

    def law(self) -> FeedbackLaw:
        """Return the feedback law of the controller's current problem variant (built once)."""
        ocp = self.controller.ocp
        if id(ocp) not in self._laws:
            self._laws[id(ocp)] = FeedbackLaw(ocp, self.controller.tau_max)
        return self._laws[id(ocp)]

    # ------------------------------------------------------------------
    def prepare(self, x_pred: np.ndarray, t: float) -> float:
        """Solve for the state predicted at sample time t [s]; the seconds it took."""
        t0 = time.perf_counter()
        mpc = self.controller
        step = mpc.solve(x_pred)
        self.preparations += 1
        turns = mpc.turns
        x_c = np.asarray(x_pred, float).copy()
        x_c[:2] -= turns
        if step.success and mpc.solution is not None:
            law = self.law().prepare(*mpc.solution)
            prep = _Preparation(t, step, law.x_pred, turns, law, law.K, law.u0, 0.0)
            self._last_good = prep
        else:
            self.preparation_failures += 1
            prep = self._shifted(step, t, turns)
        seconds = time.perf_counter() - t0
        if seconds > self.budget:
            self.preparation_overruns += 1
        if prep is not None:
            prep.seconds = seconds
        self._prepared = prep  # None: the next measurement is solved on arrival
        return seconds

    def _shifted(self, step: MpcStep, t: float, turns: np.ndarray) -> _Preparation | None:
        """Return the fallback plan of a failed preparation, with the last good gain."""
        last = self._last_good
        age = self.controller.plan_age
        if (last is None or not step.fallback or age >= len(step.X)
                or not np.all(np.isfinite(step.X[age]))):
            return None
        x_plan = step.X[age].copy()
        x_plan[:2] -= turns
        return _Preparation(t, step, x_plan, turns, None, last.K, step.u.copy(), 0.0)

    # ------------------------------------------------------------------
    def feedback(self, x: np.ndarray, t: float) -> MpcStep:
        """Return the torque for the estimate x at time t [s]: the prepared plan, corrected."""
        t0 = time.perf_counter()
        prep, self._prepared = self._prepared, None
        x = np.asarray(x, float).reshape(NX)
        if (prep is None or (prep.t is not None and abs(prep.t - t) > self.tolerance)
                or not np.all(np.isfinite(x))):
            return self._on_arrival(x)
        x_c = x.copy()
        x_c[:2] -= prep.turns
        dx = x_c - prep.x_pred
        d_angle = np.abs((dx[:2] + np.pi) % (2 * np.pi) - np.pi).max()
        if d_angle > JUMP_ANGLE or np.abs(dx[2:]).max() > JUMP_SPEED:
            return self._on_arrival(x)
        mpc = self.controller
        if prep.law is not None:
            u, info = self.law_of(prep).feedback(prep.law, x_c)
            path = info['path']
        else:
            u = np.clip(prep.u0 + prep.K @ dx, -mpc.tau_max, mpc.tau_max)
            path = 'fallback'
        u = np.where(np.isfinite(u), u, prep.u0)
        mpc.u_prev = u.copy()   # the torque-rate term of the next solve sees what acts
        self.paths[path] = self.paths.get(path, 0) + 1
        return replace(prep.step, u=u, feedback_s=time.perf_counter() - t0, path=path,
                       preparation_s=prep.seconds,
                       prediction_error=float(np.linalg.norm(dx)))

    def law_of(self, prep: _Preparation) -> FeedbackLaw:
        """Return the feedback law the preparation was made with (a problem switch keeps it)."""
        for law in self._laws.values():
            if law.ocp is prep.law.qp.ocp:
                return law
        return self.law()

    def _on_arrival(self, x: np.ndarray) -> MpcStep:
        self.arrival_solves += 1
        self.paths['solve'] = self.paths.get('solve', 0) + 1
        return self.controller.solve(x)
