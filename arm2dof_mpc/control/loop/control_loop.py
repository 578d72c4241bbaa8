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
from dataclasses import dataclass, field
import math
import time
from typing import Any

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.estimation.estimate import Estimate, Estimator, Segments
from arm2dof_mpc.control.estimation.estimator import StateEstimator
from arm2dof_mpc.control.feedback.feedback_law import CHECK_TOL
from arm2dof_mpc.control.loop.advanced_step import AdvancedStep
from arm2dof_mpc.control.loop.arrival import ANGLES, ArrivalPath
from arm2dof_mpc.control.loop.safety import SafetyMonitor
from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.mpc.controller import MpcController, MpcStep
import numpy as np

__all__ = ['ControlLoop', 'LoopSample', 'Lookahead']

DELAY_WINDOW = 20     # samples in the running median of the delay
MAX_DELAY_FRACTION = 0.5  # never predict further ahead than this part of a sample period
# advanced-step: a sample this close (part of a period) to its prepared time reuses the
# prepared prediction (moved by the time offset) instead of integrating the model again
AHEAD_TOL = 0.25


@dataclass
class LoopSample:
    """What one sample produced."""

    x_hat: np.ndarray       # (4,) estimate at the measurement time
    x_solve: np.ndarray     # (4,) state the MPC started from (x_hat predicted by the delay)
    delay_s: float          # predicted delay used
    step: MpcStep
    tau_error: np.ndarray = field(default_factory=lambda: np.zeros(NU))  # estimated [N m]
    nis: float = math.nan   # normalised innovation squared of the measurement (EKF)


@dataclass
class Lookahead:
    """
    Advanced-step: the prediction made for the next sample before its measurement arrived.

    The measurement comes a little off the prepared time t (the timer's jitter): the
    prediction is moved by its rate, x(t + eps) = x(t) + f eps, second-order accurate for an
    eps of a few ms, instead of integrating the model again in the feedback path; likewise
    the prediction over the expected delay d, moved by its Jacobian.
    """

    t: float                  # [s] the sample time prepared for
    x: np.ndarray             # filter state predicted to t
    P: np.ndarray             # its covariance
    u: np.ndarray             # (2,) torque acting at t
    rate: np.ndarray          # dx/dt at (x, u)
    delay: float              # [s] the expected delay d
    basis: tuple              # (estimate bytes, covariance bytes, t_est): what it started from
    x_delayed: np.ndarray | None = None    # x predicted on to t + d
    A_delayed: np.ndarray | None = None    # d x_delayed / d x
    rate_delayed: np.ndarray | None = None  # dx/dt at x_delayed
    _at: tuple | None = None               # (t, x, P) of the last call of `at`
    _u: list | None = None                 # u as plain floats (made by `near`)

    def near(self, t: float, u: Any, period: float) -> bool:
        """Tell whether a sample at t under torque u can reuse this prediction."""
        if abs(t - self.t) > AHEAD_TOL * period:
            return False
        if self._u is None:
            self._u = self.u.ravel().tolist()
        # (plain floats: np.all of an array comparison cost 20 us on a cold core)
        return np.asarray(u, float).ravel().tolist() == self._u

    def at(self, t: float, est: Estimator) -> tuple[np.ndarray, np.ndarray]:
        """Return the prediction (x, P) moved to the actual sample time t."""
        if self._at is not None and self._at[0] == t:   # the check's, then the update's
            return self._at[1], self._at[2]
        eps = t - self.t
        # (no process noise over a step back in time: the covariance as it was)
        P = self.P + est.process_noise(eps, self.x) if eps > 0.0 else self.P.copy()
        out = self.x + self.rate * eps, P
        self._at = (t, *out)
        return out

    def delayed(self, x_hat: np.ndarray, t: float) -> np.ndarray:
        """Return x at t + d from the corrected estimate x_hat at t, without a model call."""
        eps = t - self.t
        return (self.x_delayed + self.A_delayed @ (x_hat - self.x - self.rate * eps)
                + self.rate_delayed * eps)


class ControlLoop:
    """Estimator + MPC with exact bookkeeping of which torque acted when."""

    def __init__(self, settings: Settings, controller: MpcController | None = None,
                 estimator: Estimator | None = None) -> None:
        self.settings = settings
        self.controller = controller if controller is not None else MpcController(settings)
        self.estimator: Estimator = (estimator if estimator is not None
                                     else StateEstimator.from_settings(settings))
        self.compensate = settings.timing.delay_compensation
        self.period = 1.0 / settings.timing.rate_hz
        self.advanced = (AdvancedStep(self.controller, settings)
                         if settings.timing.scheme == 'advanced-step' else None)
        self.safety = SafetyMonitor.from_settings(settings)
        # advanced-step with the EKF: the usual sample in one function call (loop/arrival.py)
        est = self.estimator
        self.arrival = (ArrivalPath(est.n, est.R, self.safety.arm, self.period,
                                    self.controller.tau_max, settings.optimiser.jit)
                        if self.advanced is not None and isinstance(est, StateEstimator)
                        and est.mode == 'ekf' and est.measurement.leading
                        and est.measurement.size == NX else None)
        self.reset()

    def reset(self) -> None:
        """Start over: estimator back to its prior, no warm start, no torque history."""
        self.estimator.reset(*self.estimator.default_prior)
        self.controller.reset()
        if self.advanced is not None:
            self.advanced.reset()
        self.safety.reset()
        self.u_applied = np.zeros(NU)     # torque acting at t_est (as far as we know)
        self.t_est: float | None = None   # time [s] the estimate refers to
        self.delays: deque[float] = deque(maxlen=DELAY_WINDOW)
        self._expected_delay: float | None = None
        # torques published but not yet integrated into the estimate: (acting from [s], u).
        # A solve that overruns the sample period publishes after the next measurement was
        # taken; that measurement must be fused at its own time, before the switch.
        self.pending: list[tuple[float, np.ndarray]] = []
        self._lookahead: Lookahead | None = None   # advanced-step: made by prepare()
        if self.arrival is not None:
            self.arrival.disarm()

    def _segments(self, t: float, u_at_t=None) -> tuple[Segments, Any]:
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

    def _basis(self) -> tuple:
        est = self.estimator
        return est.z.tobytes(), est.Pz.tobytes(), self.t_est

    def _predicted(self, t: float, u_at_t=None) -> tuple[np.ndarray, np.ndarray]:
        """Return the EKF estimate and covariance predicted to t under the torques in force."""
        segs, u_t = self._segments(t, u_at_t)
        look = self._lookahead
        if look is not None and look.basis == self._basis() and look.near(t, u_t, self.period):
            return look.at(t, self.estimator)
        return self.estimator.predicted(segs)

    def _advance(self, t: float, u_at_t=None) -> None:
        """Predict the estimate to t under the torques in force (pending switches applied)."""
        segs, u = self._segments(t, u_at_t)
        est = self.estimator
        self.estimator.advance(segs, self._predicted(t, u_at_t) if est.mode == 'ekf' else None)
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

    def _solve_state(self, x_hat: np.ndarray, t: float) -> np.ndarray:
        """Return the state to solve from: x_hat at t predicted over the expected delay."""
        d = self.expected_delay
        look = self._lookahead
        if (d > 0 and look is not None and look.delay == d
                and look.near(t, self.u_applied, self.period)):
            # the prepared delay prediction moved by its Jacobian and the time offset: x at
            # t + d without a model call in the feedback path (second-order accurate)
            return look.delayed(x_hat, t)
        if d > 0:
            return self.estimator.propagate(x_hat, self.u_applied, d)[0]
        return x_hat

    def _estimate_at(self, z: np.ndarray) -> Estimate:
        """Return the estimator's estimate (with its covariance) at filter state z."""
        return self.estimator.estimate_of(z)

    def _sample(self, z_hat: np.ndarray, z_solve: np.ndarray, step: MpcStep) -> LoopSample:
        est = self.estimator
        nis = est.last_nis if est.last_nis is not None else math.nan
        return LoopSample(est.state_part(z_hat).copy(), est.state_part(z_solve).copy(),
                          self.expected_delay, step, est.estimate_of(z_hat).tau_error, nis)

    def sample(self, z, t: float, u_applied=None) -> LoopSample:
        """
        Fuse the measurement z taken at time t [s] and solve.

        `u_applied`: the torque the arm reports acting at t (e.g. JointState.effort); default:
        the last torque this loop published.
        """
        fast = self._arrival_sample(z, t, u_applied)
        if fast is not None:
            return fast
        u_t = None if u_applied is None else np.asarray(u_applied, float).reshape(NU)
        est = self.estimator
        if self.t_est is not None and est.initialised:
            self._advance(t, u_t)
        else:
            self.t_est = t
            self.pending.clear()
            if u_t is not None:
                self.u_applied = u_t
        t0 = time.perf_counter()
        x_hat = est.correct(z).copy()
        if self.safety.check(z):   # brake a runaway arm
            step = self.controller.braking(self.safety.brake(z), self.safety.reason, t0)
            return self._sample(x_hat, x_hat, step)
        if self.safety.resumed:
            self._restart()
        x_solve = self._solve_state(x_hat, t)
        estimate = self._estimate_at(x_solve)
        step = self._guarded(self._step(estimate, x_solve, t), estimate, x_hat, z, t0)
        return self._sample(x_hat, x_solve, step)

    # ---- the usual advanced-step sample in one call (loop/arrival.py) ----
    def _arm_arrival(self) -> None:
        """Arm the arrival path with the plan just prepared and the prediction to its time."""
        path = self.arrival
        if path is None:
            return
        path.disarm()
        look, prep = self._lookahead, self.advanced.prepared
        est = self.estimator
        if look is None or prep is None or prep.sensitivity is None or not est.initialised:
            return
        sens = prep.sensitivity
        delayed = look.delay > 0
        if not sens.ok or sens.u0_at_bound.any() or (delayed and look.x_delayed is None):
            return
        n = est.n
        pe = prep.estimate
        convert = pe is not None and self.settings.problem.plan_with_torque_error
        trip = self.safety.limits.trip_speed
        law = prep.variant.law()
        path.arm((look, prep, self._basis()),
                 [look.x, look.P.ravel(order='F'), look.rate,
                  est.process_noise(1.0, look.x).ravel(order='F'),   # (linear in the time)
                  look.x_delayed if delayed else np.zeros(n),
                  look.A_delayed.ravel(order='F') if delayed else np.zeros(n * n),
                  look.rate_delayed if delayed else np.zeros(n), [float(delayed)]],
                 [prep.turns, prep.x_pred, sens.u0, np.asarray(sens.K, float).ravel(order='F'),
                  pe.tau_error if convert else np.zeros(NU),
                  pe.tau_gain if convert else np.zeros(NU),
                  [float(convert), trip if trip > 0 else math.inf,
                   law.tau_max - law.near_bound]])

    def _arrival(self, z, t: float, u_applied) -> np.ndarray | None:
        """Return the arrival path's outputs for z at t (None: not the sample it is armed for)."""
        path = self.arrival
        if path is None or path.token is None:
            return None
        last = path.last
        if last is not None and last[0] is z and last[1] == t and last[2] is u_applied:
            return last[3]      # (the supervisor's innovation test, then the sample)
        look, prep, basis = path.token
        adv = self.advanced
        if (self._lookahead is not look or adv.prepared is not prep or self.safety.tripped
                or (prep.t is not None and abs(prep.t - t) > adv.tolerance)
                or look.delay != self.expected_delay):
            return None
        u_t = None if u_applied is None else np.asarray(u_applied, float).reshape(NU)
        if not look.near(t, self._segments(t, u_t)[1], self.period) or self._basis() != basis:
            return None
        out = path.evaluate(z, t - look.t)
        path.last = (z, t, u_applied, out)
        return out

    def _arrival_sample(self, z, t: float, u_applied) -> LoopSample | None:
        """
        Take the sample from the arrival path's evaluation, or None: the general way.

        The estimate (EKF correction, the delay prediction) is the function's whenever it
        was evaluated; the torque too where the general path takes the linear law with
        nothing else to decide, else the general path's feedback from that estimate. The
        same updates as the general path: estimate, torques in force, safety count, the
        advanced step's.
        """
        t0 = time.perf_counter()
        out = self._arrival(z, t, u_applied)
        if out is None:
            return None
        at, prep = self.arrival.at, self.arrival.token[1]
        sens = prep.sensitivity
        dx = out[at['dx']]
        linear = out[at['ok']] == 1.0 and not (
            sens.chk_A is not None and sens.chk_b.size
            and float((sens.chk_A @ dx - sens.chk_b).max()) > CHECK_TOL)   # (else the QP)
        est = self.estimator
        n = est.n
        self.u_applied = self._segments(t, None if u_applied is None else np.asarray(
            u_applied, float).reshape(NU))[1].copy()
        if self.pending:
            self.pending = [p for p in self.pending if p[0] > t]
        self.t_est = max(self.t_est, t)
        z_hat, z_solve = out[at['z_hat']], out[at['z_solve']]
        est.z, est.Pz = z_hat, out[at['P_hat']].reshape(n, n, order='F')
        est.last_innovation, est.last_nis = out[at['innovation']], float(out[at['nis']])
        self.arrival.disarm()
        if self.safety.check_speed(float(out[at['speed']])):   # brake a runaway arm
            step = self.controller.braking(self.safety.brake(z), self.safety.reason, t0)
            return self._sample(z_hat, z_hat, step)
        if not linear:
            estimate = self._estimate_at(z_solve)
            step = self._guarded(self._step(estimate, z_solve, t), estimate, z_hat, z, t0)
            return self._sample(z_hat, z_solve, step)
        step = self.advanced.linear_step(prep, out[at['u']], float(out[at['error']]), t0)
        return LoopSample(z_hat[:NX].copy(), z_solve[:NX], self.expected_delay, step,
                          z_hat[NX:NX + NU] if n > NX else np.zeros(NU), est.last_nis)

    def _guarded(self, step: MpcStep, estimate: Estimate, x_hat: np.ndarray, z,
                 t0: float) -> MpcStep:
        """
        Return the step, or what replaces a torque that would whip a joint around.

        The model's one-step speeds from x_hat under the torque the arm gets (with the
        estimated torque error and gain): a feedback correction beyond the safe-stop speed is
        answered in bounded time (`_bounded`); a torque still beyond 1.5 x it is a safe stop
        (brake) now.
        """
        x4 = self.estimator.state_part(x_hat)
        whip = self.safety.whip_speed(x4, estimate.torque_to_arm(step.u), self.period)
        if whip is not None and self.advanced is not None and step.path != 'solve':
            step, whip = self._bounded(step, estimate, x4)
        if self.safety.check_whip(whip):
            step = self.controller.braking(self.safety.brake(z), self.safety.reason, t0)
        return step

    def _bounded(self, step: MpcStep, estimate: Estimate, x4: np.ndarray
                 ) -> tuple[MpcStep, float | None]:
        """
        Answer a whipping correction without a solve: (step, its whip speed or None).

        The QP of the prepared linearisation (its speed rows) where the correction was not
        that QP already; if that whips too (every whip measured came from that QP: 7 of 7 in
        20 runs of 10 s), the command nearest it whose one-step speeds stay within omega_max
        (or, where no torque holds that, the safe-stop speed): microseconds. Only when no
        torque within the limits keeps the arm below the safe-stop speed is it solved on
        arrival (counted).
        """
        t0 = time.perf_counter()
        adv, safety = self.advanced, self.safety
        step = adv.bounded_step(step) or step
        whip = safety.whip_speed(x4, estimate.torque_to_arm(step.u), self.period)
        if whip is None:
            return step, None
        offset = estimate.torque_to_arm(np.zeros(NU))
        gain = estimate.torque_to_arm(np.ones(NU)) - offset
        trip = safety.limits.trip_speed
        for limit in (min(self.settings.problem.omega_max, trip), trip * (1.0 - 1e-6)):
            u = safety.speed_limited(x4, step.u, gain, offset, self.period, limit)
            if u is not None:
                step = adv.with_torque(step, u, t0)
                return step, safety.whip_speed(x4, estimate.torque_to_arm(u), self.period)
        step = adv.on_arrival(estimate)
        return step, safety.whip_speed(x4, estimate.torque_to_arm(step.u), self.period)

    def _restart(self) -> None:
        """After a safe stop: the MPC starts cold from the state it finds."""
        self.controller.restart()
        if self.advanced is not None:
            self.advanced.forget()

    def _step(self, estimate: Estimate, z: np.ndarray, t: float) -> MpcStep:
        """Return the step for the estimate (filter state z) at t: feedback, or a solve."""
        if self.advanced is not None:
            return self.advanced.feedback(estimate, t)
        if estimate.P is not None:   # with its one-step covariance (under the torque acting)
            estimate = self.estimator.estimate_of(z, u_next=self.u_applied)
        return self.controller.solve(estimate)

    def prepare(self, t: float) -> float | None:
        """
        Advanced-step: solve now for the sample at time t [s]; the seconds it took.

        The state solved from is the estimate predicted to t under the torques published so
        far (and on by the expected delay); None when not advanced-step or before a sample.
        """
        est = self.estimator
        if (self.advanced is None or self.t_est is None or not est.initialised
                or self.safety.tripped):
            return None
        t0 = time.perf_counter()
        look = self._look_ahead(t)
        x = look.x_delayed if look.x_delayed is not None else look.x
        self.advanced.prepare(est.estimate_of(x, look.P, u_next=look.u), t)
        self._arm_arrival()
        return time.perf_counter() - t0

    def _look_ahead(self, t: float) -> Lookahead:
        """Predict the estimate to the sample at t (and on by the delay) for its feedback."""
        est = self.estimator
        self._lookahead = None
        x_t, P_t = self._predicted(t)
        u = np.asarray(self._segments(t)[1], float).ravel()
        d = self.expected_delay
        look = Lookahead(t, x_t, P_t, u.copy(), est.rate(x_t, u), d, self._basis())
        if d > 0:
            x, look.A_delayed = est.propagate(x_t, u, d)
            look.x_delayed, look.rate_delayed = x, est.rate(x, u)
        self._lookahead = look  # the measurement at (about) t reuses this
        return look

    def published(self, sample: LoopSample, t_published: float) -> None:
        """Note that the torque of `sample` acts from t_published [s] (integrated later)."""
        if self.t_est is None:
            return
        self.delays.append(max(t_published - self.t_est, 0.0))
        self._expected_delay = None
        self.pending.append((max(t_published, self.t_est),
                             np.asarray(sample.step.u, float).copy()))

    def observe(self, z, t: float, u_applied=None) -> np.ndarray | None:
        """
        Fuse a measurement taken between the controller's samples (a faster sensor); no solve.

        The estimate is predicted to t [s] under the torques in force and corrected with z;
        the next sample starts from it. `u_applied` as in `sample`. Returns the corrected arm
        state; None (nothing fused) before the first sample.
        """
        est = self.estimator
        if self.t_est is None or not est.initialised:
            return None
        self._advance(t, None if u_applied is None else np.asarray(u_applied, float).reshape(NU))
        x = est.state_part(est.correct(z)).copy()
        if self._lookahead is not None and self._lookahead.t > t:
            self._look_ahead(self._lookahead.t)   # the next sample's prediction, from here
            self._arm_arrival()
        return x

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
        if components is not None and tuple(components) == ANGLES:
            out = self._arrival(z, t, u_applied)
            if out is not None:
                return float(out[self.arrival.at['nis_angles']])
        u_t = None if u_applied is None else np.asarray(u_applied, float).reshape(NU)
        return est.innovation_nis(z, self._predicted(t, u_t), components)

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
        x_hat = est.z.copy()
        if self.safety.tripped:   # braking: on the prediction (no measurement)
            step = self.controller.braking(self.safety.brake(x_hat), self.safety.reason,
                                           time.perf_counter())
            return self._sample(x_hat, x_hat, step)
        d = self.expected_delay
        x_solve = est.propagate(x_hat, self.u_applied, d)[0] if d > 0 else x_hat
        step = self._step(self._estimate_at(x_solve), x_solve, t)   # the plan prepared for t
        return self._sample(x_hat, x_solve, step)

    def coast(self, t: float) -> np.ndarray | None:
        """Estimate at time t without a measurement (prediction under the applied torque)."""
        if self.t_est is None or not self.estimator.initialised:
            return None
        est = self.estimator
        return est.state_part(est.predicted_state(self._segments(t)[0]))
