# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The arm fitted to recorded runs: `estimation/identification.py` and `arm2dof identify`."""

from __future__ import annotations

import math

from arm2dof_mpc.config import load_parameter_file, Settings
from arm2dof_mpc.control.estimation.identification import (FITTED, identify, MIN_INTERVALS,
                                                           Segment, segments_of)
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.results import write_trajectory
from arm2dof_mpc.runs.run_folder import write_run_parameters
from arm2dof_mpc.sim.plant import make_plant, plant_arm
import numpy as np
import pytest

NAMES = ('theta1', 'theta2', 'omega1', 'omega2')


def recorded(settings: Settings, seconds: float = 5.0, seed: int = 3) -> dict:
    """Trajectory columns of the plant swung by a fixed torque pattern (no controller)."""
    plant = make_plant(settings, seed)
    rows = []
    for k in range(int(round(seconds * settings.timing.rate_hz)) + 1):
        t = k / settings.timing.rate_hz
        z = plant.measure()
        u = np.array([6.0 * math.sin(2.1 * t), 3.0 * math.sin(3.3 * t + 1.0)])
        rows.append((t, plant.x.copy(), z, u))
        plant.set_torque(u)
        plant.advance(1.0 / settings.timing.rate_hz)
    cols = {'t': np.array([r[0] for r in rows])}
    for j, n in enumerate(NAMES):
        cols[n] = np.array([r[1][j] for r in rows])
        cols['meas_' + n] = np.array([r[2][j] for r in rows])
    for j in range(2):
        cols[f'tau{j + 1}'] = np.array([r[3][j] for r in rows[:-1]] + [math.nan])
    return cols


def test_segments_split_at_missing_samples():
    """A row without a measurement or a torque ends a segment; the last row closes one."""
    cols = recorded(Settings(), seconds=2.0)
    assert [len(s.t) for s in segments_of(cols)] == [21]   # the last torque is NaN
    cols['meas_theta1'][8] = math.nan                      # a lost measurement
    cols['tau2'][15] = math.nan                            # a lost command
    seg = segments_of(cols)
    assert [(s.t[0], len(s.t)) for s in seg] == [(0.0, 8), (0.9, 7), (1.6, 5)]
    for s in seg:
        assert s.u.shape == (len(s.t) - 1, 2) and np.all(np.isfinite(s.u))
        np.testing.assert_array_equal(s.x0, s.y)           # no estimate: the measurements
    # an encoder that wraps at +-pi: the same segments, continuous angles
    # (measured from upright, so that the noisy start about 0 crosses the wrap)
    raw = (cols['meas_theta1'] + 2 * math.pi) % (2 * math.pi) - math.pi
    assert np.max(np.abs(np.diff(raw[np.isfinite(raw)]))) > math.pi   # it does wrap
    for a, b in zip(segments_of(dict(cols, meas_theta1=raw)), seg):
        np.testing.assert_allclose(np.diff(a.y[:, 0]), np.diff(b.y[:, 0]), atol=1e-9)
        np.testing.assert_allclose(np.cos(a.y[:, 0] - b.y[:, 0]), -1.0)
    del cols['tau1']
    with pytest.raises(ConfigError, match='no tau1 column'):
        segments_of(cols)


def test_too_few_samples_are_refused():
    """Fewer than MIN_INTERVALS intervals: a message, not a fit of noise."""
    seg = segments_of(recorded(Settings(), seconds=1.0))
    with pytest.raises(ConfigError, match=f'at least {MIN_INTERVALS} sample intervals'):
        identify(seg, Settings())


@pytest.mark.parametrize('plant', [{'plant.m2': 1.2}, {'plant.payload': 0.2},
                                   {'plant.l2': 0.8, 'plant.lc2': 0.4}])
def test_the_fit_finds_the_true_arm(plant):
    """Heavier link 2, a tip load, a shorter link 2: the fitted arm's dynamics are the plant's."""
    s = Settings().replace(**plant)
    result = identify(segments_of(recorded(s)), s)
    true = plant_arm(s)
    if 'plant.l2' not in plant:   # same lengths: the very values
        for name in FITTED:
            assert result.values[name] == pytest.approx(getattr(true, name), abs=max(
                4 * result.std[name], 0.02)), name
    for name in FITTED:
        assert 0 < result.std[name] < 0.05, name
    # the same accelerations as the true arm (the fitted and true arm at random states)
    rng = np.random.default_rng(0)
    from arm2dof_mpc.control.model import forward_dynamics
    for _ in range(20):
        x, u = rng.uniform(-3, 3, 4), rng.uniform(-8, 8, 2)
        np.testing.assert_allclose(forward_dynamics(x, u, result.arm)[2:],
                                   forward_dynamics(x, u, true)[2:], rtol=0.1, atol=0.3)
    assert result.contradicts_file
    assert result.misfit_file - result.misfit > 50


def test_the_exact_arm_keeps_the_file():
    """Data of the file's own arm do not contradict it; the fit stays within its std."""
    s = Settings()
    result = identify(segments_of(recorded(s)), s)
    assert not result.contradicts_file
    for name in FITTED:
        assert result.values[name] == pytest.approx(result.file_values[name],
                                                    abs=4 * result.std[name]), name


def test_a_known_friction_is_part_of_the_fitted_model():
    """The file's friction is the arm's: the fit finds the same link 2, not a heavier one."""
    s = Settings().replace(viscous_friction=[0.1, 0.1])
    result = identify(segments_of(recorded(s)), s)
    assert result.arm.viscous == (0.1, 0.1)
    assert result.values['m2'] == pytest.approx(1.0, abs=max(4 * result.std['m2'], 0.03))
    assert not result.contradicts_file


def test_several_runs_fit_one_arm():
    """Two recordings: one arm fitted to both, more certain than from either alone."""
    s = Settings().replace(**{'plant.m2': 1.2})
    first = segments_of(recorded(s, seconds=3.0, seed=3))
    second = segments_of(recorded(s, seconds=3.0, seed=4))
    one = identify(first, s)
    both = identify(first + second, s)
    assert both.segments == 2 and both.intervals == 2 * one.intervals
    for name in FITTED:
        assert both.std[name] < one.std[name], name
    assert both.values['m2'] == pytest.approx(1.2, abs=3 * both.std['m2'])


def test_a_known_payload_is_left_as_it_is():
    """The file's payload is kept: the fitted values are link 2 without it."""
    s = Settings().replace(payload=0.2)
    result = identify(segments_of(recorded(s)), s)
    assert result.arm.m2 == pytest.approx(1.2, abs=0.05)
    assert result.values['m2'] == pytest.approx(1.0, abs=0.05)
    assert result.file_values['m2'] == 1.0
    # a payload heavier than the fitted link 2 can carry: the message says what to do
    with pytest.raises(ConfigError, match='cannot carry the known payload'):
        from arm2dof_mpc.control.estimation.identification import _file_values
        _file_values(result.arm, 1.5)


def test_identify_writes_a_parameter_file_with_the_plant_kept(cli, tmp_path):
    """`arm2dof identify RUN --out FILE`: the fitted values, the simulated arm unchanged."""
    s = Settings().replace(**{'plant.m2': 1.2, 'plant.tau_max': 9.0})
    run = tmp_path / 'run'
    run.mkdir()
    write_trajectory(run / 'trajectory.csv', recorded(s))
    write_run_parameters(run, s)
    out = tmp_path / 'fitted.yaml'
    done = cli('identify', run, '--out', out)
    assert done.returncode == 0, done.stderr
    assert 'the runs contradict the file' in done.stdout and f'wrote {out}' in done.stdout
    fitted = Settings.from_dict(load_parameter_file(out))
    assert fitted.arm.m2 == pytest.approx(1.2, abs=0.05)
    assert fitted.arm.I2 == pytest.approx(0.4, abs=0.05)
    for name in ('m1', 'm2', 'l1', 'l2', 'lc1', 'lc2', 'g', 'I1', 'I2'):
        assert getattr(plant_arm(fitted), name) == pytest.approx(getattr(plant_arm(s), name))
    assert fitted.plant.plant_tau_max == 9.0
    assert fitted.mismatched   # the plant-only values now set outright
    # an existing file is not overwritten without --force
    again = cli('identify', run, '--out', out)
    assert again.returncode == 2 and 'exists' in again.stderr
    assert cli('identify', run, '--out', out, '--force').returncode == 0


def write_measured_bag(path, cols: dict, drop: int | None = None) -> None:
    """Write a bag with /joint_states only (as a real arm records it): measurements, efforts."""
    from arm2dof_mpc.runs.bag import BagSink, jazzy_typestore
    from arm2dof_mpc.topics import JOINT_STATES

    ts = jazzy_typestore()
    types = ts.types
    sink = BagSink(path)
    sink.add_topic(JOINT_STATES, 'sensor_msgs/msg/JointState')
    t0 = 1_700_000_000_000_000_000
    for k, t in enumerate(cols['t']):
        if k == drop:
            continue
        ns = t0 + int(round(t * 1e9))
        effort = [0.0, 0.0] if k == 0 else [cols['tau1'][k - 1], cols['tau2'][k - 1]]
        msg = types['sensor_msgs/msg/JointState'](
            header=types['std_msgs/msg/Header'](stamp=types['builtin_interfaces/msg/Time'](
                sec=ns // 10 ** 9, nanosec=ns % 10 ** 9), frame_id=''),
            name=['joint1', 'joint2'],
            position=np.array([cols['meas_theta1'][k], cols['meas_theta2'][k]]),
            velocity=np.array([cols['meas_omega1'][k], cols['meas_omega2'][k]]),
            effort=np.array(effort, float))
        sink.write(JOINT_STATES, ns, bytes(ts.serialize_cdr(msg, 'sensor_msgs/msg/JointState')))
    sink.close()


def test_a_real_arms_bag_is_read_from_its_joint_states(cli, tmp_path):
    """A bag of /joint_states alone: the efforts are the torques; a lost sample ends a segment."""
    from arm2dof_mpc.runs.bag import measured_run

    s = Settings().replace(**{'plant.m2': 1.2})
    cols = recorded(s)
    write_measured_bag(tmp_path / 'bag', cols, drop=20)
    got = measured_run(tmp_path / 'bag')
    keep = np.arange(len(cols['t'])) != 20
    np.testing.assert_allclose(got['t'], cols['t'][keep], atol=1e-9)
    np.testing.assert_allclose(got['meas_theta2'], cols['meas_theta2'][keep])
    tau = cols['tau1'][keep]
    tau[19] = math.nan                        # the interval over the lost sample: unknown
    np.testing.assert_allclose(got['tau1'], tau)
    assert [len(seg.t) for seg in segments_of(got)] == [20, 30]
    out = tmp_path / 'arm.yaml'
    done = cli('identify', tmp_path / 'bag', '--out', out, '--config', 'config/default.yaml')
    assert done.returncode == 0, done.stderr
    assert Settings.from_dict(load_parameter_file(out)).arm.m2 == pytest.approx(1.2, abs=0.05)
    # without a parameter file beside it: say so
    done = cli('identify', tmp_path / 'bag', '--out', tmp_path / 'b.yaml')
    assert done.returncode == 2 and 'give the arm' in done.stderr


def test_identify_names_a_source_it_cannot_use(cli, tmp_path):
    """No such run, or a run without measurements: one error line."""
    done = cli('identify', tmp_path / 'missing', '--out', tmp_path / 'x.yaml',
               '--config', 'config/default.yaml')
    assert done.returncode == 2 and 'no such run folder' in done.stderr
    assert 'Traceback' not in done.stderr
    seg = Segment(np.zeros(1), np.zeros((1, 4)), np.zeros((0, 2)), np.zeros((1, 4)))
    with pytest.raises(ConfigError, match='the runs have 0'):
        identify([seg][:0], Settings())
