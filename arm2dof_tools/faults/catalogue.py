# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The faults: bad (or unusual) measurements made from good ones, bad torque commands.

Small pure functions on JointState messages (MEASUREMENT_FAULTS) and the commands sim_node
must reject or clip (COMMAND_FAULTS), with the two judgements every case uses: is a command
one mpc_node must never send, and is the true arm upright.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
import math
from typing import Any, Callable, Sequence

from arm2dof_mpc.control import model
from arm2dof_mpc.ros.messages import ns_to_stamp, stamp_to_ns
import numpy as np
from sensor_msgs.msg import JointState

__all__ = ['MeasurementFault', 'MEASUREMENT_FAULTS', 'COMMAND_FAULTS', 'UPRIGHT_TOL',
           'bad_command', 'is_upright', 'NAN_POSITIONS']

UPRIGHT_TOL = 0.6      # [rad] both angle errors below this = upright (balanced, not fallen)


def _copy(msg: JointState) -> JointState:
    out = copy.deepcopy(msg)
    out.name, out.position = list(msg.name), list(msg.position)
    out.velocity, out.effort = list(msg.velocity), list(msg.effort)
    return out


def _with(**changes: Callable[[JointState], Any]) -> Callable[[JointState], JointState]:
    def fault(msg: JointState) -> JointState:
        out = _copy(msg)
        for key, fn in changes.items():
            setattr(out, key, fn(msg))
        return out
    return fault


def _restamp(shift_s: float) -> Callable[[JointState], JointState]:
    def fault(msg: JointState) -> JointState:
        out = _copy(msg)
        out.header.stamp = ns_to_stamp(stamp_to_ns(msg.header.stamp) + int(shift_s * 1e9))
        return out
    return fault


def _reversed(msg: JointState) -> JointState:
    out = _copy(msg)
    out.name, out.position = out.name[::-1], out.position[::-1]
    out.velocity, out.effort = out.velocity[::-1], out.effort[::-1]
    return out


def _extra_joint(msg: JointState) -> JointState:
    out = _copy(msg)
    out.name = ['gripper', *out.name]
    out.position, out.velocity = [0.5, *out.position], [0.0, *out.velocity]
    out.effort = [0.0, *out.effort] if out.effort else []
    return out


@dataclass(frozen=True)
class MeasurementFault:
    """A bad (or merely unusual) /joint_states message made from a good one."""

    name: str
    kind: str | None     # the supervisor's counter it must raise (None: accepted as is)
    make: Callable[[JointState], JointState]
    burst: int = 3       # consecutive measurements replaced


MEASUREMENT_FAULTS: tuple[MeasurementFault, ...] = (
    MeasurementFault('duplicate joint names', 'duplicate_names',
                     _with(name=lambda m: [m.name[0], m.name[0]])),
    MeasurementFault('unknown joint names', 'missing_joints',
                     _with(name=lambda m: ['shoulder', 'elbow'])),
    MeasurementFault('one joint missing', 'missing_joints',
                     _with(name=lambda m: m.name[:1], position=lambda m: m.position[:1],
                           velocity=lambda m: m.velocity[:1], effort=lambda m: m.effort[:1])),
    MeasurementFault('3 positions for 2 joints', 'position_count',
                     _with(position=lambda m: [*m.position, 0.0])),
    MeasurementFault('1 velocity for 2 joints', 'velocity_count',
                     _with(velocity=lambda m: m.velocity[:1])),
    MeasurementFault('1 effort for 2 joints', 'effort_count',
                     _with(effort=lambda m: m.effort[:1])),
    MeasurementFault('NaN position', 'nonfinite',
                     _with(position=lambda m: [math.nan, m.position[1]])),
    MeasurementFault('Inf velocity', 'nonfinite',
                     _with(velocity=lambda m: [m.velocity[0], math.inf])),
    MeasurementFault('absurd angle 1e9 rad', 'absurd',
                     _with(position=lambda m: [1e9, m.position[1]])),
    MeasurementFault('stamp 1 s older than the last', 'stale', _restamp(-1.0)),
    MeasurementFault('stamp 10 s in the future', 'future', _restamp(10.0)),
    MeasurementFault('outlier +2 rad (2 in a row)', 'outlier',
                     _with(position=lambda m: [m.position[0] + 2.0, m.position[1]]), burst=2),
    MeasurementFault('joint names reversed (reordered)', None, _reversed),
    MeasurementFault('an extra joint (ignored)', None, _extra_joint),
)

# the flood's message: both positions NaN
NAN_POSITIONS = _with(position=lambda m: [math.nan, math.nan])

# bad torques for sim_node: (name, data, sim counter it must raise)
COMMAND_FAULTS: tuple[tuple[str, list[float], str], ...] = (
    ('1 torque for 2 joints', [1.0], 'rejected_length'),
    ('3 torques for 2 joints', [1.0, 2.0, 3.0], 'rejected_length'),
    ('empty command', [], 'rejected_length'),
    ('NaN torque', [math.nan, 0.0], 'rejected_nonfinite'),
    ('+Inf torque', [0.0, math.inf], 'rejected_nonfinite'),
    ('-Inf torque', [-math.inf, 1.0], 'rejected_nonfinite'),
    ('torque 1e9 N m (saturated)', [1e9, -1e9], 'saturated'),
)


def bad_command(data: Sequence[float], tau_max: float) -> bool:
    """Tell whether a command is one mpc_node must never send (length, NaN, beyond limits)."""
    return (len(data) != 2 or not all(math.isfinite(v) for v in data)
            or any(abs(v) > tau_max * (1 + 1e-9) for v in data))


def is_upright(msg: JointState, target: Sequence[float], tol: float = UPRIGHT_TOL) -> bool:
    """Tell whether a ground-truth sample is within tol of the target angles."""
    return bool(np.all(model.angle_errors(msg.position[:2], target) < tol))
