# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The EKF's noise models: the process noise it adds, the measurement noise it assumes."""

from __future__ import annotations

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.estimation.estimator import StateEstimator
from arm2dof_mpc.control.model import ArmParams
from arm2dof_mpc.sim.plant import make_plant
import numpy as np

STD = [0.25] * 4
Q_SMALL = [5e-4, 5e-4, 5e-3, 5e-3]


def test_predict_adds_the_configured_process_noise():
    """Predict adds exactly the configured process noise to the propagated covariance."""
    est = StateEstimator(ArmParams(), 0.1, 'ekf', STD, Q_SMALL)
    est.correct(np.array([0.3, -0.2, 1.0, 0.5]))
    P0 = est.P.copy()
    x0 = est.x.copy()
    est.predict(np.array([5.0, -2.0]))
    _, A = est.propagate(x0, np.array([5.0, -2.0]), 0.1)
    np.testing.assert_allclose(est.P, A @ P0 @ A.T + np.diag(np.square(Q_SMALL)), rtol=1e-12)


def _first_gain(s: Settings) -> float:
    """Return how far the estimate moves towards a measurement 1 rad off the prior's angle."""
    est = StateEstimator.from_settings(s)
    est.correct(s.x0)
    z = s.x0 + np.array([1.0, 0.0, 0.0, 0.0])
    return float(est.correct(z)[0] - s.x0[0])


def test_the_filter_assumes_ekf_measurement_std_or_else_noise_std():
    """R is ekf_measurement_std^2 when set, noise_std^2 when not; the plant keeps noise_std."""
    plain = Settings()
    assert plain.get('ekf_measurement_std') is None
    np.testing.assert_allclose(np.diag(StateEstimator.from_settings(plain).R), 0.25 ** 2)
    sensor = Settings(noise_std=[0.1] * 4)          # unset: the filter assumes the sensor's
    np.testing.assert_allclose(np.diag(StateEstimator.from_settings(sensor).R), 0.1 ** 2)
    told = Settings.from_dict({'noise_std': [0.1] * 4,
                               'ekf_measurement_std': [0.5, 0.4, 1.0, 2.0]})
    np.testing.assert_allclose(np.diag(StateEstimator.from_settings(told).R),
                               np.square([0.5, 0.4, 1.0, 2.0]))
    np.testing.assert_allclose(make_plant(told, 0).noise_std, 0.1)   # the sensor as it is
    # a filter that assumes more noise trusts a measurement less
    assert 0 < _first_gain(told) < 0.5 * _first_gain(sensor)
    # an empty list is unset too
    assert Settings.from_dict({'ekf_measurement_std': []}) == plain


def test_innovation_nis_of_the_angles_equals_the_matrix_form():
    """The closed-form chi-square of two components equals (r' S^-1 r) over them."""
    est = StateEstimator.from_settings(Settings())   # z = [x, d, g]: H = [I 0]
    est.correct(np.array([0.1, -0.2, 0.3, 0.4]))
    rng = np.random.default_rng(3)
    for _ in range(20):
        A = rng.normal(size=(est.n, est.n))
        P = A @ A.T * 1e-2 + np.eye(est.n) * 1e-3
        x = rng.normal(size=est.n)
        z = rng.normal(size=4)
        for comp in ((0, 1), (2, 3), (1, 3)):
            idx = np.array(comp)
            r = (z - x[:4])[idx]
            S = (P[:4, :4] + est.R)[np.ix_(idx, idx)]
            ref = float(r @ np.linalg.solve(S, r))
            assert abs(est.innovation_nis(z, (x, P), comp) - ref) <= 1e-10 * max(1.0, ref)
        full = z - x[:4]
        ref = float(full @ np.linalg.solve(P[:4, :4] + est.R, full))
        assert abs(est.innovation_nis(z, (x, P)) - ref) <= 1e-10 * max(1.0, ref)
