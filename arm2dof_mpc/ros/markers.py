# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
RViz / Foxglove markers of the arm, the objects and the plan (message building only).

Both nodes publish `visualization_msgs/MarkerArray` on `~/markers` in the frame `world`
(RViz's fixed frame; the URDF's root link), built here from plain arrays:

    sim_node  ns 'links'   id 0, 1   LINE_STRIP  link 1 (pivot -> elbow), link 2 (elbow -> tip)
              ns 'objects' id 0..n-1 CYLINDER    the circles [x, y, r] (diameter 2 r)
    mpc_node  ns 'plan'    id 0      LINE_STRIP  the predicted tip path over the horizon

Each update replaces the markers of the same ns and id; a plan without finite points is
sent as a DELETE of the plan marker. `runs.bag.markers_to_objects` reads the objects back
(the objects in force at each sample of a bag).
"""

from __future__ import annotations

from typing import Any, Sequence

from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import ArmParams
from arm2dof_mpc.topics import FRAME_ID, LINK_NS, OBJECT_NS, PLAN_NS
from geometry_msgs.msg import Point
import numpy as np
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

__all__ = ['FRAME_ID', 'LINK_NS', 'OBJECT_NS', 'PLAN_NS', 'LINE_WIDTH', 'OBJECT_HEIGHT',
           'sim_markers', 'plan_markers', 'arm_points', 'tip_path']

LINE_WIDTH = 0.05       # [m] drawn width of the links
PLAN_WIDTH = 0.02       # [m] drawn width of the predicted tip path
OBJECT_HEIGHT = 0.05    # [m] the circles are drawn as flat cylinders in the arm's plane

_COLORS = {
    'link1': (0.12, 0.47, 0.71, 1.0),
    'link2': (1.0, 0.5, 0.05, 1.0),
    'object': (0.5, 0.5, 0.5, 0.6),
    'plan': (0.17, 0.63, 0.17, 1.0),
}


def _color(name: str) -> ColorRGBA:
    r, g, b, a = _COLORS[name]
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _stamped(marker: Marker, stamp: Any) -> Marker:
    marker.header.frame_id = FRAME_ID
    marker.header.stamp = stamp
    marker.pose.orientation.w = 1.0
    return marker


def _line_strip(ns: str, mid: int, points: np.ndarray, width: float, color: str,
                stamp: Any) -> Marker:
    m = _stamped(Marker(ns=ns, id=mid, type=Marker.LINE_STRIP, action=Marker.ADD), stamp)
    m.scale.x = width
    m.color = _color(color)
    m.points = [Point(x=float(px), y=float(py), z=0.0) for px, py in points]
    return m


def arm_points(x: Sequence[float], params: ArmParams) -> np.ndarray:
    """Return pivot, elbow and tip (3, 2) [m] of the state x = [theta1, theta2, ...]."""
    th1, th2 = float(x[0]), float(x[1])
    ex, ey = model.elbow(th1, params)
    tx, ty = model.tip(th1, th2, params)
    return np.array([[0.0, 0.0], [ex, ey], [tx, ty]], float)


def tip_path(X: np.ndarray, params: ArmParams) -> np.ndarray:
    """Return the tip positions (k, 2) [m] of the finite rows of the states X (k, >= 2)."""
    X = np.atleast_2d(np.asarray(X, float))
    X = X[np.all(np.isfinite(X[:, :2]), axis=1)] if X.size else X.reshape(0, 2)
    if not len(X):
        return np.zeros((0, 2))
    tx, ty = model.tip(X[:, 0], X[:, 1], params)
    return np.column_stack([tx, ty])


def sim_markers(x: Sequence[float], params: ArmParams, obstacles: np.ndarray,
                stamp: Any) -> MarkerArray:
    """Build the sim's markers: the two links of state x, then one cylinder per object."""
    pts = arm_points(x, params)
    out = MarkerArray()
    out.markers.append(_line_strip(LINK_NS, 0, pts[:2], LINE_WIDTH, 'link1', stamp))
    out.markers.append(_line_strip(LINK_NS, 1, pts[1:], LINE_WIDTH, 'link2', stamp))
    for i, (cx, cy, r) in enumerate(np.asarray(obstacles, float).reshape(-1, 3)):
        m = _stamped(Marker(ns=OBJECT_NS, id=i, type=Marker.CYLINDER, action=Marker.ADD),
                     stamp)
        m.pose.position.x, m.pose.position.y = float(cx), float(cy)
        m.scale.x = m.scale.y = 2.0 * float(r)
        m.scale.z = OBJECT_HEIGHT
        m.color = _color('object')
        out.markers.append(m)
    return out


def plan_markers(X: np.ndarray, params: ArmParams, stamp: Any) -> MarkerArray:
    """Build the controller's marker: the predicted tip path of the plan X (N+1, 4)."""
    path = tip_path(X, params)
    if len(path) < 2:
        gone = _stamped(Marker(ns=PLAN_NS, id=0, action=Marker.DELETE), stamp)
        return MarkerArray(markers=[gone])
    return MarkerArray(markers=[_line_strip(PLAN_NS, 0, path, PLAN_WIDTH, 'plan', stamp)])
