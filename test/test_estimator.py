# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The EKF's model-error process noise: off changes nothing; on, a mismatched plant is tracked."""

from __future__ import annotations

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.estimation.estimator import StateEstimator
from arm2dof_mpc.control.model import ArmParams
from arm2dof_mpc.sim.plant import make_plant
import numpy as np

STD = [0.25] * 4
Q_SMALL = [5e-4, 5e-4, 5e-3, 5e-3]


def test_model_error_zero_is_the_plain_filter():
    """model_error 0: predict adds exactly the configured process noise."""
    est = StateEstimator(ArmParams(), 0.1, 'ekf', STD, Q_SMALL)
    est.correct(np.array([0.3, -0.2, 1.0, 0.5]))
    P0 = est.P.copy()
    x0 = est.x.copy()
    est.predict(np.array([5.0, -2.0]))
    _, A = est.propagate(x0, np.array([5.0, -2.0]), 0.1)
    np.testing.assert_allclose(est.P, A @ P0 @ A.T + np.diag(np.square(Q_SMALL)), rtol=1e-12)


def test_model_error_noise_grows_with_the_acceleration():
    """The added covariance is model_error^2 |qdd|^2 [h^2/2, h] [h^2/2, h]' per joint."""
    est = StateEstimator(ArmParams(), 0.1, 'ekf', STD, Q_SMALL, model_error=0.2)
    f = np.array([0.0, 0.0, 10.0, -5.0])
    Q = est.process_noise(f, 0.1)
    g = np.array([0.005, 0.1])
    np.testing.assert_allclose(Q[np.ix_([0, 2], [0, 2])] - est.Qw[np.ix_([0, 2], [0, 2])],
                               4.0 * np.outer(g, g), rtol=1e-12)
    np.testing.assert_allclose(Q[np.ix_([1, 3], [1, 3])] - est.Qw[np.ix_([1, 3], [1, 3])],
                               1.0 * np.outer(g, g), rtol=1e-12)
    np.testing.assert_allclose(est.process_noise(np.zeros(4), 0.1), est.Qw)


def _track(model_error: float, seed: int) -> float:
    """RMS speed error of the EKF on a plant with m2 x0.8 under a hard torque sequence."""
    plant = make_plant(Settings(noise_std=STD).replace(**{'plant.m2': 0.8}), seed)
    est = StateEstimator(ArmParams(), 0.1, 'ekf', STD, Q_SMALL, model_error=model_error)
    rng = np.random.default_rng(seed)
    errs, u_prev = [], None
    for k in range(40):
        est.update(plant.measure(), u_prev)
        errs.append(est.x[2:] - plant.x[2:])
        u = rng.uniform(-10.0, 10.0, 2)
        plant.set_torque(u)
        plant.advance(0.1)
        u_prev = u
    return float(np.sqrt(np.mean(np.square(errs[5:]))))


def test_model_error_tracks_a_mismatched_plant():
    """A 20 % lighter link 2: the plain filter lags far behind, the model-error one follows."""
    for seed in (0, 1, 2):
        plain, aware = _track(0.0, seed), _track(0.2, seed)
        assert aware < 0.6 * plain, (seed, plain, aware)
        assert aware < 0.4, (seed, aware)
