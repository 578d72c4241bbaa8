# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The bare reference of the latency benchmark: two minimal rclpy processes, no computation.

    python -m arm2dof_tools.bare_relay sim SECONDS [RATE_HZ]   # JointState at 10 Hz
    python -m arm2dof_tools.bare_relay relay          # answers each with a Float64MultiArray

`sim` publishes on /joint_states with sim_node's QoS and measures, as sim_node does, the
newest sample's stamp to the arrival of a command; at the end it prints one JSON line
{"latency_ms": [...]}. `relay` subscribes with mpc_node's QoS and publishes [0, 0] on
/effort_controller/commands at once: what is left is the transport and rclpy.
"""

from __future__ import annotations

import json
import sys
import time

from arm2dof_mpc.ros.messages import arrays_to_joint_state, torque_to_command
from arm2dof_mpc.ros.node_common import output_qos, sample_qos
from arm2dof_mpc.ros.stop_flag import install_stop_handlers, stop_requested
from arm2dof_mpc.topics import COMMANDS, JOINT_STATES
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

READY = 'bare relay ready'


class BareSim(Node):
    """Samples at rate_hz; the latency of the answers."""

    def __init__(self, rate_hz: float = 10.0) -> None:
        super().__init__('bare_sim')
        self.pub = self.create_publisher(JointState, JOINT_STATES, sample_qos())
        self.create_subscription(Float64MultiArray, COMMANDS, self.command_callback, 10)
        self.sample_ns: int | None = None
        self.latency_ms: list[float] = []
        self.create_timer(1.0 / rate_hz, self.tick_callback)

    def tick_callback(self) -> None:
        """Publish a sample stamped now."""
        now = self.get_clock().now().nanoseconds
        self.pub.publish(arrays_to_joint_state(np.zeros(4), np.zeros(2), now))
        self.sample_ns = now

    def command_callback(self, msg: Float64MultiArray) -> None:
        """Newest sample stamp to this answer's arrival [ms]."""
        if self.sample_ns is not None:
            self.latency_ms.append((self.get_clock().now().nanoseconds - self.sample_ns) * 1e-6)


class BareRelay(Node):
    """Answers every sample at once."""

    def __init__(self) -> None:
        super().__init__('bare_relay')
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.create_publisher(Float64MultiArray, COMMANDS, output_qos())
        self.create_subscription(JointState, JOINT_STATES, self.state_callback, qos)

    def state_callback(self, msg: JointState) -> None:
        """Publish [0, 0] at once."""
        self.pub.publish(torque_to_command(np.zeros(2)))


def main(argv: list[str]) -> int:
    """Run `sim SECONDS [RATE_HZ]` or `relay` until the time is up or SIGINT/SIGTERM."""
    install_stop_handlers()
    rclpy.init()
    if argv[0] == 'sim':
        node = BareSim(float(argv[2]) if len(argv) > 2 else 10.0)
    else:
        node = BareRelay()
    print(READY, flush=True)
    end = time.monotonic() + (float(argv[1]) if argv[0] == 'sim' else 1e9)
    try:
        while rclpy.ok() and not stop_requested() and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if argv[0] == 'sim':
            print(json.dumps({'latency_ms': node.latency_ms}), flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
