# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Closed loop in one process: plant + noise + estimator + MPC, the classes the nodes use."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import math
from pathlib import Path
import sys
from typing import Callable

from arm2dof_mpc import results
from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control_loop import ControlLoop
from arm2dof_mpc.mpc import MpcController
from arm2dof_mpc.plant import Plant
import numpy as np

__all__ = ['SimulationResult', 'simulate', 'run_simulation', 'COMMAND']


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
        't', 'theta1', 'theta2', 'omega1', 'omega2', 'tau1', 'tau2',
        'meas_theta1', 'meas_theta2', 'meas_omega1', 'meas_omega2',
        'est_theta1', 'est_theta2', 'est_omega1', 'est_omega2',
        'solve_ms', 'optimizer_ms', 'iterations', 'solver_status', 'fallback', 'slack')}
    failures = 0
    next_report = 1.0
    for k in range(n + 1):
        t = k * T
        z = plant.measure()
        x_true = plant.x.copy()
        for name, v in zip(('theta1', 'theta2', 'omega1', 'omega2'), x_true):
            cols[name].append(v)
        for name, v in zip(('meas_theta1', 'meas_theta2', 'meas_omega1', 'meas_omega2'), z):
            cols[name].append(v)
        cols['t'].append(t)
        if k == n:  # the last sample only closes the record
            xhat = loop.coast(t) if loop.t_est is not None else z
            for name, v in zip(('est_theta1', 'est_theta2', 'est_omega1', 'est_omega2'), xhat):
                cols[name].append(v)
            for c in ('tau1', 'tau2', 'solve_ms', 'optimizer_ms', 'iterations', 'slack',
                      'fallback'):
                cols[c].append(math.nan)
            cols['solver_status'].append('')
            break
        sample = loop.sample(z, t, plant.u)
        step = sample.step
        for name, v in zip(('est_theta1', 'est_theta2', 'est_omega1', 'est_omega2'),
                           sample.x_hat):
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
    names = ('theta1', 'theta2', 'omega1', 'omega2')
    return [float(np.sqrt(np.mean((arr[prefix + c] - arr[c]) ** 2))) for c in names]


def stderr_progress(line: str) -> None:
    """Progress printer for the command line."""
    print(line, file=sys.stderr, flush=True)


def run_simulation(settings: Settings, out: Path, seed: int, duration: float,
                   progress: Callable[[str], None] | None = stderr_progress,
                   plots: bool = True, config_path: str | None = None) -> dict:
    """Simulate and write the run folder: summary.json, trajectory.csv, parameters, figures."""
    from arm2dof_mpc.cli import write_run_parameters

    res = simulate(settings, seed, duration, progress)
    write_run_parameters(out, settings)
    results.write_trajectory(out / 'trajectory.csv', res.columns)
    figures = []
    if plots:
        from arm2dof_mpc.plotting import plot_run
        title = (f'closed loop, seed {res.summary["seed"]}, {settings.solver}, '
                 f'estimator {settings.estimator}')
        figures = plot_run(res.columns, settings, out, title)
    summary = dict(res.summary, config=config_path, figures=[p.name for p in figures])
    results.write_summary(out / 'summary.json', summary)
    return summary


# ---------------------------------------------------------------------------
# `arm2dof simulate`
# ---------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `arm2dof simulate`."""
    parser.add_argument('--config', required=True, metavar='FILE',
                        help='ROS 2 parameter file (e.g. config/default.yaml)')
    parser.add_argument('--seed', type=int, default=None, metavar='S',
                        help="noise seed (default: the file's `seed`)")
    parser.add_argument('--duration', type=float, default=10.0, metavar='T',
                        help='simulated time [s] (default 10)')
    parser.add_argument('--out', required=True, metavar='DIR', help='run folder to write')
    parser.add_argument('--no-plots', action='store_true', help='skip the figures')


def run(args: argparse.Namespace) -> int:
    """`arm2dof simulate`: 0 when the target was reached, 1 otherwise (files still written)."""
    from arm2dof_mpc.cli import prepare_out_dir
    from arm2dof_mpc.errors import ConfigError

    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError(f'--duration = {args.duration}: must be a number > 0 [s]')
    if args.seed is not None and args.seed < 0:
        raise ConfigError(f'--seed = {args.seed}: must be an integer >= 0')
    settings = load_settings(args.config)
    out = prepare_out_dir(args.out)
    summary = run_simulation(settings, out, args.seed, args.duration,
                             plots=not args.no_plots, config_path=str(args.config))
    reach = summary['reach_time_s']
    outcome = (f'reached the target at {reach:.1f} s' if reach is not None
               else 'did NOT reach the target')
    print(f'simulate: {outcome}, min clearance {summary["min_clearance_m"]:.3f} m, solve median '
          f'{summary.get("solve_ms_median", math.nan):.1f} ms, max '
          f'{summary.get("solve_ms_max", math.nan):.1f} ms, {summary["deadline_misses"]} deadline '
          f'misses, {summary["fallbacks"]} fallbacks')
    print(f'wrote {out}: ' + ', '.join(['summary.json', 'trajectory.csv'] + summary['figures']))
    return 0 if summary['success'] else 1


def _command():
    from arm2dof_mpc.cli import Command
    return Command('simulate', 'closed loop in one process (plant, noise, estimator, MPC)',
                   add_arguments, run)


COMMAND = _command()
