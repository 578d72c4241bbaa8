# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The run folder of `arm2dof open-loop`: the solution, its replays on the plant, figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params, NU
from arm2dof_mpc.control.open_loop import (DEFAULT_MAX_ITER, final_errors, OpenLoopResult,
                                           REPLAY_SEEDS, solve_open_loop)
from arm2dof_mpc.runs import results
from arm2dof_mpc.runs.run_folder import write_run_parameters
from arm2dof_mpc.sim.plant import make_plant
import numpy as np

__all__ = ['run_open_loop', 'replay', 'replay_summary', 'trajectory_columns', 'TRAJECTORY_KEYS']

# summary keys computed from the trajectory: null for a failed solve (see run_open_loop)
TRAJECTORY_KEYS = ('reach_time_s', 'rms_error_after_reach_rad', 'min_clearance_m',
                   'max_abs_omega', 'max_abs_tau', 'omega_excess_share', 'torque_saturation',
                   'held', 'falls', 'time_in_box')


def replay(settings: Settings, U: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
    """
    States at the sample times when the torques U (N, 2) drive the plant open loop.

    The plant integrates the true model with RK4 at `plant_dt` (finer than the
    controller's one step of `dt`), holding each torque for `dt`.
    """
    plant = make_plant(settings, x0=x0, noise=False, model_arm=True)
    X = [plant.x.copy()]
    for u in U:
        plant.set_torque(u)
        X.append(plant.advance(settings.problem.dt).copy())
    return np.array(X)


def replay_summary(settings: Settings, U: np.ndarray,
                   seeds: int = REPLAY_SEEDS) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """
    Summary keys and trajectory columns of the open-loop replays.

    Nominal: from the exact initial state. Noisy: from the initial state plus Gaussian noise
    of std `noise_std` (the paper's 0.25), seeds seed .. seed + seeds - 1.
    """
    arm = arm_params(settings.arm)
    t = np.arange(len(U) + 1) * settings.problem.dt
    Xn = replay(settings, U)
    en, dn = final_errors(Xn[-1], settings)
    noisy_err, noisy_tip, first = [], [], None
    for k in range(seeds):
        x0 = make_plant(settings, settings.plant.seed + k, model_arm=True).measure()
        Xs = replay(settings, U, x0)
        e, d = final_errors(Xs[-1], settings)
        noisy_err.append(e)
        noisy_tip.append(d)
        if first is None:
            first = Xs
    keys: dict[str, Any] = {
        'replay_plant_dt_s': settings.plant.plant_dt,
        'replay_final_error_nominal_rad': en,
        'replay_final_tip_distance_nominal_m': dn,
        'replay_min_clearance_nominal_m': model.min_clearance(Xn, arm, settings.obstacles,
                                                              settings.problem.link_points),
        'replay_noise_std': list(settings.plant.noise_std),
        'replay_seeds': [settings.plant.seed + k for k in range(seeds)],
        'replay_final_error_noisy_rad': noisy_err[0] if noisy_err else None,
        'replay_final_tip_distance_noisy_m': noisy_tip[0] if noisy_tip else None,
        'replay_final_error_noisy_median_rad': float(np.median(noisy_err)) if seeds else None,
        'replay_final_error_noisy_max_rad': float(np.max(noisy_err)) if seeds else None,
        'replay_final_tip_distance_noisy_median_m': (float(np.median(noisy_tip)) if seeds
                                                     else None),
    }
    cols = {'t': t}
    for j, n in enumerate(results.columns_of('nominal_')):
        cols[n] = Xn[:, j]
    if first is not None:
        for j, n in enumerate(results.columns_of('noisy_')):
            cols[n] = first[:, j]
    return keys, cols


def trajectory_columns(res: OpenLoopResult) -> dict[str, np.ndarray]:
    """trajectory.csv columns: one row per node, the torque of the last node empty."""
    tau = np.vstack([res.U, np.full((1, NU), np.nan)])
    return {'t': res.t, 'theta1': res.X[:, 0], 'theta2': res.X[:, 1], 'omega1': res.X[:, 2],
            'omega2': res.X[:, 3], 'tau1': tau[:, 0], 'tau2': tau[:, 1]}


def run_open_loop(settings: Settings, out_dir: str | Path, *, do_replay: bool = False,
                  guesses: Sequence[str] | None = None, max_iter: int = DEFAULT_MAX_ITER,
                  plots: bool = True, config_path: str | None = None) -> dict[str, Any]:
    """Solve, then write summary.json, trajectory.csv, parameters.yaml and the figures."""
    out = Path(out_dir)
    res = solve_open_loop(settings, guesses, max_iter)
    cols = trajectory_columns(res)
    if np.all(np.isfinite(res.X)):
        tau = np.stack([cols['tau1'], cols['tau2']], axis=1)
        summary = results.summarize(res.t, res.X, tau, settings)
    else:
        summary = {'success': False, 'reach_time_s': None, 'rms_error_after_reach_rad': None,
                   'min_clearance_m': None, 'max_abs_omega': None, 'max_abs_tau': None}
    if res.success and not summary['success']:
        res.message += (f'; but the target angles are never reached within '
                        f'{results.REACH_TOL:g} rad')
    if not res.success:
        # the last iterate of a failed solve is no trajectory of the arm: its figures would
        # look valid; its metrics are kept apart, the run's own are null
        last = {k: summary[k] for k in TRAJECTORY_KEYS if k in summary}
        summary = {k: (None if k in TRAJECTORY_KEYS else v) for k, v in summary.items()}
        summary['last_iterate'] = last
    summary['success'] = bool(summary['success'] and res.success)
    summary.update({
        'solve_time_s': res.solve_s,
        'iterations': res.iterations,
        'status': res.status,
        'message': res.message,
        'guess': res.guess,
        'cost': res.cost if math.isfinite(res.cost) else None,
        'build_time_s': res.build_s,
        'attempts': [a.as_dict() for a in res.attempts],
        'horizon_s': settings.open_loop.open_loop_steps * settings.problem.dt,
        'config': config_path,
    })
    if res.problems:
        summary['problems'] = res.problems
    figures: list[Path] = []
    rcols = None
    if do_replay:
        if res.success:
            keys, rcols = replay_summary(settings, res.U)
            summary.update(keys)
            results.write_csv(out / 'replay.csv', rcols)
        else:
            summary['replay_skipped'] = 'no valid open-loop solution to replay'
    write_run_parameters(out, settings)
    results.write_trajectory(out / 'trajectory.csv', cols)
    if plots and np.all(np.isfinite(res.X)):
        from arm2dof_mpc.runs.plotting import plot_replay, plot_run
        title = f'open loop ({Path(config_path).name if config_path else "parameters"})'
        figures = plot_run(cols, settings, out, title,
                           failed=None if res.success else res.status)
        if rcols is not None:
            figures.append(plot_replay(rcols, cols, settings, out, title))
    summary['figures'] = [p.name for p in figures]
    results.write_summary(out / 'summary.json', summary)
    return summary
