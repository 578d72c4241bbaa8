# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The system under test: sim_node, mpc_node and the recorder as processes, and their judges.

`FaultSystem` starts them on a private DDS domain, with mpc_node listening on RELAY_TOPIC
behind the in-process `Witness`; it starts, kills and restarts them, reads their counters
from /diagnostics and waits for what they do. `bag_losses` checks the bag against what the
witness saw.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
import math
from pathlib import Path
import re
import signal
import threading
import time
from typing import Any, Callable, Iterable, Sequence, TypeVar

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.ros.messages import stamp_to_ns
from arm2dof_mpc.ros.processes import (child_env, ChildProcess, DDS_ENV, release_domain,
                                       reserve_domain, script)
from arm2dof_mpc.ros.recorder import MATCHED_LINE, READY_LINE
from arm2dof_mpc.topics import (COMMANDS, DIAG_NAME, DIAGNOSTICS, ESTIMATED_STATE, GROUND_TRUTH,
                                JOINT_STATES, MEASUREMENT_DIAG_NAME, MPC_READY,
                                PREDICTED_TRAJECTORY, RECORDED_TOPICS, SIM_DIAG_NAME,
                                SIM_READY)
from arm2dof_tools.faults.catalogue import bad_command
from arm2dof_tools.faults.witness import RELAY_TOPIC, Witness
import numpy as np

__all__ = ['FaultSystem', 'Instance', 'bag_losses', 'bag_state', 'counter_change', 'poll',
           'rss_kib', 'START_TIMEOUT', 'STOP_TIMEOUT', 'SETTLE_TIMEOUT']

START_TIMEOUT = 180.0  # [s] start-up on a loaded 2-core machine (solver build)
STOP_TIMEOUT = 20.0
SETTLE_TIMEOUT = 30.0  # [s] generous bound of a wait for what the nodes do after a fault
MATCH_MARGIN = 0.5     # [s] after the recorder's matched line, before the stop signal

T = TypeVar('T')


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
    mpc_env: dict[str, str] = field(default_factory=dict)   # e.g. the test hooks' variable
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
        env = {**self.env, **self.mpc_env} if name == 'mpc_node' else self.env
        child = ChildProcess(name, self._argv(name), env, log, hold_signals=True)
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
        return poll(lambda: self.witness.upright_since(since), lambda t: t is not None,
                    timeout, period=0.1)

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
        def counters() -> dict[str, str] | None:
            relayed = self.witness.messages(JOINT_STATES, after)
            if len(relayed) < samples:
                return None
            first = stamp_to_ns(relayed[samples - 1][1].header.stamp)
            for _, arr in self.witness.messages(DIAGNOSTICS, after):
                found = _solve_on(arr, first)
                if found is not None:
                    return found
            return None

        return poll(counters, lambda found: found is not None, timeout) or {}

    def wait_mpc(self, before: dict[str, str], done: Callable[[dict[str, int]], bool],
                 timeout: float = SETTLE_TIMEOUT) -> dict[str, int]:
        """Wait until the change of mpc_node's counters since `before` satisfies done; it."""
        return poll(lambda: counter_change(before, self.mpc_values()), done, timeout)

    def wait_sim(self, before: dict[str, str], done: Callable[[dict[str, int]], bool],
                 timeout: float = SETTLE_TIMEOUT) -> dict[str, int]:
        """Wait until the change of sim_node's counters since `before` satisfies done; it."""
        return poll(lambda: counter_change(before, self.sim_values(fresh=False)), done, timeout)

    def wait_statuses(self, name: str, since: float, done: Callable[[list], bool],
                      timeout: float = SETTLE_TIMEOUT) -> list[tuple[float, Any]]:
        """Wait until the statuses with this name since `since` satisfy done; them."""
        return poll(lambda: self.witness.statuses(name, since), done, timeout)

    def wait_messages(self, topic: str, since: float, count: int,
                      timeout: float = SETTLE_TIMEOUT) -> list[tuple[float, Any]]:
        """Wait until `count` messages on topic arrived since `since`; those (fewer on timeout)."""
        found = poll(lambda: self.witness.messages(topic, since), lambda m: len(m) >= count,
                     timeout)
        return found[:count]

    def first_arrival(self, topic: str, since: float, timeout: float) -> float | None:
        """Wait for a message on topic since `since`; its arrival (None after timeout)."""
        found = self.wait_messages(topic, since, 1, timeout)
        return found[0][0] if found else None

    def controller_values(self, since: float = -math.inf) -> dict[str, str]:
        """Return the newest controller status values of mpc_node."""
        return self.witness.values(DIAG_NAME, since)

    def sim_values(self, fresh: bool = True) -> dict[str, str]:
        """Return the sim's newest counters (waiting for a report newer than now)."""
        if fresh:
            self.wait_statuses(SIM_DIAG_NAME, time.monotonic(), bool, timeout=5.0)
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


def poll(read: Callable[[], T], done: Callable[[T], bool], timeout: float,
         period: float = 0.05) -> T:
    """Call read() until done(its value) or `timeout` passes; the last value."""
    end = time.monotonic() + timeout
    while True:
        value = read()
        if done(value) or time.monotonic() > end:
            return value
        time.sleep(period)


def _ints(values: dict[str, str]) -> dict[str, int]:
    out = {}
    for k, v in values.items():
        try:
            out[k] = int(v)
        except ValueError:
            pass
    return out


def counter_change(before: dict[str, str], after: dict[str, str]) -> dict[str, int]:
    """Return the counters that changed from `before` to `after`, and by how much."""
    b, a = _ints(before), _ints(after)
    return {k: a[k] - b.get(k, 0) for k in a if a[k] != b.get(k, 0)}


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


def rss_kib(pid: int) -> int | None:
    """Return the resident set size of a process [KiB] (None once it has ended)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None
