# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The simulated arm: fine RK4 integration of the true dynamics, torque saturation, noise.

The plant may differ from the controller's model (`plant.*` parameters: masses, lengths,
gravity, torque limit), add a constant torque disturbance and apply each command only after
an input delay.
"""

from __future__ import annotations

import math

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import ArmParams, NU, NX
import casadi as ca
import numpy as np

__all__ = ['Plant']

CHUNK = 25  # fine RK4 steps per CasADi call


class Plant:
    """True arm state, advanced under a zero-order-held torque, measured with Gaussian noise."""

    def __init__(self, arm: ArmParams, x0, tau_max: float, noise_std, seed: int = 0,
                 plant_dt: float = 1e-3, disturbance=(0.0, 0.0),
                 input_delay: float = 0.0) -> None:
        self.arm = arm
        self.tau_max = float(tau_max)
        self.noise_std = np.asarray(noise_std, float).reshape(NX)
        self.plant_dt = float(plant_dt)
        self.x0 = np.asarray(x0, float).reshape(NX)
        self.seed = int(seed)
        self.disturbance = np.asarray(disturbance, float).reshape(NU)  # [N m] always acting
        self.input_delay = float(input_delay)   # [s] command arrival -> torque acting
        xs = ca.SX.sym('x', NX)
        us = ca.SX.sym('u', NU)
        hs = ca.SX.sym('h')
        self._step = ca.Function('plant_step', [xs, us, hs], [model.rk4_expr(xs, us, hs, arm)])
        # CHUNK steps of length h in one call (h the input): 15x fewer calls per sample
        self._chunk = ca.Function('plant_chunk', [xs, us, hs], [
            model.rk4_expr(xs, us, hs * CHUNK, arm, steps=CHUNK)])
        self.saturations = 0
        self.reset()

    @classmethod
    def from_settings(cls, s: Settings, seed: int | None = None) -> Plant:
        """Build the plant that a parameter file describes (`plant.*` values where set)."""
        return cls(ArmParams(**s.plant_arm()), s.x0, s.plant_torque_limit, s.noise_std,
                   s.seed if seed is None else seed, s.plant_dt, s.plant_torque_disturbance,
                   s.plant_input_delay)

    def reset(self, x0=None) -> None:
        """Back to x0 (or the given state) at t = 0, noise generator re-seeded."""
        self.x = (self.x0 if x0 is None else np.asarray(x0, float).reshape(NX)).copy()
        self.t = 0.0
        self.u = np.zeros(NU)
        self.pending: list[tuple[float, np.ndarray]] = []  # (acting from [s], torque)
        self.rng = np.random.default_rng(self.seed)

    def snapshot(self) -> tuple:
        """Return what `restore` needs to put the plant back (state, time, torques)."""
        return self.x.copy(), self.t, self.u.copy(), list(self.pending)

    def restore(self, snap: tuple) -> None:
        """Put the plant back to a snapshot."""
        x, self.t, u, pending = snap
        self.x, self.u, self.pending = x.copy(), u.copy(), list(pending)

    def saturate(self, u) -> np.ndarray:
        """Torque clipped to the limits; non-finite entries become 0."""
        u = np.asarray(u, float).reshape(NU)
        u = np.where(np.isfinite(u), u, 0.0)
        clipped = np.clip(u, -self.tau_max, self.tau_max)
        if np.any(clipped != u):
            self.saturations += 1
        return clipped

    def set_torque(self, u) -> np.ndarray:
        """Apply u (saturated) from now on, or after `input_delay`; returns the saturated u."""
        u = self.saturate(u)
        if self.input_delay > 0:
            self.pending.append((self.t + self.input_delay, u))
        else:
            self.u = u
        return u

    def advance(self, duration: float) -> np.ndarray:
        """Integrate for `duration` seconds in steps of at most plant_dt (delayed switches)."""
        end = self.t + max(duration, 0.0)
        while self.pending and self.pending[0][0] < end:
            t_switch, u = self.pending.pop(0)
            self._integrate(t_switch - self.t)
            self.u = u
        self._integrate(end - self.t)
        self.t = end
        return self.x

    def _integrate(self, duration: float) -> None:
        """Integrate the held torque (plus the disturbance) for `duration` seconds."""
        if duration <= 0:
            return
        n = max(1, math.ceil(duration / self.plant_dt - 1e-9))
        h = duration / n
        x = self.x
        u = self.u + self.disturbance
        for _ in range(n // CHUNK):
            x = self._chunk(x, u, h)
        for _ in range(n % CHUNK):
            x = self._step(x, u, h)
        x = np.asarray(x, float).reshape(NX)
        if not np.all(np.isfinite(x)):  # cannot happen with bounded torque; keep the state sane
            raise FloatingPointError(f'plant state became non-finite at t = {self.t:.3f} s')
        self.x = x
        self.t += duration

    def measure(self) -> np.ndarray:
        """Return the true state plus independent Gaussian noise (std per state)."""
        return self.x + self.rng.standard_normal(NX) * self.noise_std
