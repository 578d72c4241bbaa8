# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Fault injection on the real ROS 2 system, for test/test_faults.py and the fault benchmark.

`FaultSystem` starts sim_node, mpc_node and the recorder as processes on a private DDS
domain, with mpc_node listening on RELAY_TOPIC instead of /joint_states. An in-process
`Witness` node relays every sim measurement to mpc_node, so a fault can replace real
measurements by bad ones or drop them (the controller must coast), publishes extra bad
measurements and commands, calls the sim's ~/reset, and records what arrives on every topic
to judge afterwards: was the true arm upright, did mpc_node ever send a bad command, and did
the bag lose a message the witness saw. The faults themselves are small pure functions on
JointState messages (MEASUREMENT_FAULTS).
"""

from __future__ import annotations

import bisect
from collections import Counter
import copy
from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import re
import signal
import threading
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control import model
from arm2dof_mpc.ros.messages import ns_to_stamp, stamp_to_ns
from arm2dof_mpc.ros.processes import (child_env, ChildProcess, DDS_ENV, release_domain,
                                       reserve_domain, script)
from arm2dof_mpc.ros.recorder import MATCHED_LINE, READY_LINE
from arm2dof_mpc.topics import (COMMANDS, DIAG_NAME, DIAGNOSTICS, ESTIMATED_STATE, GROUND_TRUTH,
                                JOINT_STATES, MEASUREMENT_DIAG_NAME, MPC_READY,
                                PREDICTED_TRAJECTORY, RECORDED_TOPICS, SIM_DIAG_NAME, SIM_NODE,
                                SIM_READY)
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

__all__ = ['FaultSystem', 'Witness', 'RELAY_TOPIC', 'MEASUREMENT_FAULTS', 'COMMAND_FAULTS',
           'UPRIGHT_TOL', 'is_upright', 'bad_command', 'bag_losses',
           'CaseResult', 'bag_state', 'rss_kib', 'quiet_case', 'recorder_path_cases',
           'SignalledStart', 'signal_recorder_start']

RELAY_TOPIC = '/fault/joint_states'   # what mpc_node listens to in the fault runs
UPRIGHT_TOL = 0.6      # [rad] both angle errors below this = upright (balanced, not fallen)
START_TIMEOUT = 180.0  # [s] start-up on a loaded 2-core machine (solver build)
STOP_TIMEOUT = 20.0
SETTLE_TIMEOUT = 30.0  # [s] generous bound of a wait for what the nodes do after a fault
MATCH_MARGIN = 0.5     # [s] after the recorder's matched line, before the stop signal


# ---------------------------------------------------------------------------
# the faults: functions of a good JointState
# ---------------------------------------------------------------------------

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


# ---------------------------------------------------------------------------
# the in-process node
# ---------------------------------------------------------------------------

class Witness:
    """Relay, injector and recorder of what arrives, on a background executor thread."""

    def __init__(self, domain_id: int, target: Sequence[float], relay: bool = True) -> None:
        self.target = np.asarray(target, float)
        wanted = dict(DDS_ENV, ROS_DOMAIN_ID=str(domain_id))
        self._saved_env = {key: os.environ.get(key) for key in wanted}
        os.environ.update(wanted)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node('arm2dof_fault_witness', context=self.context)
        self.lock = threading.Lock()
        self.received: dict[str, list[tuple[float, Any]]] = {}
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for topic, msg_type in ((GROUND_TRUTH, JointState), (COMMANDS, Float64MultiArray),
                                (DIAGNOSTICS, DiagnosticArray), (ESTIMATED_STATE, JointState),
                                (PREDICTED_TRAJECTORY, JointTrajectory)):
            store = self.received.setdefault(topic, [])
            self.node.create_subscription(
                msg_type, topic, lambda m, store=store: store.append((time.monotonic(), m)),
                qos)
        self.transform: Callable[[JointState], list[JointState]] | None = None
        self.relayed = 0
        self.relay_pub = self.node.create_publisher(JointState, RELAY_TOPIC, 10)
        self.command_pub = self.node.create_publisher(Float64MultiArray, COMMANDS, 10)
        if relay:
            self.received[JOINT_STATES] = []
            self.node.create_subscription(JointState, JOINT_STATES, self._relay, qos)
        self.reset_client = self.node.create_client(Trigger, f'/{SIM_NODE}/reset')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='witness', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def _relay(self, msg: JointState) -> None:
        self.received[JOINT_STATES].append((time.monotonic(), msg))
        with self.lock:
            transform = self.transform
        out = [msg] if transform is None else transform(msg)
        for m in out:
            self.relay_pub.publish(m)
        self.relayed += 1

    # ---- injection ----
    def replace_next(self, make: Callable[[JointState], JointState | None], count: int,
                     timeout: float = 10.0) -> int:
        """Replace the next `count` relayed measurements by make(msg) (None: drop); wait."""
        done = threading.Event()
        left = [count]

        def transform(msg: JointState) -> list[JointState]:
            if left[0] <= 0:
                return [msg]
            left[0] -= 1
            if left[0] == 0:
                done.set()
            bad = make(msg)
            return [] if bad is None else [bad]

        with self.lock:
            self.transform = transform
        done.wait(timeout)
        with self.lock:
            self.transform = None
        return count - left[0]

    def drop_for(self, seconds: float) -> int:
        """Relay nothing for `seconds` (a measurement outage); the number dropped."""
        dropped = [0]

        def transform(msg: JointState) -> list[JointState]:
            dropped[0] += 1
            return []

        with self.lock:
            self.transform = transform
        time.sleep(seconds)
        with self.lock:
            self.transform = None
        return dropped[0]

    def publish_command(self, data: Sequence[float]) -> None:
        """Publish one torque command as if from a controller."""
        self.command_pub.publish(Float64MultiArray(data=[float(v) for v in data]))

    def call_reset(self, timeout: float = 10.0) -> Any:
        """Call the sim's ~/reset; the response, or None."""
        end = time.monotonic() + timeout
        while not self.reset_client.service_is_ready() and time.monotonic() < end:
            time.sleep(0.05)
        future = self.reset_client.call_async(Trigger.Request())
        while not future.done() and time.monotonic() < end:
            time.sleep(0.02)
        return future.result() if future.done() else None

    def wait_matched(self, timeout: float = 20.0) -> bool:
        """Wait until mpc_node listens to the relay and the sim to the command publisher."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if (self.relay_pub.get_subscription_count() > 0
                    and self.command_pub.get_subscription_count() > 0):
                return True
            time.sleep(0.05)
        return False

    # ---- what arrived ----
    def messages(self, topic: str, since: float = -math.inf, until: float = math.inf
                 ) -> list[tuple[float, Any]]:
        """Return (arrival monotonic time, msg) on topic within [since, until)."""
        # the executor thread appends in arrival order: bisect, and copy only the window (the
        # tests poll this while the relay runs in this process; a full copy of a long run's
        # messages at every poll took the CPU the relay needed)
        store = self.received.get(topic, [])
        n = len(store)
        lo = bisect.bisect_left(store, since, 0, n, key=_arrival)
        hi = n if until == math.inf else bisect.bisect_left(store, until, lo, n, key=_arrival)
        return store[lo:hi]

    def statuses(self, name: str, since: float = -math.inf, until: float = math.inf
                 ) -> list[tuple[float, Any]]:
        """Return (arrival, DiagnosticStatus) with this name within [since, until)."""
        return [(t, st) for t, arr in self.messages(DIAGNOSTICS, since, until)
                for st in arr.status if st.name == name]

    def values(self, name: str, since: float = -math.inf) -> dict[str, str]:
        """Return the key -> value of the newest status with this name (empty if none)."""
        store = self.received.get(DIAGNOSTICS, [])
        for i in range(len(store) - 1, -1, -1):  # newest first, without copying the list
            t, arr = store[i]
            if t < since:
                break
            for st in arr.status:
                if st.name == name:
                    return {kv.key: kv.value for kv in st.values}
        return {}

    def upright_since(self, t: float) -> float | None:
        """Return the first arrival >= t from which the arm stays upright for 1 s, or None."""
        truth = self.messages(GROUND_TRUTH, t)
        start = None
        for arrival, msg in truth:
            if is_upright(msg, self.target):
                start = arrival if start is None else start
                if arrival - start >= 1.0:
                    return start
            else:
                start = None
        return None

    def upright_over(self, t0: float, t1: float) -> bool | None:
        """Tell whether every ground-truth sample in [t0, t1) is upright (None: no samples)."""
        truth = self.messages(GROUND_TRUTH, t0, t1)
        return all(is_upright(m, self.target) for _, m in truth) if truth else None

    def max_error(self, t0: float, t1: float) -> float | None:
        """Return the largest angle error from upright in [t0, t1) [rad] (None: no samples)."""
        errs = [float(np.max(model.angle_errors(m.position[:2], self.target)))
                for _, m in self.messages(GROUND_TRUTH, t0, t1)]
        return max(errs) if errs else None

    def close(self) -> None:
        """Stop the thread, destroy the node and restore the environment."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        for key, value in self._saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


# ---------------------------------------------------------------------------
# the processes
# ---------------------------------------------------------------------------

@dataclass
class Instance:
    """One start of a node: its process, when it started, and (for restarts) its number."""

    child: ChildProcess
    started: float                # monotonic
    stopped: float | None = None


@dataclass
class FaultSystem:
    """sim_node, mpc_node (on the relay) and the recorder on a private domain, plus a Witness."""

    out: Path
    params: Path
    sim_args: Sequence[str] = ()
    mpc_args: Sequence[str] = ()
    relay: bool = True
    instances: dict[str, list[Instance]] = field(default_factory=dict)
    matched: list[tuple[float, str, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.domain = reserve_domain()
        self.env = child_env(domain_id=self.domain)
        self.env.update(DDS_ENV)
        self.env.setdefault('PYTHONUNBUFFERED', '1')
        self.settings = load_settings(self.params)
        self.witness = Witness(self.domain, self.settings.xf, relay=self.relay)
        self.bag: Path | None = None
        self.recorder_stop: float | None = None
        self._rec_seen = 0
        self._poll_stop = threading.Event()
        self._poller = threading.Thread(target=self._poll_recorder, daemon=True)
        self._poller.start()

    # ---- starting and stopping ----
    def _argv(self, name: str) -> list[str]:
        ros = ['--ros-args', '--params-file', str(self.params)]
        if name == 'sim_node':
            return [script('sim_node'), *ros, *self.sim_args]
        extra = ['-r', f'{JOINT_STATES}:={RELAY_TOPIC}'] if self.relay else []
        return [script('mpc_node'), *ros, *extra, *self.mpc_args]

    def start(self, name: str, wait: bool = True) -> ChildProcess:
        """Start sim_node or mpc_node (again); wait for its ready line."""
        runs = self.instances.setdefault(name, [])
        log = self.out / f'{name}-{len(runs) + 1}.log'
        # (both nodes unblock SIGINT/SIGTERM once their handlers are in: none is lost)
        child = ChildProcess(name, self._argv(name), self.env, log, hold_signals=True)
        runs.append(Instance(child, time.monotonic()))
        ready = MPC_READY if name == 'mpc_node' else SIM_READY
        if wait and not child.wait_for_output(ready, START_TIMEOUT):
            raise RuntimeError(f'{name} did not start: {child.output()[-2000:]}')
        return child

    def node(self, name: str) -> ChildProcess:
        """Return the newest process of a node."""
        return self.instances[name][-1].child

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        """End the newest process of a node with sig (SIGKILL after a timeout); its status."""
        inst = self.instances[name][-1]
        code = inst.child.stop(sig, STOP_TIMEOUT)
        inst.stopped = time.monotonic()
        return code

    def start_recorder(self, name: str = 'bag', wait: bool = True) -> ChildProcess:
        """Start `arm2dof record` on the default topics and the relay topic."""
        self.bag = self.out / name
        topics = [f'{t}:{m}' for t, m in RECORDED_TOPICS.items()]
        if self.relay:
            topics.append(f'{RELAY_TOPIC}:sensor_msgs/msg/JointState')
        argv = [script('arm2dof'), 'record', '--out', str(self.bag), '--topics', *topics]
        runs = self.instances.setdefault('record', [])
        child = ChildProcess('record', argv, self.env, self.out / f'record-{len(runs) + 1}.log',
                             hold_signals=True)
        runs.append(Instance(child, time.monotonic()))
        self._rec_seen = 0
        if wait and not child.wait_for_output(READY_LINE, START_TIMEOUT):
            raise RuntimeError(f'recorder did not start: {child.output()[-2000:]}')
        return child

    def stop_recorder(self, sig: int = signal.SIGINT) -> int:
        """Stop the recorder (the bag is closed); its exit status."""
        self.recorder_stop = time.monotonic()
        return self.kill('record', sig)

    def _poll_recorder(self) -> None:
        """Note when the recorder prints a matched line (a publisher reached it)."""
        pattern = re.compile(rf'^{MATCHED_LINE} (\S+) \((\d+)\)$')
        while not self._poll_stop.wait(0.05):
            runs = self.instances.get('record')
            if not runs:
                continue
            lines = runs[-1].child.output().splitlines()
            now = time.monotonic()
            for line in lines[self._rec_seen:]:
                m = pattern.match(line.strip())
                if m:
                    self.matched.append((now, m.group(1), int(m.group(2))))
            self._rec_seen = len(lines)

    def close(self) -> dict[str, int]:
        """Stop every process (SIGINT, then SIGKILL) and the witness; name -> last status."""
        codes: dict[str, int] = {}
        try:
            for name in ('sim_node', 'mpc_node', 'record'):
                for inst in self.instances.get(name, []):
                    if inst.child.alive() or inst.stopped is None:
                        codes[name] = inst.child.stop(signal.SIGINT, STOP_TIMEOUT)
                        inst.stopped = inst.stopped or time.monotonic()
        finally:
            self._poll_stop.set()
            self._poller.join(timeout=2.0)
            self.witness.close()
            release_domain(self.domain)
        return codes

    # ---- judging ----
    def wait_upright(self, timeout: float, since: float | None = None) -> float | None:
        """Wait until the arm has been upright for 1 s; the time that began, or None."""
        since = time.monotonic() if since is None else since
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            t = self.witness.upright_since(since)
            if t is not None:
                return t
            time.sleep(0.1)
        return None

    def describe(self, what: str, seconds: float = 20.0) -> str:
        """Tell what a failed wait needs to be understood: the arm, the controller, its log."""
        now = time.monotonic()
        lines = [what]
        truth = self.witness.messages(GROUND_TRUTH, now - seconds)
        if truth:
            speeds = [float(np.max(np.abs(m.velocity[:2]))) for _, m in truth]
            last = truth[-1][1]
            lines.append(f'true arm, last {seconds:g} s: max |omega| {max(speeds):.2f} rad/s, '
                         f'now q = {np.round(last.position[:2], 2).tolist()}, omega = '
                         f'{np.round(last.velocity[:2], 2).tolist()}, error from upright '
                         f'{self.witness.max_error(now - 1.0, now)} rad')
        else:
            lines.append(f'no ground truth in the last {seconds:g} s')
        levels = Counter((st.level[0], st.message[:70])
                         for _, st in self.witness.statuses(DIAG_NAME, now - seconds))
        lines.append('controller statuses: ' + '; '.join(
            f'{n} x level {lv} {msg!r}' for (lv, msg), n in levels.most_common(5)))
        v = self.controller_values()
        lines.append('controller counters: ' + ', '.join(f'{k}={v[k]}' for k in sorted(v)))
        if self.instances.get('mpc_node'):
            lines.append('mpc_node log (last 15 lines):')
            lines += self.node('mpc_node').output().splitlines()[-15:]
        return '\n'.join(lines)

    def mpc_values(self, since: float = -math.inf) -> dict[str, str]:
        """Return the newest measurement-supervisor counters of mpc_node."""
        return self.witness.values(MEASUREMENT_DIAG_NAME, since)

    def settled(self, after: float, samples: int = 1,
                timeout: float = SETTLE_TIMEOUT) -> dict[str, str]:
        """
        Wait until mpc_node has solved on the `samples`-th measurement relayed after `after`.

        (Or on a later one.) Returns the measurement-supervisor counters published with that
        solve ({} after `timeout`). The relay delivers in order into mpc_node's depth-1
        queue, so every measurement relayed before that one has been dealt with by then:
        used, rejected and counted, or replaced in the queue and counted as dropped.
        """
        end = time.monotonic() + timeout
        while True:
            relayed = self.witness.messages(JOINT_STATES, after)
            if len(relayed) >= samples:
                first = stamp_to_ns(relayed[samples - 1][1].header.stamp)
                for _, arr in self.witness.messages(DIAGNOSTICS, after):
                    found = _solve_on(arr, first)
                    if found is not None:
                        return found
            if time.monotonic() > end:
                return {}
            time.sleep(0.05)

    def wait_mpc(self, before: dict[str, str], done: Callable[[dict[str, int]], bool],
                 timeout: float = SETTLE_TIMEOUT) -> dict[str, int]:
        """Wait until the change of mpc_node's counters since `before` satisfies done; it."""
        end = time.monotonic() + timeout
        while True:
            d = _delta(before, self.mpc_values())
            if done(d) or time.monotonic() > end:
                return d
            time.sleep(0.05)

    def wait_sim(self, before: dict[str, str], done: Callable[[dict[str, int]], bool],
                 timeout: float = SETTLE_TIMEOUT) -> dict[str, int]:
        """Wait until the change of sim_node's counters since `before` satisfies done; it."""
        end = time.monotonic() + timeout
        while True:
            d = _delta(before, self.sim_values(fresh=False))
            if done(d) or time.monotonic() > end:
                return d
            time.sleep(0.05)

    def wait_statuses(self, name: str, since: float, done: Callable[[list], bool],
                      timeout: float = SETTLE_TIMEOUT) -> list[tuple[float, Any]]:
        """Wait until the statuses with this name since `since` satisfy done; them."""
        end = time.monotonic() + timeout
        while True:
            st = self.witness.statuses(name, since)
            if done(st) or time.monotonic() > end:
                return st
            time.sleep(0.05)

    def controller_values(self, since: float = -math.inf) -> dict[str, str]:
        """Return the newest controller status values of mpc_node."""
        return self.witness.values(DIAG_NAME, since)

    def sim_values(self, fresh: bool = True) -> dict[str, str]:
        """Return the sim's newest counters (waiting for a report newer than now)."""
        t = time.monotonic()
        if fresh:
            end = t + 5.0
            while time.monotonic() < end and not self.witness.statuses(SIM_DIAG_NAME, t):
                time.sleep(0.05)
        return self.witness.values(SIM_DIAG_NAME)

    def bad_commands(self, since: float = -math.inf, until: float = math.inf,
                     tau_max: float = 10.0, injected: Iterable[Sequence[float]] = ()) -> int:
        """Count bad commands seen in the window that the witness did not inject itself."""
        left = Counter(_key_floats(d) for d in injected)
        n = 0
        for _, msg in self.witness.messages(COMMANDS, since, until):
            if bad_command(msg.data, tau_max):
                key = _key_floats(msg.data)
                if left[key] > 0:
                    left[key] -= 1
                else:
                    n += 1
        return n

    def last_match(self, topic: str, after: float, count: int = 1) -> float | None:
        """Return when the recorder first printed 'matched topic (>= count)' after `after`."""
        for t, tp, n in self.matched:
            if tp == topic and t >= after and n >= count:
                return t
        return None


def _arrival(entry: tuple[float, Any]) -> float:
    return entry[0]


def _key_floats(data: Sequence[float]) -> tuple:
    return tuple('nan' if math.isnan(v) else v for v in data)


def _solve_on(arr: Any, stamp_ns: int) -> dict[str, str] | None:
    """Return the measurement counters of an array whose solve used a measurement >= stamp."""
    ctrl = [st for st in arr.status if st.name == DIAG_NAME]
    meas = [st for st in arr.status if st.name == MEASUREMENT_DIAG_NAME]
    if not ctrl or not meas:
        return None
    kv = {k.key: k.value for k in ctrl[0].values}
    if kv.get('coasted') != 'false' or int(kv.get('measurement_stamp', -1)) < stamp_ns:
        return None
    return {k.key: k.value for k in meas[0].values}


# ---------------------------------------------------------------------------
# the bag against the witness
# ---------------------------------------------------------------------------

_PUBLISHER = {GROUND_TRUTH: 'sim_node', COMMANDS: 'mpc_node', ESTIMATED_STATE: 'mpc_node',
              PREDICTED_TRAJECTORY: 'mpc_node'}
# every publisher of each topic: the witness's injector publishes commands too
_PUBLISHERS = {DIAGNOSTICS: ('sim_node', 'mpc_node'), COMMANDS: ('mpc_node', 'witness')}


def _alive(system: FaultSystem, name: str, t: float) -> bool:
    if name == 'witness':
        return True
    return any(i.started <= t and (i.stopped is None or i.stopped > t)
               for i in system.instances.get(name, []))


def _killed_soon_after(system: FaultSystem, name: str, t: float) -> bool:
    """Tell whether the instance of name alive at t was stopped within MATCH_MARGIN after t."""
    return any(i.started <= t and i.stopped is not None and t <= i.stopped <= t + MATCH_MARGIN
               for i in system.instances.get(name, []))


def _message_key(topic: str, msg: Any) -> Any:
    if topic == COMMANDS:
        return _key_floats(list(msg.data))
    if topic == DIAGNOSTICS:
        return (stamp_to_ns(msg.header.stamp), tuple(st.name for st in msg.status))
    return stamp_to_ns(msg.header.stamp)


def _diag_publisher(msg: Any) -> str:
    return 'sim_node' if any(st.name == SIM_DIAG_NAME for st in msg.status) else 'mpc_node'


def bag_losses(system: FaultSystem, since: float = -math.inf, until: float = math.inf
               ) -> dict[str, int]:
    """
    Count, per topic, messages the witness received that the bag lacks.

    Only messages that reached the witness while the recorder was certainly matched to their
    publisher count: from MATCH_MARGIN after the recorder's matched line for the newest start
    of that publisher, to MATCH_MARGIN before the recorder was stopped.
    """
    from arm2dof_mpc.runs.bag import read_messages

    assert system.bag is not None and system.recorder_stop is not None
    in_bag = read_messages(system.bag, [*_PUBLISHER, DIAGNOSTICS])
    stop = min(until, system.recorder_stop - MATCH_MARGIN)
    rec_start = system.instances['record'][-1].started
    losses: dict[str, int] = {}
    for topic in (*_PUBLISHER, DIAGNOSTICS):
        have = Counter(_message_key(topic, m) for _, m in in_bag.get(topic, []))
        lost = 0
        for arrival, msg in system.witness.messages(topic, since, stop):
            publisher = _diag_publisher(msg) if topic == DIAGNOSTICS else _PUBLISHER[topic]
            starts = [i.started for i in system.instances.get(publisher, [])
                      if i.started <= arrival]
            begin = max([rec_start, *starts[-1:]])
            # a topic with several publishers: the matched line that counts all those alive
            # (which one a line is about cannot be told)
            count = sum(_alive(system, n, arrival) for n in _PUBLISHERS.get(topic, ())) or 1
            matched = system.last_match(topic, begin, count)
            if matched is None or arrival < matched + MATCH_MARGIN:
                continue
            if _killed_soon_after(system, publisher, arrival):
                continue   # a reliable writer killed mid-delivery cannot resend to every reader
            key = _message_key(topic, msg)
            if have[key] > 0:
                have[key] -= 1
            else:
                lost += 1
        losses[topic] = lost
    return losses


# ---------------------------------------------------------------------------
# the cases: inject, observe, judge (test_faults.py asserts, bench_faults.py prints)
# ---------------------------------------------------------------------------

RECOVERY_TIMEOUT = 25.0   # [s] for a swing-up after a fault that drops the arm
JUDGE_AFTER = 3.0         # [s] the arm must be upright this long after the fault ended


@dataclass
class CaseResult:
    """One fault: what was injected, what the nodes did, and what held."""

    name: str
    injected: str
    count: int
    did: str = ''
    upright_after: bool | None = None   # upright over [end + 3 s, end + 4 s]
    recovered_s: float | None = None    # end of the fault to upright (held 1 s)
    bad_commands: int = 0               # commands mpc_node sent that were not finite/bounded
    ok: bool = True                     # the node did what it must (counts, states)
    window: tuple[float, float] = (0.0, 0.0)
    lost: int | None = None             # messages missing from the bag (bag_losses)
    max_error: float | None = None      # largest angle error in the judged second [rad]
    counts: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def line(self) -> str:
        """One line for the fault matrix."""
        up = {True: 'yes', False: 'NO', None: '-'}[self.upright_after]
        if self.max_error is not None:
            up += f' (max error {self.max_error:.2f} rad)'
        rec = ('' if self.recovered_s is None
               else f' (upright again after {self.recovered_s:.1f} s)')
        lost = '-' if self.lost is None else str(self.lost)
        flag = '' if self.ok else '  << FAILED'
        if self.notes:
            flag += ('  << ' if self.ok else ': ') + '; '.join(self.notes)
        return (f'{self.name:<34} | {self.injected:<38} | x{self.count:<4} | {self.did} | '
                f'bad commands {self.bad_commands} | upright +3 s: {up}{rec} | '
                f'lost in bag: {lost}{flag}')


def _ints(values: dict[str, str]) -> dict[str, int]:
    out = {}
    for k, v in values.items():
        try:
            out[k] = int(v)
        except ValueError:
            pass
    return out


def _delta(before: dict[str, str], after: dict[str, str]) -> dict[str, int]:
    b, a = _ints(before), _ints(after)
    return {k: a[k] - b.get(k, 0) for k in a if a[k] != b.get(k, 0)}


def _judge(system: FaultSystem, res: CaseResult, end: float, recover: bool = False) -> None:
    """Wait for and fill in upright_after (and recovered_s when the arm was dropped)."""
    if recover:
        t = system.wait_upright(RECOVERY_TIMEOUT, since=end)
        res.recovered_s = None if t is None else t - end
        if t is None:
            res.notes.append(system.describe(f'not upright within {RECOVERY_TIMEOUT:g} s'))
    left = end + JUDGE_AFTER + 1.0 - time.monotonic()
    if left > 0:
        time.sleep(left)
    res.upright_after = system.witness.upright_over(end + JUDGE_AFTER, end + JUDGE_AFTER + 1.0)
    res.max_error = system.witness.max_error(end + JUDGE_AFTER, end + JUDGE_AFTER + 1.0)
    res.window = (res.window[0], end + JUDGE_AFTER + 1.0)


def _level_seen(system: FaultSystem, name: str, level: int, t0: float, t1: float) -> bool:
    return any(st.level == bytes([level]) for _, st in system.witness.statuses(name, t0, t1))


def measurement_case(system: FaultSystem, fault: MeasurementFault) -> CaseResult:
    """Replace `burst` relayed measurements by the bad ones; judge the controller."""
    before = system.mpc_values()
    t0 = time.monotonic()
    n = system.witness.replace_next(fault.make, fault.burst)
    end = time.monotonic()
    res = CaseResult(fault.name, f'/joint_states {fault.kind or "accepted"}', n,
                     window=(t0, end))
    d = _delta(before, system.settled(end))
    res.counts = d
    rejected = d.get(f'rejected_{fault.kind}', 0) if fault.kind else d.get('rejected_total', 0)
    res.did = (f'rejected {fault.kind} +{rejected}' if fault.kind
               else f'accepted (rejected +{rejected})')
    res.did += f', coast solves +{d.get("coast_solves", 0)}'
    if fault.kind is None:
        res.ok = rejected == 0
    else:
        warn = _level_seen(system, MEASUREMENT_DIAG_NAME, 1, t0, time.monotonic())
        res.ok = rejected == n and d.get('coast_solves', 0) >= 1 and warn
        if not warn:
            res.notes.append('no WARN status')
    _judge(system, res, end)
    res.bad_commands = system.bad_commands(t0, res.window[1])
    if rejected != (n if fault.kind else 0):
        res.notes.append(f'counted {rejected} of {n}')
    return res


def quiet_case(system: FaultSystem) -> CaseResult:
    """Inject nothing, judge the same way: the baseline the fault cases compare with."""
    before = system.mpc_values()
    t0 = time.monotonic()
    res = CaseResult('baseline: nothing injected', '-', 0, window=(t0, t0))
    _judge(system, res, t0)
    d = _delta(before, system.mpc_values())
    res.counts = d
    res.did = (f'rejected +{d.get("rejected_total", 0)}, coast solves '
               f'+{d.get("coast_solves", 0)}')
    res.bad_commands = system.bad_commands(t0, res.window[1])
    return res


def flood_case(system: FaultSystem, n: int = 200, rate_hz: float = 1000.0) -> CaseResult:
    """Publish n NaN measurements at rate_hz on top of the real ones (the queue is depth 1)."""
    before = system.mpc_values()
    template = system.witness.messages(JOINT_STATES)[-1][1]
    bad = _with(position=lambda m: [math.nan, math.nan])(template)
    t0 = time.monotonic()
    for _ in range(n):
        system.witness.relay_pub.publish(bad)
        time.sleep(1.0 / rate_hz)
    end = time.monotonic()
    res = CaseResult('flood of NaN measurements', f'extra /joint_states at {rate_hz:g} Hz', n,
                     window=(t0, end))
    d = _delta(before, system.settled(end))
    res.counts = d
    res.did = (f'rejected nonfinite +{d.get("rejected_nonfinite", 0)} (the rest replaced in '
               f'the depth-1 queue), coast solves +{d.get("coast_solves", 0)}')
    res.ok = d.get('rejected_nonfinite', 0) >= 1 and system.node('mpc_node').alive()
    _judge(system, res, end)
    res.bad_commands = system.bad_commands(t0, res.window[1])
    return res


def gap_case(system: FaultSystem, seconds: float, max_gap: float) -> CaseResult:
    """Relay no measurement for `seconds`: coast; past max_gap stop, ERROR, then resume."""
    before = system.mpc_values()
    t0 = time.monotonic()
    n = system.witness.drop_for(seconds)
    end = time.monotonic()
    long = seconds > max_gap
    res = CaseResult(f'no measurement for {seconds:g} s', 'measurements dropped', n,
                     window=(t0, end))
    d = _delta(before, system.settled(end))
    res.counts = d
    coasts = d.get('coast_solves', 0)
    if long:
        # stopped: no command from a period after mpc_node reported ERROR to the gap's end
        errors = [t for t, st in system.witness.statuses(MEASUREMENT_DIAG_NAME, t0, end)
                  if st.level == bytes([2])]
        period = 1.0 / system.settings.rate_hz
        quiet = ([m for t, m in system.witness.messages(COMMANDS, errors[0] + period, end)]
                 if errors else [])
        error = bool(errors)
        res.did = (f'coasted ({coasts} solves), then stopped: {len(quiet)} commands after the '
                   f'gap, ERROR {"reported" if error else "MISSING"}, resumed '
                   f'(re-initialised +{d.get("resets_resume", 0)})')
        res.ok = (not quiet and error and d.get('outages', 0) == 1
                  and d.get('resets_resume', 0) == 1)
        _judge(system, res, end, recover=True)
    else:
        res.did = f'coasted on the prediction ({coasts} solves), outages +{d.get("outages", 0)}'
        res.ok = coasts >= 1 and d.get('outages', 0) == 0
        _judge(system, res, end)
    res.bad_commands = system.bad_commands(t0, res.window[1])
    return res


def command_case(system: FaultSystem) -> CaseResult:
    """Send each bad torque command once among mpc_node's; sim_node must reject or clip."""
    before = system.sim_values()
    t0 = time.monotonic()
    for _, data, _ in COMMAND_FAULTS:
        system.witness.publish_command(data)
        time.sleep(0.05)
    end = time.monotonic()
    res = CaseResult('bad torque commands to sim_node', ', '.join(n for n, _, _ in COMMAND_FAULTS),
                     len(COMMAND_FAULTS), window=(t0, end))
    want = Counter(key for _, _, key in COMMAND_FAULTS)
    d = system.wait_sim(before, lambda d: all(d.get(k, 0) >= v for k, v in want.items()))
    res.counts = d
    res.did = ', '.join(f'{k} +{d.get(k, 0)}' for k in want)
    res.ok = all(d.get(k, 0) == v for k, v in want.items())
    if not res.ok:
        res.notes.append(f'sim counted {d}')
    truth = system.witness.messages(GROUND_TRUTH, t0)
    if not all(all(math.isfinite(v) for v in (*m.position, *m.velocity)) for _, m in truth):
        res.ok = False
        res.notes.append('non-finite plant state')
    _judge(system, res, end)
    res.bad_commands = system.bad_commands(t0, res.window[1],
                                           injected=[c for _, c, _ in COMMAND_FAULTS])
    return res


def reset_case(system: FaultSystem) -> CaseResult:
    """Call the sim's ~/reset: the arm is back at x0; the controller must notice the jump."""
    before = system.mpc_values()
    truth = system.witness.messages(GROUND_TRUTH)
    moved = bool(truth) and max(abs(v) for v in truth[-1][1].position[:2]) > 1.0
    t0 = time.monotonic()
    reply = system.witness.call_reset()
    end = time.monotonic()
    res = CaseResult('sim_node ~/reset', 'std_srvs/Trigger', 1, window=(t0, end))
    # the jump is re-initialised at the third outlier: the counts are final then
    d = (system.wait_mpc(before, lambda d: d.get('resets_jump', 0) >= 1) if moved
         else _delta(before, system.settled(end)))
    res.counts = d
    res.did = (f'rejected outlier +{d.get("rejected_outlier", 0)}, then re-initialised '
               f'(jump +{d.get("resets_jump", 0)}), swung up again')
    res.ok = bool(reply and reply.success) and (d.get('resets_jump', 0) == 1 or not moved)
    if not moved:
        res.notes.append('the arm was near x0 already: no jump to detect')
    _judge(system, res, end, recover=True)
    res.bad_commands = system.bad_commands(t0, res.window[1])
    return res


def mpc_restart_case(system: FaultSystem, command_timeout: float) -> CaseResult:
    """SIGKILL mpc_node mid-run, start it again: zero torque meanwhile, then a new swing-up."""
    before = system.sim_values()
    t0 = time.monotonic()
    system.kill('mpc_node', signal.SIGKILL)
    # the sim reports its timeout; the samples it publishes from then on carry zero torque
    d = system.wait_sim(before, lambda d: d.get('timeouts', 0) >= 1)
    t_timeout = time.monotonic()
    late = _wait_messages(system, GROUND_TRUTH, t_timeout, 3)
    zero = len(late) >= 3 and all(abs(v) == 0.0 for _, m in late for v in m.effort)
    t_start = time.monotonic()
    system.start('mpc_node')
    first = _first(system, COMMANDS, t_start, 30.0)
    end = first if first is not None else time.monotonic()
    res = CaseResult('mpc_node SIGKILL + restart', 'SIGKILL, start again', 1, window=(t0, end))
    res.counts = d
    res.did = (f'sim: timeout +{d.get("timeouts", 0)}, zero torque {"yes" if zero else "NO"}; '
               f'new mpc_node commanding {end - t_start:.1f} s after its start')
    res.ok = zero and d.get('timeouts', 0) >= 1 and first is not None
    _judge(system, res, end, recover=True)
    res.bad_commands = system.bad_commands(t0, res.window[1])
    return res


def sim_restart_case(system: FaultSystem) -> CaseResult:
    """SIGKILL sim_node under a running mpc_node, start it again: ERROR, then a resume."""
    before = system.mpc_values()
    t0 = time.monotonic()
    system.kill('sim_node', signal.SIGKILL)
    t_start = time.monotonic()
    system.start('sim_node')
    first = _first(system, GROUND_TRUTH, t_start, 30.0)
    end = first if first is not None else time.monotonic()
    res = CaseResult('sim_node SIGKILL + restart', 'SIGKILL, start again', 1, window=(t0, end))
    d = system.wait_mpc(before, lambda d: d.get('resets_resume', 0) >= 1)
    res.counts = d
    error = _level_seen(system, MEASUREMENT_DIAG_NAME, 2, t0, time.monotonic())
    res.did = (f'mpc: stopped (outages +{d.get("outages", 0)}, ERROR '
               f'{"reported" if error else "MISSING"}), re-initialised on the new sim '
               f'(+{d.get("resets_resume", 0)}), swung up again')
    res.ok = error and d.get('resets_resume', 0) == 1 and first is not None
    _judge(system, res, end, recover=True)
    res.bad_commands = system.bad_commands(t0, res.window[1])
    return res


def _wait_messages(system: FaultSystem, topic: str, since: float, count: int,
                   timeout: float = SETTLE_TIMEOUT) -> list[tuple[float, Any]]:
    """Wait until `count` messages on topic arrived since `since`; those (fewer on timeout)."""
    end = time.monotonic() + timeout
    while True:
        found = system.witness.messages(topic, since)
        if len(found) >= count or time.monotonic() > end:
            return found[:count]
        time.sleep(0.05)


def _first(system: FaultSystem, topic: str, since: float, timeout: float) -> float | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        found = system.witness.messages(topic, since)
        if found:
            return found[0][0]
        time.sleep(0.05)
    return None


def solver_case(system: FaultSystem, name: str, injected: str, seconds: float,
                recover_window: bool = False) -> CaseResult:
    """Run a system whose mpc_node was started with a solver fault; count what it did."""
    t0 = time.monotonic()
    time.sleep(seconds)
    end = time.monotonic()
    res = CaseResult(name, injected, 0, window=(t0, end))
    st = system.witness.statuses(DIAG_NAME, t0, end)
    fallbacks = sum(1 for _, s in st if s.level != bytes([0])
                    and ('fallback' in s.message or 'cannot control' in s.message))
    warn = sum(1 for _, s in st if s.level == bytes([1]))
    error = sum(1 for _, s in st if s.level == bytes([2]))
    values = system.controller_values()
    res.count = int(values.get('solver_failures', 0))
    statuses = sorted({kv.value for _, s in st for kv in s.values if kv.key == 'solver_status'})
    res.did = (f'{len(st)} solves, {fallbacks} fallbacks ({warn} WARN: previous plan, '
               f'{error} ERROR: no plan yet), statuses {statuses}')
    res.ok = system.node('mpc_node').alive() and fallbacks >= 1
    if recover_window:
        injected_at = [t for t, s in st if 'Injected' in s.message]
        if injected_at:
            last = injected_at[-1]
            after = [s for t, s in st if t > last]
            ok_after = sum(1 for s in after if s.level == bytes([0]))
            res.did += f'; {ok_after} of {len(after)} solves OK afterwards'
            res.ok = res.ok and ok_after >= 1
            res.window = (injected_at[0], last)
            _judge(system, res, last, recover=True)
    res.bad_commands = system.bad_commands(t0, res.window[1])
    return res


def bag_state(bag: Path) -> tuple[bool, str, dict[str, int]]:
    """Return (readable or absent, what was found, topic counts) of a bag folder."""
    from arm2dof_mpc.runs.bag import read_messages, topic_counts
    from arm2dof_mpc.errors import BagError

    if not bag.exists():
        return True, 'no bag folder (stopped before it was created)', {}
    try:
        counts = topic_counts(bag)
        seen = {t: len(v) for t, v in read_messages(bag).items()}
    except BagError as exc:
        return False, f'UNREADABLE: {exc}', {}
    if seen != counts:
        return False, f'metadata counts {counts} but {seen} messages inside', counts
    return True, f'opens, {sum(counts.values())} messages decode', counts


def recorder_signal_case(system: FaultSystem, delay: float, sig: int) -> CaseResult:
    """Start a recorder next to the running nodes, send sig after `delay` s; judge the bag."""
    from arm2dof_mpc.ros.recorder import parse_counts

    name = f'bag-{signal.Signals(sig).name}-{delay:g}s'
    child = system.start_recorder(name, wait=False)
    time.sleep(delay)  # the moment of the signal is what the case varies
    t0 = time.monotonic()
    code = system.stop_recorder(sig)
    res = CaseResult(f'recorder {signal.Signals(sig).name} after {delay:g} s',
                     f'{signal.Signals(sig).name} to the recorder', 1, window=(t0, t0))
    readable, found, counts = bag_state(system.bag)
    printed = parse_counts(child.output())
    match = not counts or printed == counts
    res.did = f'exit {code}, bag {found}' + ('' if match else f'; printed {printed}')
    res.ok = readable and match and code == 0
    res.lost = 0 if match else sum(abs(printed.get(t, 0) - n) for t, n in counts.items())
    if not res.ok:
        res.notes.append(found)
    return res


@dataclass
class SignalledStart:
    """One start of `arm2dof record` stopped by a signal `delay` s after it was started."""

    delay: float                 # [s] start to signal
    sig: int
    sigint_ignored: bool         # started from a launcher that ignores SIGINT
    code: int | None             # exit status (None: still running at the hard timeout)
    ended_s: float | None        # [s] signal to exit (None: it did not end)
    reached: str                 # how far it got: 'no bag', 'bag' (created), 'ready'
    bag_ok: bool                 # no bag folder, or one that opens with metadata.yaml
    bag: str                     # what was found
    printed: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        """One line for a report."""
        end = 'DID NOT END' if self.ended_s is None else f'ended {self.ended_s * 1e3:6.0f} ms'
        ign = ' (SIGINT ignored by the launcher)' if self.sigint_ignored else ''
        return (f'{signal.Signals(self.sig).name:<7} after {self.delay * 1e3:5.0f} ms{ign}: '
                f'{end} after it, exit {self.code}, reached {self.reached}, bag {self.bag}')


def signal_recorder_start(out: Path, name: str, env: Mapping[str, str], delay: float,
                          sig: int, sigint_ignored: bool = False,
                          hard_timeout: float = STOP_TIMEOUT) -> SignalledStart:
    """
    Start `arm2dof record --out out/name`, send sig after `delay` s, wait for its end.

    Started as the package starts its own processes (processes.ChildProcess with
    hold_signals). `sigint_ignored`: the launcher ignores SIGINT while it starts the child,
    as a process that a non-interactive shell ran in the background (`cmd &`) does; the
    child inherits that. The time from the signal to the exit is measured here; the hard
    timeout only bounds the wait (then SIGKILL).
    """
    from arm2dof_mpc.ros.recorder import parse_counts

    bag = out / name
    argv = [script('arm2dof'), 'record', '--out', str(bag)]
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if sigint_ignored else None
    try:
        child = ChildProcess('record', argv, env, out / f'{name}.log', hold_signals=True)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    time.sleep(delay)  # the moment of the signal is what the case varies
    t_signal = time.monotonic()
    child.send(sig)
    code = child.wait(hard_timeout)
    ended = time.monotonic() - t_signal if code is not None else None
    if code is None:
        child.kill()
        child.popen.wait()
    child.close()
    log = child.output()
    reached = 'ready' if READY_LINE in log else ('bag' if bag.exists() else 'no bag')
    readable, found, counts = bag_state(bag)
    if bag.exists() and not (bag / 'metadata.yaml').is_file():
        readable, found = False, 'no metadata.yaml: ' + found
    printed = parse_counts(log)
    if counts and printed != counts:
        readable, found = False, f'{found}; the recorder printed {printed}'
    return SignalledStart(delay, sig, sigint_ignored, code, ended, reached, readable, found,
                          printed, counts)


def recorder_path_cases(existing_bag: Path, root: Path
                        ) -> list[tuple[str, Path, Callable[[Path], None] | None]]:
    """(label, --out path, prepare) of every output path the recorder must refuse."""
    return [
        ('an existing bag', existing_bag, None),
        ('an existing empty folder', root / 'empty', lambda p: p.mkdir()),
        ('a path below a file', root / 'file' / 'bag', lambda p: p.parent.write_text('x')),
        ('a 300-character name', root / ('b' * 300), None),
        ('a folder it cannot create', Path('/proc/arm2dof_bag'), None),
    ]


def recorder_path_case(system: FaultSystem, label: str, out: Path,
                       prepare: Callable[[Path], None] | None = None) -> CaseResult:
    """Start `arm2dof record --out out` where it must refuse; one line, nothing overwritten."""
    if prepare is not None:
        prepare(out)
    before = _tree(out)
    argv = [script('arm2dof'), 'record', '--out', str(out)]
    child = ChildProcess('record-path', argv, system.env, system.out / 'record-path.log')
    code = child.wait(60.0)
    if code is None:
        child.stop(signal.SIGINT, STOP_TIMEOUT)
    child.close()
    lines = [ln for ln in child.output().strip().splitlines() if ln.strip()]
    res = CaseResult(f'recorder --out {label}', 'bad output path', 1)
    untouched = _tree(out) == before
    res.did = f'exit {code}: ' + (lines[0][:90] if lines else '(no output)')
    res.ok = code == 2 and len(lines) == 1 and untouched
    if not untouched:
        res.notes.append('the existing folder changed')
    if len(lines) != 1:
        res.notes.append(f'{len(lines)} lines of output')
    res.lost = 0 if untouched else None
    return res


def _tree(path: Path) -> dict[str, bytes] | None:
    """Return relative path -> content of every file below path (None if absent)."""
    try:
        if path.is_file():
            return {'': path.read_bytes()}
        if not path.is_dir():
            return None
        return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob('*'))
                if p.is_file()}
    except OSError:
        return None


def rss_kib(pid: int) -> int | None:
    """Return the resident set size of a process [KiB] (None once it has ended)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None
