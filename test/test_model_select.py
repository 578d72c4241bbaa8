# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The plain filter of the file's arm beside the torque-error filter: which one the plan gets."""

from __future__ import annotations

import math

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.estimation.estimator import StateEstimator
from arm2dof_mpc.control.estimation.model_select import SelectingEstimator
from arm2dof_mpc.control.loop.control_loop import ControlLoop
from arm2dof_mpc.sim.plant import make_plant
import numpy as np
import pytest

DT = 0.1


def _swing(t: float) -> np.ndarray:
    """Return a torque that swings the arm through a wide range (open loop)."""
    return np.array([8.0 * math.sin(2.0 * t), 3.0 * math.cos(3.0 * t)])


def _run(s: Settings, seconds: float = 4.0, seed: int = 3):
    """Feed the pair an open-loop swing of the plant s describes; the choices and the pair."""
    pair = SelectingEstimator.from_settings(s)
    plant = make_plant(s, seed)
    chosen, u_prev = [], None
    for k in range(int(round(seconds / DT))):
        pair.update(plant.measure(), u_prev, DT)
        chosen.append(pair.plain_chosen)
        u_prev = _swing(k * DT)
        plant.set_torque(u_prev)
        plant.advance(DT)
    return np.array(chosen), pair


def test_off_is_the_single_torque_error_filter():
    """ekf_model_select 0 (or no torque-error states): the one filter, as before."""
    assert type(SelectingEstimator.from_settings(Settings(ekf_model_select=0.0))) is StateEstimator
    s = Settings(ekf_model_select=3.0, ekf_torque_error=False)
    assert type(SelectingEstimator.from_settings(s)) is StateEstimator
    assert isinstance(SelectingEstimator.from_settings(Settings(ekf_model_select=3.0)),
                      SelectingEstimator)


def test_the_files_arm_keeps_the_plain_filter():
    """On the arm the file describes the plain filter is borne out: the plan gets its state."""
    chosen, pair = _run(Settings(ekf_model_select=3.0))
    assert chosen.mean() >= 0.9, chosen
    assert pair.plain_chosen
    est = pair.estimate
    np.testing.assert_allclose(est.x, pair.plain.x)
    np.testing.assert_allclose(est.tau_error, 0.0)
    np.testing.assert_allclose(est.tau_gain, 0.0)
    # the covariance (the back-offs): that of an arm that may differ, sd times the share
    np.testing.assert_allclose(est.P, pair.robust.P * pair.backoff_share ** 2)
    np.testing.assert_allclose(pair.P, est.P)
    assert pair.backoff_share == pytest.approx(0.6)
    np.testing.assert_allclose(pair.state_part(pair.z), pair.plain.x)


@pytest.mark.parametrize('change', [{'plant.m2': 0.6},
                                    {'plant.torque_disturbance': [1.5, 0.5]}])
def test_an_arm_unlike_the_file_hands_over_to_the_torque_error_filter(change):
    """A lighter link 2 or a steady torque: the torque-error filter takes over, and keeps it."""
    chosen, pair = _run(Settings(ekf_model_select=3.0).replace(**change))
    assert not chosen[-20:].any(), chosen
    est = pair.estimate
    np.testing.assert_allclose(est.x, pair.robust.x)
    np.testing.assert_allclose(est.tau_error, pair.robust.tau_error)
    assert np.abs(est.tau_error).max() > 0.2


def test_the_pair_predicts_as_its_two_filters():
    """The stacked state: predictions, Jacobian and noise are the two filters' side by side."""
    chosen, pair = _run(Settings(ekf_model_select=3.0), seconds=1.0)
    segs = [(0.04, np.array([2.0, -1.0])), (0.06, np.array([1.0, 0.5]))]
    z, P = pair.predicted(segs)
    za, Pa = pair.robust.predicted(segs)
    zp, Pp = pair.plain.predicted(segs)
    na = pair.robust.n
    np.testing.assert_allclose(z, np.r_[za, zp])
    np.testing.assert_allclose(P[:na, :na], Pa)
    np.testing.assert_allclose(P[na:, na:], Pp)
    np.testing.assert_allclose(P[:na, na:], 0.0)
    zn, A = pair.propagate(pair.z, [1.0, 0.0], 0.05)
    assert A.shape == (pair.n, pair.n) and np.allclose(A[:na, na:], 0.0)
    np.testing.assert_allclose(zn[:na], pair.robust.propagate(pair.robust.z, [1.0, 0.0], 0.05)[0])


def test_the_control_loop_runs_with_the_pair():
    """The control loop builds the pair from the settings; a swing-up's samples use it."""
    s = Settings(ekf_model_select=3.0, deterministic=True)
    loop = ControlLoop(s)
    assert isinstance(loop.estimator, SelectingEstimator)
    plant = make_plant(s, 0)
    for k in range(12):
        sample = loop.sample(plant.measure(), k * DT, plant.u)
        plant.set_torque(sample.step.u)
        loop.published(sample, k * DT)
        loop.prepare((k + 1) * DT)
        plant.advance(DT)
        assert np.all(np.isfinite(sample.step.u))
    assert loop.estimator.plain_chosen
    np.testing.assert_allclose(sample.x_hat, loop.estimator.plain.x)
    assert sample.file_model is True
