# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""State estimation from noisy joint measurements: an EKF on the RK4 model, or none."""

from __future__ import annotations

from dataclasses import dataclass
import math

from arm2dof_mpc.config import ESTIMATORS, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.estimation.estimate import Estimate, Segments
from arm2dof_mpc.control.model import arm_params, ArmParams, NU, NX
from arm2dof_mpc.errors import ConfigError
import casadi as ca
import numpy as np

__all__ = ['StateEstimator', 'prior_estimate', 'prior_covariance', 'MeasurementModel',
           'TorqueErrorModel', 'chi2_quantile', 'Segments', 'PRIOR_QUANTILE']

PRIOR_QUANTILE = 0.999   # the first measurement is fused with the prior below this quantile
D = slice(NX, NX + NU)            # the torque error d in the filter state z
G = slice(NX + NU, NX + 2 * NU)   # the input gain g
# [(duration [s], torque (2,))]: the torques that acted, in order, over a prediction


def chi2_quantile(q: float, dof: int) -> float:
    """Return the q-quantile of the chi-square distribution with `dof` degrees of freedom."""
    def cdf(x: float) -> float:   # regularised lower incomplete gamma P(dof/2, x/2), series
        a, y = dof / 2.0, x / 2.0
        term = total = 1.0 / a
        n = 0
        while abs(term) > 1e-15 * abs(total) and n < 10000:
            n += 1
            term *= y / (a + n)
            total += term
        return total * math.exp(-y + a * math.log(y) - math.lgamma(a))

    lo, hi = 0.0, max(10.0, 10.0 * dof)
    while cdf(hi) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def prior_covariance(prior_std) -> np.ndarray:
    """Return the covariance (4, 4) of a prior with std per state (one value: all four)."""
    return np.diag(np.broadcast_to(np.asarray(prior_std, float), (NX,)) ** 2)


def prior_estimate(s: Settings) -> Estimate | None:
    """
    Return the estimator's prior (initial_state, ekf_prior_std) as an estimate; None: no filter.

    What the plan solved before the first measurement backs off by: the speeds the prior is
    sure of (without a one-step prediction, as any estimate without one).
    """
    e = s.estimation
    if e.estimator == 'none':
        return None
    return Estimate(s.x0, prior_covariance(e.ekf_prior_std))


class MeasurementModel:
    """z = H x + v, v ~ N(0, R): which combinations of the state a measurement holds."""

    def __init__(self, H: np.ndarray, std) -> None:
        self.H = np.atleast_2d(np.asarray(H, float))
        m = self.H.shape[0]
        r = np.broadcast_to(np.asarray(std, float), (m,))
        if np.any(r < 0):
            raise ConfigError('estimator noise std must be >= 0')
        # a zero measurement std would make the filter singular; floor it
        self.R = np.diag(np.maximum(r, 1e-6) ** 2)
        self.identity = self.H.shape == (NX, NX) and np.array_equal(self.H, np.eye(NX))
        # H = [I 0]: the first m states measured (the filter's extra states unseen); the
        # products with H are then slices (the same numbers, without the matrix products)
        self.leading = (m <= self.H.shape[1] and np.array_equal(self.H[:, :m], np.eye(m))
                        and not np.any(self.H[:, m:]))
        self.threshold = chi2_quantile(PRIOR_QUANTILE, m)

    @classmethod
    def joint_states(cls, std) -> MeasurementModel:
        """Both angles and both speeds measured (a JointState with position and velocity)."""
        return cls(np.eye(NX), std)

    @property
    def size(self) -> int:
        """Return the number of measured values."""
        return self.H.shape[0]

    def residual(self, z: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Return z - H x."""
        if self.leading:
            return z - x[:z.shape[0]]
        return z - self.H @ x

    def innovation_cov(self, P: np.ndarray) -> np.ndarray:
        """Return S = H P H' + R."""
        if self.leading:
            m = self.R.shape[0]
            return P[:m, :m] + self.R
        return self.H @ P @ self.H.T + self.R

    def gain(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return the Kalman gain P H' S^-1 and S for the filter covariance P."""
        S = self.innovation_cov(P)
        HP = P[:self.R.shape[0]] if self.leading else self.H @ P
        return np.linalg.solve(S, HP).T, S

    def state_of(self, z: np.ndarray, fill: np.ndarray) -> np.ndarray:
        """Return a state from a measurement alone: z where measured, `fill` elsewhere."""
        if self.identity:
            return z.copy()
        x = fill.copy()
        x += np.linalg.lstsq(self.H, z - self.H @ fill, rcond=None)[0]
        return x


GAIN_REVERT = 60.0  # [s] the input gain's mean reversion (slow: a gain is a property of the arm)


@dataclass(frozen=True)
class TorqueErrorModel:
    """
    The torque error d the estimator may add to its state: the arm gets u + d, not u.

    The arm is fully actuated, so every model error (a mass, a length, friction, a payload)
    is a joint-torque error. d follows a random walk pulled back to 0 with time constant
    `tau_revert` (a prior that keeps it from drifting where nothing observes it). Its std per
    sample depends on where the arm is: `std` while it swings (the errors of a mass or a
    length follow the accelerations and the pose, fast), `hold_std` once both angles are
    within `near` of the target (upright the gravity torque vanishes whatever the masses:
    the error is nearly constant there, and a quiet d keeps the estimate smooth), blended
    linearly up to 2 `near`.
    """

    std: tuple[float, float]       # [N m] per sample while swinging (ekf_torque_std)
    hold_std: tuple[float, float]  # [N m] per sample near the target (ekf_torque_hold_std)
    target: tuple                  # the state near which hold_std applies
    near: float                    # [rad] (ekf_torque_near)
    prior_std: float               # [N m] at the first measurement (ekf_torque_prior_std)
    tau_revert: float              # [s] mean reversion, inf: none (ekf_torque_revert)
    limit: float                   # [N m] |d| clipped to this (ekf_torque_limit)
    # the input gain g: the arm gets (1 + g) u + d (a heavier arm, a weaker motor, a lower
    # torque limit all answer the command less, whatever its sign); None: no gain states
    gain_std: float | None         # per sample (ekf_gain_std; 0 in the file: None)
    gain_prior_std: float          # at the first measurement (ekf_gain_prior_std)
    gain_limit: float              # |g| clipped to this (ekf_gain_limit)
    gain_revert: float = GAIN_REVERT  # [s]

    @classmethod
    def from_settings(cls, s: Settings) -> TorqueErrorModel:
        """Return the torque-error model a parameter file describes (its `estimation` group)."""
        e = s.estimation
        return cls(std=tuple(e.ekf_torque_std), hold_std=tuple(e.ekf_torque_hold_std),
                   target=tuple(s.problem.target), near=e.ekf_torque_near,
                   prior_std=e.ekf_torque_prior_std, tau_revert=e.ekf_torque_revert,
                   limit=e.ekf_torque_limit,
                   gain_std=e.ekf_gain_std if e.ekf_gain_std > 0 else None,
                   gain_prior_std=e.ekf_gain_prior_std, gain_limit=e.ekf_gain_limit)

    @property
    def size(self) -> int:
        """Return the number of states it adds: d, and g with the gain."""
        return NU * (2 if self.gain_std is not None else 1)

    def noise(self, h: float, dt: float, x=None) -> np.ndarray:
        """Return the covariance of d's change over h [s] from x (dt: the nominal sample)."""
        w = 1.0
        if x is not None and self.near > 0:
            err = float(np.max(model.angle_errors(np.asarray(x, float)[:NX], self.target)))
            w = min(max(err / self.near - 1.0, 0.0), 1.0)
        hold, swing = np.asarray(self.hold_std, float), np.asarray(self.std, float)
        sd = hold + w * (swing - hold)
        return np.diag(sd ** 2 * (h / dt))


class StateEstimator:
    """
    `ekf`: extended Kalman filter with the applied torques; `none`: the raw measurement.

    EKF model: x_{k+1} = F(x_k, u_k) + w_k (F = one RK4 step over the sample time), w_k with
    std `process_std`; z_k = H x_k + v_k (`MeasurementModel`; default: the full state, with
    std `measurement_std`: from a parameter file ekf_measurement_std, unset noise_std).

    `torque_error` (a TorqueErrorModel, None = off) adds two states, the torque error d of
    each joint: the filter state is z = [x, d] (6 values), the model x_{k+1} = F(x_k, u_k +
    d_k); `x`, `P` and `tau_error` are the parts of z and its covariance `Pz`.

    The estimator owns prediction and correction: `predicted(segments)` (cached, nothing
    changes), `advance(segments)`, `correct(z)`, `innovation_nis(z, segments)`.
    """

    def __init__(self, arm: ArmParams, dt: float, mode: str = 'ekf', measurement_std=0.25,
                 process_std=(5e-4, 5e-4, 5e-3, 5e-3), rk4_steps: int = 10,
                 measurement: MeasurementModel | None = None,
                 torque_error: TorqueErrorModel | None = None) -> None:
        if mode not in ESTIMATORS:
            raise ConfigError(f'estimator = {mode!r}: unknown; allowed: {", ".join(ESTIMATORS)}')
        self.mode = mode
        self.dt = float(dt)
        self.torque_error = torque_error if mode == 'ekf' else None
        self.n = NX + (self.torque_error.size if self.torque_error is not None else 0)
        self.gain = self.n > NX + NU          # z = [x, d, g]
        if measurement is None:
            measurement = MeasurementModel.joint_states(measurement_std)
            if self.n > NX:   # z = [x, d, (g)]: the measurement sees x only
                measurement = MeasurementModel(
                    np.hstack([measurement.H, np.zeros((NX, self.n - NX))]), measurement_std)
        self.measurement = measurement
        q = np.broadcast_to(np.asarray(process_std, float), (NX,))
        if np.any(q < 0):
            raise ConfigError('estimator noise std must be >= 0')
        self.R = self.measurement.R
        self._eye = np.eye(self.n)
        self.Qw = np.diag(q ** 2)                   # state part of the process noise
        self._predict, self._rate = _model_functions(arm, rk4_steps, self.n - NX)
        self.default_prior: tuple = (None, None)
        self._cache: tuple | None = None   # (key, x, P) of the last prediction
        self.reset()

    @classmethod
    def from_settings(cls, s: Settings) -> StateEstimator:
        """Build the estimator a parameter file describes (sample time 1 / rate_hz)."""
        e = s.estimation
        torque = TorqueErrorModel.from_settings(s) if e.ekf_torque_error else None
        est = cls(arm_params(s.arm), 1.0 / s.timing.rate_hz, e.estimator, s.measurement_std,
                  e.ekf_process_std, torque_error=torque)
        est.default_prior = (s.x0, e.ekf_prior_std)
        est.reset(*est.default_prior)
        return est

    def reset(self, prior=None, prior_std=None) -> None:
        """
        Forget everything; the next measurement initialises the estimate.

        With a `prior` (e.g. the known resting start state) and its std, the first measurement
        is fused with it when it is consistent with it (chi-square test at PRIOR_QUANTILE), and
        taken on its own otherwise (the arm was not where the prior said, e.g. after a restart).
        The torque error starts at 0 with its prior std.
        """
        self.z: np.ndarray | None = None
        self.Pz = self._first_cov(self._measured_cov())
        self.prior = None if prior is None else np.asarray(prior, float).reshape(NX).copy()
        self.prior_P = None if prior is None else prior_covariance(prior_std)
        self.last_innovation = np.zeros(self.measurement.size)
        self.last_nis: float | None = None   # of the last correction (all components)
        self.prior_used = False

    def _measured_cov(self) -> np.ndarray:
        """Covariance of x from a measurement alone (R when it measures the whole state)."""
        return self.R.copy() if self.R.shape == (NX, NX) else np.eye(NX)

    def _first_cov(self, Pxx: np.ndarray) -> np.ndarray:
        """Covariance of the filter state from that of x (the torque error's prior added)."""
        if self.n == NX:
            return Pxx.copy()
        te = self.torque_error
        P = np.zeros((self.n, self.n))
        P[:NX, :NX] = Pxx
        P[D, D] = np.eye(NU) * te.prior_std ** 2
        if self.gain:
            P[G, G] = np.eye(NU) * te.gain_prior_std ** 2
        return P

    def _first_state(self, x: np.ndarray) -> np.ndarray:
        return x.copy() if self.n == NX else np.concatenate([x, np.zeros(self.n - NX)])

    # ---- parts of the filter state ----
    @property
    def initialised(self) -> bool:
        return self.z is not None

    @property
    def x(self) -> np.ndarray | None:
        """Return the estimated arm state (4,), None before a measurement."""
        return None if self.z is None else self.z[:NX]

    @property
    def P(self) -> np.ndarray:
        """Return the covariance of the arm state (4, 4)."""
        return self.Pz[:NX, :NX]

    @property
    def tau_error(self) -> np.ndarray:
        """Return the estimated torque error d (2,) [N m] (zeros without those states)."""
        return self.z[D].copy() if self.z is not None and self.n > NX else np.zeros(NU)

    @property
    def tau_gain(self) -> np.ndarray:
        """Return the estimated input gain error g (2,) (the arm gets (1 + g) u + d)."""
        return self.z[G].copy() if self.z is not None and self.gain else np.zeros(NU)

    @property
    def estimate(self) -> Estimate | None:
        """Return the current estimate with its covariance (None before a measurement)."""
        return None if self.z is None else self.estimate_of(self.z)

    def estimate_of(self, z: np.ndarray, Pz: np.ndarray | None = None,
                    u_next: np.ndarray | None = None) -> Estimate:
        """
        Return filter state z (covariance Pz, default the current one) as an Estimate.

        With `u_next` (the torque that will act), also the covariance one sample on.
        """
        Pz = self.Pz if Pz is None else Pz
        d = z[D].copy() if self.n > NX else np.zeros(NU)
        g = z[G].copy() if self.gain else np.zeros(NU)
        if self.mode == 'none':
            return Estimate(z[:NX].copy(), None, d)
        P_next = None
        if u_next is not None:
            _, A = self.propagate(z, u_next, self.dt)
            P_next = (A @ Pz @ A.T + self.step_noise(z, u_next, self.dt))[:NX, :NX]
        return Estimate(z[:NX].copy(), Pz[:NX, :NX].copy(), d, P_next, g)

    def state_part(self, z: np.ndarray) -> np.ndarray:
        """Return the arm state (4,) of a filter state."""
        return np.asarray(z, float)[:NX]

    # ---- the model ----
    def propagate(self, z, u, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Model prediction (filter state, Jacobian) of z over dt [s] under torque u."""
        zn, A = self._predict(np.asarray(z, float).reshape(self.n),
                              np.asarray(u, float).reshape(NU), float(dt))
        zn = zn.full().ravel()
        if self.n > NX:   # the torque error's (and gain's) mean reversion and limit
            te = self.torque_error
            A = A.full()
            for sl, T, lim in ((D, te.tau_revert, te.limit), (G, te.gain_revert, te.gain_limit)):
                if sl.stop > self.n:
                    break
                a = _revert(dt, T)
                zn[sl] = np.clip(a * zn[sl], -lim, lim)
                A[sl, sl] *= a
            return zn, A
        return zn, A.full()

    def rate(self, z, u) -> np.ndarray:
        """Return dz/dt of the model at filter state z under torque u (d constant)."""
        return np.asarray(self._rate(np.asarray(z, float).reshape(self.n),
                                     np.asarray(u, float).reshape(NU)), float).ravel()

    def process_noise(self, h: float, z=None) -> np.ndarray:
        """Process noise covariance over h [s] from filter state z."""
        Q = self.Qw * (h / self.dt)
        if self.n == NX:
            return Q
        Qz = np.zeros((self.n, self.n))
        Qz[:NX, :NX] = Q
        te = self.torque_error
        Qz[D, D] = te.noise(h, self.dt, z)
        if self.gain:
            Qz[G, G] = np.eye(NU) * te.gain_std ** 2 * (h / self.dt)
        return Qz

    def step_noise(self, z, u, h: float) -> np.ndarray:
        """Process noise covariance of a step of h [s] from z under u."""
        return self.process_noise(h, z)

    # ---- prediction ----
    def predicted(self, segments: Segments) -> tuple[np.ndarray, np.ndarray]:
        """
        Return the filter state and covariance predicted over `segments`; nothing changes.

        Cached by what decides it (the estimate and the segments): a measurement's check and
        the update that follows it need the same prediction.
        """
        key = (tuple((h, tuple(np.asarray(u, float).ravel())) for h, u in segments),
               self.z.tobytes(), self.Pz.tobytes())
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        z, P = self.z, self.Pz
        for h, u in segments:
            Q = self.step_noise(z, u, h)
            z, A = self.propagate(z, u, h)
            P = A @ P @ A.T + Q
        self._cache = (key, z, P)
        return z, P

    def predicted_state(self, segments: Segments) -> np.ndarray:
        """Return the filter state predicted over `segments` (no covariance)."""
        z = self.z
        for h, u in segments:
            z, _ = self.propagate(z, u, h)
        return z

    def advance(self, segments: Segments,
                prediction: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Propagate the estimate over `segments` (or take their given `prediction`)."""
        if self.z is None:
            return
        if self.mode == 'ekf':
            self.z, self.Pz = self.predicted(segments) if prediction is None else prediction
        else:
            for h, u in segments:
                self.predict(u, h)

    def predict(self, u, dt: float | None = None) -> np.ndarray | None:
        """Propagate the estimate over dt [s] under the applied torque u (no measurement)."""
        if self.z is None:
            return None
        h = self.dt if dt is None else float(dt)
        if self.mode == 'none' or h <= 0:
            return self.z
        Q = self.step_noise(self.z, u, h)
        self.z, A = self.propagate(self.z, u, h)
        self.Pz = A @ self.Pz @ A.T + Q
        return self.z

    # ---- correction ----
    def correct(self, z) -> np.ndarray:
        """Fuse the measurement z (H x + noise); return the filter state."""
        meas = self.measurement
        z = np.asarray(z, float).reshape(meas.size)
        if self.mode == 'ekf' and self.z is None and self.prior is not None:
            d = meas.residual(z, self._first_state(self.prior))
            S = meas.innovation_cov(self._first_cov(self.prior_P))
            if float(d @ np.linalg.solve(S, d)) < meas.threshold:
                self.z, self.Pz = self._first_state(self.prior), self._first_cov(self.prior_P)
                self.prior_used = True
        if self.mode == 'none' or self.z is None:
            fill = self.prior if self.prior is not None else np.zeros(NX)
            x = (meas.state_of(z, self._first_state(fill))[:NX] if not meas.identity
                 else z.copy())
            self.z = self._first_state(x)
            self.Pz = self._first_cov(self._measured_cov())
            self.last_innovation = np.zeros(meas.size)
            return self.z
        innov = meas.residual(z, self.z)
        K, S = meas.gain(self.Pz)          # P H' S^-1 (P, S symmetric)
        IK = self._eye.copy()
        if meas.leading:                   # I - K H with H = [I 0]
            IK[:, :meas.size] -= K
        else:
            IK -= K @ meas.H
        self.z = self.z + K @ innov
        self.Pz = IK @ self.Pz @ IK.T + K @ self.R @ K.T  # Joseph form
        self.last_innovation = innov
        self.last_nis = float(innov @ np.linalg.solve(S, innov))
        return self.z

    def update(self, z, u_prev=None, dt: float | None = None) -> np.ndarray:
        """One sample: predict with the torque applied since the last one, then correct."""
        if self.z is not None and u_prev is not None and self.mode == 'ekf':
            self.predict(u_prev, dt)
        return self.correct(z)

    def innovation_nis(self, z, prediction: tuple[np.ndarray, np.ndarray],
                       components=None) -> float:
        """
        Normalised innovation squared of z against a prediction (z, Pz), over `components`.

        Chi-square with that many degrees of freedom while the filter is consistent, far
        larger after a jump of the arm (a reset or restart of the plant).
        """
        x, P = prediction
        meas = self.measurement
        z = np.asarray(z, float).reshape(-1)
        if meas.leading and components is not None and len(components) == 2:
            i, j = components        # two measured states (the angles): in closed form
            ri, rj = float(z[i] - x[i]), float(z[j] - x[j])
            R = meas.R
            a, b = P[i, i] + R[i, i], P[i, j] + R[i, j]
            c, d = P[j, i] + R[j, i], P[j, j] + R[j, j]
            return float((d * ri * ri - (b + c) * ri * rj + a * rj * rj) / (a * d - b * c))
        r = meas.residual(z, x)
        S = meas.innovation_cov(P)
        if components is not None:
            idx = np.asarray(components, int)
            r, S = r[idx], S[idx][:, idx]
        return float(r @ np.linalg.solve(S, r))

    @property
    def std(self) -> np.ndarray:
        """Return the standard deviation of the estimated arm state (the filter's belief)."""
        return np.sqrt(np.diag(self.P))


def _revert(h: float, T: float) -> float:
    """Return the factor of a mean reversion with time constant T over h (T 0: none)."""
    return math.exp(-h / T) if math.isfinite(T) and T > 0 else 1.0


def _model_functions(arm: ArmParams, rk4_steps: int, extra: int):
    """
    (predict: (z, u, h) -> (z_next, dz_next/dz), rate: (z, u) -> dz/dt) of the filter.

    z = [x] (extra = 0), [x, d] (2) or [x, d, g] (4): the arm gets (1 + g) u + d.
    """
    if not extra:
        return model.rk4_function(arm, rk4_steps, jacobian=True), model.dynamics_function(arm)
    z = ca.SX.sym('z', NX + extra)
    u = ca.SX.sym('u', NU)
    h = ca.SX.sym('h')
    x, d = z[:NX], z[D]
    v = (1 + z[G]) * u + d if extra > NU else u + d    # the torque the arm gets
    xn = model.rk4_function(arm, rk4_steps)(x, v, h)
    zn = ca.vertcat(xn, z[NX:])
    predict = ca.Function('ekf_predict', [z, u, h], [zn, ca.jacobian(zn, z)])
    rate = ca.Function('ekf_rate', [z, u],
                       [ca.vertcat(model.dynamics_function(arm)(x, v), ca.DM.zeros(extra))])
    return predict, rate
