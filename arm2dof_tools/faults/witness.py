# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The witness: an in-process node that relays, injects and records what arrives.

mpc_node listens on RELAY_TOPIC instead of /joint_states; the witness relays every sim
measurement there, so a fault can replace real measurements by bad ones or drop them (the
controller must coast). It publishes extra measurements and commands, calls the sim's
~/reset, and keeps every message of the watched topics with its arrival time, to judge
afterwards (the arm upright, the commands mpc_node sent).
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from typing import Any, Callable, Sequence

from arm2dof_mpc.control import model
from arm2dof_mpc.ros.probe_node import ProbeNode
from arm2dof_mpc.ros.processes import DDS_ENV
from arm2dof_mpc.topics import (COMMANDS, DIAGNOSTICS, ESTIMATED_STATE, GROUND_TRUTH,
                                JOINT_STATES, PREDICTED_TRAJECTORY, SIM_NODE)
from arm2dof_tools.faults.catalogue import is_upright
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

__all__ = ['Witness', 'RELAY_TOPIC']

RELAY_TOPIC = '/fault/joint_states'   # what mpc_node listens to in the fault runs


class Witness(ProbeNode):
    """Relay, injector and recorder of what arrives, on a background executor thread."""

    def __init__(self, domain_id: int, target: Sequence[float], relay: bool = True) -> None:
        super().__init__('arm2dof_fault_witness', domain_id,
                         env=dict(DDS_ENV, ROS_DOMAIN_ID=str(domain_id)))
        self.target = np.asarray(target, float)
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
        super().close()


def _arrival(entry: tuple[float, Any]) -> float:
    return entry[0]
