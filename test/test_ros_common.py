# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""ros_common without a ROS graph: JointState and command conversion, child_env, settings."""

from __future__ import annotations

import math

from arm2dof_mpc.config import param_specs, Settings
from arm2dof_mpc.errors import MessageError
from arm2dof_mpc.ros.messages import (arrays_to_joint_state, command_to_torque,
                                      joint_state_to_arrays, ns_to_stamp, stamp_to_ns,
                                      torque_to_command)
from arm2dof_mpc.ros.node_common import LogThrottle
from arm2dof_mpc.ros.processes import child_env
import numpy as np
import pytest
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def _js(names, pos, vel, eff=(), stamp_ns=1_700_000_000_123_456_789):
    msg = JointState(name=list(names), position=list(pos), velocity=list(vel),
                     effort=list(eff))
    msg.header.stamp = ns_to_stamp(stamp_ns)
    return msg


def test_round_trip():
    """Round trip arrays -> JointState -> arrays: the same state, torque and stamp."""
    x = np.array([0.1, -0.2, 0.3, -0.4])
    msg = arrays_to_joint_state(x, [1.5, -2.5], 12_345_678_901)
    assert list(msg.name) == ['joint1', 'joint2']
    x2, eff, stamp = joint_state_to_arrays(msg)
    assert np.array_equal(x2, x) and np.array_equal(eff, [1.5, -2.5])
    assert stamp == 12_345_678_901


def test_reorders_by_name_and_ignores_other_joints():
    """Names in another order are reordered; extra joints are ignored."""
    msg = _js(['gripper', 'joint2', 'joint1'], [9.0, 2.0, 1.0], [9.0, 4.0, 3.0],
              [9.0, 6.0, 5.0])
    x, eff, _ = joint_state_to_arrays(msg)
    assert np.array_equal(x, [1.0, 2.0, 3.0, 4.0]) and np.array_equal(eff, [5.0, 6.0])


def test_effort_optional():
    """An empty effort array is allowed and gives None."""
    x, eff, _ = joint_state_to_arrays(_js(['joint1', 'joint2'], [1, 2], [3, 4]))
    assert eff is None and np.array_equal(x, [1, 2, 3, 4])


@pytest.mark.parametrize('msg, kind', [
    (_js(['joint1'], [1.0], [2.0]), 'names'),
    (_js([], [1.0, 2.0], [3.0, 4.0]), 'names'),
    (_js(['a', 'b'], [1.0, 2.0], [3.0, 4.0]), 'names'),
    (_js(['joint1', 'joint1'], [1.0, 2.0], [3.0, 4.0]), 'names'),
    (_js(['joint1', 'joint2'], [1.0], [3.0, 4.0]), 'length'),
    (_js(['joint1', 'joint2'], [1.0, 2.0], []), 'length'),
    (_js(['joint1', 'joint2'], [1.0, 2.0], [3.0, 4.0], [1.0]), 'length'),
    (_js(['joint1', 'joint2'], [math.nan, 2.0], [3.0, 4.0]), 'nonfinite'),
    (_js(['joint1', 'joint2'], [1.0, 2.0], [3.0, math.inf]), 'nonfinite'),
    (_js(['joint1', 'joint2'], [1.0, 2.0], [3.0, 4.0], [0.0, -math.inf]), 'nonfinite'),
])
def test_bad_joint_states(msg, kind):
    """Unusable joint states raise MessageError with the kind of problem."""
    with pytest.raises(MessageError) as info:
        joint_state_to_arrays(msg)
    assert info.value.kind == kind


def test_in_order_fast_path_matches_the_general_one():
    """The joints in order (the usual message) give what the reordering path gives."""
    msg = _js(['joint1', 'joint2'], [1.0, 2.0], [3.0, 4.0], [5.0, 6.0])
    other = _js(['joint2', 'joint1'], [2.0, 1.0], [4.0, 3.0], [6.0, 5.0])
    a, b = joint_state_to_arrays(msg), joint_state_to_arrays(other)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    x = a[0]
    x[0] = 99.0                       # a fresh array each time, not the message's storage
    assert list(msg.position) == [1.0, 2.0]


def test_command_written_into_a_given_message():
    """torque_to_command with `out` fills that message (no new one) with the torque."""
    out = Float64MultiArray()
    assert torque_to_command(np.array([1.5, -2.0]), out) is out
    assert list(out.data) == [1.5, -2.0]
    assert list(torque_to_command([0.25, 0.5], out).data) == [0.25, 0.5]


def test_arrays_to_joint_state_checks_sizes():
    """Wrong state or effort sizes are refused."""
    with pytest.raises(ValueError, match='state has 3'):
        arrays_to_joint_state([1, 2, 3], None, 0)
    with pytest.raises(ValueError, match='effort has 1'):
        arrays_to_joint_state([1, 2, 3, 4], [1], 0)
    assert list(arrays_to_joint_state([1, 2, 3, 4], None, 0).effort) == []


def test_stamps():
    """Nanoseconds survive the builtin_interfaces/Time round trip."""
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_797_104_554_106_384_302):
        assert stamp_to_ns(ns_to_stamp(ns)) == ns


def test_commands():
    """Two finite values are a torque; anything else is refused with a kind."""
    assert np.array_equal(command_to_torque(torque_to_command([1.0, -2.0])), [1.0, -2.0])
    for data, kind in (([1.0], 'length'), ([], 'length'), ([1.0, 2.0, 3.0], 'length'),
                       ([math.nan, 0.0], 'nonfinite'), ([0.0, -math.inf], 'nonfinite')):
        with pytest.raises(MessageError) as info:
            command_to_torque(Float64MultiArray(data=data))
        assert info.value.kind == kind


def test_child_env_defaults_and_keeps_user_values():
    """DDS settings are added unless present; a private domain is picked unless set."""
    env = child_env({'PATH': '/bin'})
    assert env['FASTDDS_BUILTIN_TRANSPORTS'] == 'SHM'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 1 <= int(env['ROS_DOMAIN_ID']) <= 101 and env['PATH'] == '/bin'
    user = {'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
            'ROS_DOMAIN_ID': '7'}
    assert child_env(user) == user
    assert child_env(user, domain_id=42)['ROS_DOMAIN_ID'] == '42'
    assert child_env({'ROS_DOMAIN_ID': ''})['ROS_DOMAIN_ID'] != ''


def test_child_env_does_not_modify_base():
    """The base mapping is copied, not changed."""
    base = {'HOME': '/root'}
    child_env(base)
    assert base == {'HOME': '/root'}


def test_log_throttle():
    """One line per kind and period."""
    th = LogThrottle(period=1.0)
    assert th.ready('a', 0) and not th.ready('a', 500_000_000) and th.ready('b', 500_000_000)
    assert th.ready('a', 1_000_000_000)


def test_every_parameter_belongs_to_a_node_or_the_tool():
    """Each parameter's used_by is one that declare_settings knows."""
    assert {spec.used_by for spec in param_specs().values()} <= {'sim', 'mpc', 'both', 'none'}
    assert Settings().to_dict().keys() == param_specs().keys()


@pytest.fixture
def ros_context(monkeypatch):
    """Yield a private rclpy context on an isolated domain (no other process involved)."""
    import rclpy

    from ros_probe import private_domain

    monkeypatch.setenv('FASTDDS_BUILTIN_TRANSPORTS', 'SHM')
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    domain = private_domain()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def _node(ctx, **overrides):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    return Node('arm2dof_sim', context=ctx,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


def test_declare_settings_reads_overrides(ros_context):
    """Integers for floats work; only this role's parameters are declared, others default."""
    from arm2dof_mpc.ros.node_common import declare_settings

    node = _node(ros_context, m1=2, obstacle_x=[1, 2], horizon=5, seed=3)
    try:
        s = declare_settings(node, 'sim')
        assert s.arm.m1 == 2.0 and isinstance(s.arm.m1, float)
        assert s.problem.obstacle_x == [1.0, 2.0]
        assert s.plant.seed == 3 and s.problem.horizon == Settings().problem.horizon
        assert node.has_parameter('seed') and not node.has_parameter('horizon')
        assert not node.has_parameter('open_loop_steps')
        desc = node.describe_parameter('m1')
        assert '[kg]' in desc.description and '> 0' in desc.additional_constraints
    finally:
        node.destroy_node()


def test_descriptors_are_typed_ranged_and_read_only(ros_context):
    """What `ros2 param describe` shows: type, range, read_only; no type drift on set."""
    from rclpy.parameter import Parameter

    from arm2dof_mpc.ros.node_common import declare_settings

    node = _node(ros_context, **{'plant.m2': 1.2})
    try:
        s = declare_settings(node, 'mpc')
        m1 = node.describe_parameter('m1')
        assert m1.type == Parameter.Type.DOUBLE.value and not m1.dynamic_typing
        assert m1.read_only  # the model is built once: fixed while the node runs
        assert m1.floating_point_range[0].from_value == 0.0
        horizon = node.describe_parameter('horizon')
        assert horizon.type == Parameter.Type.INTEGER.value and horizon.read_only
        rng = horizon.integer_range[0]
        assert (rng.from_value, rng.to_value) == (1, 1000)
        q = node.describe_parameter('q_diag')
        assert q.type == Parameter.Type.DOUBLE_ARRAY.value and not q.read_only  # run time
        # `ros2 param set /arm2dof_mpc q_diag "[1000, 100, 1, 1]"`: refused, stays doubles
        res = node.set_parameters([Parameter('q_diag', value=[1000, 100, 1, 1])])[0]
        assert not res.successful and 'type' in res.reason
        assert node.get_parameter('q_diag').type_ == Parameter.Type.DOUBLE_ARRAY
        res = node.set_parameters([Parameter('horizon', value=30)])[0]
        assert not res.successful and 'read-only' in res.reason
        # plant-only values belong to the sim: the controller neither declares nor uses them
        assert not node.has_parameter('plant.m2') and s.plant.plant_m2 is None
    finally:
        node.destroy_node()
    node = _node(ros_context, **{'plant.m2': 1.2})
    try:
        s = declare_settings(node, 'sim')
        assert s.plant.plant_m2 == 1.2 and s.plant.plant_m1 is None and s.arm.m2 == 1.0
        assert node.describe_parameter('plant.m1').type == Parameter.Type.DOUBLE.value
    finally:
        node.destroy_node()


def test_declare_settings_ekf_measurement_std_unset_or_set(ros_context):
    """mpc: ekf_measurement_std unset is noise_std; set, it is the filter's (sim: undeclared)."""
    from arm2dof_mpc.ros.node_common import declare_settings

    for over, expect in (({'noise_std': [0.1] * 4}, [0.1] * 4),
                         ({'noise_std': [0.1] * 4, 'ekf_measurement_std': [0.3] * 4},
                          [0.3] * 4)):
        node = _node(ros_context, **over)
        try:
            s = declare_settings(node, 'mpc')
            assert s.measurement_std == expect and s.plant.noise_std == [0.1] * 4
            assert node.has_parameter('ekf_measurement_std')
        finally:
            node.destroy_node()
    node = _node(ros_context)
    try:
        declare_settings(node, 'sim')
        assert not node.has_parameter('ekf_measurement_std')
    finally:
        node.destroy_node()


def test_declare_settings_bad_value(ros_context):
    """A bad value: ConfigError naming it, or SystemExit(2) after one logged line."""
    from arm2dof_mpc.errors import ConfigError
    from arm2dof_mpc.ros.node_common import declare_settings

    node = _node(ros_context, tau_max=-1.0)
    try:
        with pytest.raises(ConfigError, match=r'tau_max = -1.0: out of range; allowed: > 0'):
            declare_settings(node, 'sim', exit_on_error=False)
    finally:
        node.destroy_node()
    node = _node(ros_context, seed='x')
    try:
        with pytest.raises(SystemExit) as info:
            declare_settings(node, 'sim')
        assert info.value.code == 2
    finally:
        node.destroy_node()


def test_reserve_domain_is_exclusive_across_processes(tmp_path):
    """An id held by one process is never handed to another; a process's ids end with it."""
    import subprocess
    import sys

    from arm2dof_mpc.ros.processes import release_domain, reserve_domain

    mine = [reserve_domain(str(tmp_path)) for _ in range(20)]
    assert len(set(mine)) == 20 and all(1 <= d <= 101 for d in mine)
    code = ('import sys; from arm2dof_mpc.ros.processes import reserve_domain\n'
            'ids = [reserve_domain(sys.argv[1]) for _ in range(81)]\n'
            'try:\n    reserve_domain(sys.argv[1])\nexcept RuntimeError:\n'
            '    ids.append("exhausted")\nprint(*ids)')
    other = subprocess.run([sys.executable, '-c', code, str(tmp_path)], capture_output=True,
                           text=True, timeout=60, check=True).stdout.split()
    assert other[-1] == 'exhausted' and len(other) == 82, other
    assert not set(mine) & {int(d) for d in other[:-1]}
    rest = [reserve_domain(str(tmp_path)) for _ in range(81)]  # the child's ended with it
    assert sorted(mine + rest) == list(range(1, 102))
    assert len(list(tmp_path.glob('*.lock'))) == 101
    for d in mine + rest:
        release_domain(d, str(tmp_path))
    assert not list(tmp_path.glob('*.lock'))  # no lock file left behind
