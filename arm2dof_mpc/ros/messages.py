# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Messages <-> arrays: joint states, torque commands and stamps (message classes, no rclpy).

Every conversion checks what it reads and raises `MessageError` with a `kind` that says
exactly what is wrong (the supervisor counts rejects per kind).
"""

from __future__ import annotations

from array import array
import math
from typing import Any, Sequence

from arm2dof_mpc.errors import MessageError
from arm2dof_mpc.topics import JOINT_NAMES
from builtin_interfaces.msg import Time
import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

__all__ = ['joint_state_to_arrays', 'read_joint_state', 'arrays_to_joint_state',
           'command_to_torque', 'torque_to_command', 'stamp_to_ns', 'ns_to_stamp',
           'stamp_to_sec', 'plain_value']


# ---------------------------------------------------------------------------

def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_to_sec(stamp: Time) -> float:
    """builtin_interfaces/Time as float seconds."""
    return stamp_to_ns(stamp) * 1e-9


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds as builtin_interfaces/Time."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def joint_state_to_arrays(msg: JointState, names: Sequence[str] = JOINT_NAMES
                          ) -> tuple[np.ndarray, np.ndarray | None, int]:
    """
    (x = [positions..., velocities...], effort or None, stamp [ns]) ordered as `names`.

    Joints are matched by name (other joints in the message are ignored). Raises MessageError
    with kind 'names' (missing/duplicate names), 'length' (arrays do not match the names),
    'nonfinite' (NaN/Inf in position, velocity or effort).
    """
    n = len(names)
    if (list(msg.name) == list(names) and len(msg.position) == n and len(msg.velocity) == n
            and len(msg.effort) in (0, n)):
        return _in_order(msg, n)    # the usual message: the joints in order, nothing else
    msg_names = list(msg.name)
    if len(set(msg_names)) != len(msg_names):
        raise MessageError('names', f'duplicate joint names {msg_names}')
    missing = [n for n in names if n not in msg_names]
    if missing:
        raise MessageError('names', f'joint names {msg_names} lack {missing}')
    n = len(msg_names)
    if len(msg.position) != n or len(msg.velocity) != n:
        raise MessageError('length', f'{n} names but {len(msg.position)} positions and '
                                     f'{len(msg.velocity)} velocities')
    if len(msg.effort) not in (0, n):
        raise MessageError('length', f'{n} names but {len(msg.effort)} efforts')
    idx = [msg_names.index(name) for name in names]
    pos = np.asarray(msg.position, float)[idx]
    vel = np.asarray(msg.velocity, float)[idx]
    x = np.concatenate([pos, vel])
    effort = np.asarray(msg.effort, float)[idx] if len(msg.effort) else None
    if not np.all(np.isfinite(x)) or (effort is not None and not np.all(np.isfinite(effort))):
        raise MessageError('nonfinite', 'NaN or Inf in the joint state')
    return x, effort, stamp_to_ns(msg.header.stamp)


def _in_order(msg: JointState, n: int) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Return the arrays of a JointState whose names are exactly the joints, in order."""
    x = np.empty(2 * n)
    x[:n] = msg.position
    x[n:] = msg.velocity
    effort = np.array(msg.effort, float) if len(msg.effort) else None
    if not np.isfinite(x).all() or (effort is not None and not np.isfinite(effort).all()):
        raise MessageError('nonfinite', 'NaN or Inf in the joint state')
    return x, effort, stamp_to_ns(msg.header.stamp)


def arrays_to_joint_state(x: Any, effort: Any, stamp_ns: int,
                          names: Sequence[str] = JOINT_NAMES, frame_id: str = '') -> JointState:
    """Build a JointState: position = x[:n], velocity = x[n:], effort (None: empty)."""
    x = np.asarray(x, float).reshape(-1)
    n = len(names)
    if x.size != 2 * n:
        raise ValueError(f'state has {x.size} entries, needs {2 * n}')
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [float(v) for v in x[:n]]
    msg.velocity = [float(v) for v in x[n:]]
    if effort is not None:
        e = np.asarray(effort, float).reshape(-1)
        if e.size != n:
            raise ValueError(f'effort has {e.size} entries, needs {n}')
        msg.effort = [float(v) for v in e]
    return msg


def command_to_torque(msg: Float64MultiArray, n: int = len(JOINT_NAMES)) -> np.ndarray:
    """[tau1, tau2] from a JointGroupEffortController command; MessageError if unusable."""
    data = list(msg.data)
    if len(data) != n:
        raise MessageError('length', f'command has {len(data)} values, needs {n}')
    if not all(math.isfinite(v) for v in data):
        raise MessageError('nonfinite', f'command {data} is not finite')
    return np.asarray(data, float)


def torque_to_command(u: Any, out: Float64MultiArray | None = None) -> Float64MultiArray:
    """Float64MultiArray carrying [tau1, tau2] (written into `out` when given: no new message)."""
    data = array('d', np.asarray(u, float).reshape(-1).tobytes())
    if out is None:
        return Float64MultiArray(data=data)
    out.data = data
    return out


def read_joint_state(msg: Any, names: Sequence[str] = JOINT_NAMES
                     ) -> tuple[np.ndarray, np.ndarray | None, int]:
    """
    Return (x, effort or None, stamp [ns]) of a JointState ordered as names.

    Like joint_state_to_arrays (joints matched by name, other joints ignored), with a
    MessageError kind from the supervisor's REJECT_KINDS that says exactly what is wrong.
    """
    try:
        return joint_state_to_arrays(msg, names)
    except MessageError as exc:
        raise MessageError(_refine(exc.kind, msg), str(exc)) from None


def _refine(kind: str, msg: Any) -> str:
    n = len(msg.name)
    if kind == 'names':
        return 'duplicate_names' if len(set(msg.name)) != n else 'missing_joints'
    if kind == 'length':
        if len(msg.position) != n:
            return 'position_count'
        return 'velocity_count' if len(msg.velocity) != n else 'effort_count'
    return kind


def plain_value(value: Any) -> Any:
    """Convert a ROS parameter value to plain Python (arrays become lists)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return list(value)
