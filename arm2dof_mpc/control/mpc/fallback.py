# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
What the MPC applies when a solve gives nothing usable: the last good plan, or a brake.

`PlanFallback` keeps the last good plan (states and torques) and its age in samples. When a
solve fails it gives the plan's next torque; a used-up plan gives no torque (holding its last
one for ever, with every solve failing, pumped energy into the arm until it spun at ~100
rad/s); without a plan it brakes: zero torque within omega_max, a torque against the excess
speed beyond it (tau . omega <= 0, so the arm's energy can only fall).
"""

from __future__ import annotations

import math

from arm2dof_mpc.control.model import NU, NX
import numpy as np

__all__ = ['PlanFallback', 'BRAKE_GAIN']

BRAKE_GAIN = 5.0   # [N m s/rad] against the speed beyond omega_max


class PlanFallback:
    """The last good plan of a controller and the torque it gives when a solve fails."""

    def __init__(self, N: int, tau_max: float, omega_max: float) -> None:
        self.N = int(N)
        self.tau_max = float(tau_max)
        self.omega_max = float(omega_max)
        self.reset()

    def reset(self) -> None:
        """No plan, no state seen."""
        self.X: np.ndarray | None = None    # (N+1, 4) states of the last good plan
        self.U: np.ndarray | None = None    # (N, 2) its torques
        self.age = 0                        # samples since the plan was computed
        self.x_last: np.ndarray | None = None  # the state of the last solve (for the brake)

    def accept(self, X: np.ndarray, U: np.ndarray) -> None:
        """Take a new plan, valid from now."""
        self.X, self.U, self.age = X, U, 0

    def torque(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Give a failed sample (u, X, U): the plan's next control as it ages, or the brake."""
        if self.U is not None:
            self.age += 1
            k = self.age
            u = self.U[k] if k < self.N else self.brake(self.x_last)
            X, U = self.X, self.U
        else:
            u = self.brake(self.x_last)
            X = np.full((self.N + 1, NX), math.nan)
            U = np.zeros((self.N, NU))
        u = np.where(np.isfinite(u), u, 0.0)
        return np.clip(u, -self.tau_max, self.tau_max), X, U

    def brake(self, x: np.ndarray | None) -> np.ndarray:
        """
        Return the torque without a plan: zero within omega_max, against the excess beyond.

        A restarted controller on an arm that fell and spins freely (no friction) may fail
        every solve from there; braking the excess speed calms the arm until a solve works.
        """
        if x is None:
            return np.zeros(NU)
        w = np.asarray(x, float)[2:]
        excess = np.sign(w) * np.maximum(np.abs(w) - self.omega_max, 0.0)
        return np.clip(-BRAKE_GAIN * excess, -self.tau_max, self.tau_max)
