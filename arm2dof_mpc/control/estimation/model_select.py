# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Two filters of one arm, and the one whose model the measurements bear out.

The torque-error EKF (`StateEstimator` with a `TorqueErrorModel`) follows an arm that
differs from the parameter file, but on the arm the file describes its torque error wanders
(a random walk has to, to follow an error that changes with the pose) and its covariance
is wide: the plan's speed back-off and the estimate both pay for a robustness not needed.
`SelectingEstimator` runs beside it a plain EKF of the file's arm (the same measurements and
torques) and compares their innovations: the log-likelihood of each measurement under each
filter's prediction, log N(nu; 0, S), summed with exponential forgetting over `window`
samples. While the plain filter's sum is not more than `threshold` below the torque-error
filter's, the arm behaves as the file says and the plan gets the plain filter's estimate
(no torque error); otherwise the torque-error filter's. Both filters always run, so the one
taken over is up to date (a multiple-model estimator with a hard choice, as in Maybeck's
multiple model adaptive estimation).

The filter state of the pair is the two stacked, z = [z_torque_error, x_plain], with a
block-diagonal covariance: everything that predicts a filter state (the control loop's
delay and advanced-step predictions) works on the pair unchanged, and `state_part`,
`estimate_of`, `x`, `P` give the chosen filter's part.
"""

from __future__ import annotations

from dataclasses import replace
import math

from arm2dof_mpc.control.estimation.estimate import Estimate
from arm2dof_mpc.control.estimation.estimator import Segments, StateEstimator
from arm2dof_mpc.control.model import NU, NX
import numpy as np

__all__ = ['SelectingEstimator']


def _block(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    n, m = A.shape[0], B.shape[0]
    P = np.zeros((n + m, n + m))
    P[:n, :n] = A
    P[n:, n:] = B
    return P


def _log_likelihood(innov: np.ndarray, S: np.ndarray) -> float:
    """Return log N(innov; 0, S) without the constant (the same for both filters)."""
    _, logdet = np.linalg.slogdet(S)
    return -0.5 * (float(innov @ np.linalg.solve(S, innov)) + logdet)


class SelectingEstimator:
    """The torque-error EKF and a plain EKF of the file's arm; the plan gets the one that fits."""

    mode = 'ekf'

    def __init__(self, robust: StateEstimator, plain: StateEstimator, threshold: float,
                 window: float, backoff_share: float = 1.0) -> None:
        if robust.torque_error is None or plain.n != NX:
            raise ValueError('SelectingEstimator: a torque-error EKF and a plain one')
        self.robust, self.plain = robust, plain
        self.threshold = float(threshold)
        self.forget = 1.0 - 1.0 / max(float(window), 1.0)
        self.backoff_share = float(backoff_share)
        self.na = robust.n
        self.n = robust.n + NX
        self.dt = robust.dt
        self.measurement = robust.measurement
        self.torque_error = robust.torque_error
        self.default_prior: tuple = (None, None)
        self.reset()

    @classmethod
    def from_settings(cls, s) -> SelectingEstimator | StateEstimator:
        """Return the pair a parameter file asks for, or the single filter (selection off)."""
        robust = StateEstimator.from_settings(s)
        e = s.estimation
        if not e.ekf_model_select > 0 or robust.torque_error is None:
            return robust
        plain = StateEstimator(s.arm.params(), robust.dt, 'ekf', s.plant.noise_std,
                               e.ekf_process_std, model_error=e.ekf_model_error)
        pair = cls(robust, plain, e.ekf_model_select, e.ekf_select_window,
                   e.ekf_select_backoff)
        pair.default_prior = robust.default_prior
        pair.reset(*pair.default_prior)
        return pair

    def reset(self, prior=None, prior_std=None) -> None:
        """Forget everything (both filters); the plain filter is chosen until shown wrong."""
        self.robust.reset(prior, prior_std)
        self.plain.reset(prior, prior_std)
        self.score = 0.0        # forgetting sum of log-likelihood plain - robust
        self.plain_chosen = True

    # ---- the chosen filter ----
    @property
    def file_model(self) -> bool:
        """Tell whether the plan gets the plain filter of the file's arm."""
        return self.plain_chosen

    @property
    def chosen(self) -> StateEstimator:
        """Return the filter whose estimate the plan gets."""
        return self.plain if self.plain_chosen else self.robust

    def _parts(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        z = np.asarray(z, float).reshape(self.n)
        return z[:self.na], z[self.na:]

    def _cov_parts(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return P[:self.na, :self.na], P[self.na:, self.na:]

    @property
    def initialised(self) -> bool:
        return self.robust.initialised

    @property
    def z(self) -> np.ndarray | None:
        if self.robust.z is None or self.plain.z is None:
            return None
        return np.concatenate([self.robust.z, self.plain.z])

    @property
    def Pz(self) -> np.ndarray:
        return _block(self.robust.Pz, self.plain.Pz)

    @property
    def x(self) -> np.ndarray | None:
        """Return the chosen filter's arm state (4,), None before a measurement."""
        return self.chosen.x

    @property
    def P(self) -> np.ndarray:
        """Return the covariance of the plan's arm state (4, 4): see `estimate_of`."""
        return self.robust.P * (self.backoff_share ** 2 if self.plain_chosen else 1.0)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.diag(self.P))

    @property
    def tau_error(self) -> np.ndarray:
        """Return the torque error the plan gets (zeros while the plain filter is chosen)."""
        return self.chosen.tau_error

    @property
    def tau_gain(self) -> np.ndarray:
        return self.chosen.tau_gain

    @property
    def estimate(self) -> Estimate | None:
        z = self.z
        return None if z is None else self.estimate_of(z)

    def estimate_of(self, z: np.ndarray, Pz: np.ndarray | None = None,
                    u_next: np.ndarray | None = None) -> Estimate:
        """
        Return the pair's state z as the Estimate the plan gets.

        The torque-error filter chosen: its estimate. The plain filter chosen: its state, no
        torque error, and the torque-error filter's covariance with the standard deviations
        times `backoff_share`: the back-offs guard the true arm against an error the
        innovations have not shown yet (the plain filter's own covariance is right only on
        the file's arm), by less while the arm behaves as the file says.
        """
        za, zp = self._parts(z)
        Pa, Pp = (None, None) if Pz is None else self._cov_parts(Pz)
        robust = self.robust.estimate_of(za, Pa, u_next)
        if self.plain_chosen:   # its state; the covariance of an arm that may differ
            f = self.backoff_share ** 2
            return replace(robust, x=zp.copy(), tau_error=np.zeros(NU), tau_gain=np.zeros(NU),
                           P=None if robust.P is None else robust.P * f,
                           P_next=None if robust.P_next is None else robust.P_next * f)
        return robust

    def state_part(self, z: np.ndarray) -> np.ndarray:
        """Return the chosen filter's arm state (4,) of the pair's state."""
        za, zp = self._parts(z)
        return zp.copy() if self.plain_chosen else za[:NX].copy()

    # ---- the torque-error filter's innovations (the safety check, the samples' nis) ----
    @property
    def last_nis(self) -> float | None:
        return self.robust.last_nis

    # ---- the model, both filters ----
    def propagate(self, z, u, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Model prediction (pair state, block-diagonal Jacobian) of z over dt under u."""
        za, zp = self._parts(z)
        na, Aa = self.robust.propagate(za, u, dt)
        n_p, Ap = self.plain.propagate(zp, u, dt)
        return np.concatenate([na, n_p]), _block(Aa, Ap)

    def rate(self, z, u) -> np.ndarray:
        za, zp = self._parts(z)
        return np.concatenate([self.robust.rate(za, u), self.plain.rate(zp, u)])

    def process_noise(self, f, h: float, u=None, z=None) -> np.ndarray:
        fa, fp = (None, None) if f is None else self._parts(f)
        za, zp = (None, None) if z is None else self._parts(z)
        return _block(self.robust.process_noise(fa, h, u, za),
                      self.plain.process_noise(fp, h, u, zp))

    def step_noise(self, z, u, h: float) -> np.ndarray:
        za, zp = self._parts(z)
        return _block(self.robust.step_noise(za, u, h), self.plain.step_noise(zp, u, h))

    def predicted(self, segments: Segments) -> tuple[np.ndarray, np.ndarray]:
        """Return the pair's state and covariance predicted over `segments` (cached each)."""
        za, Pa = self.robust.predicted(segments)
        zp, Pp = self.plain.predicted(segments)
        return np.concatenate([za, zp]), _block(Pa, Pp)

    def predicted_state(self, segments: Segments) -> np.ndarray:
        return np.concatenate([self.robust.predicted_state(segments),
                               self.plain.predicted_state(segments)])

    def advance(self, segments: Segments,
                prediction: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Propagate both filters over `segments` (or take the pair's given `prediction`)."""
        if prediction is None:
            self.robust.advance(segments)
            self.plain.advance(segments)
            return
        (za, zp), (Pa, Pp) = self._parts(prediction[0]), self._cov_parts(prediction[1])
        self.robust.advance(segments, (za, Pa))
        self.plain.advance(segments, (zp, Pp))

    def predict(self, u, dt: float | None = None) -> np.ndarray | None:
        self.robust.predict(u, dt)
        self.plain.predict(u, dt)
        return self.z

    # ---- correction and the choice ----
    def correct(self, z) -> np.ndarray:
        """Fuse the measurement into both filters; choose the filter it bears out."""
        score = None
        if self.robust.initialised and self.plain.initialised:
            meas_r, meas_p = self.robust.measurement, self.plain.measurement
            z_arr = np.asarray(z, float).reshape(meas_r.size)
            S_r, S_p = meas_r.innovation_cov(self.robust.Pz), meas_p.innovation_cov(self.plain.Pz)
            score = (_log_likelihood(meas_p.residual(z_arr, self.plain.z), S_p)
                     - _log_likelihood(meas_r.residual(z_arr, self.robust.z), S_r))
        self.robust.correct(z)
        self.plain.correct(z)
        if score is not None and math.isfinite(score):
            self.score = self.forget * self.score + score
            self.plain_chosen = bool(self.score >= -self.threshold)
        return self.z

    def update(self, z, u_prev=None, dt: float | None = None) -> np.ndarray:
        if self.initialised and u_prev is not None:
            self.predict(u_prev, dt)
        return self.correct(z)

    def innovation_nis(self, z, prediction: tuple[np.ndarray, np.ndarray],
                       components=None) -> float:
        """Return the torque-error filter's normalised innovation squared of z (its prediction)."""
        (za, _), (Pa, _) = self._parts(prediction[0]), self._cov_parts(prediction[1])
        return self.robust.innovation_nis(z, (za, Pa), components)
