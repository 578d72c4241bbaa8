# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
What both nodes share: parameters into Settings, the main() idiom, QoS, log throttling.

Nothing here does control or model math; the nodes stay thin.
"""

from __future__ import annotations

import gc
import math
import re
import sys
import time
from typing import Any, Callable, Sequence

from arm2dof_mpc.config import check_retired, check_value, param_specs, Settings
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.ros.live_params import RUNTIME_PARAMETERS
from arm2dof_mpc.ros.messages import plain_value
from arm2dof_mpc.ros.stop_flag import install_stop_handlers, stop_requested
import rclpy
from rclpy.executors import ExternalShutdownException

__all__ = ['declare_settings', 'descriptor', 'PARAMETER_TYPES', 'spin_node', 'EXIT_BAD_PARAMETER',
           'LogThrottle', 'sample_qos', 'output_qos', 'SAMPLE_HISTORY']

EXIT_BAD_PARAMETER = 2
STOP_POLL = 0.1  # [s] longest wait of the executor before it looks at the stop flag

# sim_node keeps this many samples for late-joining TRANSIENT_LOCAL subscribers (the recorder)
SAMPLE_HISTORY = 100

# parameters that rclpy declares itself or that belong to ROS 2 mechanisms, never "unknown"
_ROS_OWNED = re.compile(r'^(use_sim_time|start_type_description_service|qos_overrides\..*)$')


def clock_ns(node: Any) -> int:
    """
    Return the node's clock now [ns]: ROS time (sim time when use_sim_time), else system time.

    Without a time source overriding it a node's ROS clock is the system clock, read here
    without building an rclpy Time (0.07 ms on a cold core, on the measurement's path).
    """
    clock = node.get_clock()
    return clock.now().nanoseconds if clock.ros_time_is_active else time.time_ns()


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


def output_qos() -> Any:
    """
    Return the QoS of the nodes' other outputs: reliable, VOLATILE, the last 100 messages.

    A reliable writer resends only what its history still holds: with the last 10 a
    recorder that stalls for more than a second (a loaded machine; measured with a recorder
    stopped for 3 s: 21 messages lost per topic) loses messages; 100 are 10 s at 10 Hz
    (doc/performance.md: fewer losses, not none in every run). Compatible with any
    subscriber (e.g. ros2_control's effort controller, `ros2 topic echo`).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SAMPLE_HISTORY,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


# ---------------------------------------------------------------------------
# parameters
# ---------------------------------------------------------------------------

# Settings kind -> ROS 2 parameter type name (rclpy.Parameter.Type)
PARAMETER_TYPES = {'float': 'DOUBLE', 'int': 'INTEGER', 'str': 'STRING', 'bool': 'BOOL',
                   'floats': 'DOUBLE_ARRAY'}


def descriptor(name: str, spec: Any, read_only: bool) -> Any:
    """
    Return the ParameterDescriptor of one parameter: its type, range, read_only and help.

    Statically typed (`ros2 param set` of an integer array on a double array is refused); a
    scalar with both bounds gets a FloatingPointRange / IntegerRange (a bound only on one side
    is open to +-inf; a strict lower bound is refused by the node's own check); parameters
    the node cannot change while it runs are read_only.
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    from rclpy.parameter import Parameter

    d = ParameterDescriptor(
        name=name, type=getattr(Parameter.Type, PARAMETER_TYPES[spec.kind]).value,
        description=f'{spec.doc} [{spec.unit}]', additional_constraints=spec.allowed(),
        read_only=read_only, dynamic_typing=False)
    if spec.kind in ('float', 'int') and (spec.low is not None or spec.high is not None):
        lo = -math.inf if spec.low is None else spec.low
        hi = math.inf if spec.high is None else spec.high
        if spec.kind == 'float':
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
        else:
            big = 2 ** 63 - 1
            d.integer_range = [IntegerRange(from_value=int(max(lo, -big)),
                                            to_value=int(min(hi, big)), step=1)]
    return d


def declare_settings(node: Any, role: str, exit_on_error: bool = True) -> Settings:
    """
    Declare the parameters this node uses (role 'sim' or 'mpc') and return them validated.

    Parameters used by the other node only keep their defaults. A parameter-file value is
    checked (and an integer for a double parameter made a double) before rclpy sees it, so a
    bad value gives one error line naming the parameter and its allowed range; then the node
    raises SystemExit(2) (or ConfigError when exit_on_error is False).
    """
    from rclpy.parameter import Parameter

    if role not in ('sim', 'mpc'):
        raise ValueError(f'role must be sim or mpc, not {role!r}')
    specs = param_specs()
    defaults = Settings().to_dict()
    runtime = set(RUNTIME_PARAMETERS[role])
    overrides = getattr(node, '_parameter_overrides', {})
    values: dict[str, Any] = {}
    source = 'parameters'
    try:
        check_retired(overrides, source)
        for name, spec in specs.items():
            if spec.used_by not in (role, 'both'):
                continue
            if name in overrides:  # as Settings reads it: `m1: 1` is 1.0, bad values named
                value = check_value(name, plain_value(overrides[name].value), source)
                if value is None:   # an optional list left empty: unset
                    del overrides[name]
                else:
                    overrides[name] = Parameter(name, value=value)
            default = defaults[name]
            node.declare_parameter(
                name, default if default is not None else getattr(
                    Parameter.Type, PARAMETER_TYPES[spec.kind]),
                descriptor(name, spec, read_only=name not in runtime))
            values[name] = (plain_value(node.get_parameter(name).value)
                            if default is not None or name in overrides else None)
        unknown = sorted(n for n in overrides if n not in specs and not _ROS_OWNED.match(n)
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


# ---------------------------------------------------------------------------
# main() idiom
# ---------------------------------------------------------------------------

def spin_node(node_cls: Callable[[], Any], args: Sequence[str] | None = None,
              cleanup: Callable[[], Any] | None = None, drain: bool = False) -> int:
    """
    Run one node the Jazzy way; return the exit status (0 on SIGINT/SIGTERM, 2 bad input).

    `rclpy.init`, build the node, spin, `destroy_node`, `rclpy.try_shutdown` (STYLE.md),
    with install_stop_handlers first so that a signal at any moment, even while the node is
    being built, ends it with status 0. rclpy's own signal handlers stay out
    (SignalHandlerOptions.NO): they would shut the context down from the signal, so that
    nothing could be taken from the node's subscriptions any more. Instead the executor
    looks at the stop flag at least every STOP_POLL seconds. With `drain`, the callbacks
    that are ready when the flag is seen still run (a recorder writes every message that had
    reached it). `cleanup` runs on every way out once the node is destroyed (e.g. closing a
    bag), also when a stop came before rclpy.init (then no DDS participant is made at all).
    """
    from rclpy.signals import SignalHandlerOptions

    install_stop_handlers()
    node = None
    status = 0
    try:
        if stop_requested():  # e.g. during the imports: end before DDS starts
            return status
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as exc:  # rcl could not parse --ros-args, e.g. a broken param file
            print(f'[ERROR] {_rcl_message(exc)}', file=sys.stderr, flush=True)
            return EXIT_BAD_PARAMETER
        try:
            if stop_requested():
                return status
            node = node_cls()
            if not stop_requested():
                # everything built so far (CasADi functions, solvers, rclpy) lives as long as
                # the node: out of the collector's sight, a full collection is cheap instead
                # of landing in a solve now and then
                gc.collect()
                gc.freeze()
            _spin_until_stopped(node, drain)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except SystemExit as exc:
            status = exc.code if isinstance(exc.code, int) else 1
        except Exception:
            if rclpy.ok() and not stop_requested():
                raise
            # a signal arrived while the node was being built: end quietly
        finally:
            if node is not None:
                node.destroy_node()
            if cleanup is not None:
                cleanup()
                cleanup = None
            rclpy.try_shutdown()
    finally:
        if cleanup is not None:  # the ways out before the node existed
            cleanup()
    return status


def _spin_until_stopped(node: Any, drain: bool) -> None:
    """Spin node on the global executor until a stop; with drain, run what is ready then."""
    executor = rclpy.get_global_executor()
    executor.add_node(node)
    try:
        while not stop_requested() and rclpy.ok():
            executor.spin_once(timeout_sec=STOP_POLL)
        if drain:
            _drain(executor)
    finally:
        executor.remove_node(node)


def _drain(executor: Any, limit: int = 100_000) -> None:
    """Run the callbacks that are ready now (messages already received), without waiting."""
    from rclpy.executors import ShutdownException, TimeoutException

    for _ in range(limit):
        try:
            handler, _, _ = executor.wait_for_ready_callbacks(timeout_sec=0.0)
        except (TimeoutException, ShutdownException, ExternalShutdownException):
            return
        handler()
        exc = handler.exception()
        if exc is not None:
            raise exc


def _rcl_message(exc: BaseException) -> str:
    """Shorten an RCLError to its useful part (drop the C source locations)."""
    text = ' '.join(str(exc).split())
    text = re.sub(r', at /\S+:\d+', '', text)
    return text


class IdleTask:
    """
    Run `fn` about every `period` s in the node's idle time, right after its sample's work.

    The owner calls `idle` when a sample's work is done (the command sent, the next plan
    prepared): fn then runs well away from the next sample, where on a timer of its own it
    fell on a sample now and then (every second for a 1 s timer made with the 10 Hz sample
    timer: 1-2 ms on that sample's latency). A timer of half the period runs fn only when
    `idle` was not called for 1.25 periods (no samples flowing).
    """

    def __init__(self, node: Any, period: float, fn: Callable[[], Any]) -> None:
        self.node = node
        self.period_ns = int(period * 1e9)
        self.fn = fn
        self.last_ns: int | None = None
        self.timer = node.create_timer(period / 2, self._fallback)

    def idle(self, t_ns: int) -> None:
        """Run fn if a period has passed since it last ran (t_ns: the node's clock now)."""
        if self.last_ns is None or t_ns - self.last_ns >= self.period_ns:
            self.last_ns = t_ns
            self.fn()

    def _fallback(self) -> None:
        t_ns = clock_ns(self.node)
        if self.last_ns is None or t_ns - self.last_ns >= 1.25 * self.period_ns:
            self.last_ns = t_ns
            self.fn()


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
