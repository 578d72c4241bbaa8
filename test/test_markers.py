# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Marker building and run-time parameter validation as plain functions (no ROS graph)."""

from __future__ import annotations

import math

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.ros import live_params
from arm2dof_mpc.ros import markers
from arm2dof_mpc.runs.bag import markers_to_objects
from builtin_interfaces.msg import Time
import numpy as np
import pytest
from visualization_msgs.msg import Marker

ARM = model.ArmParams()
STAMP = Time(sec=12, nanosec=5)


def test_sim_markers_links_and_objects():
    """Two line strips pivot-elbow-tip of the state, one cylinder (diameter 2 r) per object."""
    s = Settings()
    x = [0.3, -0.4, 0.0, 0.0]
    arr = markers.sim_markers(x, ARM, s.obstacles, STAMP)
    assert len(arr.markers) == 2 + len(s.problem.obstacle_r)
    assert {m.header.frame_id for m in arr.markers} == {'world'}
    assert all(m.header.stamp == STAMP for m in arr.markers)
    link1, link2 = arr.markers[:2]
    assert (link1.ns, link1.id, link2.id) == ('links', 0, 1)
    assert (link1.points[0].x, link1.points[0].y) == (0.0, 0.0)
    ex, ey = model.elbow(0.3, ARM)
    tx, ty = model.tip(0.3, -0.4, ARM)
    assert np.allclose([link1.points[1].x, link1.points[1].y], [ex, ey])
    assert np.allclose([link2.points[1].x, link2.points[1].y], [tx, ty])
    cyl = arr.markers[2]
    assert cyl.type == Marker.CYLINDER and cyl.scale.x == cyl.scale.y == 1.0
    assert np.allclose(markers_to_objects(arr), s.obstacles)


def test_plan_markers_tip_path_and_delete():
    """The plan is the tip path of the finite states; no plan is a DELETE of the marker."""
    X = np.array([[0.0, 0.0, 0, 0], [0.5, 0.1, 0, 0], [1.0, 0.2, 0, 0]])
    (m,) = markers.plan_markers(X, ARM, STAMP).markers
    assert m.type == Marker.LINE_STRIP and m.ns == 'plan' and len(m.points) == 3
    assert np.allclose([m.points[2].x, m.points[2].y], model.tip(1.0, 0.2, ARM))
    (gone,) = markers.plan_markers(np.full((21, 4), math.nan), ARM, STAMP).markers
    assert gone.action == Marker.DELETE and gone.ns == 'plan'


def test_apply_changes_validates():
    """Accept the run-time names with valid values; say why anything else is refused."""
    s = Settings()
    new = live_params.apply_changes(s, {'obstacle_x': [1.6, 1.75], 'q_diag': [1, 2, 3, 4]},
                                    'mpc')
    assert new.problem.obstacle_x == [1.6, 1.75] and s.problem.obstacle_x == [1.75, 1.75]
    with pytest.raises(ConfigError, match='obstacle_r'):
        live_params.apply_changes(s, {'obstacle_r': [-0.5, 0.5]}, 'mpc')
    with pytest.raises(ConfigError, match='horizon: fixed while the node runs'):
        live_params.apply_changes(s, {'horizon': 30}, 'mpc')
    with pytest.raises(ConfigError, match='target: fixed'):
        live_params.apply_changes(s, {'target': [0.0, 0.0, 0.0, 0.0]}, 'sim')
    with pytest.raises(ConfigError, match='number of objects cannot change'):
        live_params.apply_changes(s, {'obstacle_x': [1, 2, 3], 'obstacle_y': [1, 2, 3],
                                      'obstacle_r': [0.5, 0.5, 0.5]}, 'mpc')
    with pytest.raises(ConfigError, match='same length'):
        live_params.apply_changes(s, {'obstacle_x': [1, 2, 3]}, 'mpc')


def test_update_takes_the_new_problem_and_weights():
    """MpcController.update follows changed parameters: objects, target, weights."""
    from arm2dof_mpc.control.mpc.controller import MpcController

    s = Settings(deterministic=True)
    mpc = MpcController(s)
    new = live_params.apply_changes(s, {'obstacle_y': [1.5, -1.75],
                                        'target': [math.pi, 0.1, 0.0, 0.0],
                                        'r_diag': [0.5, 0.5]}, 'mpc')
    mpc.update(new)
    assert np.allclose(mpc.problem.obstacles, [[1.75, 1.5, 0.5], [1.75, -1.75, 0.5]])
    assert np.allclose(mpc.problem.x_target, [math.pi, 0.1, 0, 0])
    np.testing.assert_allclose(mpc.schedule.weights()[1], np.diag([0.5, 0.5]))
    with pytest.raises(ConfigError, match='unknown MPC problem field'):
        mpc.set_problem(Q=[1.0, 1.0, 1.0, 1.0])


@pytest.mark.slow
def test_run_time_change_reparameterises_without_rebuild():
    """An accepted change rebuilds nothing and the next solve obeys it."""
    from arm2dof_mpc.control.mpc.controller import MpcController

    # iteration limits only: a wall-time budget cut the cold solve short on a loaded machine
    s = Settings(deterministic=True)
    mpc = MpcController(s)
    solver = mpc.solvers.warm
    built = mpc.variants.built
    upright = np.array([math.pi, 0.0, 0.0, 0.0])
    first = mpc.solve(upright)
    moved = live_params.apply_changes(s, {'obstacle_x': [0.45, 1.75], 'obstacle_y': [2.0, -1.75],
                                          'obstacle_r': [0.4, 0.5]}, 'mpc')
    before = model.min_clearance(first.X[3:], arm_params(s.arm), moved.obstacles,
                                 s.problem.link_points)
    assert before < s.problem.obstacle_margin - 0.03  # the old plan would pass too close
    mpc.update(moved)
    # the moved object comes within reach of link-2 points the far objects could not reach:
    # the controller switched to its prebuilt problem with every point; nothing was built
    assert mpc.solvers.warm is not solver
    assert mpc.variants.built == built
    assert mpc.ocp.dims.checked_points == mpc.variants.all_points
    for _ in range(5):
        step = mpc.solve(upright)
    assert step.success
    clearance = model.min_clearance(step.X[3:], arm_params(s.arm), moved.obstacles,
                                    s.problem.link_points)
    assert clearance >= s.problem.obstacle_margin - 0.02
    mpc.update(s)  # back: the smaller problem
    assert mpc.solvers.warm is solver
    assert mpc.solve(upright).success
