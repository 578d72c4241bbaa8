# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
sim_node and mpc_node as processes: markers, parameters at run time, declared parameters.

Both run on one private domain for the whole module with the default parameter file. The
sim hangs at rest (nobody commands it); mpc_node is fed the upright state at rest by the
test (remapped input, estimator `none`, solves limited by iterations only), so its plans are
deterministic and independent of the machine's load and of the swing-up.
"""

from __future__ import annotations

import math
import signal

from arm2dof_mpc.config import param_specs, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.ros.markers import arm_points, tip_path
from arm2dof_mpc.ros.messages import arrays_to_joint_state, joint_state_to_arrays, stamp_to_ns
from arm2dof_mpc.runs.bag import markers_to_objects
from arm2dof_mpc.topics import FRAME_ID
from arm2dof_mpc.topics import (GROUND_TRUTH, MPC_MARKERS, MPC_NODE, PREDICTED_TRAJECTORY,
                                SIM_MARKERS, SIM_NODE)
from arm2dof_tools.readme import README, readme_parameter_rows
import numpy as np
import pytest
from rcl_interfaces.srv import (DescribeParameters, GetParameters, ListParameters, SetParameters,
                                SetParametersAtomically)
from rclpy.parameter import Parameter, parameter_value_to_python
from ros_probe import CONFIG, isolated_env, private_domain, Probe, start_node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

STARTUP = 60.0   # [s] casadi import, solver build and DDS discovery on a loaded machine
WAIT = 30.0      # [s] generous bound of a wait for messages of the running nodes
SETTLE_PLANS = 10  # plans after a run-time change before they are judged (about 1 s)

pytestmark = [pytest.mark.ros, pytest.mark.slow]
SETTINGS = Settings()
# the moved object: just beside the upright arm, closer than the margin to its tip at (0, 2)
MOVED = {'obstacle_x': [0.45, 1.75], 'obstacle_y': [2.0, -1.75], 'obstacle_r': [0.4, 0.5]}
FAKE_STATES = '/live_test/joint_states'   # mpc_node's input, remapped
UPRIGHT = np.array([math.pi, 0.0, 0.0, 0.0])
# deterministic: iteration limits only (a 0.4 s wall budget still failed most solves on a
# machine loaded 3x over its cores, and the fallback plans then decided the verdicts)
MPC_ARGS = ['-p', 'estimator:=none', '-p', 'deadline:=0.5', '-p', 'deterministic:=true',
            '-r', f'/joint_states:={FAKE_STATES}',
            '-r', '/effort_controller/commands:=/live_test/commands']


@pytest.fixture(scope='module')
def system(tmp_path_factory):
    """Start mpc_node (fed the upright state by the probe) and sim_node; record their output."""
    tmp = tmp_path_factory.mktemp('live')
    env = isolated_env(private_domain())
    args = ['--ros-args', '--params-file', str(CONFIG)]
    children = []
    probe = None
    try:
        mpc = start_node('mpc_node', args + MPC_ARGS, env, tmp)
        children.append(mpc)
        assert mpc.wait_for_output('MPC ready', STARTUP), mpc.output()
        sim = start_node('sim_node', args, env, tmp)
        children.append(sim)
        probe = Probe(int(env['ROS_DOMAIN_ID']))
        stores = {
            'sim_markers': probe.subscribe(MarkerArray, SIM_MARKERS),
            'mpc_markers': probe.subscribe(MarkerArray, MPC_MARKERS),
            'plans': probe.subscribe(JointTrajectory, PREDICTED_TRAJECTORY),
            'truth': probe.subscribe(JointState, GROUND_TRUTH),
        }
        fake = probe.node.create_publisher(JointState, FAKE_STATES, 10)
        probe.node.create_timer(0.1, lambda: fake.publish(arrays_to_joint_state(
            UPRIGHT, np.zeros(2), probe.node.get_clock().now().nanoseconds)))
        assert probe.spin_until(lambda: len(stores['mpc_markers']) >= 5, STARTUP), \
            sim.output() + mpc.output()
        yield probe, stores, mpc, sim
    finally:
        if probe is not None:
            probe.close()
        for child in reversed(children):
            child.stop(signal.SIGINT, timeout=20.0)


def _set(probe: Probe, node: str, values: dict, atomic: bool = True):
    params = [Parameter(name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in value])
              .to_parameter_msg() for name, value in values.items()]
    if atomic:
        req = SetParametersAtomically.Request(parameters=params)
        reply = probe.call(SetParametersAtomically, f'/{node}/set_parameters_atomically', req)
        assert reply is not None, f'no answer from /{node}/set_parameters_atomically'
        return [reply.result]
    reply = probe.call(SetParameters, f'/{node}/set_parameters',
                       SetParameters.Request(parameters=params))
    assert reply is not None, f'no answer from /{node}/set_parameters'
    return list(reply.results)


def _get(probe: Probe, node: str, names: list[str]) -> dict:
    reply = probe.call(GetParameters, f'/{node}/get_parameters',
                       GetParameters.Request(names=names))
    assert reply is not None
    out = {}
    for name, value in zip(names, reply.values):
        v = parameter_value_to_python(value)
        out[name] = v if isinstance(v, (bool, int, float, str)) else list(v)
    return out


def _plan_states(msg: JointTrajectory) -> np.ndarray:
    return np.array([[*pt.positions, *pt.velocities] for pt in msg.points], float)


def _plan_clearance(msg: JointTrajectory, obstacles: np.ndarray, first_node: int) -> float:
    """Smallest clearance of the link-2 points of plan nodes first_node.. to the objects."""
    X = _plan_states(msg)[first_node:]
    return model.min_clearance(X, arm_params(SETTINGS.arm), obstacles,
                               SETTINGS.problem.link_points)


def test_markers_in_world_frame(system):
    """Sim: 2 links of the TRUE state + one cylinder per object; MPC: one tip path of N+1."""
    probe, stores, _, _ = system
    assert probe.spin_until(lambda: min(len(stores['sim_markers']),
                                        len(stores['mpc_markers'])) >= 25, WAIT)
    sim_arrays = [arr for _, arr in stores['sim_markers'][-20:]]
    mpc_arrays = [arr for _, arr in stores['mpc_markers'][-20:]]

    def stamps(store: str) -> set[int]:
        return {stamp_to_ns(m.header.stamp) for _, m in stores[store]}

    # the truth and plans of those markers (published with them, arriving about as fast)
    assert probe.spin_until(lambda: sum(
        stamp_to_ns(a.markers[0].header.stamp) in stamps('truth') for a in sim_arrays) >= 10
        and sum(stamp_to_ns(a.markers[0].header.stamp) in stamps('plans')
                for a in mpc_arrays) >= 10, WAIT)
    truth = {stamp_to_ns(m.header.stamp): m for _, m in stores['truth']}
    checked = 0
    for arr in sim_arrays:
        assert len(arr.markers) == 2 + len(SETTINGS.problem.obstacle_r)
        assert {m.header.frame_id for m in arr.markers} == {FRAME_ID}
        links = [m for m in arr.markers if m.ns == 'links']
        assert [m.type for m in links] == [Marker.LINE_STRIP] * 2
        assert all(len(m.points) == 2 for m in links)
        assert np.allclose(markers_to_objects(arr), SETTINGS.obstacles)
        stamp = stamp_to_ns(arr.markers[0].header.stamp)
        if stamp in truth:  # the links are the true arm of the sample with the same stamp
            pts = arm_points(joint_state_to_arrays(truth[stamp])[0], arm_params(SETTINGS.arm))
            drawn = [(p.x, p.y) for p in links[0].points] + [(p.x, p.y) for p in
                                                             links[1].points[1:]]
            assert np.allclose(drawn, pts, atol=1e-9)
            checked += 1
    assert checked >= 10
    plans = {stamp_to_ns(m.header.stamp): m for _, m in stores['plans']}
    matched = 0
    for arr in mpc_arrays:
        assert len(arr.markers) == 1
        m = arr.markers[0]
        assert m.header.frame_id == FRAME_ID and m.ns == 'plan' and m.type == Marker.LINE_STRIP
        assert len(m.points) == SETTINGS.problem.horizon + 1
        stamp = stamp_to_ns(m.header.stamp)
        if stamp in plans:
            path = tip_path(_plan_states(plans[stamp]), arm_params(SETTINGS.arm))
            assert np.allclose([(p.x, p.y) for p in m.points], path, atol=1e-9)
            matched += 1
    assert matched >= 10


def test_nodes_declare_their_parameters(system):
    """Each node declares exactly the parameters of its role, as the README documents them."""
    probe = system[0]
    for node, role in ((SIM_NODE, 'sim'), (MPC_NODE, 'mpc')):
        reply = probe.call(ListParameters, f'/{node}/list_parameters',
                           ListParameters.Request())
        assert reply is not None
        declared = set(reply.result.names) & set(param_specs())
        expected = {n for n, spec in param_specs().items() if spec.used_by in (role, 'both')}
        assert declared == expected, (node, declared ^ expected)
        documented = {n for n, row in readme_parameter_rows(README.read_text()).items()
                      if role in row['declared by'].split(', ')}
        assert declared == documented, (node, declared ^ documented)


def test_parameter_descriptors_as_ros2_param_describe_shows_them(system):
    """Types, ranges and read_only in each node's descriptors; an int array is refused."""
    probe = system[0]
    reply = probe.call(DescribeParameters, f'/{MPC_NODE}/describe_parameters',
                       DescribeParameters.Request(names=['horizon', 'q_diag', 'dt', 'm1']))
    horizon, q_diag, dt, m1 = reply.descriptors
    assert horizon.type == Parameter.Type.INTEGER.value and horizon.read_only
    assert (horizon.integer_range[0].from_value, horizon.integer_range[0].to_value) == (1, 1000)
    assert q_diag.type == Parameter.Type.DOUBLE_ARRAY.value and not q_diag.read_only
    assert '4 numbers' in q_diag.additional_constraints
    assert dt.floating_point_range[0].to_value == 10.0 and dt.read_only and m1.read_only
    reply = probe.call(DescribeParameters, f'/{SIM_NODE}/describe_parameters',
                       DescribeParameters.Request(names=['obstacle_x', 'rate_hz']))
    assert not reply.descriptors[0].read_only and reply.descriptors[1].read_only
    # `ros2 param set /arm2dof_mpc q_diag "[1000, 100, 1, 1]"`: refused, no type drift
    ints = Parameter('q_diag', Parameter.Type.INTEGER_ARRAY, [1000, 100, 1, 1])
    reply = probe.call(SetParameters, f'/{MPC_NODE}/set_parameters',
                       SetParameters.Request(parameters=[ints.to_parameter_msg()]))
    assert not reply.results[0].successful and 'type' in reply.results[0].reason
    reply = probe.call(GetParameters, f'/{MPC_NODE}/get_parameters',
                       GetParameters.Request(names=['q_diag']))
    assert reply.values[0].type == Parameter.Type.DOUBLE_ARRAY.value


def test_move_object_at_run_time(system):
    """Move an object beside the upright arm: the plans keep the margin; bad values refused."""
    probe, stores, mpc, sim = system
    margin = SETTINGS.problem.obstacle_margin
    new = np.array([MOVED['obstacle_x'], MOVED['obstacle_y'], MOVED['obstacle_r']]).T
    assert probe.spin_until(lambda: len(stores['plans']) >= 10, WAIT), mpc.output()
    before = [m for _, m in stores['plans'][-5:]]
    # held upright the plans end at the target: the moved circle would be too close to the tip
    assert min(_plan_clearance(m, new, 3) for m in before) < margin - 0.03

    for node in (MPC_NODE, SIM_NODE):
        (result,) = _set(probe, node, MOVED)
        assert result.successful, (node, result.reason)
    # the plans lean away from the circle within a few samples; the 15 after those are judged
    n1 = len(stores['plans']) + SETTLE_PLANS
    assert probe.spin_until(lambda: len(stores['plans']) >= n1 + 15, WAIT), mpc.output()
    after = [m for _, m in stores['plans'][n1:n1 + 15]]
    worst = min(_plan_clearance(m, new, 3) for m in after)
    assert worst >= margin - 0.02, f'plans come within {worst:.3f} m of the moved circle'
    assert np.allclose(markers_to_objects(stores['sim_markers'][-1][1]), new)
    assert _get(probe, MPC_NODE, ['obstacle_x'])['obstacle_x'] == MOVED['obstacle_x']

    # a negative radius is refused with the reason; the moved objects stay in force
    for node in (MPC_NODE, SIM_NODE):
        (result,) = _set(probe, node, {'obstacle_r': [-0.5, 0.5]}, atomic=False)
        assert not result.successful and 'obstacle_r' in result.reason, result.reason
        assert _get(probe, node, ['obstacle_r'])['obstacle_r'] == MOVED['obstacle_r']
    (result,) = _set(probe, MPC_NODE, {'obstacle_x': [0.45, 1.75, 2.0]}, atomic=False)
    assert not result.successful and 'same length' in result.reason, result.reason
    reply = probe.call(SetParameters, f'/{MPC_NODE}/set_parameters', SetParameters.Request(
        parameters=[Parameter('horizon', Parameter.Type.INTEGER, 30).to_parameter_msg()]))
    assert not reply.results[0].successful and 'read-only' in reply.results[0].reason
    n2 = len(stores['plans'])
    assert probe.spin_until(lambda: len(stores['plans']) >= n2 + 10, WAIT), mpc.output()
    worst = min(_plan_clearance(m, new, 3) for _, m in stores['plans'][n2:])
    assert worst >= margin - 0.02
    assert 'rejected parameter change' in mpc.output()
    assert mpc.alive() and sim.alive()
