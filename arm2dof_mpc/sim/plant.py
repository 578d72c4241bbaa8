# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The simulated arm: a `Plant` interface, one implementation over a physics engine, one factory.

A plant is something the loop can set a torque on, advance in time and measure (as MuJoCo's
`mj_step` or ros2_control's `read()` / `write()`): `Plant` is that interface. `SimulatedArm`
implements it for every simulated arm: the plant-side effects live there, in one place
(torque saturation at the plant's limit, the input delay, a constant torque disturbance, the
measurement noise and its seed, snapshots). The physics of the true arm (its masses,
lengths, joint friction, a payload) is an `Engine` that only integrates the state under a
constant joint torque: `Rk4Engine` (the package's own model by fine RK4 steps) or MuJoCo
(`plant_engine: mujoco`, sim/mujoco_engine.py). `make_plant` builds the plant a
parameter file describes; nothing else constructs one.

The plant may differ from the controller's model: `plant.m1 .. plant.g`, `plant.tau_max`,
`plant.torque_disturbance`, `plant.input_delay`, `plant.viscous_friction`,
`plant.coulomb_friction`, `plant.payload` are the plant's only.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, Protocol

from arm2dof_mpc.config import ARM_NAMES, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params, ArmParams, NU, NX
import casadi as ca
import numpy as np

__all__ = ['Plant', 'Engine', 'SimulatedArm', 'Rk4Engine', 'make_plant', 'plant_arm',
           'COULOMB_SMOOTHING']

CHUNK = 25  # fine RK4 steps per CasADi call
PEAK_DT = 0.025  # [s] with peak tracking: the true speed is looked at this often
# [rad/s] Coulomb friction as c tanh(omega / COULOMB_SMOOTHING) in the RK4 engine (the sign
# function smoothed so that RK4 at 1 ms stays stable: slope c / 0.01 per rad/s)
COULOMB_SMOOTHING = 0.01


class Plant(Protocol):
    """The arm as the closed loop sees it: set a torque, advance, measure, read the truth."""

    t: float              # [s] plant time
    x: np.ndarray         # (4,) the TRUE state
    u: np.ndarray         # (2,) [N m] the torque acting now (saturated)
    seed: int
    saturations: int      # commands clipped to the plant's torque limit

    def set_torque(self, u: Any) -> np.ndarray:
        """Apply u from now on (or after the input delay); return it as saturated."""

    def advance(self, duration: float) -> np.ndarray:
        """Integrate for `duration` seconds; return the true state."""

    def measure(self, x: np.ndarray | None = None) -> np.ndarray:
        """Return a measurement of the state (true state + noise; of x where given)."""

    def snapshot(self) -> Any:
        """Return what `restore` needs to put the plant back."""

    def restore(self, snap: Any) -> None:
        """Put the plant back to a snapshot."""

    def reset(self, x0: Any = None) -> None:
        """Back to x0 (or the given state) at t = 0."""


class Engine(Protocol):
    """The physics of the true arm: the state after `duration` s under constant torques."""

    def integrate(self, x: np.ndarray, tau: np.ndarray, duration: float) -> np.ndarray:
        """Return the state after `duration` seconds under the joint torques tau."""


@dataclass(frozen=True)
class Rk4Engine:
    """The package's model (plus joint friction) by RK4 steps of at most plant_dt."""

    arm: ArmParams
    plant_dt: float                           # [s]
    viscous: tuple[float, float] = (0.0, 0.0)  # [N m s/rad] -b omega per joint
    coulomb: tuple[float, float] = (0.0, 0.0)  # [N m] -c sign(omega) per joint (smoothed)

    def __post_init__(self) -> None:
        f = None
        if any(self.viscous) or any(self.coulomb):
            x = ca.SX.sym('x', NX)
            u = ca.SX.sym('u', NU)
            w = x[2:]
            b, c = ca.DM(self.viscous), ca.DM(self.coulomb)
            friction = -b * w - c * ca.tanh(w / COULOMB_SMOOTHING)
            f = ca.Function('f_plant', [x, u], [model.dynamics_expr(x, u + friction, self.arm)])
        object.__setattr__(self, '_step', model.rk4_function(self.arm, 1, f=f))
        # CHUNK steps in one call (input: their total length): 15x fewer calls per sample
        object.__setattr__(self, '_chunk', model.rk4_function(self.arm, CHUNK, f=f))

    def integrate(self, x: np.ndarray, tau: np.ndarray, duration: float) -> np.ndarray:
        """Return the state after `duration` seconds under the torques tau."""
        n = max(1, math.ceil(duration / self.plant_dt - 1e-9))
        h = duration / n
        for _ in range(n // CHUNK):
            x = self._chunk(x, tau, h * CHUNK)
        for _ in range(n % CHUNK):
            x = self._step(x, tau, h)
        return np.asarray(x, float).reshape(NX)


class SimulatedArm:
    """True arm state, advanced under a zero-order-held torque, measured with Gaussian noise."""

    def __init__(self, engine: Engine, x0, tau_max: float, noise_std, seed: int = 0,
                 disturbance=(0.0, 0.0), input_delay: float = 0.0,
                 track_peak: bool = False) -> None:
        self.engine = engine
        # the largest true |omega| per joint since take_peak(), looked at every PEAK_DT
        # between the samples (simulate's check of the speed limit between the nodes)
        self.track_peak = bool(track_peak)
        self.tau_max = float(tau_max)
        self.noise_std = np.asarray(noise_std, float).reshape(NX)
        self.x0 = np.asarray(x0, float).reshape(NX)
        self.seed = int(seed)
        self.disturbance = np.asarray(disturbance, float).reshape(NU)  # [N m] always acting
        self.input_delay = float(input_delay)   # [s] command arrival -> torque acting
        self.saturations = 0
        self.reset()

    def reset(self, x0=None) -> None:
        """Back to x0 (or the given state) at t = 0, noise generator re-seeded."""
        self.x = (self.x0 if x0 is None else np.asarray(x0, float).reshape(NX)).copy()
        self.t = 0.0
        self.u = np.zeros(NU)
        self.pending: list[tuple[float, np.ndarray]] = []  # (acting from [s], torque)
        self.rng = np.random.default_rng(self.seed)
        self.peak = np.abs(self.x[2:]).copy()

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
        """Integrate for `duration` seconds (delayed torque switches applied on the way)."""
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
        pieces = max(1, math.ceil(duration / PEAK_DT - 1e-9)) if self.track_peak else 1
        x = self.x
        for _ in range(pieces):
            x = self.engine.integrate(x, self.u + self.disturbance, duration / pieces)
            if not np.all(np.isfinite(x)):  # cannot happen with bounded torque; keep it sane
                raise FloatingPointError(f'plant state became non-finite at t = {self.t:.3f} s')
            if self.track_peak:
                self.peak = np.maximum(self.peak, np.abs(x[2:]))
        self.x = x
        self.t += duration

    def take_peak(self) -> np.ndarray:
        """Return the largest true |omega| per joint since the last call (track_peak only)."""
        peak, self.peak = self.peak, np.abs(self.x[2:]).copy()
        return peak

    def measure(self, x: np.ndarray | None = None) -> np.ndarray:
        """Return the true state (or x) plus independent Gaussian noise (std per state)."""
        return (self.x if x is None else x) + self.rng.standard_normal(NX) * self.noise_std


def plant_arm(s: Settings) -> ArmParams:
    """
    Return the simulated arm's parameters: `plant.<name>` where set, else the controller's.

    It carries the controller's known `payload` and the plant-only `plant.payload` on top,
    both point masses at the tip of link 2 (`ArmParams.with_payload`); no friction (the
    engine adds the known and the plant-only friction, unsmoothed).
    """
    return ArmParams(**s.plant_arm()).with_payload(s.arm.payload + s.plant.plant_payload)


def _engine(s: Settings) -> Engine:
    """Build the physics engine of a parameter file's plant."""
    if s.plant.plant_engine == 'mujoco':
        from arm2dof_mpc.sim.mujoco_engine import default_urdf, MujocoEngine

        # the package's URDF is the parameter file's arm: every value as for the RK4 plant;
        # a user's URDF is the truth, changed only by the plant.* values that are set
        overrides = (s.plant_arm() if not s.plant.plant_urdf else
                     {n: v for n in ARM_NAMES if (v := s.get(f'plant.{n}')) is not None})
        known = 0.0 if s.plant.plant_urdf else 1.0   # a user's URDF has its own friction, load
        return MujocoEngine(s.plant.plant_urdf or default_urdf(), overrides,
                            viscous=tuple(_friction(s, 'viscous', known)),
                            coulomb=tuple(_friction(s, 'coulomb', known)),
                            payload=s.plant.plant_payload + known * s.arm.payload,
                            timestep=s.plant.plant_dt)
    return Rk4Engine(plant_arm(s), s.plant.plant_dt, tuple(_friction(s, 'viscous')),
                     tuple(_friction(s, 'coulomb')))


def _friction(s: Settings, kind: str, known: float = 1.0) -> np.ndarray:
    """Return the simulated arm's friction of a kind: the known one (x `known`), plant.* on top."""
    return (known * np.asarray(s.get(f'{kind}_friction'), float)
            + np.asarray(s.get(f'plant.{kind}_friction'), float))


def make_plant(s: Settings, seed: int | None = None, *, x0=None, noise: bool = True,
               model_arm: bool = False, track_peak: bool = False) -> Plant:
    """
    Build the plant a parameter file describes (the one place a plant is constructed).

    seed: of the measurement noise (default the settings'); x0: the start state (default
    initial_state); noise False: exact measurements; model_arm: the controller's own arm by
    the RK4 engine, without any plant-only value (the open-loop replay of a plan);
    track_peak: the largest true speed between the samples is kept (`take_peak`).
    """
    start = s.x0 if x0 is None else x0
    std = s.plant.noise_std if noise else np.zeros(NX)
    seed = s.plant.seed if seed is None else seed
    if model_arm:
        return SimulatedArm(Rk4Engine(arm_params(s.arm), s.plant.plant_dt), start,
                            s.problem.tau_max, std, seed)
    return SimulatedArm(_engine(s), start, s.plant_torque_limit, std, seed,
                        s.plant.plant_torque_disturbance, s.plant.plant_input_delay, track_peak)
