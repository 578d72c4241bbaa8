# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
What both nodes share: parameters into Settings, the main() idiom, message conversion, DDS env.

Nothing here does control or model math; the nodes stay thin.
"""

from __future__ import annotations

import gc
import math
import os
import random
import re
import signal
import sys
from typing import Any, Callable, Mapping, Sequence

from arm2dof_mpc import stop_flag
from arm2dof_mpc.config import param_specs, Settings
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.topics import JOINT_NAMES
from builtin_interfaces.msg import Time
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

__all__ = ['declare_settings', 'spin_node', 'install_stop_handlers', 'stop_requested',
           'child_env', 'reserve_domain', 'release_domain', 'DDS_ENV', 'EXIT_BAD_PARAMETER',
           'MessageError', 'LogThrottle', 'joint_state_to_arrays', 'arrays_to_joint_state',
           'command_to_torque', 'torque_to_command', 'stamp_to_ns', 'ns_to_stamp',
           'stamp_to_sec', 'sample_qos', 'SAMPLE_HISTORY']

EXIT_BAD_PARAMETER = 2

# DESIGN.md section 2: what the package sets for the processes it starts itself
DDS_ENV = {
    'FASTDDS_BUILTIN_TRANSPORTS': 'SHM',
    'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
}
DOMAIN_ID_RANGE = (100, 200)  # private domains are picked from here (Fast DDS allows 0..232)

# sim_node keeps this many samples for late-joining TRANSIENT_LOCAL subscribers (the recorder)
SAMPLE_HISTORY = 100

# parameters that rclpy declares itself or that belong to ROS 2 mechanisms, never "unknown"
_ROS_OWNED = re.compile(r'^(use_sim_time|start_type_description_service|qos_overrides\..*)$')


def sample_qos() -> Any:
    """
    Return the sim's joint-state QoS: reliable, TRANSIENT_LOCAL, the last 100 samples.

    DDS discovery of a newly started node can take most of a second; a TRANSIENT_LOCAL
    subscriber (the recorder) matched that late still receives every sample from the first.
    VOLATILE subscribers (mpc_node, rviz, `ros2 topic echo`) are compatible and get no history.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SAMPLE_HISTORY,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


# ---------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------

def _descriptor(spec: Any) -> Any:
    from rcl_interfaces.msg import ParameterDescriptor

    return ParameterDescriptor(
        dynamic_typing=True,  # `m1: 1` and `m1: 1.0` both reach Settings, which coerces
        description=f'{spec.doc} [{spec.unit}]; allowed: {spec.allowed()}')


def declare_settings(node: Any, role: str, exit_on_error: bool = True) -> Settings:
    """
    Declare the parameters this node uses (role 'sim' or 'mpc') and return them validated.

    Parameters used by the other node only keep their defaults. On a bad value the node logs
    one error line naming the parameter and its allowed range, then raises SystemExit(2)
    (or ConfigError when exit_on_error is False).
    """
    if role not in ('sim', 'mpc'):
        raise ValueError(f'role must be sim or mpc, not {role!r}')
    specs = param_specs()
    defaults = Settings().to_dict()
    values: dict[str, Any] = {}
    for name, spec in specs.items():
        if spec.used_by not in (role, 'both'):
            continue
        node.declare_parameter(name, defaults[name], _descriptor(spec))
        values[name] = _plain(node.get_parameter(name).value)
    source = 'parameters'
    try:
        unknown = sorted(n for n in getattr(node, '_parameter_overrides', {})
                         if n not in specs and not _ROS_OWNED.match(n)
                         and not node.has_parameter(n))
        if unknown:
            raise ConfigError(f'{source}: unknown parameter {unknown[0]!r} (known: '
                              f'{", ".join(sorted(specs))})')
        return Settings.from_dict(values, source=source)
    except ConfigError as exc:
        if not exit_on_error:
            raise
        node.get_logger().error(str(exc))
        raise SystemExit(EXIT_BAD_PARAMETER) from None


def _plain(value: Any) -> Any:
    """Convert a ROS parameter value to plain Python (arrays become lists)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return list(value)


# ---------------------------------------------------------------------------
# main() idiom
# ---------------------------------------------------------------------------

_STOP = stop_flag.STOP  # shared with stop_flag, which `arm2dof record` sets up before imports
_request_stop = stop_flag.request_stop


def install_stop_handlers() -> None:
    """
    Make SIGINT and SIGTERM only set a flag at the Python level (call before rclpy.init).

    rclpy 7.1 installs its own C handlers for both signals in `rclpy.init`; they shut the
    context down (so `spin` returns or raises ExternalShutdownException) and then chain to the
    handler that was there before. With Python's defaults that previous handler raises
    KeyboardInterrupt for SIGINT at an arbitrary point (e.g. halfway through writing a bag
    record) and SIGTERM before `rclpy.init` kills the process outright. With this flag
    handler both signals end the process through the same clean path, at any moment.
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _request_stop)


def stop_requested() -> bool:
    """Tell whether SIGINT or SIGTERM arrived since install_stop_handlers."""
    return _STOP.is_set()


def spin_node(node_cls: Callable[[], Any], args: Sequence[str] | None = None) -> int:
    """
    Run one node the Jazzy way; return the exit status (0 on SIGINT/SIGTERM, 2 bad input).

    `rclpy.init`, build the node, `rclpy.spin`, KeyboardInterrupt/ExternalShutdownException,
    `destroy_node`, `rclpy.try_shutdown` (STYLE.md), with install_stop_handlers first so that
    a signal at any moment, even while the node is being built, ends it with status 0.
    """
    install_stop_handlers()
    try:
        rclpy.init(args=args)
    except Exception as exc:  # rcl could not parse --ros-args, e.g. a broken parameter file
        print(f'[ERROR] {_rcl_message(exc)}', file=sys.stderr, flush=True)
        return EXIT_BAD_PARAMETER
    node = None
    status = 0
    try:
        node = node_cls()
        # everything built so far (CasADi functions, solvers, rclpy) lives as long as the
        # node: out of the collector's sight, a full collection takes 0.01 ms instead of 6 ms
        # (measured in-process with the MPC built), which would otherwise land in a solve now
        # and then
        gc.collect()
        gc.freeze()
        if not stop_requested():
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as exc:
        status = exc.code if isinstance(exc.code, int) else 1
    except Exception:
        if rclpy.ok() and not stop_requested():
            raise
        # a signal arrived while the node was being built: the context is gone, end quietly
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


def _rcl_message(exc: BaseException) -> str:
    """Shorten an RCLError to its useful part (drop the C source locations)."""
    text = ' '.join(str(exc).split())
    text = re.sub(r', at /\S+:\d+', '', text)
    return text


# ---------------------------------------------------------------------------
# environment of the processes the package starts itself
# ---------------------------------------------------------------------------

_DOMAIN_LOCKS: dict[tuple[str, int], Any] = {}  # open lock files, held until process end


def reserve_domain(lock_dir: str | None = None) -> int:
    """
    Pick a random private domain id that no other run of this package on the machine holds.

    Each id is claimed with an exclusive lock on `<tmp>/arm2dof_mpc-domain-<id>.lock`, held
    while this process lives (the kernel drops it when the process ends, even on SIGKILL), so
    concurrent demos, tests and benchmarks never share a domain.
    """
    import fcntl
    import tempfile

    folder = lock_dir or tempfile.gettempdir()
    ids = list(range(DOMAIN_ID_RANGE[0], DOMAIN_ID_RANGE[1] + 1))
    random.SystemRandom().shuffle(ids)  # independent of any seeding of the global generator
    for domain in ids:
        if (folder, domain) in _DOMAIN_LOCKS:
            continue
        fh = open(os.path.join(folder, f'arm2dof_mpc-domain-{domain}.lock'), 'a')
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            continue
        _DOMAIN_LOCKS[(folder, domain)] = fh
        return domain
    raise RuntimeError(f'no free ROS domain id in {DOMAIN_ID_RANGE}')


def release_domain(domain: int, lock_dir: str | None = None) -> None:
    """Give a domain id from reserve_domain back (its processes have ended)."""
    import tempfile

    fh = _DOMAIN_LOCKS.pop((lock_dir or tempfile.gettempdir(), domain), None)
    if fh is not None:
        fh.close()


def child_env(base: Mapping[str, str] | None = None, domain_id: int | None = None
              ) -> dict[str, str]:
    """
    Environment for child ROS processes: SHM transport, localhost discovery, own domain.

    Values already present in `base` (default: os.environ) are kept; `domain_id` forces one;
    otherwise a private id is taken with reserve_domain.
    """
    env = dict(os.environ if base is None else base)
    for key, value in DDS_ENV.items():
        env.setdefault(key, value)
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(int(domain_id))
    elif not env.get('ROS_DOMAIN_ID'):
        env['ROS_DOMAIN_ID'] = str(reserve_domain())
    return env


# ---------------------------------------------------------------------------
# messages <-> arrays
# ---------------------------------------------------------------------------

class MessageError(ValueError):
    """A message that cannot be used; `kind` says why (for counting and throttled logging)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class LogThrottle:
    """At most one log line per kind and period (rclpy throttles per call site, not per kind)."""

    def __init__(self, period: float = 5.0) -> None:
        self.period_ns = int(period * 1e9)
        self._last: dict[str, int] = {}

    def ready(self, kind: str, now_ns: int) -> bool:
        """Tell whether a line about `kind` may be logged now (and remember that it was)."""
        last = self._last.get(kind)
        if last is not None and now_ns - last < self.period_ns:
            return False
        self._last[kind] = now_ns
        return True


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


def torque_to_command(u: Any) -> Float64MultiArray:
    """Float64MultiArray carrying [tau1, tau2]."""
    return Float64MultiArray(data=[float(v) for v in np.asarray(u, float).reshape(-1)])
