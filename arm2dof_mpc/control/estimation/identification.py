# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The arm's inertial parameters from recorded runs: least squares over whole runs.

The dynamics of the planar two-link arm depend on its masses, centres of mass and inertias
through four combinations only (with the lengths and g known): I1 + I2 + m2 l1^2, I2,
g (m1 lc1 + m2 l1) and g m2 lc2 (m2 l1 lc2 follows from the last). So with link 1's mass m1,
its centre lc1 and both lengths as the parameter file has them, `m2`, `lc2`, `I1` and `I2`
reproduce any arm's dynamics exactly: those four are fitted. (A heavier link 1 shows up as
a heavier link 2 with a shorter lc2 and a smaller I1: the same dynamics, not the same
masses. A known `payload` stays as it is: the fitted values are link 2 without it.)

The fit is a batch estimate over every sample (not a filter): the states at all samples and
the four parameters are the unknowns of one nonlinear least-squares problem,

    sum_k |(x_k - y_k) / meas_std|^2 + sum_k |(x_k+1 - F(x_k, tau_k; theta)) / process_std|^2

(y the measurements, meas_std the filter's `ekf_measurement_std` (unset: `noise_std`), tau
the torque applied over each interval, F the model's RK4 over the interval, process_std the
filter's `ekf_process_std`), solved by IPOPT. The standard
deviations come from its Gauss-Newton curvature. The misfit with the file's own arm (the
states fitted again, the parameters held) says whether the data contradict the file: the
drop is about chi-square with 4 degrees of freedom if they do not (> 9.5: at 5 %; on
closed-loop runs of the exact arm it exceeded 9.5 in 15 % of them, doc/performance.md).

Not fitted: joint friction (the file's known `viscous_friction` and `coulomb_friction` are
part of the model; an unknown one biases the fitted masses, see doc/performance.md), the
delay from the sample to the torque (a feedback time of a few ms), a torque limit of the motor
below the commanded torque (the fit uses the torque that was applied).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import types
from typing import Any, Mapping, Sequence

from arm2dof_mpc.config import ARM_NAMES
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params, ArmParams, NX
from arm2dof_mpc.errors import ConfigError, SolverError
import casadi as ca
import numpy as np

__all__ = ['FITTED', 'Segment', 'Identification', 'segments_of', 'identify', 'MIN_INTERVALS']

FITTED = ('m2', 'lc2', 'I1', 'I2')   # on the loaded arm; with the file's m1, lc1, l1, l2, g
MIN_INTERVALS = 20                   # sample intervals needed (2 s at 10 Hz)
MAX_STEP = 0.0125                    # [s] the RK4 step at most (at 25 ms fast swings bias I1)
BOUNDS = (0.1, 10.0)                 # each fitted value relative to the file's
CHI2_4_95 = 9.49                     # the 95 % point of chi-square with 4 degrees of freedom


@dataclass(frozen=True)
class Segment:
    """Consecutive samples: times (n,), measurements (n, 4), torques over each interval."""

    t: np.ndarray        # [s] (n,)
    y: np.ndarray        # (n, 4) measured states
    u: np.ndarray        # (n - 1, 2) [N m] the torque applied over [t_k, t_k+1)
    x0: np.ndarray       # (n, 4) the first guess of the states (the filter's, else y)


@dataclass(frozen=True)
class Identification:
    """The fitted arm, its parameter-file values with standard deviations, the misfits."""

    arm: ArmParams                 # the arm to plan with (the known payload folded in)
    values: dict[str, float]       # parameter-file values of FITTED (link 2 without payload)
    std: dict[str, float]          # their standard deviations
    file_values: dict[str, float]  # the parameter file's values of FITTED
    misfit: float                  # the least-squares cost at the fitted arm
    misfit_file: float             # ... at the file's arm (the states fitted again)
    intervals: int                 # sample intervals used
    segments: int

    @property
    def contradicts_file(self) -> bool:
        """Say whether the file's arm fits the data worse than chance allows (at 5 %)."""
        return self.misfit_file - self.misfit > CHI2_4_95


def segments_of(columns: Mapping[str, Any]) -> list[Segment]:
    """
    Split trajectory columns (`meas_*`, `tau1`, `tau2`, optionally `est_*`) into segments.

    A row without a finite measurement or torque ends a segment (its measurement still
    closes the interval before it); segments shorter than 2 samples are dropped. Measured
    angles that wrap at +-pi are made continuous (steps below pi per sample).
    """
    names = ('theta1', 'theta2', 'omega1', 'omega2')
    missing = [c for c in ('t', 'tau1', 'tau2', *('meas_' + n for n in names))
               if c not in columns]
    if missing:
        raise ConfigError(f'the run has no {", ".join(missing)} column: identification needs '
                          'the measurements and the applied torques')
    t = np.asarray(columns['t'], float)
    y = np.stack([np.asarray(columns['meas_' + n], float) for n in names], 1)
    for j in (0, 1):   # encoders that wrap at +-pi: continuous angles (where measured)
        ok = np.isfinite(y[:, j])
        y[ok, j] = np.unwrap(y[ok, j])
    u = np.stack([np.asarray(columns[c], float) for c in ('tau1', 'tau2')], 1)
    x0 = (np.stack([np.asarray(columns['est_' + n], float) for n in names], 1)
          if all('est_' + n in columns for n in names) else y)
    x0 = np.where(np.isfinite(x0), x0, y)
    ok_y = np.all(np.isfinite(y), 1) & np.isfinite(t)
    ok_u = np.all(np.isfinite(u), 1)
    out, start = [], None
    for k in range(len(t) + 1):
        inside = k < len(t) and ok_y[k]
        if inside and start is None:
            start = k
        if start is not None and (not inside or not ok_u[k] or k == len(t) - 1):
            end = k + 1 if inside else k        # rows start..end-1, intervals start..end-2
            if end - start >= 2:
                out.append(Segment(t[start:end], y[start:end], u[start:end - 1],
                                   x0[start:end]))
            start = None
    return out


def identify(segments: Sequence[Segment], settings: Any) -> Identification:
    """Fit FITTED to the segments (one arm for all); ConfigError / SolverError if it cannot."""
    n_int = sum(len(s.t) - 1 for s in segments)
    if n_int < MIN_INTERVALS:
        raise ConfigError(f'identification needs at least {MIN_INTERVALS} sample intervals '
                          f'with measurements and torques; the runs have {n_int}')
    file_arm = arm_params(settings.arm)
    problem = _Problem(segments, file_arm, np.asarray(settings.measurement_std, float),
                       np.asarray(settings.estimation.ekf_process_std, float))
    z, cost = problem.solve(free=True)
    theta = z[-len(FITTED):]
    _, cost_file = problem.solve(free=False, z0=z)
    std = problem.std(z) * np.array([getattr(file_arm, n) for n in FITTED])
    arm = _arm(file_arm, theta)
    values = _file_values(arm, settings.arm.payload)
    unloaded = ArmParams(**{n: getattr(settings.arm, n) for n in ARM_NAMES})   # without payload
    bare = {n: getattr(unloaded, n) for n in FITTED}
    return Identification(arm=arm, values=values, std=dict(zip(FITTED, map(float, std))),
                          file_values=bare, misfit=cost, misfit_file=cost_file,
                          intervals=n_int, segments=len(segments))


def _arm(file_arm: ArmParams, theta: Sequence[float]) -> ArmParams:
    """Return the file's arm with FITTED scaled by theta."""
    values = {n: getattr(file_arm, n) for n in (*ARM_NAMES, 'viscous', 'coulomb')}
    values.update({n: float(f) * values[n] for n, f in zip(FITTED, theta)})
    return ArmParams(**values)


def _file_values(arm: ArmParams, payload: float) -> dict[str, float]:
    """Parameter-file values of FITTED: link 2 of the fitted arm without the known payload."""
    m2 = arm.m2 - payload
    out = {'m2': m2, 'lc2': (arm.m2 * arm.lc2 - payload * arm.l2) / m2 if m2 > 0 else math.nan,
           'I1': arm.I1, 'I2': arm.I2 - payload * arm.l2 ** 2}
    if not (m2 > 0 and 0 < out['lc2'] <= arm.l2 and out['I2'] >= m2 * out['lc2'] ** 2):
        raise ConfigError(f'the fitted link 2 (m2 = {arm.m2:.4g} kg, lc2 = {arm.lc2:.4g} m, '
                          f'I2 = {arm.I2:.4g} kg m^2 with the load) cannot carry the known '
                          f'payload = {payload:g} kg: set payload to what the arm really '
                          'carries, or 0 and use the fitted link 2 as it is')
    return out


class _Problem:
    """The least-squares problem of one set of segments (built once, solved twice)."""

    def __init__(self, segments: Sequence[Segment], file_arm: ArmParams,
                 noise_std: np.ndarray, process_std: np.ndarray) -> None:
        self.segments = list(segments)
        n_th = len(FITTED)
        theta = ca.SX.sym('theta', n_th)
        arm = types.SimpleNamespace(**{n: getattr(file_arm, n) for n in (
            'm1', 'l1', 'l2', 'lc1', 'g', 'viscous', 'coulomb')})   # known friction kept
        for name, f in zip(FITTED, ca.vertsplit(theta)):
            setattr(arm, name, f * getattr(file_arm, name))
        x, u, h = ca.SX.sym('x', NX), ca.SX.sym('u', 2), ca.SX.sym('h')
        dt = max(float(np.max(np.diff(s.t))) for s in self.segments)
        steps = max(1, math.ceil(dt / MAX_STEP - 1e-9))
        xn = model.rk4_expr(x, u, h, arm, steps, f=lambda a, b: model.dynamics_expr(a, b, arm))
        step = ca.Function('F', [x, u, h, theta], [xn])
        th = ca.MX.sym('th', n_th)
        states, residuals = [], []
        for s in self.segments:
            X = ca.MX.sym('X', NX, len(s.t))
            states.append(X)
            nxt = step.map(len(s.t) - 1)(X[:, :-1], s.u.T, np.diff(s.t)[None, :], th)
            residuals += [ca.vec((X - s.y.T) / noise_std[:, None]),
                          ca.vec((X[:, 1:] - nxt) / process_std[:, None])]
        r = ca.vertcat(*residuals)
        self.z = ca.vertcat(*[ca.vec(X) for X in states], th)
        self.n_th = n_th
        # physical: link 2's inertia about the elbow includes m2 lc2^2; lc2 within the link
        m2, lc2, inertia2 = (arm.m2, arm.lc2, arm.I2)
        g = ca.Function('g', [theta], [ca.vertcat(inertia2 - m2 * lc2 ** 2, file_arm.l2 - lc2,
                                                  arm.I1 - file_arm.m1 * file_arm.lc1 ** 2)])
        self.nlp = {'x': self.z, 'f': ca.sumsqr(r), 'g': g(th)}
        jac = ca.jacobian(r, self.z)
        self.information = ca.Function('info', [self.z], [ca.mtimes(jac.T, jac)])
        self.x0 = np.concatenate([s.x0.T.ravel(order='F') for s in self.segments]
                                 + [np.ones(n_th)])
        self.solver = ca.nlpsol('identify', 'ipopt', self.nlp, {
            'ipopt.print_level': 0, 'print_time': False, 'ipopt.max_iter': 500,
            'ipopt.sb': 'yes'})

    def solve(self, free: bool, z0: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Minimise over the states and (free) the parameters, else with them at the file's."""
        n = self.z.numel() - self.n_th
        lb = np.r_[np.full(n, -np.inf), np.full(self.n_th, BOUNDS[0] if free else 1.0)]
        ub = np.r_[np.full(n, np.inf), np.full(self.n_th, BOUNDS[1] if free else 1.0)]
        start = self.x0 if z0 is None else np.r_[z0[:n], np.ones(self.n_th)]
        try:
            sol = self.solver(x0=start, lbx=lb, ubx=ub, lbg=0.0, ubg=np.inf)
        except RuntimeError as exc:
            raise SolverError(f'identification: IPOPT failed ({exc})') from None
        status = self.solver.stats().get('return_status', '?')
        converged = status in ('Solve_Succeeded', 'Solved_To_Acceptable_Level')
        # the file's check may end unconverged: its cost then only overstates the misfit
        if not converged and (free or not math.isfinite(float(sol['f']))):
            raise SolverError(f'identification: IPOPT ended with {status} (too little motion '
                              'in the runs, or a torque that is not the one applied?)')
        return np.asarray(sol['x'], float).ravel(), float(sol['f'])

    def std(self, z: np.ndarray) -> np.ndarray:
        """Return the parameters' (relative) standard deviations: Gauss-Newton curvature."""
        info = self.information(z)             # sparse: J' J of the residuals
        e = ca.DM.zeros(info.size1(), self.n_th)
        e[-self.n_th:, :] = ca.DM.eye(self.n_th)
        try:
            cov = np.asarray(ca.solve(info, e, 'csparse', {}).full(), float)[-self.n_th:, :]
        except RuntimeError:
            return np.full(self.n_th, math.inf)
        d = np.diag(cov)
        return np.where(np.isfinite(d) & (d >= 0), np.sqrt(np.abs(d)), math.inf)
