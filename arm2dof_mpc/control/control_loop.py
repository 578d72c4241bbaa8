# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
One controller sample, as `simulate` and `mpc_node` both run it: estimate, predict, solve.

With `scheme: advanced-step` the solve runs in `prepare`, right after a torque was
published, for the state predicted at the next sample (scheme.AdvancedStep); `sample` then
only corrects the prepared plan with the measurement. With `on-arrival` `sample` solves.

The torque computed from the measurement taken at t_k reaches the arm only at t_k + d, d the
computation (and transport) delay; until then the previous torque still acts. With
`delay_compensation` the loop therefore solves from the estimate predicted to t_k + d_hat
(d_hat: the median of the recent delays) under the torque still applied, and afterwards
integrates the estimator exactly: the old torque until the new one was published, the new
one from then on. With d = 0 (the in-process simulation) this is the plain EKF + MPC loop.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import time
from typing import Any

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.estimator import StateEstimator
from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.mpc import MpcController, MpcStep
from arm2dof_mpc.control.scheme import AdvancedStep
import numpy as np

__all__ = ['ControlLoop', 'LoopSample']

DELAY_WINDOW = 20     # samples in the running median of the delay
MAX_DELAY_FRACTION = 0.5  # never predict further ahead than this part of a sample period
# advanced-step: a sample this close (part of a period) to its prepared time reuses the
# prepared prediction (moved by the time offset) instead of integrating the model again
AHEAD_TOL = 0.25


@dataclass
class LoopSample:
    """What one sample produced."""

    x_hat: np.ndarray       # estimate at the measurement time
    x_solve: np.ndarray     # state the MPC started from (x_hat predicted by the delay)
    delay_s: float          # predicted delay used
    step: MpcStep


class ControlLoop:
    """Estimator + MPC with exact bookkeeping of which torque acted when."""

    def __init__(self, settings: Settings, controller: MpcController | None = None,
                 estimator: StateEstimator | None = None) -> None:
        self.settings = settings
        self.controller = controller if controller is not None else MpcController(settings)
        self.estimator = (estimator if estimator is not None
                          else StateEstimator.from_settings(settings))
        self.compensate = settings.delay_compensation
        self.period = 1.0 / settings.rate_hz
        self.advanced = (AdvancedStep(self.controller, settings)
                         if settings.scheme == 'advanced-step' else None)
        self.reset()

    def reset(self) -> None:
        """Start over: estimator back to its prior, no warm start, no torque history."""
        self.estimator.reset(*self.estimator.default_prior)
        self.controller.reset()
        if self.advanced is not None:
            self.advanced.reset()
        self.u_applied = np.zeros(NU)     # torque acting at t_est (as far as we know)
        self.t_est: float | None = None   # time [s] the estimate refers to
        self.delays: deque[float] = deque(maxlen=DELAY_WINDOW)
        self._expected_delay: float | None = None
        # torques published but not yet integrated into the estimate: (acting from [s], u).
        # A solve that overruns the sample period publishes after the next measurement was
        # taken; that measurement must be fused at its own time, before the switch.
        self.pending: list[tuple[float, np.ndarray]] = []
        self._prediction: tuple | None = None  # (key, x, P) of the last _predicted
        # advanced-step: the prediction made by prepare (x, P, rate at t; x, Jacobian, rate
        # at t + d), which the measurement at t reuses
        self._ahead: dict | None = None

    def _segments(self, t: float, u_at_t=None) -> tuple[list[tuple[float, np.ndarray]], Any]:
        """Return [(duration, torque)] from t_est to t, and the torque acting at t."""
        segs: list[tuple[float, np.ndarray]] = []
        t0, u = self.t_est, self.u_applied
        for ts, un in self.pending:
            if ts > t:
                break
            if ts > t0:
                segs.append((ts - t0, u))
                t0 = ts
            u = un
        if u_at_t is not None:  # what the arm reports acting at t rules the last stretch
            u = u_at_t
        if t > t0:
            segs.append((t - t0, u))
        return segs, u

    def _predicted(self, t: float, u_at_t=None) -> tuple[np.ndarray, np.ndarray]:
        """
        Return the EKF estimate and covariance predicted to t under the torques in force.

        Cached by what decides it (the estimate and the torque segments): the measurement check
        (innovation_nis) and the update that follows it (_advance) need the same prediction,
        and advanced-step's `prepare` computes it before the measurement arrives.
        """
        est = self.estimator
        segs, u_t = self._segments(t, u_at_t)
        key = (t, tuple((h, tuple(np.asarray(u, float).ravel())) for h, u in segs),
               est.x.tobytes(), est.P.tobytes())
        if self._prediction is not None and self._prediction[0] == key:
            return self._prediction[1], self._prediction[2]
        near = self._near_prepared(t, u_t)
        if near is not None:
            self._prediction = (key, *near)
            return near
        x, P = est.x, est.P
        for h, u in segs:
            Q = est.step_noise(x, u, h)
            x, A = est.propagate(x, u, h)
            P = A @ P @ A.T + Q
        self._prediction = (key, x, P)
        return x, P

    def _near_prepared(self, t: float, u_t) -> tuple[np.ndarray, np.ndarray] | None:
        """
        Advanced-step: the prediction prepared for t_p, moved to the actual sample time t.

        The sample comes a little off the time it was prepared for (the timer's jitter):
        x(t) = x(t_p) + f(x(t_p), u) (t - t_p), second-order accurate for |t - t_p| of a few
        ms, instead of integrating the model again in the feedback path. None unless the
        estimate and the torque are those of the preparation.
        """
        ah = self._ahead
        est = self.estimator
        if (ah is None or ah['state'] != (est.x.tobytes(), est.P.tobytes(), self.t_est)
                or abs(t - ah['t']) > AHEAD_TOL * self.period
                or not np.array_equal(np.asarray(u_t, float).ravel(), ah['u'])):
            return None
        eps = t - ah['t']
        return ah['x'] + ah['f'] * eps, ah['P'] + est.process_noise(ah['f'], max(eps, 0.0))

    def _advance(self, t: float, u_at_t=None) -> None:
        """Predict the estimate to t under the torques in force (pending switches applied)."""
        segs, u = self._segments(t, u_at_t)
        est = self.estimator
        if est.mode == 'ekf':
            est.x, est.P = self._predicted(t, u_at_t)
        else:
            for h, uk in segs:
                est.predict(uk, h)
        self.pending = [p for p in self.pending if p[0] > t]
        self.u_applied = np.asarray(u, float).copy()
        self.t_est = max(self.t_est, t)

    @property
    def expected_delay(self) -> float:
        """[s] median of the recent measurement-to-command delays (0 without compensation)."""
        if self._expected_delay is None:  # (recomputed when a delay is added: np.median is slow)
            self._expected_delay = (
                min(float(np.median(self.delays)), MAX_DELAY_FRACTION * self.period)
                if self.compensate and self.delays else 0.0)
        return self._expected_delay

    def sample(self, z, t: float, u_applied=None) -> LoopSample:
        """
        Fuse the measurement z taken at time t [s] and solve.

        `u_applied`: the torque the arm reports acting at t (e.g. JointState.effort); default:
        the last torque this loop published.
        """
        u_t = None if u_applied is None else np.asarray(u_applied, float).reshape(NU)
        est = self.estimator
        if self.t_est is not None and est.initialised:
            self._advance(t, u_t)
        else:
            self.t_est = t
            self.pending.clear()
            if u_t is not None:
                self.u_applied = u_t
        x_hat = est.correct(z).copy()
        d = self.expected_delay
        x_solve = x_hat
        ah = self._ahead
        if (d > 0 and ah is not None and ah['d'] == d and abs(t - ah['t']) <= AHEAD_TOL *
                self.period and np.array_equal(self.u_applied, ah['u'])):
            # the prepared delay prediction moved by its Jacobian and the time offset: x at
            # t + d without a model call in the feedback path (second-order accurate)
            eps = t - ah['t']
            x_solve = ah['x_d'] + ah['A_d'] @ (x_hat - ah['x'] - ah['f'] * eps) + ah['f_d'] * eps
        elif d > 0:
            x_solve, _ = est.propagate(x_hat, self.u_applied, d)
        if self.advanced is not None:
            step = self.advanced.feedback(x_solve, t)
        else:
            step = self.controller.solve(x_solve)
        return LoopSample(x_hat, x_solve, d, step)

    def prepare(self, t: float) -> float | None:
        """
        Advanced-step: solve now for the sample at time t [s]; the seconds it took.

        The state solved from is the estimate predicted to t under the torques published so
        far (and on by the expected delay); None when not advanced-step or before a sample.
        """
        est = self.estimator
        if self.advanced is None or self.t_est is None or not est.initialised:
            return None
        t0 = time.perf_counter()
        self._ahead = None
        x_t, P_t = self._predicted(t)
        u = np.asarray(self._segments(t)[1], float).ravel()
        d = self.expected_delay
        ah = {'t': t, 'x': x_t, 'P': P_t, 'u': u.copy(), 'f': est.rate(x_t, u), 'd': d,
              'state': (est.x.tobytes(), est.P.tobytes(), self.t_est)}
        x = x_t
        if d > 0:
            x, ah['A_d'] = est.propagate(x_t, u, d)
            ah['x_d'], ah['f_d'] = x, est.rate(x, u)
        self._ahead = ah  # the measurement at (about) t reuses this (_near_prepared)
        self.advanced.prepare(x, t)
        return time.perf_counter() - t0

    def published(self, sample: LoopSample, t_published: float) -> None:
        """Note that the torque of `sample` acts from t_published [s] (integrated later)."""
        if self.t_est is None:
            return
        self.delays.append(max(t_published - self.t_est, 0.0))
        self._expected_delay = None
        self.pending.append((max(t_published, self.t_est),
                             np.asarray(sample.step.u, float).copy()))

    def innovation_nis(self, z, t: float, u_applied=None, components=None) -> float | None:
        """
        Return the normalised innovation squared of z at t against the prediction.

        z - x_pred weighted by (P_pred + R)^-1 over `components` (indices, default all):
        chi-square with that many degrees of freedom while the filter is consistent, far
        larger after a jump of the arm (a reset or restart of the plant). Nothing changes;
        None before the first measurement or without the EKF.
        """
        est = self.estimator
        if self.t_est is None or not est.initialised or est.mode != 'ekf':
            return None
        u_t = None if u_applied is None else np.asarray(u_applied, float).reshape(NU)
        x, P = self._predicted(t, u_t)
        idx = list(range(NX)) if components is None else list(components)
        d = (np.asarray(z, float).reshape(-1) - x)[idx]
        return float(d @ np.linalg.solve((P + est.R)[np.ix_(idx, idx)], d))

    def predicted_sample(self, t: float) -> LoopSample | None:
        """
        Solve from the estimate predicted to time t [s], without a measurement (coasting).

        The estimator is advanced to t under the applied torque (its covariance grows, so the
        next measurement weighs more); None before the first measurement.
        """
        est = self.estimator
        if self.t_est is None or not est.initialised:
            return None
        self._advance(t)
        x_hat = est.x.copy()
        d = self.expected_delay
        x_solve = est.propagate(x_hat, self.u_applied, d)[0] if d > 0 else x_hat
        if self.advanced is not None:  # the plan prepared for t, if there is one
            step = self.advanced.feedback(x_solve, t)
        else:
            step = self.controller.solve(x_solve)
        return LoopSample(x_hat, x_solve, d, step)

    def coast(self, t: float) -> np.ndarray | None:
        """Estimate at time t without a measurement (prediction under the applied torque)."""
        if self.t_est is None or not self.estimator.initialised:
            return None
        x = self.estimator.x
        for h, u in self._segments(t)[0]:
            x, _ = self.estimator.propagate(x, u, h)
        return x
