# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""sim_node: the simulated arm as a ROS 2 node (noisy /joint_states, ground truth, torques in)."""

from __future__ import annotations

from collections import deque
from typing import Any, Sequence

from arm2dof_mpc.errors import MessageError
from arm2dof_mpc.ros.live_params import parameters_callback
from arm2dof_mpc.ros.markers import sim_markers
from arm2dof_mpc.ros.messages import arrays_to_joint_state, command_to_torque, ns_to_stamp
from arm2dof_mpc.ros.node_common import (declare_settings, IdleTask, LogThrottle, output_qos,
                                         sample_qos, spin_node)
from arm2dof_mpc.ros.publisher_watch import CHECK_PERIOD, TopicWatch
from arm2dof_mpc.sim.plant import make_plant, plant_arm
from arm2dof_mpc.topics import (COMMANDS, DIAGNOSTICS, GROUND_TRUTH, JOINT_STATES, MPC_NODE,
                                SIM_COUNTERS, SIM_DIAG_NAME, SIM_NODE, SIM_READY)
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

__all__ = ['SimNode', 'main']
DIAG_PERIOD = 1.0  # [s] how often the sim reports its counters on /diagnostics
# [s] a sample this late after the instant the plant was integrated to takes the state along
# the slope over this interval past it (then integrates exactly)
AHEAD_SLOPE_S = 0.002
LATENCY_WINDOW = 20000  # commands kept for the latency statistics (over half an hour at 10 Hz)


class SimNode(Node):
    """Owns the Plant; integrates it on the wall clock under the zero-order-held command."""

    def __init__(self) -> None:
        super().__init__(SIM_NODE)
        self.settings = declare_settings(self, 'sim')
        s = self.settings
        self.plant = make_plant(s)
        self.timeout_ns = int(s.plant.command_timeout * 1e9)
        self.period_ns = int(round(1e9 / s.timing.rate_hz))
        self.counts = dict.fromkeys(SIM_COUNTERS, 0)
        # latency: stamp of the latest published sample to the arrival of a valid command [ms]
        self.latencies: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self.sample_ns: int | None = None
        self.throttle = LogThrottle(period=5.0)
        # with history for a late-matching recorder; the controller subscribes VOLATILE
        self.meas_pub = self.create_publisher(JointState, JOINT_STATES, sample_qos())
        self.truth_pub = self.create_publisher(JointState, GROUND_TRUTH, sample_qos())
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, output_qos())
        # with history like the samples: a recorder matched late still gets every pose
        self.marker_pub = self.create_publisher(MarkerArray, '~/markers', sample_qos())
        self.arm = plant_arm(s)  # the true arm (plant.* where set) for the markers
        self.command_sub = self.create_subscription(
            Float64MultiArray, COMMANDS, self.command_callback, 10)
        # a second command publisher, from the graph on a timer of its own
        self.publisher_watch = TopicWatch(self, self.command_sub, preferred=MPC_NODE, period=None)
        self.reset_srv = self.create_service(Trigger, '~/reset', self.reset_callback)
        self.sim_ns = self._now_ns()     # the plant state is the true state at this instant
        # (plant snapshot, sim_ns, (t, x, slope) there) before integrating ahead
        self._ahead: tuple | None = None
        self.command_ns: int | None = None  # arrival of the last valid command
        self._truth: tuple | None = None  # (x, u, stamp) of the sample not yet published
        self.timer = self.create_timer(1.0 / s.sensor_rate, self.tick_callback)
        # the objects can move at run time (markers; the bag's clearance reads them back)
        self.add_on_set_parameters_callback(parameters_callback(self, 'sim'))
        # the graph check and the counters once a second, in the idle time after a command
        self.idle_tasks = [IdleTask(self, CHECK_PERIOD, self.publisher_watch.check),
                           IdleTask(self, DIAG_PERIOD, self.diag_callback)]
        self.get_logger().info(
            f'{SIM_READY} {s.sensor_rate:g} Hz from x0 = {list(s.problem.initial_state)}, '
            f'noise std {list(s.plant.noise_std)}, seed {s.plant.seed}, command timeout '
            f'{s.plant.command_timeout:g} s, physics {s.plant.plant_engine}' + _mismatch(s))

    # ---- time ----
    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _advance_to(self, t_ns: int) -> None:
        """Integrate the plant under the held torque up to t_ns, zeroing it on a timeout."""
        if self.command_ns is not None:
            deadline = self.command_ns + self.timeout_ns
            if deadline <= t_ns:
                self._integrate(deadline)
                self.plant.set_torque(np.zeros(2))
                self.command_ns = None
                self.counts['timeouts'] += 1
                self.get_logger().warning(
                    f'no valid command for {self.settings.plant.command_timeout:g} s: '
                    'applying zero torque')
        self._integrate(t_ns)

    def _integrate(self, t_ns: int) -> None:
        if t_ns < self.sim_ns and self._ahead is not None:
            # integrated ahead (see _integrate_ahead) past a new event: back to the snapshot
            snap, self.sim_ns, _ = self._ahead
            self.plant.restore(snap)
        self._ahead = None
        if t_ns <= self.sim_ns:
            return
        try:
            self.plant.advance((t_ns - self.sim_ns) * 1e-9)
        except FloatingPointError as exc:  # cannot happen with saturated torques; stay sane
            self.get_logger().error(f'{exc}; resetting the arm to x0')
            self.plant.reset()
            self.command_ns = None
        self.sim_ns = t_ns

    # ---- callbacks ----
    def tick_callback(self) -> None:
        """Sample: integrate up to now, publish the noisy state; the true one after."""
        now = self._now_ns()
        line = self._ahead[2] if self._ahead is not None else None
        late_s = (now - line[0]) * 1e-9 if line is not None else -1.0
        if 0.0 <= late_s <= AHEAD_SLOPE_S:
            # integrated while idle up to the instant due (_integrate_ahead): the state now
            # along its slope from there (within ~1e-4 of the integrated one for 2 ms, far
            # below the noise) goes out at once; integrating the timer's lateness first held
            # the message up by 0.5 ms. The plant is integrated up to now right after.
            u = self.plant.u.copy()
            self.meas_pub.publish(arrays_to_joint_state(
                self.plant.measure(line[1] + line[2] * late_s), u, now))
            self._advance_to(now)
        else:
            self._advance_to(now)    # (a command timeout on the way zeroes the torque)
            u = self.plant.u.copy()
            self.meas_pub.publish(arrays_to_joint_state(self.plant.measure(), u, now))
        self._publish_truth()   # the previous sample's, if no command came after it
        # while commands come, the true state and markers of this sample go out after the
        # next one (or at the next sample): built here they held its callback up by ~0.7 ms
        self._truth = (self.plant.x.copy(), u, now)
        if self.command_ns is None:
            self._publish_truth()
        self.sample_ns = now
        self.counts['samples'] += 1

    def _publish_truth(self) -> None:
        """Publish the ground truth and markers of the last sample (once)."""
        if self._truth is None:
            return
        x, u, stamp_ns = self._truth
        self._truth = None
        self.truth_pub.publish(arrays_to_joint_state(x, u, stamp_ns))
        self.marker_pub.publish(sim_markers(x, self.arm, self.settings.obstacles,
                                            ns_to_stamp(stamp_ns)))

    def command_callback(self, msg: Float64MultiArray) -> None:
        """Apply a valid command from its arrival on (zero-order hold); reject a bad one."""
        now = self._now_ns()
        try:
            u = command_to_torque(msg)
        except MessageError as exc:
            self.counts[f'rejected_{exc.kind}'] += 1
            if self.throttle.ready(exc.kind, now):
                self.get_logger().warning(
                    f'rejected command ({exc}); {self.counts[f"rejected_{exc.kind}"]} so far, '
                    'keeping the last valid one')
            return
        self._advance_to(now)
        before = self.plant.saturations
        self.plant.set_torque(u)
        if self.plant.saturations > before:
            self.counts['saturated'] += 1
            if self.throttle.ready('saturated', now):
                self.get_logger().warning(
                    f'command {list(u)} beyond tau_max = {self.settings.problem.tau_max:g} N m: '
                    f'saturated ({self.counts["saturated"]} so far)')
        if self.command_ns is None and self.counts['commands'] > 0:
            self.get_logger().info('valid commands again')
        self.command_ns = now
        self.counts['commands'] += 1
        if self.sample_ns is not None:
            self.latencies.append((now - self.sample_ns) * 1e-6)
        self._publish_truth()
        self._integrate_ahead()
        for task in self.idle_tasks:
            task.idle(now)

    def _integrate_ahead(self) -> None:
        """
        Integrate now, while idle, up to the next sample's instant under the torque just applied.

        The sample then takes the state at the instant it is taken along the slope from
        there (AHEAD_SLOPE_S on) without integrating first (integrating the period took ~1 ms
        between the stamp and the message). A command or reset before that instant rolls the
        plant back to the snapshot (_integrate).
        """
        wait_ns = self.timer.time_until_next_call()
        # None or huge when the timer is cancelled (shutting down): nothing to integrate
        if wait_ns is None or self.command_ns is None or not 0 < wait_ns <= self.period_ns:
            return
        t_next = self._now_ns() + int(wait_ns)
        if self.command_ns + self.timeout_ns <= t_next:  # the timeout comes first
            return
        snapshot = (self.plant.snapshot(), self.sim_ns)
        self._integrate(t_next)
        x_next, at_next = self.plant.x.copy(), self.plant.snapshot()
        self.plant.advance(AHEAD_SLOPE_S)
        slope = (self.plant.x - x_next) / AHEAD_SLOPE_S
        self.plant.restore(at_next)
        self._ahead = (*snapshot, (t_next, x_next, slope))

    def reset_callback(self, request: Trigger.Request, response: Trigger.Response
                       ) -> Trigger.Response:
        """Put the arm back at x0 at rest with zero torque."""
        self._advance_to(self._now_ns())
        self.plant.reset()
        self.command_ns = None
        self.sample_ns = None
        self.counts['resets'] += 1
        response.success = True
        response.message = f'arm reset to x0 = {list(self.settings.problem.initial_state)}'
        self.get_logger().info(response.message)
        return response

    def diag_callback(self) -> None:
        """Report the counters on /diagnostics (WARN: no command in force, a second publisher)."""
        now = self._now_ns()
        st = DiagnosticStatus(name=SIM_DIAG_NAME, hardware_id=SIM_NODE)
        age = '' if self.command_ns is None else f'{(now - self.command_ns) * 1e-6:.1f}'
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self.counts.items()]
        st.values.append(KeyValue(key='command_age_ms', value=age))
        lat = np.asarray(self.latencies, float)
        stats = {'latency_count': str(lat.size)}
        if lat.size:
            stats.update({'latency_last_ms': f'{lat[-1]:.3f}',
                          'latency_median_ms': f'{np.median(lat):.3f}',
                          'latency_p99_ms': f'{np.percentile(lat, 99):.3f}',
                          'latency_max_ms': f'{lat.max():.3f}'})
        st.values += [KeyValue(key=k, value=v) for k, v in stats.items()]
        st.values += [KeyValue(key=k, value=str(v))
                      for k, v in self.publisher_watch.values().items()]
        if self.command_ns is None:
            level, message = ord(DiagnosticStatus.WARN), 'no valid command in force: zero torque'
        else:
            level, message = ord(DiagnosticStatus.OK), 'commanded'
        level, st.message = self.publisher_watch.status(level, message)
        st.level = bytes([level])
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(arr)


def _mismatch(s: Any) -> str:
    """Say which plant-only values make the simulated arm differ from the controller's model."""
    if not s.mismatched:
        return ''
    return '; plant differs from the model: ' + ', '.join(f'{n} = {s.get(n)}'
                                                          for n in s.mismatched)


def main(args: Sequence[str] | None = None) -> int:
    """Console script `sim_node`."""
    return spin_node(SimNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
