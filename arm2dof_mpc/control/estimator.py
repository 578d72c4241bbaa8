# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""State estimation from noisy joint measurements: an EKF on the RK4 model, or none."""

from __future__ import annotations

from arm2dof_mpc.config import ESTIMATORS, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import ArmParams, NU, NX
from arm2dof_mpc.errors import ConfigError
import casadi as ca
import numpy as np

__all__ = ['StateEstimator']

_CHI2_4DOF_999 = 18.47  # 99.9 % quantile of the chi-square distribution with 4 dof


class StateEstimator:
    """
    `ekf`: extended Kalman filter with the applied torques; `none`: the raw measurement.

    EKF model: x_{k+1} = F(x_k, u_k) + w_k (F = one RK4 step over the sample time), w_k with
    std `process_std`; z_k = x_k + v_k with std `measurement_std` (the sensor noise).

    `model_error` (relative, 0 = off) adds the error of a model whose masses or lengths are a
    little off: an acceleration error of model_error * |qdd| per joint, held over the step
    (angle and speed errors h^2/2 and h times it, correlated). Where the arm accelerates hard
    (the swing-up) the filter then trusts the measurements more; near rest, where the model is
    good, it keeps the small process noise and a smooth estimate.
    """

    def __init__(self, arm: ArmParams, dt: float, mode: str = 'ekf', measurement_std=0.25,
                 process_std=(0.002, 0.002, 0.02, 0.02), rk4_steps: int = 10,
                 model_error: float = 0.0) -> None:
        if mode not in ESTIMATORS:
            raise ConfigError(f'estimator = {mode!r}: unknown; allowed: {", ".join(ESTIMATORS)}')
        self.mode = mode
        self.dt = float(dt)
        r = np.broadcast_to(np.asarray(measurement_std, float), (NX,))
        q = np.broadcast_to(np.asarray(process_std, float), (NX,))
        if np.any(r < 0) or np.any(q < 0):
            raise ConfigError('estimator noise std must be >= 0')
        # a zero measurement std would make the filter singular; floor it
        self.R = np.diag(np.maximum(r, 1e-6) ** 2)
        self.Qw = np.diag(q ** 2)
        if not model_error >= 0:
            raise ConfigError('estimator model error must be >= 0')
        self.model_error = float(model_error)
        x = ca.SX.sym('x', NX)
        u = ca.SX.sym('u', NU)
        h = ca.SX.sym('h')
        xn = model.rk4_expr(x, u, h, arm, rk4_steps)
        self._predict = ca.Function('ekf_predict', [x, u, h], [xn, ca.jacobian(xn, x)])
        self._rate = ca.Function('ekf_rate', [x, u], [model.dynamics_expr(x, u, arm)])
        self.default_prior: tuple = (None, None)
        self.reset()

    @classmethod
    def from_settings(cls, s: Settings) -> StateEstimator:
        """Build the estimator a parameter file describes (sample time 1 / rate_hz)."""
        est = cls(s.arm(), 1.0 / s.rate_hz, s.estimator, s.noise_std, s.ekf_process_std,
                  model_error=s.ekf_model_error)
        est.default_prior = (s.x0, s.ekf_prior_std)
        est.reset(*est.default_prior)
        return est

    def reset(self, prior=None, prior_std=None) -> None:
        """
        Forget everything; the next measurement initialises the estimate.

        With a `prior` (e.g. the known resting start state) and its std, the first measurement
        is fused with it when it is consistent with it (chi-square test at 99.9 %), and taken
        on its own otherwise (the arm was not where the prior said, e.g. after a restart).
        """
        self.x = None
        self.P = self.R.copy()
        self.prior = None if prior is None else np.asarray(prior, float).reshape(NX).copy()
        self.prior_P = (None if prior is None else
                        np.diag(np.broadcast_to(np.asarray(prior_std, float), (NX,)) ** 2))
        self.last_innovation = np.zeros(NX)
        self.prior_used = False

    @property
    def initialised(self) -> bool:
        return self.x is not None

    def propagate(self, x, u, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Model prediction (state, Jacobian) of x over dt [s] under torque u; no update."""
        xn, A = self._predict(np.asarray(x, float).reshape(NX),
                              np.asarray(u, float).reshape(NU), float(dt))
        return xn.full().ravel(), A.full()

    def rate(self, x, u) -> np.ndarray:
        """Return dx/dt of the model at x under torque u."""
        return np.asarray(self._rate(np.asarray(x, float).reshape(NX),
                                     np.asarray(u, float).reshape(NU)), float).ravel()

    def process_noise(self, f, h: float) -> np.ndarray:
        """Process noise covariance over h [s] from a state whose rate dx/dt is f."""
        Q = self.Qw * (h / self.dt)
        if self.model_error > 0 and h > 0:
            da = self.model_error * np.abs(np.asarray(f, float)[2:])   # [rad/s^2] per joint
            g = np.array([0.5 * h * h, h])                            # angle, speed
            for j in range(NX // 2):
                idx = np.array([j, j + NX // 2])
                Q[np.ix_(idx, idx)] += da[j] ** 2 * np.outer(g, g)
        return Q

    def step_noise(self, x, u, h: float) -> np.ndarray:
        """Process noise covariance of a step of h [s] from x under u (no model call when off)."""
        if not self.model_error:
            return self.Qw * (h / self.dt)
        return self.process_noise(self.rate(x, u), h)

    def predict(self, u, dt: float | None = None) -> np.ndarray | None:
        """Propagate the estimate over dt [s] under the applied torque u (no measurement)."""
        if self.x is None:
            return None
        h = self.dt if dt is None else float(dt)
        if self.mode == 'none' or h <= 0:
            return self.x
        Q = self.step_noise(self.x, u, h)
        self.x, A = self.propagate(self.x, u, h)
        self.P = A @ self.P @ A.T + Q
        return self.x

    def correct(self, z) -> np.ndarray:
        """Fuse the measurement z (the full state, noisy)."""
        z = np.asarray(z, float).reshape(NX)
        if self.mode == 'ekf' and self.x is None and self.prior is not None:
            d = z - self.prior
            S = self.prior_P + self.R
            if float(d @ np.linalg.solve(S, d)) < _CHI2_4DOF_999:
                self.x, self.P = self.prior.copy(), self.prior_P.copy()
                self.prior_used = True
        if self.mode == 'none' or self.x is None:
            self.x = z.copy()
            self.P = self.R.copy()
            self.last_innovation = np.zeros(NX)
            return self.x
        innov = z - self.x
        S = self.P + self.R
        K = np.linalg.solve(S, self.P).T  # P S^-1 (P, S symmetric)
        self.x = self.x + K @ innov
        IK = np.eye(NX) - K
        self.P = IK @ self.P @ IK.T + K @ self.R @ K.T  # Joseph form
        self.last_innovation = innov
        return self.x

    def update(self, z, u_prev=None, dt: float | None = None) -> np.ndarray:
        """One sample: predict with the torque applied since the last one, then correct."""
        if self.x is not None and u_prev is not None and self.mode == 'ekf':
            self.predict(u_prev, dt)
        return self.correct(z)

    @property
    def std(self) -> np.ndarray:
        """Return the standard deviation of the estimate per state (the filter's belief)."""
        return np.sqrt(np.diag(self.P))
