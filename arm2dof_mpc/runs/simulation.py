# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Closed loop in one process: the simulated plant (with sensor noise) and the ControlLoop."""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Callable

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.loop.control_loop import ControlLoop
from arm2dof_mpc.control.mpc.controller import MpcController, MpcStep
from arm2dof_mpc.runs import results
from arm2dof_mpc.runs.run_folder import write_run_parameters
from arm2dof_mpc.sim.plant import make_plant
import numpy as np

__all__ = ['SimulationResult', 'simulate', 'run_simulation']


@dataclass
class SimulationResult:
    """Columns for trajectory.csv and the summary.json dictionary."""

    columns: dict
    summary: dict


SAMPLE_COLUMNS = ('solve_ms', 'optimizer_ms', 'iterations', 'solver_status', 'fallback',
                  'slack', 'feedback_ms', 'preparation_ms', 'prediction_error', 'path',
                  'est_tau_error1', 'est_tau_error2', 'nis', 'omega_peak')


def simulate(settings: Settings, seed: int | None = None, duration: float = 10.0,
             progress: Callable[[str], None] | None = None,
             controller: MpcController | None = None,
             compute_delay: float | None = None) -> SimulationResult:
    """
    Run the closed loop for `duration` seconds of simulated time (deterministic per seed).

    At each sample t_k = k / rate_hz: measure (true state + noise), update the estimator with
    the torque applied since t_{k-1}, compute the torque and apply it until t_{k+1}. With a
    faster sensor (`sensor_rate_hz`), the measurements between the samples are fused too
    (`ControlLoop.observe`), after the plan for the next sample was prepared (as mpc_node,
    which prepares right after publishing).
    On-arrival: the torque is the solve's, acting from t_k + compute_delay. Advanced-step:
    the torque is the feedback on the plan prepared for t_k, acting from t_k + the measured
    feedback time + compute_delay (with `deterministic`: t_k + compute_delay); then the plan
    for t_{k+1} is prepared, which delays nothing. compute_delay [s]: default the settings'
    transport_delay.
    """
    s = settings
    compute_delay = s.timing.transport_delay if compute_delay is None else compute_delay
    plant = make_plant(s, seed, track_peak=True)
    loop = ControlLoop(s, controller)
    T = 1.0 / s.timing.rate_hz
    n = int(round(duration * s.timing.rate_hz))
    cols: dict[str, list] = {c: [] for c in (
        *results.TRUE_COLUMNS, *results.columns_of('meas_'), *results.columns_of('est_'),
        *SAMPLE_COLUMNS)}
    next_report = 1.0
    for k in range(n + 1):
        t = k * T
        z = plant.measure()
        _record_state(cols, t, plant.x, z)
        if k == n:  # the last sample only closes the record
            xhat = loop.coast(t) if loop.t_est is not None else z
            _record_sample(cols, xhat, None, None)
            cols['omega_peak'].append(float(np.max(np.abs(plant.x[2:]))))
            break
        sample = loop.sample(z, t, plant.u)
        step = sample.step
        on_arrival = step.path in ('solve', 'brake')   # computed when the measurement came
        feedback = step.solve_s if on_arrival else step.feedback_s
        d = compute_delay if s.timing.deterministic or on_arrival else compute_delay + feedback
        d = min(max(d, 0.0), T)
        if d > 0:
            plant.advance(d)  # the previous torque acts while the solve or feedback runs
        u = plant.set_torque(step.u)
        loop.published(sample, t + d)
        loop.prepare(t + T)   # advanced-step: the plan for the next sample (no delay)
        _record_sample(cols, sample.x_hat, step, u, feedback, sample.tau_error, sample.nis)
        peak = _between_samples(plant, loop, t, d, T, s.measurements_per_sample)
        cols['omega_peak'].append(peak)
        if progress is not None and t + T >= next_report - 1e-9:
            progress(f'simulate: t = {t + T:4.1f} s  theta = ({plant.x[0]:+.2f}, '
                     f'{plant.x[1]:+.2f}) rad  feedback {feedback * 1e3:5.2f} ms  '
                     f'{step.status}')
            next_report += 1.0
    return SimulationResult(*_result(cols, s, loop, plant.seed, n * T))


def _between_samples(plant, loop: ControlLoop, t: float, d: float, T: float, k: int) -> float:
    """
    Advance the plant from t + d (the torque switch) to the next sample t + T.

    With k measurements per sample the sensor measures at t + j T / k (j = 1 .. k - 1, not
    before the switch) and the loop fuses them. Returns the largest true joint speed over
    the period.
    """
    done = d   # [s] since t
    for j in range(1, k):
        at = max(j * T / k, done)
        plant.advance(at - done)
        done = at
        loop.observe(plant.measure(), t + at, plant.u)
    plant.advance(T - done)
    return float(np.max(plant.take_peak()))


def _record_state(cols: dict, t: float, x_true: np.ndarray, z: np.ndarray) -> None:
    cols['t'].append(t)
    for name, v in zip(results.STATE_COLUMNS, x_true):
        cols[name].append(v)
    for name, v in zip(results.columns_of('meas_'), z):
        cols[name].append(v)


def _record_sample(cols: dict, x_hat: np.ndarray, step: MpcStep | None, u: np.ndarray | None,
                   feedback: float = math.nan, tau_error=(math.nan, math.nan),
                   nis: float = math.nan) -> None:
    """Record the estimate and what the controller did (empty for the closing sample)."""
    for name, v in zip(results.columns_of('est_'), x_hat):
        cols[name].append(v)
    if step is None:
        for c in ('tau1', 'tau2', *SAMPLE_COLUMNS):
            if c != 'omega_peak':
                cols[c].append('' if c in ('solver_status', 'path') else math.nan)
        return
    cols['est_tau_error1'].append(float(tau_error[0]))
    cols['est_tau_error2'].append(float(tau_error[1]))
    cols['nis'].append(float(nis))
    values = {'tau1': u[0], 'tau2': u[1], 'solve_ms': step.solve_s * 1e3,
              'optimizer_ms': step.optimizer_s * 1e3, 'iterations': step.iterations,
              'solver_status': step.status, 'fallback': int(step.fallback),
              'slack': step.slack, 'feedback_ms': feedback * 1e3,
              'preparation_ms': step.preparation_s * 1e3,
              'prediction_error': step.prediction_error, 'path': step.path}
    for c, v in values.items():
        cols[c].append(v)


def _result(cols: dict, s: Settings, loop: ControlLoop, seed: int, duration: float
            ) -> tuple[dict, dict]:
    """Return the column arrays and the summary of a finished run."""
    arr = {c: np.array(v, dtype=object if c in ('solver_status', 'path') else float)
           for c, v in cols.items()}
    X = np.column_stack([arr[c] for c in results.STATE_COLUMNS])
    tau = np.column_stack([arr['tau1'], arr['tau2']])
    fb = arr['feedback_ms'][:-1]
    fallback = arr['fallback'][:-1]
    extra = {'fallbacks': loop.controller.fallbacks, 'safe_stops': loop.safety.stops,
             'seed': seed, 'duration_s': duration,
             'solver': s.optimiser.solver, 'estimator': s.estimation.estimator,
             'scheme': s.timing.scheme,
             'max_slack': (float(np.nanmax(arr['slack']))
                           if np.any(np.isfinite(arr['slack'])) else None),
             'est_rms_error': _rms(arr, 'est_'), 'meas_rms_error': _rms(arr, 'meas_'),
             # the TRUE speed between the samples too (looked at every PEAK_DT)
             'max_abs_omega_between': float(np.max(arr['omega_peak'])),
             'omega_excess_between_share': float(np.mean(arr['omega_peak'] > s.problem.omega_max))}
    extra.update(results.time_figures(fb, arr['preparation_ms'][:-1], s))
    if loop.advanced is not None:
        adv = loop.advanced
        extra.update({'preparation_overruns': adv.preparation_overruns,
                      'preparation_failures': adv.preparation_failures,
                      'arrival_solves': adv.arrival_solves, 'whip_qps': adv.whip_qps,
                      'qp_share': adv.paths.get('qp', 0) / max(len(fb), 1)})
    summary = results.summarize(arr['t'], X, tau, s, solve_ms=arr['solve_ms'][:-1],
                                solver_failures=int(np.sum(fallback)),
                                deadline_misses=int(np.sum(fb > s.timing.deadline * 1e3)),
                                extra=extra)
    return arr, summary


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
        title = (f'closed loop, seed {res.summary["seed"]}, {settings.optimiser.solver}, '
                 f'estimator {settings.estimation.estimator}')
        figures = plot_run(res.columns, settings, out, title,
                           failed=None if res.summary['success'] else 'target not reached')
    summary = dict(res.summary, config=config_path, figures=[p.name for p in figures])
    results.write_summary(out / 'summary.json', summary)
    return summary
