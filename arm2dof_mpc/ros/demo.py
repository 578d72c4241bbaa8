# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
`arm2dof demo`: sim_node, mpc_node and the recorder as real ROS 2 processes, then the run.

The three children run with the DDS settings the package sets for its own processes (shared
memory, localhost discovery, a private domain unless the environment sets one), each in its
own process group. Start order: recorder, mpc_node (until its solver is built and the
recorder has matched its topics), sim_node (t = 0 is its first sample; the recorder receives
every sample thanks to the sim's TRANSIENT_LOCAL history). After T seconds of samples:
SIGINT to sim_node, mpc_node, recorder in that order, exit codes checked, then summary.json,
trajectory.csv and the figures are computed from the bag alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import signal
import time
from typing import Any, Callable

from arm2dof_mpc.config import Settings
from arm2dof_mpc.errors import Arm2dofError, ConfigError
from arm2dof_mpc.ros.messages import stamp_to_ns
from arm2dof_mpc.ros.node_common import sample_qos
from arm2dof_mpc.ros.probe_node import ProbeNode
from arm2dof_mpc.ros.processes import child_env, ChildProcess, DDS_ENV, script
from arm2dof_mpc.ros.publisher_watch import full_name, full_name_of, PublisherWatch
from arm2dof_mpc.ros.recorder import MATCHED_LINE, parse_counts, READY_LINE
from arm2dof_mpc.runs import bag as bagmod
from arm2dof_mpc.runs import results
from arm2dof_mpc.runs.run_folder import PARAMETERS_FILE, write_run_parameters
from arm2dof_mpc.topics import (COMMANDS, DIAG_NAME, DIAGNOSTICS, ESTIMATED_STATE, GROUND_TRUTH,
                                JOINT_STATES, MPC_MARKERS, MPC_NODE, MPC_READY,
                                PREDICTED_TRAJECTORY, SIM_NODE, SIM_READY)
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState

__all__ = ['DemoResult', 'DemoError', 'BusyDomainError', 'run_demo', 'OWN_PUBLISHERS']

RECORDER_START = 30.0   # [s] generous start-up limits on a loaded machine
MPC_START = 180.0       # solver build (jit may compile C)
SIM_START = 60.0
MATCH_WAIT = 15.0       # recorder matching mpc_node's topics
STOP_TIMEOUT = 20.0     # SIGINT, then SIGKILL
MPC_TOPICS_FOR_RECORDER = (COMMANDS, ESTIMATED_STATE, PREDICTED_TRAJECTORY, DIAGNOSTICS,
                           MPC_MARKERS)
FOREIGN_WAIT = 3.0      # [s] for discovery to show a system already running in the domain
# the topics the demo judges, and the one node that may publish each
OWN_PUBLISHERS = {JOINT_STATES: SIM_NODE, GROUND_TRUTH: SIM_NODE, COMMANDS: MPC_NODE}


class DemoError(Arm2dofError, RuntimeError):
    """A child process did not start or stop as it should."""


class BusyDomainError(ConfigError):
    """The ROS domain already carries another system's arm topics."""


@dataclass
class DemoResult:
    """What the demo produced and how the processes ended."""

    out: Path
    bag: Path
    summary: dict[str, Any]
    exit_codes: dict[str, int]
    recorded: dict[str, int]
    bag_counts: dict[str, int]
    figures: list[Path] = field(default_factory=list)
    interrupted: bool = False

    @property
    def clean(self) -> bool:
        """Tell whether every child ended with status 0 and the bag holds what was recorded."""
        return (all(c == 0 for c in self.exit_codes.values())
                and self.recorded == self.bag_counts and not self.interrupted)


def _tail(text: str, n: int = 5) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return ' | '.join(lines[-n:]) if lines else '(no output)'


class _Monitor(ProbeNode):
    """In-process node on the children's domain that watches ground truth and diagnostics."""

    def __init__(self, domain_id: int) -> None:
        super().__init__('arm2dof_demo_monitor', domain_id)
        self.start_ns: int | None = None  # stamp of the first measurement the MPC solved on
        self.last: Any = None
        self.diag: dict[str, str] = {}
        # the judged topics: every node seen publishing them besides the demo's own
        self.publishers = {topic: PublisherWatch(topic, expected=full_name_of(name))
                           for topic, name in OWN_PUBLISHERS.items()}
        self.node.create_subscription(JointState, GROUND_TRUTH, self._truth, sample_qos())
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._diag, 10)

    def _truth(self, msg: Any) -> None:
        if self.last is None or (stamp_to_ns(msg.header.stamp)
                                 >= stamp_to_ns(self.last.header.stamp)):
            self.last = msg

    def _diag(self, msg: Any) -> None:
        for st in msg.status:
            if st.name == DIAG_NAME:
                self.diag = {kv.key: kv.value for kv in st.values}
                if self.start_ns is None:
                    age_ms = _number(self.diag.get('measurement_age_ms'))
                    self.start_ns = stamp_to_ns(msg.header.stamp) - int(
                        (age_ms if math.isfinite(age_ms) else 0.0) * 1e6)

    def others(self) -> list[str]:
        """Return the publishers and subscribers of the demo's topics that are not this node."""
        me = self.node.get_name()
        found = []
        for topic in OWN_PUBLISHERS:
            for kind, infos in (('publisher', self.node.get_publishers_info_by_topic(topic)),
                                ('subscriber',
                                 self.node.get_subscriptions_info_by_topic(topic))):
                found += [f'{kind} {full_name(i)} on {topic}' for i in infos if i.node_name != me]
        return found

    def note_publishers(self) -> None:
        """Remember every node publishing the judged topics (checked after the run)."""
        for topic, watch in self.publishers.items():
            watch.update(full_name(i) for i in self.node.get_publishers_info_by_topic(topic))

    def foreign_publishers(self) -> list[str]:
        """Return the publishers seen on a judged topic other than the demo's own node."""
        return [f'{name} on {topic}' for topic, watch in sorted(self.publishers.items())
                for name in sorted(watch.seen_foreign)]

    def elapsed(self) -> float | None:
        """Time of the newest ground-truth sample since control started [s]."""
        if self.last is None or self.start_ns is None:
            return None
        return (stamp_to_ns(self.last.header.stamp) - self.start_ns) * 1e-9

    def spin(self, seconds: float) -> None:
        """Process callbacks for a while."""
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            self.executor.spin_once(timeout_sec=min(0.05, left))

    def line(self) -> str:
        """One progress line from the newest sample and solve."""
        msg = self.last
        t = self.elapsed() or 0.0
        pos = list(msg.position) + [math.nan] * 2
        eff = list(msg.effort) + [math.nan] * 2
        d = self.diag
        return (f'demo: t = {t:4.1f} s  theta = ({pos[0]:+.2f}, {pos[1]:+.2f}) rad  '
                f'tau = ({eff[0]:+5.1f}, {eff[1]:+5.1f}) N m  solve '
                f'{_number(d.get("solve_time_ms")):5.1f} ms (max '
                f'{_number(d.get("solve_time_max_ms")):5.1f})  misses '
                f'{d.get("deadline_misses", "-")}  {d.get("solver_status", "")}')


def _number(text: str | None) -> float:
    try:
        return float(text) if text else math.nan
    except ValueError:
        return math.nan


def _start(name: str, argv: list[str], env: dict[str, str], logs: Path, ready: str,
           timeout: float, children: list[ChildProcess]) -> ChildProcess:
    # all three install the package's stop handlers: a stop signal sent while one is still
    # starting is held until then, never lost (processes.ChildProcess)
    child = ChildProcess(name, argv, env, logs / f'{name}.log', hold_signals=True)
    children.append(child)
    if not child.wait_for_output(ready, timeout):
        why = (f'exited with status {child.returncode}' if not child.alive()
               else f'not ready after {timeout:g} s')
        raise DemoError(f'{name} {why}: {_tail(child.output())} (log: {child.log_path})')
    return child


def run_demo(settings: Settings, duration: float, out: Path, config_path: str | None = None,
             progress: Callable[[str], None] | None = None, plots: bool = True) -> DemoResult:
    """Run the three processes for `duration` seconds of samples and write the run folder."""
    say = progress or (lambda line: None)
    bag = out / 'bag'
    if bag.exists():
        raise ConfigError(f'{bag} exists already; not overwriting it (choose a new --out)')
    env = child_env()
    env.setdefault('PYTHONUNBUFFERED', '1')
    domain = int(env['ROS_DOMAIN_ID'])
    for key in (*DDS_ENV, 'ROS_DOMAIN_ID'):  # the monitor in this process joins the same domain
        os.environ[key] = env[key]
    logs = out / 'logs'
    params = out / PARAMETERS_FILE
    run = _DemoRun(settings, duration, env, logs, ['--ros-args', '--params-file', str(params)],
                   say)
    try:
        run.check_domain()   # before anything is written: nothing of another system's
    except BaseException:
        run.monitor.close()
        raise
    write_run_parameters(out, settings)
    logs.mkdir(exist_ok=True)
    say(f'demo: ROS_DOMAIN_ID={domain}, {env["FASTDDS_BUILTIN_TRANSPORTS"]} transport, '
        f'discovery {env["ROS_AUTOMATIC_DISCOVERY_RANGE"]}; logs in {logs}')
    previous_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        run.start(bag)
        run.control()
    except KeyboardInterrupt:
        run.interrupted = True
        say('demo: interrupted; stopping the nodes')
    finally:
        run.stop(previous_term)
    for name, code in run.codes.items():
        if code != 0:
            say(f'demo: {name} exited with status {code} (log: {logs / (name + ".log")})')
    foreign = run.foreign
    if foreign:  # the bag holds another system's messages too: nothing to judge
        raise BusyDomainError(f'another system published in ROS_DOMAIN_ID={domain} during the '
                              f'run ({", ".join(foreign)}); no summary written (the bag: {bag})')
    return _write_run(run, out, bag, domain, config_path, plots)


class _DemoRun:
    """The three children of one demo and the in-process monitor."""

    def __init__(self, settings: Settings, duration: float, env: dict[str, str], logs: Path,
                 ros_params: list[str], say: Callable[[str], None]) -> None:
        self.settings, self.duration, self.env, self.logs = settings, duration, env, logs
        self.ros_params, self.say = ros_params, say
        self.children: list[ChildProcess] = []
        self.codes: dict[str, int] = {}
        self.monitor: _Monitor | None = None
        self.interrupted = False
        self.foreign: list[str] = []   # publishers on the judged topics that are not ours

    # ---- start: recorder, mpc_node (solver built, topics matched), sim_node ----
    def check_domain(self) -> None:
        """Refuse a domain where another system's arm topics already have endpoints."""
        self.monitor = _Monitor(int(self.env['ROS_DOMAIN_ID']))
        end = time.monotonic() + FOREIGN_WAIT
        while time.monotonic() < end:
            self.monitor.spin(0.1)
            others = self.monitor.others()
            if others:
                raise BusyDomainError(
                    f'ROS_DOMAIN_ID={self.env["ROS_DOMAIN_ID"]} is in use: {others[0]} '
                    f'({len(others)} endpoints of the arm topics); stop that system or run '
                    'the demo in another domain (unset ROS_DOMAIN_ID: a private one is used)')

    def start(self, bag: Path) -> None:
        """Start the recorder, mpc_node and sim_node in that order, each once it is ready."""
        env, logs, children = self.env, self.logs, self.children
        rec = _start('record', [script('arm2dof'), 'record', '--out', str(bag)], env, logs,
                     READY_LINE, RECORDER_START, children)
        self.say(f'demo: recorder ready, writing {bag}')
        mpc = _start('mpc_node', [script('mpc_node'), *self.ros_params], env, logs, MPC_READY,
                     MPC_START, children)
        self.say('demo: ' + _tail(mpc.output(), 1).split(']: ')[-1])
        end = time.monotonic() + MATCH_WAIT
        while time.monotonic() < end and not all(
                f'{MATCHED_LINE} {topic} ' in rec.output() for topic in MPC_TOPICS_FOR_RECORDER):
            self.monitor.spin(0.1)
        _start('sim_node', [script('sim_node'), *self.ros_params], env, logs, SIM_READY,
               SIM_START, children)
        self.say(f'demo: sim_node running; swinging up for {self.duration:g} s')

    # ---- control: watch until `duration` seconds of controlled samples ----
    def control(self) -> None:
        """Print a progress line per second of samples; end after `duration` of them."""
        duration, monitor = self.duration, self.monitor
        wall_end = time.monotonic() + duration + SIM_START
        half_period = 0.5 / self.settings.timing.rate_hz
        next_line = 1.0
        while True:
            monitor.spin(0.05)
            dead = [c for c in self.children if not c.alive()]
            if dead:
                raise DemoError(f'{dead[0].name} ended early with status {dead[0].returncode}: '
                                f'{_tail(dead[0].output())}')
            t = monitor.elapsed()
            if t is not None and t >= next_line - half_period:
                self.say(monitor.line())
                monitor.note_publishers()
                next_line = math.floor(t + half_period) + 1.0
            if t is not None and t >= duration + half_period:
                return
            if time.monotonic() > wall_end:
                raise DemoError(f'no {duration:g} s of controlled samples within '
                                f'{duration + SIM_START:g} s (logs: {self.logs})')

    # ---- stop: SIGINT to sim_node, mpc_node, recorder (bounded, SIGKILL after) ----
    def stop(self, previous_term: Any) -> None:
        """Stop every child (the clean-up must finish: no orphans), then the monitor."""
        previous_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            if self.monitor is not None:
                self.monitor.note_publishers()
                self.foreign = self.monitor.foreign_publishers()
            for child in reversed(self.children):  # sim_node, mpc_node, then the recorder
                self.codes[child.name] = child.stop(signal.SIGINT, STOP_TIMEOUT)
            if self.monitor is not None:
                self.monitor.close()
        finally:
            signal.signal(signal.SIGINT, previous_int)
            signal.signal(signal.SIGTERM, previous_term)


def _write_run(run: _DemoRun, out: Path, bag: Path, domain: int, config_path: str | None,
               plots: bool) -> DemoResult:
    """summary.json, trajectory.csv and the figures from the bag alone."""
    settings = run.settings
    if not (bag / 'metadata.yaml').is_file():
        raise DemoError(f'the recorder left no readable bag at {bag} '
                        f'(log: {run.logs / "record.log"})')
    recorded = parse_counts(run.children[0].output())
    counts = bagmod.topic_counts(bag)
    # the bag also holds what arrived while the nodes were being stopped: keep T seconds
    columns, summary = bagmod.read_run(bag, settings, t_max=run.duration)
    results.write_trajectory(out / 'trajectory.csv', columns)
    figures = []
    if plots:
        from arm2dof_mpc.runs.plotting import plot_run
        figures = plot_run(columns, settings, out, f'ROS 2 demo ({settings.optimiser.solver}, '
                                                   f'estimator {settings.estimation.estimator})',
                           failed=None if summary['success'] else 'target not reached')
    summary.update({'config': config_path, 'exit_codes': run.codes, 'recorded': recorded,
                    'bag': str(bag), 'figures': [p.name for p in figures],
                    'ros_domain_id': domain})
    results.write_summary(out / 'summary.json', summary)
    return DemoResult(out, bag, summary, run.codes, recorded, counts, figures, run.interrupted)


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt
