# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
What the sensors allow at all: the estimation and linear-control floor at the upright target.

The paper's measurements (every state, noise std 0.25, 10 Hz) of an arm whose upright
equilibrium has unstable modes of several 1/s bound how still any controller can hold it.
This script linearises the arm at the target (sample-and-hold over 1 / rate_hz), then prints

1. the unstable modes and their growth per sample;
2. the steady-state Kalman filter error std per state, with the configured process noise and
   with none (the plant has none: the floor of any estimator on these measurements), and that
   floor with a sensor 2 and 4 times faster than the controller (sensor_rate_hz);
3. the linear LQG closed loop (Kalman filter + LQR with the MPC's Q and R times a factor),
   simulated without any torque limit: angle RMS (as rms_error_after_reach_rad), torque std,
   and how often the torque would exceed tau_max.

No torque limit, no speed limit, no objects: each figure is a lower bound for the nonlinear,
constrained closed loop. Usage: python benchmarks/bench_floor.py [--config FILE]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.estimation.estimator import StateEstimator
from arm2dof_mpc.control.model import NU, NX
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = 50000        # simulated samples of the linear closed loop
R_FACTORS = (1.0, 10.0, 100.0, 1000.0)
SENSOR_FACTORS = (2, 4)  # a sensor this many times faster than the controller (sensor_rate_hz)


def linearise(est: StateEstimator, x0: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Sample-and-hold linearisation (A, B) of the arm at x0 with zero torque."""
    f0, A = est.propagate(x0, np.zeros(NU), h)
    B = np.zeros((NX, NU))
    for j in range(NU):
        du = np.zeros(NU)
        du[j] = 1e-6
        B[:, j] = (est.propagate(x0, du, h)[0] - f0) / 1e-6
    return A, B


def kalman(A: np.ndarray, Qw: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the steady-state Kalman gain and posterior covariance (full-state measurement)."""
    P = R.copy()
    for _ in range(5000):
        K = P @ np.linalg.inv(P + R)
        post = (np.eye(NX) - K) @ P
        P = A @ post @ A.T + Qw
    return K, post


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Return the discrete LQR gain (u = -K x)."""
    P = Q.copy()
    for _ in range(5000):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


def lqg_closed_loop(A, B, K, L, noise_std, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Simulate the linear LQG loop (deviations from the target); return states, torques."""
    rng = np.random.default_rng(seed)
    x = np.zeros(NX)
    xh = np.zeros(NX)
    X = np.empty((SAMPLES, NX))
    U = np.empty((SAMPLES, NU))
    for k in range(SAMPLES):
        u = -K @ xh
        x = A @ x + B @ u
        pred = A @ xh + B @ u
        z = x + rng.standard_normal(NX) * noise_std
        xh = pred + L @ (z - pred)
        X[k], U[k] = x, u
    return X, U


def main(argv=None) -> int:
    """Print the three tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--config', default=str(ROOT / 'config' / 'default.yaml'))
    args = ap.parse_args(argv)
    s = load_settings(args.config)
    h = 1.0 / s.timing.rate_hz
    # the arm's state alone (no torque-error states): the floor of the state itself
    est = StateEstimator.from_settings(load_settings(args.config, ekf_torque_error=False))
    A, B = linearise(est, s.xf, h)
    noise = np.broadcast_to(np.asarray(s.plant.noise_std, float), (NX,))
    Rm = np.diag(np.maximum(noise, 1e-9) ** 2)
    print(f'# floor at the target {[round(float(v), 4) for v in s.xf]}, '
          f'{Path(args.config).name}: sample time {h:g} s, noise std '
          f'{[float(v) for v in noise]}, tau_max {s.problem.tau_max:g} N m')

    growth = np.abs(np.linalg.eigvals(A))
    rates = np.log(growth[growth > 1]) / h
    modes = [f'{r:.2f} 1/s (x{g:.2f} per sample)' for r, g in zip(rates, growth[growth > 1])]
    print('\n1. unstable modes: ' + ', '.join(modes))

    print('\n2. steady-state Kalman error std [theta1, theta2, omega1, omega2]')
    qw = np.diag(np.broadcast_to(np.asarray(s.estimation.ekf_process_std, float), (NX,)) ** 2)
    for name, Qw in (('configured ekf_process_std', qw), ('no process noise (floor)',
                                                          np.zeros((NX, NX)))):
        _, post = kalman(A, Qw + 1e-14 * np.eye(NX), Rm)
        print(f'   {name:28s} {np.round(np.sqrt(np.diag(post)), 3).tolist()}')
    print(f'   raw measurement              {[float(v) for v in noise]}')
    for k in SENSOR_FACTORS:   # sensor_rate_hz = k rate_hz: k measurements of std `noise`
        A_k, _ = linearise(est, s.xf, h / k)
        _, post = kalman(A_k, 1e-14 * np.eye(NX), Rm)
        label = f'sensor {k} x rate_hz (floor)'
        print(f'   {label:28s} {np.round(np.sqrt(np.diag(post)), 3).tolist()}')

    print('\n3. linear LQG without torque limit (Kalman filter + LQR on Q, R x factor)')
    print('   R factor  angle_rms_rad  tau_std_Nm        |tau| > tau_max')
    L, _ = kalman(A, qw, Rm)
    Q = np.diag(s.problem.q_diag)
    for factor in R_FACTORS:
        K = lqr(A, B, Q, factor * np.diag(s.problem.r_diag))
        X, U = lqg_closed_loop(A, B, K, L, noise)
        rms = float(np.sqrt(np.mean(X[:, :2] ** 2)))
        over = float(np.mean(np.any(np.abs(U) > s.problem.tau_max, axis=1)))
        print(f'   {factor:8g}  {rms:13.3f}  {np.round(U.std(0), 2).tolist()!s:16s}  '
              f'{over:6.1%} of samples')
    print(f'\n   Weights of {Path(args.config).name}: q_diag {list(s.problem.q_diag)}, r_diag '
          f'{list(s.problem.r_diag)}. Higher gains (smaller R) hold the\n   angles closer only '
          'with '
          'torques beyond the limit in more samples; lower gains need the limit less often but '
          'hold\n   the arm less still.')
    return 0


if __name__ == '__main__':
    sys.exit(main())
