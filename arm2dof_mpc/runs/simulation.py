# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Closed loop in one process: plant + noise + estimator + MPC, the classes the nodes use."""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Callable

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.control_loop import ControlLoop
from arm2dof_mpc.control.mpc import MpcController
from arm2dof_mpc.control.plant import Plant
from arm2dof_mpc.runs import results
from arm2dof_mpc.runs.run_folder import write_run_parameters
import numpy as np

__all__ = ['SimulationResult', 'simulate', 'run_simulation']


@dataclass
class SimulationResult:
    """Columns for trajectory.csv and the summary.json dictionary."""

    columns: dict
    summary: dict


def simulate(settings: Settings, seed: int | None = None, duration: float = 10.0,
             progress: Callable[[str], None] | None = None,
             controller: MpcController | None = None,
             compute_delay: float = 0.0) -> SimulationResult:
    """
    Run the closed loop for `duration` seconds of simulated time (deterministic per seed).

    At each sample t_k = k / rate_hz: measure (true state + noise), update the estimator with
    the torque applied since t_{k-1}, solve the MPC, apply its torque until t_{k+1}.
    """
    s = settings
    plant = Plant.from_settings(s, seed)
    loop = ControlLoop(s, controller)
    mpc = loop.controller
    T = 1.0 / s.rate_hz
    n = int(round(duration * s.rate_hz))
    cols: dict[str, list] = {c: [] for c in (
        *results.TRUE_COLUMNS, *results.columns_of('meas_'), *results.columns_of('est_'),
        'solve_ms', 'optimizer_ms', 'iterations', 'solver_status', 'fallback', 'slack')}
    failures = 0
    next_report = 1.0
    for k in range(n + 1):
        t = k * T
        z = plant.measure()
        x_true = plant.x.copy()
        for name, v in zip(results.STATE_COLUMNS, x_true):
            cols[name].append(v)
        for name, v in zip(results.columns_of('meas_'), z):
            cols[name].append(v)
        cols['t'].append(t)
        if k == n:  # the last sample only closes the record
            xhat = loop.coast(t) if loop.t_est is not None else z
            for name, v in zip(results.columns_of('est_'), xhat):
                cols[name].append(v)
            for c in ('tau1', 'tau2', 'solve_ms', 'optimizer_ms', 'iterations', 'slack',
                      'fallback'):
                cols[c].append(math.nan)
            cols['solver_status'].append('')
            break
        sample = loop.sample(z, t, plant.u)
        step = sample.step
        for name, v in zip(results.columns_of('est_'), sample.x_hat):
            cols[name].append(v)
        failures += 0 if step.success else 1
        d = min(max(compute_delay, 0.0), T)
        if d > 0:
            plant.advance(d)  # the previous torque acts while the solve runs
        u = plant.set_torque(step.u)
        loop.published(sample, t + d)
        cols['tau1'].append(u[0])
        cols['tau2'].append(u[1])
        cols['solve_ms'].append(step.solve_s * 1e3)
        cols['optimizer_ms'].append(step.optimizer_s * 1e3)
        cols['iterations'].append(step.iterations)
        cols['solver_status'].append(step.status)
        cols['fallback'].append(int(step.fallback))
        cols['slack'].append(step.slack)
        plant.advance(T - d)
        if progress is not None and t + T >= next_report - 1e-9:
            progress(f'simulate: t = {t + T:4.1f} s  theta = ({plant.x[0]:+.2f}, '
                     f'{plant.x[1]:+.2f}) rad  solve {step.solve_s * 1e3:5.1f} ms  '
                     f'{step.status}')
            next_report += 1.0
    arr = {c: np.array(v, dtype=object if c == 'solver_status' else float)
           for c, v in cols.items()}
    X = np.column_stack([arr['theta1'], arr['theta2'], arr['omega1'], arr['omega2']])
    tau = np.column_stack([arr['tau1'], arr['tau2']])
    summary = results.summarize(arr['t'], X, tau, s, solve_ms=arr['solve_ms'][:-1],
                                solver_failures=failures,
                                extra={'fallbacks': mpc.fallbacks, 'seed': plant.seed,
                                       'duration_s': n * T, 'solver': s.solver,
                                       'estimator': s.estimator,
                                       'max_slack': float(np.nanmax(arr['slack']))
                                       if np.any(np.isfinite(arr['slack'])) else None,
                                       'est_rms_error': _rms(arr, 'est_'),
                                       'meas_rms_error': _rms(arr, 'meas_')})
    return SimulationResult(arr, summary)


def _rms(arr: dict, prefix: str) -> list[float]:
    """RMS error per state of the measurement or estimate against the true state."""
    return [float(np.sqrt(np.mean((arr[prefix + c] - arr[c]) ** 2)))
            for c in results.STATE_COLUMNS]


def run_simulation(settings: Settings, out: Path, seed: int, duration: float,
                   progress: Callable[[str], None] | None = None,
                   plots: bool = True, config_path: str | None = None) -> dict:
    """Simulate and write the run folder: summary.json, trajectory.csv, parameters, figures."""
    res = simulate(settings, seed, duration, progress)
    write_run_parameters(out, settings)
    results.write_trajectory(out / 'trajectory.csv', res.columns)
    figures = []
    if plots:
        from arm2dof_mpc.runs.plotting import plot_run
        title = (f'closed loop, seed {res.summary["seed"]}, {settings.solver}, '
                 f'estimator {settings.estimator}')
        figures = plot_run(res.columns, settings, out, title,
                           failed=None if res.summary['success'] else 'target not reached')
    summary = dict(res.summary, config=config_path, figures=[p.name for p in figures])
    results.write_summary(out / 'summary.json', summary)
    return summary
