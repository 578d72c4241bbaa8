# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The MPC's weight schedule: swing-up weights far from the target, holding weights near it.

Noise-aware holding needs a torque weight about 100 x the paper's and theta2 weighted like
theta1; those weights are too slow for the swing-up. The schedule therefore uses the swing-up
weights (Q, R) until both angle errors of the state solved from are below `hold_enter`, then
the holding weights (hold_Q, hold_R), reached geometrically over `ramp_steps` solves, and the
swing-up weights again once an error exceeds `hold_exit` (hysteresis). hold_enter = 0: no
schedule, the swing-up weights always.
"""

from __future__ import annotations

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.model import angle_errors, NU, NX
from arm2dof_mpc.control.problem.parameters import weight_matrix
from arm2dof_mpc.errors import ConfigError
import numpy as np

__all__ = ['WeightSchedule', 'SWING', 'HOLD']

SWING, HOLD = 'swing', 'hold'


class WeightSchedule:
    """Which weights the next solve uses, from the states solved from (phase and ramp)."""

    def __init__(self, Q, R, hold_Q, hold_R, hold_enter: float, hold_exit: float,
                 ramp_steps: int) -> None:
        self.hold_enter = float(hold_enter)
        self.hold_exit = float(hold_exit)
        self.ramp_steps = max(0, int(ramp_steps))
        self.set_weights(Q, R, hold_Q, hold_R)
        self.reset()

    @classmethod
    def from_settings(cls, s: Settings) -> WeightSchedule:
        """Build the schedule of a parameter file (the ramp in solves at the sample rate)."""
        h = s.schedule
        return cls(s.problem.q_diag, s.problem.r_diag, h.hold_q_diag, h.hold_r_diag,
                   h.hold_enter, h.hold_exit, int(round(h.hold_ramp * s.timing.rate_hz)))

    @property
    def active(self) -> bool:
        """Tell whether the schedule switches weights at all (hold_enter > 0)."""
        return self.hold_enter > 0

    def set_weights(self, Q, R, hold_Q, hold_R) -> None:
        """Set the swing-up and holding weights (diagonals or matrices); ConfigError if bad."""
        mats = {}
        for name, w, n in (('Q', Q, NX), ('R', R, NU), ('hold_Q', hold_Q, NX),
                           ('hold_R', hold_R, NU)):
            mats[name] = weight_matrix(w, n, name)
            if n == NU and np.linalg.eigvalsh(mats[name]).min() <= 0:
                raise ConfigError(f'{name} must be positive definite')
        self._swing = (mats['Q'], mats['R'])
        self._hold = (mats['hold_Q'], mats['hold_R'])
        self._blended: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def reset(self) -> None:
        """Back to the swing-up weights; the next state decides the phase."""
        self.phase: str | None = None
        self.hold_age = 0     # solves since the holding weights were entered

    def update(self, x: np.ndarray, target: np.ndarray) -> None:
        """Pick the phase for a solve from state x (hysteresis on the larger angle error)."""
        if not self.active:
            return
        err = float(angle_errors(x, target).max())
        if self.phase != HOLD and err < self.hold_enter:
            self.phase, self.hold_age = HOLD, 0
        elif self.phase == HOLD and err > self.hold_exit:
            self.phase = SWING
        elif self.phase is None:
            self.phase = SWING
        if self.phase == HOLD:
            self.hold_age += 1

    @property
    def blend(self) -> float:
        """Return the weights' blend now: 0 the swing-up ones .. 1 the holding ones."""
        if self.phase != HOLD:
            return 0.0
        return 1.0 if self.ramp_steps == 0 else min(1.0, self.hold_age / self.ramp_steps)

    def weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (Q, R) in force: each entry exp((1 - w) log a + w log b) at blend w."""
        w = self.blend
        key = round(w, 9)
        if key not in self._blended:
            self._blended[key] = (_blend(self._swing[0], self._hold[0], w),
                                  _blend(self._swing[1], self._hold[1], w))
        return self._blended[key]


def _blend(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """Interpolate entry-wise geometrically from a (w = 0) to b (w = 1); linearly where 0."""
    if w <= 0:
        return a
    if w >= 1:
        return b
    pos = (a > 0) & (b > 0)
    out = (1 - w) * a + w * b
    out[pos] = np.exp((1 - w) * np.log(a[pos]) + w * np.log(b[pos]))
    return out
