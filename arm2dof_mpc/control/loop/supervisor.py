# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
What mpc_node does with measurements it cannot trust and with missing ones.

`MeasurementSupervisor` stands in front of the ControlLoop. It rejects a bad measurement
without solving (counted per kind), keeps controlling from the estimator's prediction while
measurements are missing (coasting), stops commanding once no valid measurement arrived for
`max_measurement_gap`, and re-initialises the loop (estimator and warm start) when the arm
jumped (the plant was reset: several measurements in a row far outside the prediction) or
when measurements return after an outage (a restarted plant, also one whose clock went
back). It knows no ROS: the node hands it arrays and integer-nanosecond times and publishes
what it returns.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import math
import statistics
from typing import Any

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.loop.control_loop import ControlLoop, LoopSample
from arm2dof_mpc.errors import MessageError
import numpy as np

__all__ = ['MeasurementSupervisor', 'Solved', 'Event', 'REJECT_KINDS', 'RESET_REASONS',
           'COAST_ON_REJECT_PERIODS', 'WAITING', 'MEASURED', 'COASTING', 'STOPPED', 'OK', 'WARN',
           'ERROR']

# why a /joint_states message is not used (each kind counted on its own)
REJECT_KINDS = (
    'duplicate_names',   # a joint name appears twice
    'missing_joints',    # joint1 or joint2 absent (unknown names only, or too few)
    'position_count',    # len(position) != len(name)
    'velocity_count',    # len(velocity) != len(name)
    'effort_count',      # effort neither empty nor len(name)
    'nonfinite',         # NaN or Inf in position, velocity or effort
    'absurd',            # finite but no real arm gets there (|angle| or |speed| > 1e3)
    'stale',             # stamp not newer than the previous measurement
    'future',            # stamp ahead of this node's clock by more than half a period
    'outlier',           # angles far outside the EKF's prediction (chi-square)
)
# why the loop was re-initialised
RESET_REASONS = ('resume', 'jump')

ABSURD_ANGLE = 1e3          # [rad]
ABSURD_SPEED = 1e3          # [rad/s]
ABSURD_EFFORT = 1e3         # [N m]
FUTURE_PERIODS = 0.5        # a stamp further ahead than this part of a period is rejected
COAST_AFTER_PERIODS = 1.5   # coast when no valid measurement arrived for this long
COAST_ON_REJECT_PERIODS = 0.5  # a rejected measurement is replaced by a coast solve at once
COAST_SPACING_PERIODS = 0.5  # at least this long after the end of the previous solve
JUMP_SAMPLES = 3            # outliers in a row that mean the arm jumped
FAST_SAMPLES = 5            # spacings in a row below half the sensor period: say so (once)
SPACING_WINDOW = 8          # stamp spacings whose median tells a sensor's real period
# The consistency test looks at the two angles only: a reset or restarted plant moves them by
# up to pi (chi-square ~ 150), while the speeds' innovations also grow with every error in
# the torque timing (a late solve on a loaded machine), which is no reason to reject.
NIS_COMPONENTS = (0, 1)
NIS_THRESHOLD = 30.0        # chi-square, 2 degrees of freedom: p = 3e-7 (a 1.5 rad error)
WARN_HOLD = 5.0             # [s] WARN for this long after a rejected or dropped measurement

WAITING, MEASURED, COASTING, STOPPED = 'waiting', 'measured', 'coasting', 'stopped'
OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs/DiagnosticStatus levels (as numbers)


@dataclass
class Event:
    """Something the node should log: a throttling key, a level and the line."""

    key: str
    level: str          # 'info', 'warn' or 'error'
    text: str


@dataclass
class Solved:
    """A solve to publish: the loop sample, the time it refers to, how it was started."""

    sample: LoopSample
    stamp_ns: int       # measurement stamp, or the predicted instant when coasting
    coasted: bool       # solved from the prediction, without a measurement


class MeasurementSupervisor:
    """
    Gate measurements into a ControlLoop; coast, stop and re-initialise it as needed.

    Times are integer nanoseconds: `stamp_ns` on the plant's clock, `now_ns` / `arrival_ns`
    on this node's clock (the same clock on one machine; only differences of node times and
    differences of stamps are used, apart from the `future` check).
    """

    def __init__(self, loop: ControlLoop, rate_hz: float, max_gap: float,
                 jump_samples: int = JUMP_SAMPLES, nis_threshold: float = NIS_THRESHOLD,
                 per_sample: int = 1) -> None:
        self.loop = loop
        self.period_ns = int(round(1e9 / rate_hz))
        # a sensor faster than the controller: `per_sample` measurements per period, the
        # ones between the solves fused without solving (ControlLoop.observe)
        self.sensor_ns = self.period_ns // max(int(per_sample), 1)
        self.next_solve_ns: int | None = None   # stamp from which a measurement is solved on
        self.fused_between = 0
        self._fast_run = 0      # measurements in a row closer than half the sensor's period
        self.fast_warned = False
        self._spacings: deque[int] = deque(maxlen=SPACING_WINDOW)   # between stamps [ns]
        self._spacing_ns = self.sensor_ns   # the spacing _solve_due allows for (cached)
        self.max_gap_ns = int(round(max_gap * 1e9))
        self.jump_samples = int(jump_samples)
        self.nis_threshold = float(nis_threshold)
        self.mode = WAITING
        self.rejected = dict.fromkeys(REJECT_KINDS, 0)
        self.resets = dict.fromkeys(RESET_REASONS, 0)
        self.dropped = 0              # samples that never arrived (stamp gaps), e.g. under load
        self.coast_solves = 0
        self.outages = 0              # times commanding stopped for want of measurements
        self.last_nis: float | None = None
        self.last_stamp_ns: int | None = None
        self.last_valid_ns: int | None = None   # arrival of the last valid measurement
        self.last_solve_end_ns: int | None = None
        self.last_trouble_ns: int | None = None  # last rejected or dropped measurement
        self.events: list[Event] = []
        self._rejected_since_valid = 0
        self._outlier_run = 0

    @classmethod
    def from_settings(cls, loop: ControlLoop, settings: Settings) -> MeasurementSupervisor:
        """Supervise `loop` at the sample rate and gap of a parameter file."""
        return cls(loop, settings.timing.rate_hz, settings.supervisor.max_measurement_gap,
                   per_sample=settings.measurements_per_sample)

    # ------------------------------------------------------------------
    def reject(self, kind: str, text: str, now_ns: int) -> MessageError:
        """Count a rejected measurement of `kind`; return the error to raise."""
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        self._rejected_since_valid += 1
        self.last_trouble_ns = now_ns
        self.events.append(Event(
            'reject-' + kind, 'warn',
            f'rejected /joint_states ({kind}): {text} [{self.rejected[kind]} so far]; '
            + ('controlling from the prediction' if self.mode in (MEASURED, COASTING)
               else 'not controlling')))
        return MessageError(kind, text)

    def measurement(self, x: Any, effort: Any, stamp_ns: int, arrival_ns: int
                    ) -> Solved | None:
        """
        Check a parsed measurement and solve on it; MessageError (counted) if rejected.

        With a sensor faster than the controller, a measurement before the next solve is due
        is fused without a solve (None: nothing to publish).
        """
        x = np.asarray(x, float).reshape(-1)
        if effort is not None:
            effort = np.asarray(effort, float).reshape(-1)
        self._check_values(x, effort, arrival_ns)
        ahead = stamp_ns - arrival_ns
        if ahead > FUTURE_PERIODS * self.period_ns:
            raise self.reject('future', f"stamp {ahead * 1e-9:.3f} s ahead of this node's "
                                        'clock', arrival_ns)
        reason = None
        if self.mode == STOPPED:
            reason = 'resume'
        elif self.mode in (MEASURED, COASTING):
            reason = self._check_continuity(x, effort, stamp_ns, arrival_ns)
        if reason is not None:
            self._reset(reason, arrival_ns)
        elif self.mode in (MEASURED, COASTING):
            self._note_spacing(stamp_ns - self.last_stamp_ns)
            missing = round((stamp_ns - self.last_stamp_ns) / self.sensor_ns) - 1
            lost = max(0, missing - self._rejected_since_valid)
            if lost:
                self.dropped += lost
                self.last_trouble_ns = arrival_ns
            if self.mode == COASTING:
                self.events.append(Event('coast-end', 'info', 'valid measurements again after '
                                         f'{(arrival_ns - self.last_valid_ns) * 1e-6:.0f} ms '
                                         'of coasting'))
        self.mode = MEASURED
        self.last_stamp_ns = stamp_ns
        self.last_valid_ns = arrival_ns
        self._rejected_since_valid = 0
        self._outlier_run = 0
        if not self._solve_due(stamp_ns):
            self.loop.observe(x, stamp_ns * 1e-9, effort)
            self.fused_between += 1
            return None
        self.next_solve_ns = stamp_ns + self.period_ns
        return Solved(self.loop.sample(x, stamp_ns * 1e-9, effort), stamp_ns, False)

    def _check_values(self, x: np.ndarray, effort: np.ndarray | None, arrival_ns: int) -> None:
        """Reject NaN or Inf ('nonfinite') and values no real arm gets to ('absurd')."""
        xs = x.tolist()
        # plain comparisons (NaN fails every one of them): the usual case decided at once
        if (all(-ABSURD_ANGLE <= v <= ABSURD_ANGLE for v in xs[:2])
                and all(-ABSURD_SPEED <= v <= ABSURD_SPEED for v in xs[2:])
                and (effort is None
                     or all(-ABSURD_EFFORT <= v <= ABSURD_EFFORT for v in effort.tolist()))):
            return
        if not np.all(np.isfinite(x)) or (effort is not None and not np.all(np.isfinite(effort))):
            raise self.reject('nonfinite', 'NaN or Inf in the joint state', arrival_ns)
        raise self.reject('absurd', f'implausible joint state {_short(x)}', arrival_ns)

    def _note_spacing(self, spacing_ns: int) -> None:
        """Say once when the measurements come much faster than the parameters say."""
        self._spacings.append(spacing_ns)
        if len(self._spacings) == self._spacings.maxlen:   # (statistics: no numpy call)
            self._spacing_ns = min(self.sensor_ns, int(statistics.median(self._spacings)))
        self._fast_run = self._fast_run + 1 if spacing_ns < self.sensor_ns // 2 else 0
        if self._fast_run >= FAST_SAMPLES and not self.fast_warned:
            self.fast_warned = True
            self.events.append(Event(
                'fast-sensor', 'info',
                f'measurements arrive every {spacing_ns * 1e-6:.1f} ms, more often than the '
                f'{self.sensor_ns * 1e-6:g} ms of rate_hz / sensor_rate_hz: solving once per '
                f'{self.period_ns * 1e-6:g} ms and fusing the others; set sensor_rate_hz to '
                "the sensor's rate (lost measurements are counted by it)"))

    def _solve_due(self, stamp_ns: int) -> bool:
        """Tell whether a measurement (or a coast) at stamp_ns is the controller's sample."""
        if self.next_solve_ns is None:
            return True
        # half the sensor's period early is still the sample (jitter); the period the stamps
        # show when a sensor is faster than the parameters say (kept by _note_spacing)
        return stamp_ns >= self.next_solve_ns - self._spacing_ns // 2

    def _check_continuity(self, x: np.ndarray, effort: np.ndarray | None, stamp_ns: int,
                          arrival_ns: int) -> str | None:
        """
        Reject a stale stamp or an outlier; a run of outliers is a jump ('jump', reset).

        Stamps that went back for good (a plant restarted on another clock) are rejected
        until max_measurement_gap has passed; the first one after that resumes.
        """
        if stamp_ns <= self.last_stamp_ns:
            raise self.reject('stale', f'stamp {(self.last_stamp_ns - stamp_ns) * 1e-9:.3f} s '
                                       'older than the previous measurement', arrival_ns)
        nis = self.loop.innovation_nis(x, stamp_ns * 1e-9, effort, NIS_COMPONENTS)
        self.last_nis = nis
        if nis is None or nis <= self.nis_threshold:
            self._outlier_run = 0
            return None
        self._outlier_run += 1
        if self._outlier_run < self.jump_samples:
            raise self.reject('outlier', f'{_short(x)} is far outside the prediction '
                                         f'(chi-square {nis:.0f} > {self.nis_threshold:g})',
                              arrival_ns)
        return 'jump'

    def _reset(self, reason: str, now_ns: int) -> None:
        gap = (now_ns - self.last_valid_ns) * 1e-9 if self.last_valid_ns is not None else 0.0
        why = {
            'resume': f'valid measurements again after {gap:.1f} s without',
            'jump': f'{self.jump_samples} measurements in a row far outside the prediction '
                    '(the arm was reset or moved)',
        }[reason]
        self.loop.reset()
        self.next_solve_ns = None
        self.resets[reason] += 1
        self.events.append(Event('reset-' + reason, 'warn' if reason != 'resume' else 'info',
                                 f'{why}: estimator and warm start re-initialised, '
                                 'controlling again'))

    # ------------------------------------------------------------------
    def tick(self, now_ns: int, after_periods: float = COAST_AFTER_PERIODS) -> Solved | None:
        """
        Coast when a measurement is overdue, stop past max_measurement_gap.

        Overdue: no valid measurement for `after_periods` sample periods (the node's timer
        uses 1.5; right after a rejected measurement the node asks with 0.5, so the rejected
        sample is replaced by a solve on the prediction when it was due). Never closer than
        half a period to the end of the previous solve, so neither a flood of bad messages
        nor a solver slower than the sample rate makes the solves pile up.
        """
        if self.mode in (WAITING, STOPPED):
            return None
        since = now_ns - self.last_valid_ns
        if since > self.max_gap_ns:
            self.mode = STOPPED
            self.outages += 1
            self.events.append(Event('stopped', 'error', f'no valid measurement for '
                                     f'{since * 1e-9:.2f} s (max_measurement_gap '
                                     f'{self.max_gap_ns * 1e-9:g} s): commands stopped'))
            return None
        if since <= after_periods * self.period_ns or not self._solve_due(
                self.last_stamp_ns + since):
            return None
        if (self.last_solve_end_ns is not None
                and now_ns - self.last_solve_end_ns < COAST_SPACING_PERIODS * self.period_ns):
            return None  # a solve just ended (the solver is slower than the sample rate)
        sample = self.loop.predicted_sample((self.last_stamp_ns + since) * 1e-9)
        if sample is None:
            return None
        if self.mode != COASTING:
            self.mode = COASTING
            self.events.append(Event('coasting', 'warn', f'no valid measurement for '
                                     f'{since * 1e-6:.0f} ms: controlling from the prediction'))
        self.coast_solves += 1
        return Solved(sample, self.last_stamp_ns + since, True)

    def published(self, solved: Solved, now_ns: int) -> None:
        """Note that the torque of `solved` was published at now_ns (node clock)."""
        self.loop.published(solved.sample, now_ns * 1e-9)
        self.last_solve_end_ns = now_ns

    def take_events(self) -> list[Event]:
        """Return the events since the last call (the node logs them)."""
        events, self.events = self.events, []
        return events

    # ------------------------------------------------------------------
    @property
    def commanding(self) -> bool:
        """Tell whether the node should be publishing commands."""
        return self.mode in (MEASURED, COASTING)

    def gap_s(self, now_ns: int) -> float:
        """Return the time since the last valid measurement arrived [s] (nan before one)."""
        return math.nan if self.last_valid_ns is None else (now_ns - self.last_valid_ns) * 1e-9

    def status(self, now_ns: int) -> tuple[int, str]:
        """Return (level OK/WARN/ERROR, message) for the diagnostics."""
        gap = self.gap_s(now_ns)
        if self.mode == WAITING:
            return WARN, 'waiting for a valid measurement'
        if self.mode == STOPPED:
            return ERROR, (f'cannot control: no valid measurement for {gap:.1f} s '
                           f'(> max_measurement_gap {self.max_gap_ns * 1e-9:g} s)')
        if self.mode == COASTING:
            return WARN, f'coasting on the prediction: no valid measurement for {gap * 1e3:.0f} ms'
        recent = (self.last_trouble_ns is not None
                  and now_ns - self.last_trouble_ns < WARN_HOLD * 1e9)
        if recent:
            parts = [f'{k} {v}' for k, v in self.rejected.items() if v]
            if self.dropped:
                parts.append(f'dropped {self.dropped}')
            return WARN, 'measurements rejected or dropped: ' + ', '.join(parts)
        return OK, 'measurements ok'

    def values(self, now_ns: int) -> dict[str, Any]:
        """Return the counters for the diagnostics (every kind, zeros included)."""
        out: dict[str, Any] = {'mode': self.mode}
        out.update({f'rejected_{k}': v for k, v in self.rejected.items()})
        out['rejected_total'] = sum(self.rejected.values())
        out['measurements_dropped'] = self.dropped
        out['coast_solves'] = self.coast_solves
        out['measurements_fused_between'] = self.fused_between
        out['outages'] = self.outages
        out.update({f'resets_{k}': v for k, v in self.resets.items()})
        gap = self.gap_s(now_ns)
        out['measurement_gap_ms'] = gap * 1e3 if math.isfinite(gap) else math.nan
        out['innovation_nis'] = self.last_nis if self.last_nis is not None else math.nan
        return out


def _short(x: np.ndarray) -> str:
    return '[' + ', '.join(f'{v:.3g}' for v in x) + ']'
