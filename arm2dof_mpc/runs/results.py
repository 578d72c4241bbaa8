# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Run folders: trajectory.csv and summary.json (keys in the README), and their metrics."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Mapping

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params
import numpy as np

__all__ = ['STATE_COLUMNS', 'TRUE_COLUMNS', 'columns_of', 'reach_time', 'summarize',
           'holding_keys', 'time_figures', 'outcome', 'timing', 'FALL_TOL', 'BOX_TOL',
           'write_trajectory', 'read_trajectory', 'write_csv', 'write_summary', 'read_summary',
           'REACH_TOL']

STATE_COLUMNS = ('theta1', 'theta2', 'omega1', 'omega2')   # [rad, rad, rad/s, rad/s]
# the first columns of every trajectory.csv: time, TRUE state, torque applied from that row on
TRUE_COLUMNS = ['t', *STATE_COLUMNS, 'tau1', 'tau2']
REACH_TOL = 0.1  # [rad] |wrap(theta1 - pi)| and |wrap(theta2)| below this = reached
FALL_TOL = 0.5   # [rad] an angle error beyond this after the first reach is a fall
BOX_TOL = 0.1    # [rad] time_in_box: both angle errors below this


def columns_of(prefix: str = '') -> tuple[str, ...]:
    """Return the four state column names with a prefix ('meas_', 'est_', ...)."""
    return tuple(prefix + c for c in STATE_COLUMNS)


def reach_time(t: np.ndarray, X: np.ndarray, target: np.ndarray,
               tol: float = REACH_TOL) -> float | None:
    """First time with both angle errors of the true state below tol, or None."""
    err = model.angle_errors(np.asarray(X, float).reshape(len(t), -1), target)
    hit = np.flatnonzero((err[:, 0] < tol) & (err[:, 1] < tol))
    return float(t[hit[0]]) if hit.size else None


def summarize(t: np.ndarray, X: np.ndarray, tau: np.ndarray, settings: Settings,
              solve_ms: np.ndarray | None = None, solver_failures: int | None = None,
              deadline_misses: int | None = None, extra: Mapping[str, Any] | None = None
              ) -> dict[str, Any]:
    """Compute the summary.json keys (README, Outputs) from the TRUE X and tau."""
    t = np.asarray(t, float)
    X = np.asarray(X, float)
    tau = np.asarray(tau, float)
    target = settings.xf
    tr = reach_time(t, X, target)
    if tr is not None:
        after = t >= tr
        err = model.wrap_angle(X[after, :2] - target[:2])
        rms = float(np.sqrt(np.mean(err ** 2)))
    else:
        rms = None
    arm = arm_params(settings.arm)
    speeds = np.abs(X[:, 2:])
    out: dict[str, Any] = {
        'success': tr is not None,
        'reach_time_s': tr,
        'rms_error_after_reach_rad': rms,
        'min_clearance_m': _finite_or_none(
            model.min_clearance(X, arm, settings.obstacles, settings.problem.link_points)),
        'max_abs_omega': float(np.max(speeds)) if len(X) else None,
        'max_abs_tau': float(np.nanmax(np.abs(tau))) if np.any(np.isfinite(tau)) else None,
        'omega_excess_share': (float(np.mean(np.any(speeds > settings.problem.omega_max, axis=1)))
                               if len(X) else None),
    }
    out.update(holding_keys(t, X, tau, settings, tr))
    if solve_ms is not None:
        s = np.asarray(solve_ms, float)
        s = s[np.isfinite(s)]
        if s.size:
            out.update({'solve_ms_median': float(np.median(s)),
                        'solve_ms_p95': float(np.percentile(s, 95)),
                        'solve_ms_max': float(np.max(s)),
                        'solves': int(s.size)})
            if deadline_misses is None:
                deadline_misses = int(np.sum(s > settings.timing.deadline * 1e3))
    if deadline_misses is not None:
        out['deadline_misses'] = int(deadline_misses)
    if solver_failures is not None:
        out['solver_failures'] = int(solver_failures)
    if extra:
        out.update(extra)
    return out


def time_figures(feedback_ms: np.ndarray, preparation_ms: np.ndarray, settings: Settings
                 ) -> dict[str, Any]:
    """feedback_ms_* (measurement to torque) and preparation_ms_* of a run's samples."""
    return {**_spread(feedback_ms, 'feedback_ms', 99),
            **_spread(preparation_ms, 'preparation_ms', 95)}


def _spread(values: np.ndarray, name: str, q: int) -> dict[str, float]:
    """Return name_median, name_p{q} and name_max of the finite values ({} if none)."""
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    if not a.size:
        return {}
    return {f'{name}_median': float(np.median(a)), f'{name}_p{q}': float(np.percentile(a, q)),
            f'{name}_max': float(a.max())}


def holding_keys(t: np.ndarray, X: np.ndarray, tau: np.ndarray, settings: Settings,
                 reach: float | None) -> dict[str, Any]:
    """
    How well the arm was held after the first reach (TRUE state).

    `falls`: times the larger angle error left FALL_TOL; `held`: reached and no fall;
    `time_in_box`: share of the samples from the reach on with both errors below BOX_TOL;
    `torque_saturation`: share of the samples with a torque at the plant's limit.
    """
    fin = np.all(np.isfinite(tau), axis=1)
    limit = settings.plant_torque_limit * (1 - 1e-6)
    out: dict[str, Any] = {
        'torque_saturation': (float(np.mean(np.any(np.abs(tau[fin]) >= limit, axis=1)))
                              if fin.any() else None)}
    if reach is None:
        out.update({'held': False, 'falls': None, 'time_in_box': None})
        return out
    err = model.angle_errors(X[t >= reach], settings.xf)
    out_ = err.max(axis=1) > FALL_TOL
    falls = int(np.sum(out_[1:] & ~out_[:-1]) + (out_[0] if out_.size else 0))
    out.update({'held': falls == 0, 'falls': falls,
                'time_in_box': float(np.mean(np.all(err < BOX_TOL, axis=1)))})
    return out


def outcome(summary: Mapping[str, Any]) -> str:
    """One line on a run: reached when, then held or how often it fell, holding RMS."""
    reach = summary.get('reach_time_s')
    if reach is None:
        return 'did NOT reach the target'
    line = f'reached the target at {reach:.1f} s'
    falls, rms = summary.get('falls'), summary.get('rms_error_after_reach_rad')
    if falls is not None:
        line += (', held it' if falls == 0 else
                 f', then FELL {falls} time{"s" if falls != 1 else ""} (error > {FALL_TOL:g} rad)')
    if rms is not None:
        line += f' (holding RMS {rms:.3f} rad)'
    return line


def timing(summary: Mapping[str, Any]) -> str:
    """One line on the compute times: feedback and preparation (advanced-step), or solves."""
    def ms(key):
        v = summary.get(key)
        return '?' if v is None or not math.isfinite(float(v)) else f'{float(v):.2f}'

    if summary.get('feedback_ms_median') is not None and \
            summary.get('preparation_ms_median') is not None:
        line = (f'feedback median {ms("feedback_ms_median")} ms, max {ms("feedback_ms_max")} '
                f'ms; preparation median {ms("preparation_ms_median")} ms, '
                f'{summary.get("preparation_overruns", "?")} overruns')
    else:
        line = f'solve median {ms("solve_ms_median")} ms, max {ms("solve_ms_max")} ms'
    return line + f'; {summary.get("deadline_misses", "?")} deadline misses'


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def write_trajectory(path: str | Path, columns: Mapping[str, Any]) -> None:
    """
    Write trajectory.csv: the TRUE_COLUMNS first, then the rest in the given order.

    Non-finite numbers and None are written as empty cells.
    """
    missing = [c for c in TRUE_COLUMNS if c not in columns]
    if missing:
        raise ValueError(f'trajectory is missing columns {missing}')
    write_csv(path, {c: columns[c] for c in TRUE_COLUMNS + [c for c in columns
                                                            if c not in TRUE_COLUMNS]})


def write_csv(path: str | Path, columns: Mapping[str, Any]) -> None:
    """Write columns of equal length as a CSV with a header row (nan and None: empty)."""
    names = list(columns)
    n = len(columns[names[0]]) if names else 0
    data = [list(columns[c]) for c in names]
    for c, col in zip(names, data):
        if len(col) != n:
            raise ValueError(f'column {c} has {len(col)} rows, {names[0]} has {n}')
    with open(path, 'w', newline='') as fh:
        wr = csv.writer(fh)
        wr.writerow(names)
        for i in range(n):
            wr.writerow([_cell(col[i]) for col in data])


def _cell(v: Any) -> str:
    if v is None:
        return ''
    if isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    f = float(v)
    return repr(f) if math.isfinite(f) else ''


def read_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """Read a trajectory.csv back: numeric columns as float arrays (empty -> nan)."""
    with open(path, newline='') as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        col = [r[j] for r in body]
        try:
            out[name] = np.array([float(v) if v != '' else math.nan for v in col])
        except ValueError:
            out[name] = np.array(col, dtype=object)
    return out


def write_summary(path: str | Path, summary: Mapping[str, Any]) -> None:
    """Write summary.json (NaN/inf become null)."""
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, np.generic):
            return clean(v.item())
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    Path(path).write_text(json.dumps(clean(dict(summary)), indent=2) + '\n')


def read_summary(path: str | Path) -> dict[str, Any]:
    """Read summary.json."""
    return json.loads(Path(path).read_text())
