# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""A sensor faster than the controller (sensor_rate_hz): all measurements fused."""

from __future__ import annotations

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control.loop.control_loop import ControlLoop
from arm2dof_mpc.control.loop.supervisor import MeasurementSupervisor
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.errors import ConfigError, MessageError
from arm2dof_mpc.runs.simulation import simulate
import numpy as np
import pytest

T_NS = 100_000_000  # the controller's period at 10 Hz [ns]
T0 = 1_700_000_000 * 1_000_000_000
ZERO = np.zeros(2)


def test_sensor_rate_must_be_a_multiple_of_the_rate():
    """0 is rate_hz; 20 and 40 Hz give 2 and 4 measurements a period; 15 Hz is refused."""
    assert Settings().measurements_per_sample == 1 and Settings().sensor_rate == 10.0
    assert load_settings(sensor_rate_hz=20.0).measurements_per_sample == 2
    assert load_settings(sensor_rate_hz=40.0).measurements_per_sample == 4
    for bad in (15.0, 5.0):
        with pytest.raises(ConfigError, match='integer multiple of rate_hz'):
            load_settings(sensor_rate_hz=bad)


def _estimate_error(sensor_rate_hz: float) -> tuple[np.ndarray, dict]:
    """RMS of the estimate's error per state over three 3 s swing-ups (seeds 3..5)."""
    rms = []
    s = load_settings('config/default.yaml', deterministic=True, sensor_rate_hz=sensor_rate_hz)
    mpc = MpcController(s)  # one for the three runs (test_sweep: a reused one is a new one)
    for seed in (3, 4, 5):
        c = simulate(s, seed=seed, duration=3.0, controller=mpc).columns
        err = np.array([np.asarray(c['est_' + n]) - np.asarray(c[n])
                        for n in ('theta1', 'theta2', 'omega1', 'omega2')])
        rms.append(np.sqrt(np.mean(err ** 2, axis=1)))
    return np.mean(rms, axis=0), c


def test_a_faster_sensor_sharpens_the_estimate_not_the_control_rate():
    """
    Four measurements a period: the estimate nearer the true arm, one command per 0.1 s.

    The EKF fused each one (about 0.7 of the error at 10 Hz in every state), while the
    controller still commands once per period (the rows of a run).
    """
    slow, c10 = _estimate_error(0.0)
    fast, c40 = _estimate_error(40.0)
    assert len(c40['t']) == len(c10['t']) == 31   # one row per controller sample
    assert np.allclose(np.diff(c40['t']), 0.1)
    assert np.all(fast < 0.85 * slow), (fast, slow)


def test_the_same_run_without_a_faster_sensor():
    """sensor_rate_hz equal to rate_hz changes nothing (the default, 0, is rate_hz)."""
    a = simulate(load_settings('config/default.yaml', deterministic=True), seed=1, duration=1.0)
    b = simulate(load_settings('config/default.yaml', deterministic=True, sensor_rate_hz=10.0),
                 seed=1, duration=1.0)
    for name in ('theta1', 'omega2', 'est_theta1', 'tau1'):
        assert np.array_equal(a.columns[name], b.columns[name], equal_nan=True), name


@pytest.fixture(scope='module')
def loop():
    """Build one ControlLoop (the solver build is the slow part) for the module."""
    return ControlLoop(Settings())


def test_supervisor_solves_once_a_period_and_fuses_the_rest(loop):
    """At 20 Hz every second measurement is solved on; the others only fused."""
    loop.reset()
    sup = MeasurementSupervisor.from_settings(loop, load_settings(sensor_rate_hz=20.0))
    rng = np.random.default_rng(0)
    half = T_NS // 2
    results = []
    for k in range(8):
        stamp = T0 + k * half + (1_000_000 if k % 3 == 0 else 0)   # a little jitter
        solved = sup.measurement(rng.normal(0.0, 0.25, 4), ZERO, stamp, stamp + 2_000_000)
        results.append(solved is not None)
        if solved is not None:
            sup.published(solved, stamp + 5_000_000)
    assert results == [True, False] * 4
    assert sup.fused_between == 4
    assert sup.values(T0 + 8 * half)['measurements_fused_between'] == 4
    assert sup.dropped == 0
    # a rejected measurement between the solves is no reason to coast
    solved = sup.measurement(rng.normal(0.0, 0.25, 4), ZERO, T0 + 8 * half,
                             T0 + 8 * half + 2_000_000)
    sup.published(solved, T0 + 8 * half + 5_000_000)
    arrival = T0 + 9 * half + 2_000_000
    with pytest.raises(MessageError):
        sup.measurement(np.array([1e9, 0, 0, 0]), ZERO, T0 + 9 * half, arrival)
    assert sup.tick(arrival + 5_000_000, 0.5) is None and sup.coast_solves == 0
    # the one after it is lost: counted as dropped (the sensor's period), the next solved on
    solved = sup.measurement(rng.normal(0.0, 0.25, 4), ZERO, T0 + 11 * half,
                             T0 + 11 * half + 2_000_000)
    assert solved is not None and sup.dropped == 1


def test_a_sensor_faster_than_the_parameters_say(loop):
    """Measurements at 40 Hz to a 10 Hz supervisor: solved once a period, the rest fused, said."""
    loop.reset()
    sup = MeasurementSupervisor.from_settings(loop, Settings())
    rng = np.random.default_rng(1)
    quarter = T_NS // 4
    solved = []
    for k in range(24):
        stamp = T0 + k * quarter
        out = sup.measurement(rng.normal(0.0, 0.25, 4), ZERO, stamp, stamp + 2_000_000)
        solved.append(out is not None)
        if out is not None:
            sup.published(out, stamp + 5_000_000)
    # once its stamps have shown the sensor's period (8 spacings), one solve per 0.1 s
    first = solved.index(True, 9)
    assert solved[first:] == ([True, False, False, False] * 6)[:24 - first]
    assert sup.dropped == 0 and sum(solved) <= 9
    events = [e for e in sup.take_events() if e.key == 'fast-sensor']
    assert len(events) == 1 and 'sensor_rate_hz' in events[0].text
