# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Safe failure: stop driving an arm the controller does not understand, and brake it.

A controller whose model is badly wrong pumps energy into the arm until it spins. The
`SafetyMonitor` watches what does not depend on that model: the measured joint speeds. It
trips when a measured speed is far beyond the limit (`trip_speed`, on two samples in a row,
or 1.5 x that once), or when the torque about to be sent would take a joint beyond 1.5
`trip_speed` within one sample (the model's one-step prediction from the estimate: an arm
falling past what the torque limit holds, whipped around; the loop first solves again a
feedback correction that would go beyond `trip_speed`). While tripped the loop does not run
the MPC: the arm is braked (the model's gravity torque held, each joint's speed damped with
its inertia over brake_time, clipped), and the stop is reported (ERROR on /diagnostics,
`safe_stops`). Once the measured speeds stayed below `resume_speed` for `resume_samples`
samples the MPC takes over again from a cold start.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params, ArmParams, NU, NX
import numpy as np

__all__ = ['SafetyMonitor', 'SafetyLimits']


@dataclass(frozen=True)
class SafetyLimits:
    """When the monitor trips and when it lets the MPC go on (0 or less: that trip off)."""

    trip_speed: float      # [rad/s] measured |omega| beyond this on 2 samples in a row
    brake_time: float      # [s] the brake removes the speed in about this time
    resume_speed: float    # [rad/s] measured |omega| below this ...
    resume_samples: int    # ... on this many samples in a row: resume

    @classmethod
    def from_settings(cls, s: Settings) -> SafetyLimits:
        """Return the limits of a parameter file (its `supervisor` group's safe_* values)."""
        v = s.supervisor
        return cls(v.safe_stop_speed, v.safe_stop_brake_time, v.safe_resume_speed,
                   v.safe_resume_samples)


class SafetyMonitor:
    """Trip on a runaway speed (measured or one sample on); brake; resume when calm."""

    def __init__(self, arm: ArmParams, tau_max: float, limits: SafetyLimits) -> None:
        self.arm = arm
        self.tau_max = float(tau_max)
        self.limits = limits
        self.stops = 0
        self.reset()

    @classmethod
    def from_settings(cls, s: Settings) -> SafetyMonitor:
        """Build the monitor of a parameter file."""
        return cls(arm_params(s.arm), s.problem.tau_max, SafetyLimits.from_settings(s))

    def reset(self) -> None:
        """Not tripped; no history (the count of stops stays)."""
        self.tripped = False
        self.reason = ''
        self._fast = 0     # samples in a row beyond trip_speed
        self._calm = 0     # samples in a row below resume_speed while tripped

    def check(self, z: np.ndarray) -> bool:
        """
        Look at one measurement z (the full state); return whether tripped.

        Returns True while the MPC must not drive the arm (the loop brakes); the sample that
        ends a stop returns False (and `resumed` tells the loop to start the MPC cold).
        """
        return self.check_speed(float(np.max(np.abs(np.asarray(z, float)[2:NX]))))

    def check_speed(self, speed: float) -> bool:
        """Return `check` of a measurement whose largest |omega| is `speed` [rad/s]."""
        lim = self.limits
        self.resumed = False
        if self.tripped:
            self._calm = self._calm + 1 if speed < lim.resume_speed else 0
            if self._calm >= lim.resume_samples:
                self.tripped, self.reason, self.resumed = False, '', True
                self._fast = 0
            return self.tripped
        self._fast = self._fast + 1 if lim.trip_speed > 0 and speed > lim.trip_speed else 0
        if self._fast >= 2 or (lim.trip_speed > 0 and speed > 1.5 * lim.trip_speed):
            return self._trip(f'measured joint speed {speed:.1f} rad/s beyond '
                              f'{lim.trip_speed:g} rad/s')
        return False

    def check_whip(self, speed: float | None) -> bool:
        """
        Trip when the torque chosen would take a joint beyond 1.5 trip_speed within a sample.

        speed: `whip_speed` of that torque (None: within trip_speed). A plan
        that trades the speed limit for the angles (an arm falling past what the torque limit
        holds) whips a link around; braking then, not a sample later, keeps the fall slow.
        """
        if self.tripped:
            return True
        if speed is not None and speed > 1.5 * self.limits.trip_speed:
            return self._trip(f'the torque would take a joint to {speed:.1f} rad/s '
                              f'(beyond {self.limits.trip_speed:g}) within a sample')
        return False

    def whip_speed(self, x: np.ndarray, tau: np.ndarray, period: float) -> float | None:
        """
        Return the largest joint speed one sample on when beyond trip_speed, else None.

        One explicit step of the model's accelerations at x under tau (plain floats: a few
        microseconds, no solver call in the feedback path).
        """
        if self.limits.trip_speed <= 0:
            return None
        xs = np.asarray(x, float)[:NX].tolist()
        us = np.asarray(tau, float).reshape(NU).tolist()
        if not all(map(math.isfinite, xs + us)):
            return None
        try:
            a1, a2 = model.accelerations(xs, us, self.arm, math)
        except (OverflowError, ValueError, ZeroDivisionError):
            return None
        w = max(abs(xs[2] + period * a1), abs(xs[3] + period * a2))
        return w if math.isfinite(w) and w > self.limits.trip_speed else None

    def speed_limited(self, x: np.ndarray, u: np.ndarray, gain: np.ndarray, offset: np.ndarray,
                      period: float, limit: float) -> np.ndarray | None:
        """
        Return the command nearest u whose one-step speeds stay within limit (None: none does).

        The arm gets gain * u + offset; the one-step speeds of `whip_speed` are affine in it,
        omega + period M^-1 (gain * u + offset - b - f), so with |u| <= tau_max this is a
        2-variable QP with 8 rows, solved by trying its vertices, edges and interior (plain
        floats, microseconds): the bounded-time answer to a torque that would whip a link.
        """
        xs = np.asarray(x, float)[:NX].tolist()
        m11, m12, m22 = model.mass_matrix(xs[1], self.arm, math)
        b1, b2 = model.bias_forces(xs, self.arm, math)
        f1, f2 = model.friction_torques(xs, self.arm, math)
        det = m11 * m22 - m12 * m12
        inv = ((m22 / det, -m12 / det), (-m12 / det, m11 / det))
        g, d = np.asarray(gain, float).tolist(), np.asarray(offset, float).tolist()
        r = (d[0] - b1 - f1, d[1] - b2 - f2)
        rows, rhs = [], []          # G u <= h
        for i in (0, 1):
            a = [period * inv[i][j] * g[j] for j in (0, 1)]
            c = xs[2 + i] + period * (inv[i][0] * r[0] + inv[i][1] * r[1])
            rows += [a, [-a[0], -a[1]]]
            rhs += [limit - c, limit + c]
        for j in (0, 1):
            e = [float(j == 0), float(j == 1)]
            rows += [e, [-e[0], -e[1]]]
            rhs += [self.tau_max, self.tau_max]
        out = _nearest_in_polygon(np.asarray(u, float).reshape(NU), np.array(rows),
                                  np.array(rhs))
        return None if out is None else np.clip(out, -self.tau_max, self.tau_max)

    def _trip(self, reason: str) -> bool:
        self.tripped, self.reason = True, reason
        self.stops += 1
        self._calm = 0
        return True

    def brake(self, z: np.ndarray) -> np.ndarray:
        """
        Return the braking torque at the measured state z: gravity held, speed damped.

        tau = G(q) - diag(M(q)) omega / brake_time, clipped: the model's gravity torque
        resists a fall (the work of gravity and of G cancel) and the damping takes the
        kinetic energy out joint by joint; nothing is planned, nothing is pumped in.
        """
        x = np.asarray(z, float)[:NX]
        m11, _, m22 = model.mass_matrix(x[1], self.arm, np)
        gravity = np.array(model.bias_forces(np.array([x[0], x[1], 0.0, 0.0]), self.arm, np),
                           float)
        damping = np.array([m11, m22]) / max(self.limits.brake_time, 1e-3)
        u = gravity - damping * x[2:]
        u = np.where(np.isfinite(u), u, 0.0)
        return np.clip(u, -self.tau_max, self.tau_max).reshape(NU)


def _nearest_in_polygon(r: np.ndarray, G: np.ndarray, h: np.ndarray,
                        tol: float = 1e-9) -> np.ndarray | None:
    """Return argmin |u - r| s.t. G u <= h in two dimensions (None: empty); plain floats."""
    rows = G.tolist()
    hs = h.tolist()
    r0, r1 = r.tolist()
    scale = tol * max(1.0, max(abs(v) for v in hs))

    def feasible(u0: float, u1: float) -> bool:
        return all(a * u0 + b * u1 <= c + scale for (a, b), c in zip(rows, hs))

    if feasible(r0, r1):
        return r.copy()
    candidates = []
    for (a, b), c in zip(rows, hs):             # on one row: the projection onto its line
        n2 = a * a + b * b
        if n2 > 0.0:
            t = (a * r0 + b * r1 - c) / n2
            candidates.append((r0 - t * a, r1 - t * b))
    for i, ((a, b), c) in enumerate(zip(rows, hs)):   # on two rows: their corner
        for (e, f), g in zip(rows[i + 1:], hs[i + 1:]):
            det = a * f - b * e
            if abs(det) > 1e-12 * max(1.0, a * a + b * b, e * e + f * f):
                candidates.append(((c * f - b * g) / det, (a * g - c * e) / det))
    best, best_d = None, math.inf
    for u0, u1 in candidates:
        d = (u0 - r0) ** 2 + (u1 - r1) ** 2
        if d < best_d and feasible(u0, u1):
            best, best_d = (u0, u1), d
    return None if best is None else np.array(best)
