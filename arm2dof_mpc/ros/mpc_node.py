# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
mpc_node: the control loop as a ROS 2 node, driven by /joint_states and a watchdog timer.

Each measurement goes to the MeasurementSupervisor, which rejects bad ones and has the
ControlLoop (estimator, MPC, feedback scheme, safe stop) solve on the good ones at rate_hz
(a faster sensor's samples in between are fused without a solve); the watchdog coasts on the
prediction while one is overdue and stops commanding past max_measurement_gap.
"""

from __future__ import annotations

from collections import deque
import math
import time
from typing import Sequence

from arm2dof_mpc.control.loop.control_loop import ControlLoop, LoopSample
from arm2dof_mpc.control.loop.supervisor import (COAST_ON_REJECT_PERIODS, MeasurementSupervisor,
                                                 Solved)
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.control.mpc.controller import MpcStep
from arm2dof_mpc.errors import MessageError
from arm2dof_mpc.ros.live_params import parameters_callback
from arm2dof_mpc.ros.markers import plan_markers
from arm2dof_mpc.ros.messages import (arrays_to_joint_state, ns_to_stamp, read_joint_state,
                                      torque_to_command)
from arm2dof_mpc.ros.node_common import (clock_ns, declare_settings, IdleTask, LogThrottle,
                                         output_qos, spin_node)
from arm2dof_mpc.ros.publisher_watch import CHECK_PERIOD, TopicWatch
from arm2dof_mpc.topics import (COMMANDS, DIAG_KEYS, DIAG_NAME, DIAGNOSTICS, JOINT_NAMES,
                                JOINT_STATES, MEASUREMENT_DIAG_NAME, MPC_NODE, MPC_READY, SIM_NODE)
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from visualization_msgs.msg import MarkerArray

__all__ = ['MpcNode', 'main']

STATS_WINDOW = 100          # solves in the rolling mean / p95 / max
STOPPED_STATUS_PERIOD = 1.0  # [s] how often the ERROR status repeats while not commanding


class MpcNode(Node):
    """
    Messages in and out of a ControlLoop and its MeasurementSupervisor; no control math here.

    The node converts /joint_states, times each solve against the deadline, publishes the
    torque, the estimate, the plan, markers and /diagnostics, and runs the advanced-step
    preparation for the next sample after publishing.
    """

    def __init__(self) -> None:
        super().__init__(MPC_NODE)
        self.settings = declare_settings(self, 'mpc')
        s = self.settings
        t0 = time.perf_counter()
        self.loop = ControlLoop(s)
        self.controller = self.loop.controller
        build_s = time.perf_counter() - t0
        self.deadline_ms = s.timing.deadline * 1e3
        self.period_ns = int(round(1e9 / s.timing.rate_hz))
        self.solve_ms: deque[float] = deque(maxlen=STATS_WINDOW)
        self.deadline_misses = 0
        self.throttle = LogThrottle(period=5.0)
        # bad, missing and jumping measurements (loop/supervisor.py); coasting runs on the timer
        self.supervisor = MeasurementSupervisor.from_settings(self.loop, s)
        self.status_ns: int | None = None  # last measurement status published
        self.stop_reported = False  # the ERROR status went out since commanding stopped
        inj = self.controller.injector
        if inj.count > 0:
            self.get_logger().warning(
                f'TEST HOOK ({inj.ENV}): solves {inj.after + 1} .. '
                f'{inj.after + inj.count} will report failure')
        if inj.delay > 0.0:
            self.get_logger().warning(
                f'TEST HOOK ({inj.ENV}): every solve takes {inj.delay * 1e3:g} ms longer')
        # newest measurement only: a solve never works through a queue of stale samples
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE)
        out = output_qos()   # 100 kept for a reader that lags (a stalled recorder)
        self.command_pub = self.create_publisher(Float64MultiArray, COMMANDS, out)
        self._command = Float64MultiArray(data=[0.0, 0.0])   # refilled for every command
        self.estimate_pub = self.create_publisher(JointState, '~/estimated_state', out)
        self.plan_pub = self.create_publisher(JointTrajectory, '~/predicted_trajectory', out)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, out)
        self.marker_pub = self.create_publisher(MarkerArray, '~/markers', out)
        self.arm = arm_params(s.arm)
        self.state_sub = self.create_subscription(JointState, JOINT_STATES,
                                                  self.joint_state_callback, qos)
        # a second /joint_states publisher, from the graph on a timer of its own
        self.publisher_watch = TopicWatch(self, self.state_sub, preferred=SIM_NODE, period=None)
        self.graph_check = IdleTask(self, CHECK_PERIOD, self.publisher_watch.check)
        self.watchdog = self.create_timer(1.0 / s.timing.rate_hz, self.watchdog_callback)
        # objects, target and weights at run time: re-parameterised, never rebuilt
        self.add_on_set_parameters_callback(parameters_callback(
            self, 'mpc', lambda old, new: self.controller.update(new)))
        self.get_logger().info(
            f'{MPC_READY} ({s.optimiser.solver}, {s.timing.scheme}, N = {s.problem.horizon}, '
            f'dt = {s.problem.dt:g} s, estimator {s.estimation.estimator}, deadline '
            f'{self.deadline_ms:g} ms, built in {build_s:.2f} s)')

    # ------------------------------------------------------------------
    def joint_state_callback(self, msg: JointState) -> None:
        """Check the measurement, estimate, solve, publish the torque; the deadline runs here."""
        t_arrival = time.perf_counter()
        t_ns = clock_ns(self)
        try:
            x, effort, stamp_ns = read_joint_state(msg, JOINT_NAMES)
        except MessageError as exc:
            self.supervisor.reject(exc.kind, str(exc), t_ns)
            self._coast(t_arrival, t_ns, COAST_ON_REJECT_PERIODS)
            return
        try:
            solved = self.supervisor.measurement(x, effort, stamp_ns, t_ns)
        except MessageError:  # counted by the supervisor; solve on the prediction instead
            self._coast(t_arrival, t_ns, COAST_ON_REJECT_PERIODS)
            return
        self._log_events(t_ns)
        if solved is not None:   # None: fused between the solves (a faster sensor)
            self._publish(solved, t_arrival, t_ns)

    def watchdog_callback(self) -> None:
        """Coast on the prediction while a measurement is overdue; ERROR once stopped."""
        self._coast(time.perf_counter(), self.get_clock().now().nanoseconds)

    def _coast(self, t_start: float, now_ns: int, after_periods: float | None = None) -> None:
        """Solve on the prediction if a measurement is overdue; the status when stopped."""
        solved = (self.supervisor.tick(now_ns) if after_periods is None
                  else self.supervisor.tick(now_ns, after_periods))
        self._log_events(now_ns)
        if solved is not None:
            self._publish(solved, t_start, now_ns)
        elif not self.supervisor.commanding and (
                not self.stop_reported or self.status_ns is None
                or now_ns - self.status_ns >= STOPPED_STATUS_PERIOD * 1e9):
            msg = DiagnosticArray(status=[self._measurement_status(now_ns)])
            msg.header.stamp = ns_to_stamp(now_ns)
            self.diag_pub.publish(msg)
            self.stop_reported = True

    def _log_events(self, now_ns: int) -> None:
        """Log what the supervisor noticed (rejects and coasting throttled per kind)."""
        log = self.get_logger()
        for ev in self.supervisor.take_events():
            throttled = ev.key.startswith(('reject-', 'coast'))
            if throttled and not self.throttle.ready(ev.key, now_ns):
                continue
            # one call site per severity: rclpy refuses a site whose severity changes
            if ev.level == 'error':
                log.error(ev.text)
            elif ev.level == 'warn':
                log.warning(ev.text)
            else:
                log.info(ev.text)

    def _publish(self, solved: Solved, t_start: float, now_ns: int) -> None:
        """Publish the torque of a solve, then the rest; then prepare the next sample's plan."""
        self.command_pub.publish(torque_to_command(solved.sample.step.u, self._command))
        solve_ms = (time.perf_counter() - t_start) * 1e3
        sample, stamp_ns = solved.sample, solved.stamp_ns
        step = sample.step
        self.stop_reported = False
        self.supervisor.published(solved, self.get_clock().now().nanoseconds)
        xhat = sample.x_hat
        self.solve_ms.append(solve_ms)
        missed = solve_ms > self.deadline_ms
        if missed:
            self.deadline_misses += 1
            if self.throttle.ready('deadline', now_ns):
                self.get_logger().warn(f'deadline missed: {solve_ms:.1f} ms > '
                                       f'{self.deadline_ms:g} ms')
        if step.fallback and self.throttle.ready('fallback', now_ns):
            self.get_logger().warn(f'solver failed ({step.status}); applying the shifted '
                                   f'previous plan ({self.controller.fallbacks} fallbacks)')
        self.estimate_pub.publish(arrays_to_joint_state(xhat, step.u, stamp_ns))
        self.plan_pub.publish(self._plan_message(step, stamp_ns))
        self.marker_pub.publish(plan_markers(step.X, self.arm, ns_to_stamp(stamp_ns)))
        self.diag_pub.publish(self._diagnostics(step, solve_ms, missed, stamp_ns, now_ns,
                                                solved.coasted, sample))
        # advanced-step: the plan for the next sample, now, off the path sensor -> torque
        prep_s = self.loop.prepare((stamp_ns + self.period_ns) * 1e-9)
        if prep_s is not None and prep_s > self.settings.preparation_time \
                and self.throttle.ready('preparation', now_ns):
            self.get_logger().warn(
                f'preparation took {prep_s * 1e3:.1f} ms > its budget '
                f'{self.settings.preparation_time * 1e3:g} ms '
                f'({self.loop.advanced.preparation_overruns} overruns)')
        self.graph_check.idle(now_ns)   # the graph once a second, away from the samples

    def _measurement_status(self, now_ns: int) -> DiagnosticStatus:
        """Return the measurement status: the supervisor's counters, foreign publishers."""
        level, message = self.publisher_watch.status(*self.supervisor.status(now_ns))
        status = DiagnosticStatus(name=MEASUREMENT_DIAG_NAME, hardware_id='arm2dof',
                                  level=bytes([level]), message=message)
        values = {**self.supervisor.values(now_ns), **self.publisher_watch.values()}
        status.values = [KeyValue(key=k, value=_fmt(v)) for k, v in values.items()]
        self.status_ns = now_ns
        return status

    # ------------------------------------------------------------------
    def _plan_message(self, step: MpcStep, stamp_ns: int) -> JointTrajectory:
        msg = JointTrajectory()
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.joint_names = list(JOINT_NAMES)
        dt = self.settings.problem.dt
        for k, xk in enumerate(step.X):
            if not np.all(np.isfinite(xk)):
                break
            pt = JointTrajectoryPoint()
            pt.positions = [float(xk[0]), float(xk[1])]
            pt.velocities = [float(xk[2]), float(xk[3])]
            if k < len(step.U):
                pt.effort = [float(step.U[k][0]), float(step.U[k][1])]
            sec, frac = divmod(k * dt, 1.0)
            pt.time_from_start = Duration(sec=int(sec), nanosec=int(round(frac * 1e9)))
            msg.points.append(pt)
        return msg

    def _diagnostics(self, step: MpcStep, solve_ms: float, missed: bool, stamp_ns: int,
                     now_ns: int, coasted: bool = False,
                     sample: LoopSample | None = None) -> DiagnosticArray:
        """Return the controller's status (level, message, DIAG_KEYS) and the measurements'."""
        values = self._diag_values(step, solve_ms, stamp_ns, now_ns, sample)
        status = DiagnosticStatus(name=DIAG_NAME, hardware_id='arm2dof')
        status.level, status.message = self._diag_level(step, solve_ms, missed, coasted)
        status.values = [KeyValue(key=k, value=_fmt(values[k])) for k in DIAG_KEYS]
        status.values.append(KeyValue(key='delay_compensation_ms',
                                      value=_fmt(values['delay_compensation_ms'])))
        status.values.append(KeyValue(key='coasted', value=str(coasted).lower()))
        inj = self.controller.injector
        if inj.active:  # TEST HOOK: the failures it made (of solver_failures)
            status.values.append(KeyValue(key='injected_failures', value=str(inj.injected)))
        msg = DiagnosticArray()
        msg.header.stamp = ns_to_stamp(now_ns)
        msg.status = [status, self._measurement_status(now_ns)]
        return msg

    def _diag_values(self, step: MpcStep, solve_ms: float, stamp_ns: int, now_ns: int,
                     sample: LoopSample | None) -> dict:
        window = np.array(self.solve_ms)
        tau_error = sample.tau_error if sample is not None else np.full(2, math.nan)
        return {
            'solve_time_ms': solve_ms,
            'optimizer_ms': step.optimizer_s * 1e3,
            'deadline_ms': self.deadline_ms,
            'deadline_misses': self.deadline_misses,
            'iterations': step.iterations,
            'solver_status': step.status,
            'solve_time_mean_ms': float(window.mean()),
            'solve_time_p95_ms': float(np.percentile(window, 95)),
            'solve_time_max_ms': float(window.max()),
            'fallbacks': self.controller.fallbacks,
            'solver_failures': self.controller.failures,
            'measurement_age_ms': (now_ns - stamp_ns) * 1e-6,
            'measurement_stamp': stamp_ns,  # integer nanoseconds (a float loses them)
            'slack': step.slack,
            'solves': self.controller.solves,
            'delay_compensation_ms': self.loop.expected_delay * 1e3,
            'feedback_ms': solve_ms,
            'preparation_ms': step.preparation_s * 1e3,
            'prediction_error': step.prediction_error,
            'preparation_overruns': (self.loop.advanced.preparation_overruns
                                     if self.loop.advanced is not None else 0),
            'path': step.path,
            'safe_stops': self.loop.safety.stops,
            'tau_error1': float(tau_error[0]),
            'tau_error2': float(tau_error[1]),
            'nis': sample.nis if sample is not None else math.nan,
        }

    def _diag_level(self, step: MpcStep, solve_ms: float, missed: bool,
                    coasted: bool) -> tuple[bytes, str]:
        """Return (level, message): ERROR when it cannot control or brakes, WARN, OK."""
        if step.path == 'brake':
            return DiagnosticStatus.ERROR, (f'{step.status}: braking, not driving the arm '
                                            f'({self.loop.safety.stops} safe stops)')
        if step.fallback and self.controller.plan[1] is None:
            return DiagnosticStatus.ERROR, f'cannot control: no usable plan ({step.status})'
        if step.fallback:
            return DiagnosticStatus.WARN, f'fallback to the previous plan ({step.status})'
        if missed:
            return DiagnosticStatus.WARN, f'deadline missed ({solve_ms:.1f} ms)'
        if coasted:
            return DiagnosticStatus.WARN, 'solved from the prediction: no valid measurement'
        return DiagnosticStatus.OK, 'ok'


def _fmt(v) -> str:
    if isinstance(v, float):
        return f'{v:.6g}' if math.isfinite(v) else 'nan'
    return str(v)


def main(args: Sequence[str] | None = None) -> int:
    """Console script `mpc_node` (also `ros2 run arm2dof_mpc mpc_node`)."""
    return spin_node(MpcNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
