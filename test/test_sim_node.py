# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""sim_node as a real process on a private DDS domain: rate, stamps, commands, faults, exit."""

from __future__ import annotations

import math
import signal
import time

from arm2dof_mpc.ros.messages import joint_state_to_arrays
from arm2dof_mpc.ros.sim_node import SIM_DIAG_NAME
from arm2dof_mpc.topics import COMMANDS, DIAGNOSTICS, GROUND_TRUTH, JOINT_STATES, SIM_NODE
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from ros_probe import CONFIG, isolated_env, private_domain, Probe, refused_start, start_node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

STARTUP = 30.0  # [s] generous: casadi import and DDS discovery on a loaded 2-core machine

pytestmark = pytest.mark.ros


@pytest.fixture
def sim(tmp_path, request):
    """Start sim_node (default parameter file) and a probe on its private domain."""
    domain = private_domain()
    env = isolated_env(domain)
    extra = list(getattr(request, 'param', []))
    child = start_node('sim_node', ['--ros-args', '--params-file', str(CONFIG), *extra], env,
                       tmp_path)
    probe = Probe(domain)
    meas = probe.subscribe(JointState, JOINT_STATES)
    truth = probe.subscribe(JointState, GROUND_TRUTH)
    diag = probe.subscribe(DiagnosticArray, DIAGNOSTICS)
    try:
        assert probe.spin_until(lambda: len(truth) >= 2 and len(meas) >= 2, STARTUP), \
            'no joint states from sim_node:\n' + child.output()
        yield child, probe, meas, truth, diag
    finally:
        probe.close()
        child.stop(signal.SIGINT, timeout=20.0)


def _state(msg: JointState) -> tuple[np.ndarray, np.ndarray, int]:
    x, effort, stamp = joint_state_to_arrays(msg)
    assert effort is not None
    return x, effort, stamp


def _sim_counts(diag: list) -> dict[str, str]:
    for _, arr in reversed(diag):
        for st in arr.status:
            if st.name == SIM_DIAG_NAME:
                return {kv.key: kv.value for kv in st.values}
    return {}


def _publisher(probe: Probe):
    pub = probe.node.create_publisher(Float64MultiArray, COMMANDS, 10)
    assert probe.spin_until(lambda: pub.get_subscription_count() > 0, 10.0)
    return pub


def test_rate_stamps_and_names(sim):
    """Samples 1 / rate_hz apart; measurement and ground truth share stamps; joint names."""
    child, probe, meas, truth, _ = sim
    n0 = len(truth)
    assert probe.spin_until(lambda: len(truth) >= n0 + 30, STARTUP), child.output()
    stamps = np.array([_state(m)[2] for _, m in truth[n0:]], float) * 1e-9
    # a late timer tick on a loaded machine moves single spacings; the median is the period
    # (how the arrival times spread is bench_latency's figure, not a verdict here)
    assert np.median(np.diff(stamps)) == pytest.approx(0.1, rel=0.1), np.diff(stamps)
    assert np.all(np.diff(stamps) > 0)
    truth_stamps = {_state(m)[2] for _, m in truth}
    meas_stamps = [_state(m)[2] for _, m in meas[n0:-2]]
    assert meas_stamps and all(s in truth_stamps for s in meas_stamps)
    for _, msg in truth[n0:] + meas[n0:]:
        assert list(msg.name) == ['joint1', 'joint2']
        assert len(msg.position) == len(msg.velocity) == len(msg.effort) == 2
    # no command: the arm hangs at x0 = 0 exactly, zero torque; the measurement is noisy
    xt = np.array([_state(m)[0] for _, m in truth[n0:]])
    xm = np.array([_state(m)[0] for _, m in meas[n0:]])
    assert np.allclose(xt, 0.0) and np.allclose([_state(m)[1] for _, m in truth], 0.0)
    assert 0.1 < float(np.std(xm)) < 0.5


@pytest.mark.parametrize('sim', [['-p', 'sensor_rate_hz:=20.0']], indirect=True)
def test_a_faster_sensor_publishes_at_its_own_rate(sim):
    """sensor_rate_hz 20 beside rate_hz 10: samples 0.05 s apart, as many as ground truth."""
    child, probe, meas, truth, _ = sim
    n0 = len(truth)
    assert probe.spin_until(lambda: len(truth) >= n0 + 30, STARTUP), child.output()
    stamps = np.array([_state(m)[2] for _, m in truth[n0:]], float) * 1e-9
    assert np.median(np.diff(stamps)) == pytest.approx(0.05, rel=0.1), np.diff(stamps)
    assert '20 Hz' in child.output()


def _effort_is(truth: list, since: int, effort) -> bool:
    return len(truth) > since and np.allclose(_state(truth[-1][1])[1], effort)


@pytest.mark.parametrize('sim', [['-p', 'command_timeout:=1.0']], indirect=True)
def test_command_applied_then_timeout(sim):
    """A command moves the true arm and shows as effort; without commands: zero torque."""
    child, probe, meas, truth, _ = sim
    pub = _publisher(probe)
    sent_ns = []

    def moved() -> bool:  # commanding at 10 Hz until the true arm shows it
        sent_ns.append(time.time_ns())  # (the sim stamps with the same system clock)
        pub.publish(Float64MultiArray(data=[3.0, 0.0]))
        probe.spin_for(0.1)
        x, effort, _ = _state(truth[-1][1])
        return bool(np.allclose(effort, [3.0, 0.0]) and x[0] > 0.05 and x[2] > 0.1)

    assert probe.spin_until(moved, STARTUP), f'true state did not respond: {truth[-1][1]}'
    n_stop = len(truth)
    # no more commands: after command_timeout the sim applies zero torque, says so once
    assert probe.spin_until(lambda: _effort_is(truth, n_stop, [0.0, 0.0]), STARTUP), \
        child.output()
    assert child.wait_for_output('no valid command for 1 s', STARTUP), child.output()
    # the torque is held until the timeout: the first sample without it comes 1 s or more
    # after the last command was sent (it arrived later still; load only delays it more)
    zero = next(_state(m)[2] for _, m in truth[n_stop:] if np.allclose(_state(m)[1], 0.0))
    assert zero >= sent_ns[-1] + 1_000_000_000, (zero - sent_ns[-1]) * 1e-9
    assert probe.spin_until(lambda: np.allclose(_state(meas[-1][1])[1], 0.0), STARTUP)
    assert child.output().count('no valid command for 1 s') == 1, child.output()


@pytest.mark.parametrize('sim', [['-p', 'command_timeout:=10.0']], indirect=True)
def test_bad_commands_rejected_and_saturated(sim):
    """Wrong length, NaN and Inf are rejected and counted; 50 N m is saturated; no NaN state."""
    child, probe, meas, truth, diag = sim
    pub = _publisher(probe)
    pub.publish(Float64MultiArray(data=[1.0, 0.0]))
    assert probe.spin_until(lambda: _effort_is(truth, 0, [1.0, 0.0]), STARTUP)
    bad = [[1.0], [1.0, 2.0, 3.0], [], [math.nan, 0.0], [0.0, math.inf], [-math.inf, 1.0]]
    for data in bad:
        pub.publish(Float64MultiArray(data=data))
    assert probe.spin_until(lambda: _sim_counts(diag).get('rejected_length') == '3' and
                            _sim_counts(diag).get('rejected_nonfinite') == '3', STARTUP), \
        _sim_counts(diag)
    n = len(truth)
    assert probe.spin_until(lambda: len(truth) >= n + 2, STARTUP)
    assert all(np.allclose(_state(m)[1], [1.0, 0.0]) for _, m in truth[n:]), \
        'last valid command not kept'
    pub.publish(Float64MultiArray(data=[50.0, -50.0]))
    assert probe.spin_until(lambda: _effort_is(truth, n, [10.0, -10.0]), STARTUP)
    assert probe.spin_until(lambda: _sim_counts(diag).get('saturated') == '1', STARTUP)
    counts = _sim_counts(diag)
    assert counts['rejected_length'] == '3' and counts['rejected_nonfinite'] == '3', counts
    assert counts['saturated'] == '1' and counts['commands'] == '2', counts
    for _, msg in truth + meas:
        assert all(math.isfinite(v) for v in [*msg.position, *msg.velocity, *msg.effort])
    assert 'rejected command' in child.output()


def test_reset_service(sim):
    """~/reset puts the arm back at x0 with zero torque."""
    child, probe, meas, truth, _ = sim
    pub = _publisher(probe)

    def moved() -> bool:
        pub.publish(Float64MultiArray(data=[5.0, 2.0]))
        probe.spin_for(0.1)
        return abs(_state(truth[-1][1])[0][0]) > 0.05

    assert probe.spin_until(moved, STARTUP), truth[-1][1]
    reply = probe.call(Trigger, f'/{SIM_NODE}/reset', Trigger.Request())
    assert reply is not None and reply.success, reply
    n = len(truth)
    assert probe.spin_until(lambda: len(truth) >= n + 3, STARTUP)
    x, effort, _ = _state(truth[-1][1])
    assert np.allclose(x, 0.0) and np.allclose(effort, 0.0), (x, effort)


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_exits_cleanly(tmp_path, sig):
    """SIGINT and SIGTERM both end sim_node with status 0 and no traceback."""
    domain = private_domain()
    child = start_node('sim_node', ['--ros-args', '--params-file', str(CONFIG)],
                       isolated_env(domain), tmp_path)
    probe = Probe(domain)
    try:
        truth = probe.subscribe(JointState, GROUND_TRUTH)
        assert probe.spin_until(lambda: len(truth) >= 2, STARTUP), child.output()
    finally:
        probe.close()
        code = child.stop(sig, timeout=20.0)
    assert code == 0, child.output()
    assert 'Traceback' not in child.output()


@pytest.mark.parametrize('line, name', [
    ('m1: -1.0', 'm1'),
    ('noise_std: [0.25, 0.25]', 'noise_std'),
    ('rate_hz: fast', 'rate_hz'),
    ('command_timeout: 0.0', 'command_timeout'),
    ('tau_maxx: 5.0', 'tau_maxx'),
])
def test_bad_parameter_exits_with_one_line(tmp_path, line, name):
    """A bad value in the parameter file: exit status 2 and one error line naming it."""
    key = line.split(':')[0]
    lines = CONFIG.read_text().splitlines()
    lines = [f'    {line}' if ln.startswith(f'    {key}:') else ln for ln in lines]
    if f'    {line}' not in lines:
        lines.append(f'    {line}')
    text = '\n'.join(lines)
    params = tmp_path / 'bad.yaml'
    params.write_text(text + '\n')
    code, errors, out = refused_start('sim_node', params, tmp_path, STARTUP)
    assert code == 2, out
    assert len(errors) == 1 and name in errors[0], out
    assert 'allowed' in errors[0] or 'unknown' in errors[0], out
    assert 'Traceback' not in out
