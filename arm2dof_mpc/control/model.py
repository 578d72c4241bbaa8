# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The two-link arm: Lagrangian dynamics, RK4, kinematics, energy and clearance to circles.

Conventions (doc/design.md): x = [theta1, theta2, omega1, omega2], u = [tau1, tau2];
theta1 from the negative y axis counter-clockwise (0 = hanging), theta2 relative to link 1.

The equations of motion are written once, symbolically in CasADi; numeric evaluation goes
through CasADi Functions built from them, so the plant and every optimiser share one model.
The kinematics are written once for any array library (`numpy` or `casadi`).
"""

from __future__ import annotations

from dataclasses import dataclass
import functools
import math
from typing import Any, TYPE_CHECKING

from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.paper import TABLE_I
import casadi as ca
import numpy as np

if TYPE_CHECKING:
    from arm2dof_mpc.config import ArmSettings

__all__ = ['ArmParams', 'arm_params', 'forward_dynamics', 'mass_matrix', 'bias_forces',
           'friction_torques',
           'dynamics_expr', 'dynamics_function', 'rk4_step', 'rk4_expr', 'rk4_function',
           'elbow', 'tip', 'link2_points',
           'energy', 'clearances', 'min_clearance', 'wrap_angle', 'angle_errors', 'NX', 'NU',
           'COULOMB_SMOOTHING']

NX = 4  # [theta1, theta2, omega1, omega2]
NU = 2  # [tau1, tau2]
# [rad/s] the model's Coulomb friction is c tanh(omega / COULOMB_SMOOTHING): smooth enough
# for the plan's RK4 step of 0.1 s (slope c / 0.2 per rad/s); the simulated arm's is sharper
COULOMB_SMOOTHING = 0.2


@dataclass(frozen=True)
class ArmParams:
    """Arm parameters (paper Table I); I1, I2 are about each link's own pivot."""

    m1: float = TABLE_I['m1']     # [kg]
    m2: float = TABLE_I['m2']     # [kg]
    l1: float = TABLE_I['l1']     # [m]
    l2: float = TABLE_I['l2']     # [m]
    lc1: float = TABLE_I['lc1']   # [m] pivot -> centre of mass of link 1
    lc2: float = TABLE_I['lc2']   # [m] elbow -> centre of mass of link 2
    g: float = TABLE_I['g']       # [m/s^2]
    I1: float | None = None  # [kg m^2] default m1 l1^2 / 3 (uniform rod about its end)
    I2: float | None = None  # [kg m^2] default m2 l2^2 / 3
    viscous: tuple = (0.0, 0.0)  # [N m s/rad] joint friction torque -b omega, per joint
    coulomb: tuple = (0.0, 0.0)  # [N m] -c tanh(omega / COULOMB_SMOOTHING), per joint

    def __post_init__(self) -> None:
        for name in ('viscous', 'coulomb'):
            v = tuple(float(c) for c in np.ravel(getattr(self, name)))
            if len(v) != 2 or not all(math.isfinite(c) and c >= 0 for c in v):
                raise ConfigError(f'ArmParams.{name} = {getattr(self, name)!r}: must be two '
                                  'finite numbers >= 0')
            object.__setattr__(self, name, v)
        self._check_inertial()

    def _check_inertial(self) -> None:
        for name in ('m1', 'm2', 'l1', 'l2', 'lc1', 'lc2'):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f'ArmParams.{name} = {v!r}: must be a finite number > 0')
        if not (math.isfinite(self.g) and self.g >= 0):
            raise ConfigError(f'ArmParams.g = {self.g!r}: must be a finite number >= 0')
        if self.lc1 > self.l1:
            raise ConfigError(f'ArmParams.lc1 = {self.lc1} must be <= l1 = {self.l1}')
        if self.lc2 > self.l2:
            raise ConfigError(f'ArmParams.lc2 = {self.lc2} must be <= l2 = {self.l2}')
        if self.I1 is None:
            object.__setattr__(self, 'I1', self.m1 * self.l1 ** 2 / 3.0)
        if self.I2 is None:
            object.__setattr__(self, 'I2', self.m2 * self.l2 ** 2 / 3.0)
        for name in ('I1', 'I2'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f'ArmParams.{name} = {v!r}: must be a finite number > 0')

    def with_payload(self, mass: float) -> ArmParams:
        """
        Return this arm carrying a point mass `mass` [kg] at the tip of link 2.

        Folded into link 2: mass m2 + m_p, centre of mass (m2 lc2 + m_p l2) / (m2 + m_p),
        inertia about the elbow I2 + m_p l2^2 (`mass` 0: this arm).
        """
        if not (math.isfinite(mass) and mass >= 0):
            raise ConfigError(f'payload = {mass!r}: must be a finite number >= 0')
        if mass == 0:
            return self
        m2 = self.m2 + mass
        return ArmParams(m1=self.m1, m2=m2, l1=self.l1, l2=self.l2, lc1=self.lc1,
                         lc2=(self.m2 * self.lc2 + mass * self.l2) / m2, g=self.g,
                         I1=self.I1, I2=self.I2 + mass * self.l2 ** 2, viscous=self.viscous,
                         coulomb=self.coulomb)


# ---------------------------------------------------------------------------
# dynamics: M(q) qdd + C(q, qd) + G(q) = tau, from the Lagrangian
#   T = 1/2 I1 w1^2 + 1/2 m2 l1^2 w1^2 + m2 l1 lc2 cos(th2) w1 (w1 + w2) + 1/2 I2 (w1 + w2)^2
#   V = -m1 g lc1 cos(th1) - m2 g (l1 cos(th1) + lc2 cos(th1 + th2))
# (the paper's printed eq. (9) has m1 for m2 in the Coriolis term and l2 for lc2 in gravity)
# ---------------------------------------------------------------------------

def arm_params(arm: ArmSettings) -> ArmParams:
    """Return a parameter file's arm (its `arm` group) as ArmParams, the payload folded in."""
    return ArmParams(m1=arm.m1, m2=arm.m2, l1=arm.l1, l2=arm.l2, lc1=arm.lc1, lc2=arm.lc2,
                     g=arm.g, I1=arm.I1, I2=arm.I2, viscous=tuple(arm.viscous_friction),
                     coulomb=tuple(arm.coulomb_friction)).with_payload(arm.payload)


def mass_matrix(theta2: Any, p: ArmParams, lib: Any = ca) -> tuple:
    """Entries (M11, M12, M22) of the symmetric inertia matrix."""
    c2 = lib.cos(theta2)
    m12 = p.I2 + p.m2 * p.l1 * p.lc2 * c2
    m11 = p.I1 + p.I2 + p.m2 * p.l1 ** 2 + 2.0 * p.m2 * p.l1 * p.lc2 * c2
    return m11, m12, p.I2


def bias_forces(x: Any, p: ArmParams, lib: Any = ca) -> tuple:
    """Coriolis/centrifugal plus gravity generalised forces (b1, b2) = C(q, qd) + G(q)."""
    th1, th2, w1, w2 = x[0], x[1], x[2], x[3]
    h = p.m2 * p.l1 * p.lc2 * lib.sin(th2)
    s1 = lib.sin(th1)
    s12 = lib.sin(th1 + th2)
    b1 = -h * (2.0 * w1 * w2 + w2 ** 2) + p.m1 * p.g * p.lc1 * s1 + p.m2 * p.g * (
        p.l1 * s1 + p.lc2 * s12)
    b2 = h * w1 ** 2 + p.m2 * p.g * p.lc2 * s12
    return b1, b2


def friction_torques(x: Any, p: ArmParams, lib: Any = ca) -> tuple:
    """Joint friction torques (f1, f2) the model knows (0 without): u - b - f accelerates."""
    out = []
    for i in (0, 1):
        w, f = x[2 + i], 0.0
        if p.viscous[i]:
            f = f + p.viscous[i] * w
        if p.coulomb[i]:
            f = f + p.coulomb[i] * lib.tanh(w / COULOMB_SMOOTHING)
        out.append(f)
    return out[0], out[1]


def accelerations(x: Any, u: Any, p: ArmParams, lib: Any = ca) -> tuple:
    """Return the joint accelerations [a1, a2] at state x under torques u (M a = u - b - f)."""
    m11, m12, m22 = mass_matrix(x[1], p, lib)
    b1, b2 = bias_forces(x, p, lib)
    f1, f2 = friction_torques(x, p, lib)
    r1 = u[0] - b1 - f1
    r2 = u[1] - b2 - f2
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


def dynamics_expr(x: ca.SX | ca.MX, u: ca.SX | ca.MX, p: ArmParams) -> ca.SX | ca.MX:
    """Symbolic dx/dt = f(x, u) (solves the 2x2 inertia system in closed form)."""
    a1, a2 = accelerations(x, u, p)
    return ca.vertcat(x[2], x[3], a1, a2)


def rk4_expr(x: Any, u: Any, h: Any, p: ArmParams, steps: int = 1,
             f: ca.Function | None = None) -> Any:
    """
    Symbolic state after `steps` RK4 steps of length h/steps with constant u.

    `f(x, u) -> dx/dt`: the dynamics to integrate (default: the arm's, `dynamics_expr`).
    """
    f = dynamics_function(p) if f is None else f
    hs = h / steps
    for _ in range(steps):
        k1 = f(x, u)
        k2 = f(x + hs / 2 * k1, u)
        k3 = f(x + hs / 2 * k2, u)
        k4 = f(x + hs * k3, u)
        x = x + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@functools.lru_cache(maxsize=32)
def dynamics_function(p: ArmParams) -> ca.Function:
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    return ca.Function('f', [x, u], [dynamics_expr(x, u, p)], ['x', 'u'], ['xdot'])


def rk4_function(p: ArmParams, steps: int = 1, h: float | None = None,
                 f: ca.Function | None = None, jacobian: bool = False) -> ca.Function:
    """
    Return the one RK4 integrator as a CasADi Function (built once per arguments, cached).

    Inputs (x, u) and, with h = None, the interval length h [s]; `steps` RK4 steps of h /
    steps with constant u; output the state after h and, with `jacobian`, d x_next / d x.
    `f`: other dynamics than the arm's (e.g. the plant's, with friction).
    """
    return _rk4_function(p, int(steps), None if h is None else float(h), f, bool(jacobian))


@functools.lru_cache(maxsize=64)
def _rk4_function(p: ArmParams, steps: int, h: float | None, f: ca.Function | None,
                  jacobian: bool) -> ca.Function:
    x = ca.SX.sym('x', NX)
    u = ca.SX.sym('u', NU)
    hs = ca.SX.sym('h')
    xn = rk4_expr(x, u, hs if h is None else h, p, steps, f)
    args, names = ([x, u], ['x', 'u']) if h is not None else ([x, u, hs], ['x', 'u', 'h'])
    outs, out_names = [xn], ['xn']
    if jacobian:
        outs.append(ca.jacobian(xn, x))
        out_names.append('A')
    return ca.Function('rk4', args, outs, names, out_names)


def forward_dynamics(x: Any, u: Any, params: ArmParams = ArmParams()) -> np.ndarray:
    """Numeric dx/dt, shape (4,), for state x (4,) and torques u (2,)."""
    return np.asarray(dynamics_function(params)(np.asarray(x, float), np.asarray(u, float)),
                      float).reshape(NX)


def rk4_step(x: Any, u: Any, h: float, params: ArmParams = ArmParams()) -> np.ndarray:
    """Numeric state after one RK4 step of length h [s] with constant torques u."""
    return np.asarray(rk4_function(params)(np.asarray(x, float), np.asarray(u, float), h),
                      float).reshape(NX)


# ---------------------------------------------------------------------------
# kinematics (y up; the target has the tip at (0, l1 + l2))
# ---------------------------------------------------------------------------

def elbow(theta1: Any, p: ArmParams, lib: Any = np) -> tuple:
    """Elbow position (x, y)."""
    return p.l1 * lib.sin(theta1), -p.l1 * lib.cos(theta1)


def link2_points(theta1: Any, theta2: Any, p: ArmParams, n_points: int = 5,
                 lib: Any = np) -> list[tuple]:
    """Return the P+1 points p = 0..P of link 2, elbow first, tip last, as (x, y) pairs."""
    ex, ey = elbow(theta1, p, lib)
    s12 = lib.sin(theta1 + theta2)
    c12 = lib.cos(theta1 + theta2)
    return [(ex + p.l2 * (k / n_points) * s12, ey - p.l2 * (k / n_points) * c12)
            for k in range(n_points + 1)]


def tip(theta1: Any, theta2: Any, p: ArmParams, lib: Any = np) -> tuple:
    """Tip position (x, y)."""
    return link2_points(theta1, theta2, p, 1, lib)[-1]


def energy(x: Any, p: ArmParams = ArmParams(), lib: Any = np) -> Any:
    """Total mechanical energy T + V [J] (V = 0 with the pivot height as reference)."""
    th1, th2, w1, w2 = x[0], x[1], x[2], x[3]
    m11, m12, m22 = mass_matrix(th2, p, lib)
    kinetic = 0.5 * (m11 * w1 ** 2 + 2 * m12 * w1 * w2 + m22 * w2 ** 2)
    potential = -p.m1 * p.g * p.lc1 * lib.cos(th1) - p.m2 * p.g * (
        p.l1 * lib.cos(th1) + p.lc2 * lib.cos(th1 + th2))
    return kinetic + potential


def clearances(theta1: Any, theta2: Any, p: ArmParams, obstacles: Any, n_points: int = 5,
               lib: Any = np, eps: float = 0.0, points: Any = None) -> list:
    """
    Distance to the surface of each object of each link-2 point (negative = inside).

    `obstacles` rows are [x, y, r]; entries are ordered object-major, point-minor.
    `eps` smooths the square root for symbolic use. `points`: per object, the indices of
    the points to measure (default all P+1).
    """
    pts = link2_points(theta1, theta2, p, n_points, lib)
    out = []
    for j, (cx, cy, r) in enumerate(obstacles):
        for i in (range(n_points + 1) if points is None else points[j]):
            px, py = pts[i]
            out.append(lib.sqrt((px - cx) ** 2 + (py - cy) ** 2 + eps) - r)
    return out


def min_clearance(states: np.ndarray, p: ArmParams, obstacles: np.ndarray,
                  n_points: int = 5) -> float:
    """Smallest clearance over a (T, >=2) array of states (inf without objects)."""
    states = np.atleast_2d(np.asarray(states, float))
    obstacles = np.asarray(obstacles, float).reshape(-1, 3)
    if len(obstacles) == 0 or len(states) == 0:
        return math.inf
    c = clearances(states[:, 0], states[:, 1], p, obstacles, n_points, np)
    return float(np.min(np.array(c)))


def wrap_angle(a: Any) -> Any:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def angle_errors(x: Any, target: Any) -> np.ndarray:
    """
    |wrap(theta_i - target_i)| of the two joint angles [rad], whole turns ignored.

    `x`: one state (>= 2 entries) or an (n, >= 2) array of states; `target`: the target
    state (its first two entries are used). The one test of "how far from upright".
    """
    X = np.asarray(x, float)
    return np.abs(wrap_angle(X[..., :2] - np.asarray(target, float)[:2]))
