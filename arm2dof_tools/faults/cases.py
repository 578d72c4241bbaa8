# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The fault cases: inject, observe, judge (test_faults.py asserts, bench_faults.py prints).

Every case is one `Case` run by `run_case`: read the counters of the node that must react,
inject the fault, wait for the counters to settle, let the case say what the nodes did and
whether that was right, then judge the true arm (upright JUDGE_AFTER after the fault; after
a swing-up first where the fault drops it) and count the bad commands mpc_node sent.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
import math
import signal
import time
from typing import Callable, Sequence

from arm2dof_mpc.topics import (COMMANDS, DIAG_NAME, GROUND_TRUTH, JOINT_STATES,
                                MEASUREMENT_DIAG_NAME)
from arm2dof_tools.faults.catalogue import COMMAND_FAULTS, MeasurementFault, NAN_POSITIONS
from arm2dof_tools.faults.system import counter_change, FaultSystem

__all__ = ['Case', 'CaseResult', 'run_case', 'measurement_case', 'quiet_case', 'flood_case',
           'gap_case', 'command_case', 'reset_case', 'mpc_restart_case', 'sim_restart_case',
           'solver_case', 'RECOVERY_TIMEOUT', 'JUDGE_AFTER']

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


def _judge_upright(system: FaultSystem, res: CaseResult, end: float,
                   recover: bool = False) -> None:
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


Counters = dict[str, int]


@dataclass
class Case:
    """
    One fault case: what to inject, what to wait for, what to judge.

    `inject(before)` does the fault (given the counters read before it) and returns how many
    faulty items it injected; `settle(before, end)` waits for the change of the counters that
    the fault causes (default: until mpc_node has solved on a measurement relayed after
    `end`); `judge(res)` fills in res.did and res.ok (and notes) from res.counts and
    res.window. `upright`: 'hold' (the arm must stay up: judged JUDGE_AFTER after the end),
    'recover' (the fault drops it: a swing-up first) or 'none' (the case judges itself).
    """

    name: str
    injected: str
    inject: Callable[[dict[str, str]], int]
    judge: Callable[[CaseResult], None]
    counters: str | None = 'mpc'      # whose counters: 'mpc' (supervisor), 'sim' or None
    settle: Callable[[dict[str, str], float], Counters] | None = None
    upright: str = 'hold'
    own_commands: Sequence[Sequence[float]] = ()   # bad commands the witness sent itself


def run_case(system: FaultSystem, case: Case) -> CaseResult:
    """Run one case on a running system: inject, settle, judge; its result."""
    before = {'mpc': system.mpc_values, 'sim': system.sim_values,
              None: dict}[case.counters]()
    t0 = time.monotonic()
    n = case.inject(before)
    end = time.monotonic()
    res = CaseResult(case.name, case.injected, n, window=(t0, end))
    if case.counters is not None:
        res.counts = (case.settle(before, end) if case.settle is not None
                      else counter_change(before, system.settled(end)))
    case.judge(res)
    if case.upright != 'none':
        _judge_upright(system, res, end, recover=case.upright == 'recover')
    res.bad_commands = system.bad_commands(t0, res.window[1], injected=case.own_commands)
    return res


def measurement_case(system: FaultSystem, fault: MeasurementFault) -> CaseResult:
    """Replace `burst` relayed measurements by the bad ones; judge the controller."""
    def judge(res: CaseResult) -> None:
        d, n = res.counts, res.count
        rejected = (d.get(f'rejected_{fault.kind}', 0) if fault.kind
                    else d.get('rejected_total', 0))
        res.did = (f'rejected {fault.kind} +{rejected}' if fault.kind
                   else f'accepted (rejected +{rejected})')
        res.did += f', coast solves +{d.get("coast_solves", 0)}'
        if fault.kind is None:
            res.ok = rejected == 0
        else:
            warn = _level_seen(system, MEASUREMENT_DIAG_NAME, 1, res.window[0], time.monotonic())
            res.ok = rejected == n and d.get('coast_solves', 0) >= 1 and warn
            if not warn:
                res.notes.append('no WARN status')
        if rejected != (n if fault.kind else 0):
            res.notes.append(f'counted {rejected} of {n}')

    return run_case(system, Case(
        fault.name, f'/joint_states {fault.kind or "accepted"}',
        inject=lambda before: system.witness.replace_next(fault.make, fault.burst), judge=judge))


def quiet_case(system: FaultSystem) -> CaseResult:
    """Inject nothing, judge the same way: the baseline the fault cases compare with."""
    def settle(before: dict[str, str], end: float) -> Counters:
        time.sleep(max(0.0, end + JUDGE_AFTER + 1.0 - time.monotonic()))  # the judged second
        return counter_change(before, system.mpc_values())

    def judge(res: CaseResult) -> None:
        d = res.counts
        res.did = (f'rejected +{d.get("rejected_total", 0)}, coast solves '
                   f'+{d.get("coast_solves", 0)}')

    return run_case(system, Case('baseline: nothing injected', '-', inject=lambda before: 0,
                                 settle=settle, judge=judge))


def flood_case(system: FaultSystem, n: int = 200, rate_hz: float = 1000.0) -> CaseResult:
    """Publish n NaN measurements at rate_hz on top of the real ones (the queue is depth 1)."""
    bad = NAN_POSITIONS(system.witness.messages(JOINT_STATES)[-1][1])

    def inject(before: dict[str, str]) -> int:
        for _ in range(n):
            system.witness.relay_pub.publish(bad)
            time.sleep(1.0 / rate_hz)
        return n

    def judge(res: CaseResult) -> None:
        d = res.counts
        res.did = (f'rejected nonfinite +{d.get("rejected_nonfinite", 0)} (the rest replaced '
                   f'in the depth-1 queue), coast solves +{d.get("coast_solves", 0)}')
        res.ok = d.get('rejected_nonfinite', 0) >= 1 and system.node('mpc_node').alive()

    return run_case(system, Case('flood of NaN measurements',
                                 f'extra /joint_states at {rate_hz:g} Hz', inject=inject,
                                 judge=judge))


def gap_case(system: FaultSystem, seconds: float, max_gap: float) -> CaseResult:
    """Relay no measurement for `seconds`: coast; past max_gap stop, ERROR, then resume."""
    long = seconds > max_gap

    def judge(res: CaseResult) -> None:
        d, (t0, end) = res.counts, res.window
        coasts = d.get('coast_solves', 0)
        if not long:
            res.did = (f'coasted on the prediction ({coasts} solves), outages '
                       f'+{d.get("outages", 0)}')
            res.ok = coasts >= 1 and d.get('outages', 0) == 0
            return
        # stopped: no command from a period after mpc_node reported ERROR to the gap's end
        errors = [t for t, st in system.witness.statuses(MEASUREMENT_DIAG_NAME, t0, end)
                  if st.level == bytes([2])]
        period = 1.0 / system.settings.timing.rate_hz
        quiet = ([m for t, m in system.witness.messages(COMMANDS, errors[0] + period, end)]
                 if errors else [])
        error = bool(errors)
        res.did = (f'coasted ({coasts} solves), then stopped: {len(quiet)} commands after the '
                   f'gap, ERROR {"reported" if error else "MISSING"}, resumed '
                   f'(re-initialised +{d.get("resets_resume", 0)})')
        res.ok = (not quiet and error and d.get('outages', 0) == 1
                  and d.get('resets_resume', 0) == 1)

    return run_case(system, Case(f'no measurement for {seconds:g} s', 'measurements dropped',
                                 inject=lambda before: system.witness.drop_for(seconds),
                                 judge=judge, upright='recover' if long else 'hold'))


def command_case(system: FaultSystem) -> CaseResult:
    """Send each bad torque command once among mpc_node's; sim_node must reject or clip."""
    want = Counter(key for _, _, key in COMMAND_FAULTS)

    def inject(before: dict[str, str]) -> int:
        for _, data, _ in COMMAND_FAULTS:
            system.witness.publish_command(data)
            time.sleep(0.05)
        return len(COMMAND_FAULTS)

    def judge(res: CaseResult) -> None:
        d = res.counts
        res.did = ', '.join(f'{k} +{d.get(k, 0)}' for k in want)
        res.ok = all(d.get(k, 0) == v for k, v in want.items())
        if not res.ok:
            res.notes.append(f'sim counted {d}')
        truth = system.witness.messages(GROUND_TRUTH, res.window[0])
        if not all(all(math.isfinite(v) for v in (*m.position, *m.velocity)) for _, m in truth):
            res.ok = False
            res.notes.append('non-finite plant state')

    return run_case(system, Case(
        'bad torque commands to sim_node', ', '.join(n for n, _, _ in COMMAND_FAULTS),
        inject=inject, counters='sim', judge=judge,
        settle=lambda before, end: system.wait_sim(
            before, lambda d: all(d.get(k, 0) >= v for k, v in want.items())),
        own_commands=[c for _, c, _ in COMMAND_FAULTS]))


def reset_case(system: FaultSystem) -> CaseResult:
    """Call the sim's ~/reset: the arm is back at x0; the controller must notice the jump."""
    truth = system.witness.messages(GROUND_TRUTH)
    moved = bool(truth) and max(abs(v) for v in truth[-1][1].position[:2]) > 1.0
    reply = []

    def inject(before: dict[str, str]) -> int:
        reply.append(system.witness.call_reset())
        return 1

    def settle(before: dict[str, str], end: float) -> Counters:
        # the jump is re-initialised at the third outlier: the counts are final then
        return (system.wait_mpc(before, lambda d: d.get('resets_jump', 0) >= 1) if moved
                else counter_change(before, system.settled(end)))

    def judge(res: CaseResult) -> None:
        d = res.counts
        res.did = (f'rejected outlier +{d.get("rejected_outlier", 0)}, then re-initialised '
                   f'(jump +{d.get("resets_jump", 0)}), swung up again')
        res.ok = (bool(reply[0] and reply[0].success)
                  and (d.get('resets_jump', 0) == 1 or not moved))
        if not moved:
            res.notes.append('the arm was near x0 already: no jump to detect')

    return run_case(system, Case('sim_node ~/reset', 'std_srvs/Trigger', inject=inject,
                                 settle=settle, judge=judge, upright='recover'))


def mpc_restart_case(system: FaultSystem, command_timeout: float) -> CaseResult:
    """SIGKILL mpc_node mid-run, start it again: zero torque meanwhile, then a new swing-up."""
    seen: dict = {}

    def timed_out(d: Counters) -> bool:
        return d.get('timeouts', 0) >= 1

    def inject(before: dict[str, str]) -> int:
        system.kill('mpc_node', signal.SIGKILL)
        # the sim reports its timeout; the samples it publishes from then on carry zero torque
        system.wait_sim(before, timed_out)
        late = system.wait_messages(GROUND_TRUTH, time.monotonic(), 3)
        seen['zero'] = len(late) >= 3 and all(abs(v) == 0.0 for _, m in late for v in m.effort)
        seen['start'] = time.monotonic()
        system.start('mpc_node')
        seen['first'] = system.first_arrival(COMMANDS, seen['start'], 30.0)
        return 1

    def judge(res: CaseResult) -> None:
        d, zero = res.counts, seen['zero']
        res.did = (f'sim: timeout +{d.get("timeouts", 0)}, zero torque '
                   f'{"yes" if zero else "NO"}; new mpc_node commanding '
                   f'{res.window[1] - seen["start"]:.1f} s after its start')
        res.ok = zero and timed_out(d) and seen['first'] is not None

    return run_case(system, Case('mpc_node SIGKILL + restart', 'SIGKILL, start again',
                                 inject=inject, counters='sim', judge=judge,
                                 settle=lambda before, end: system.wait_sim(before, timed_out),
                                 upright='recover'))


def sim_restart_case(system: FaultSystem) -> CaseResult:
    """SIGKILL sim_node under a running mpc_node, start it again: ERROR, then a resume."""
    first = []

    def inject(before: dict[str, str]) -> int:
        system.kill('sim_node', signal.SIGKILL)
        # the outage itself, before the new sim: a sim_node that starts again within
        # max_measurement_gap (a fast machine) would otherwise be no outage at all
        system.wait_mpc(before, lambda d: d.get('outages', 0) >= 1)
        t_start = time.monotonic()
        system.start('sim_node')
        first.append(system.first_arrival(GROUND_TRUTH, t_start, 30.0))
        return 1

    def judge(res: CaseResult) -> None:
        d = res.counts
        error = _level_seen(system, MEASUREMENT_DIAG_NAME, 2, res.window[0], time.monotonic())
        res.did = (f'mpc: stopped (outages +{d.get("outages", 0)}, ERROR '
                   f'{"reported" if error else "MISSING"}), re-initialised on the new sim '
                   f'(+{d.get("resets_resume", 0)}), swung up again')
        res.ok = error and d.get('resets_resume', 0) == 1 and first[0] is not None

    return run_case(system, Case(
        'sim_node SIGKILL + restart', 'SIGKILL, start again', inject=inject, judge=judge,
        settle=lambda before, end: system.wait_mpc(
            before, lambda d: d.get('resets_resume', 0) >= 1),
        upright='recover'))


def solver_case(system: FaultSystem, name: str, injected: str, seconds: float,
                recover_window: bool = False) -> CaseResult:
    """Run a system whose mpc_node was started with a solver fault; count what it did."""
    def judge(res: CaseResult) -> None:
        t0, end = res.window
        st = system.witness.statuses(DIAG_NAME, t0, end)
        fallbacks = sum(1 for _, s in st if s.level != bytes([0])
                        and ('fallback' in s.message or 'cannot control' in s.message))
        warn = sum(1 for _, s in st if s.level == bytes([1]))
        error = sum(1 for _, s in st if s.level == bytes([2]))
        res.count = int(system.controller_values().get('solver_failures', 0))
        statuses = sorted({kv.value for _, s in st for kv in s.values
                           if kv.key == 'solver_status'})
        res.did = (f'{len(st)} solves, {fallbacks} fallbacks ({warn} WARN: previous plan, '
                   f'{error} ERROR: no plan yet), statuses {statuses}')
        res.ok = system.node('mpc_node').alive() and fallbacks >= 1
        injected_at = [t for t, s in st if 'Injected' in s.message]
        if recover_window and injected_at:
            last = injected_at[-1]
            after = [s for t, s in st if t > last]
            ok_after = sum(1 for s in after if s.level == bytes([0]))
            res.did += f'; {ok_after} of {len(after)} solves OK afterwards'
            res.ok = res.ok and ok_after >= 1
            res.window = (injected_at[0], last)
            _judge_upright(system, res, last, recover=True)

    def inject(before: dict[str, str]) -> int:
        time.sleep(seconds)  # the fault is in mpc_node's parameters: watch it for a while
        return 0

    return run_case(system, Case(name, injected, inject=inject, counters=None, judge=judge,
                                 upright='none'))
