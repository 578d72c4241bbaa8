# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Figures of any run (open loop, closed loop, bag) from its trajectory columns; `arm2dof plot`.

Everything works on the column dict of `results.read_trajectory` (`t`, the true state and
torques, optionally `meas_*`, `est_*`, `solve_ms`, `slack`), so every producer of a run
folder or a bag gets the same figures:

    angles.png      theta1, theta2 against time, with the target (and measurement/estimate)
    speeds.png      omega1, omega2 with the +-omega_max limits (and measurement/estimate)
    torques.png     tau1, tau2 (zero-order hold) with the +-tau_max limits
    solve_time.png  feedback and preparation (or solve) time per sample against the deadline
    snapshots.png   a strip of arm poses with the circles (the paper's Fig. 2a / Fig. 3)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.results import read_trajectory, STATE_COLUMNS as STATE
from arm2dof_mpc.runs.run_folder import find_run_parameters
import numpy as np

__all__ = ['plot_run', 'plot_replay', 'snapshot_times', 'load_source', 'pyplot']

SNAPSHOTS = 8
LIMIT_STYLE = {'color': 'tab:red', 'linestyle': '--', 'linewidth': 1.0}


def pyplot():
    """Return matplotlib.pyplot on the Agg backend (no screen needed)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _col(columns: Mapping[str, Any], name: str) -> np.ndarray | None:
    """Return a numeric column as a float array, or None when absent or not numeric."""
    if name not in columns:
        return None
    try:
        return np.asarray(columns[name], float)
    except (TypeError, ValueError):
        return None


def _around(values: np.ndarray | None, centre: float | None) -> np.ndarray | None:
    """Angles shown within centre +- pi (whole turns of a spinning arm taken off)."""
    if values is None or centre is None:
        return values
    return centre + model.wrap_angle(values - centre)


def _state_figure(plt, columns, t, names, ylabels, title, limit=None, target=None):
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.6 * len(names)), sharex=True,
                             squeeze=False)
    for ax, name, ylabel, j in zip(axes[:, 0], names, ylabels, range(len(names))):
        centre = None if target is None else target[j]  # angles: within target +- pi
        meas = _around(_col(columns, f'meas_{name}'), centre)
        est = _around(_col(columns, f'est_{name}'), centre)
        if meas is not None:
            ax.plot(t, meas, '.', color='0.6', markersize=3, label='measured')
        ax.plot(t, _around(_col(columns, name), centre), color='tab:blue', linewidth=1.6,
                label='true')
        if est is not None:   # (a bag of a faster sensor: estimates on the solved samples)
            ok = np.isfinite(est)
            ax.plot(np.asarray(t)[ok], est[ok], color='tab:orange', linewidth=1.0,
                    linestyle='-.', label='estimate')
        if target is not None:
            ax.axhline(target[j], color='tab:green', linestyle=':', linewidth=1.0,
                       label='target')
        if limit is not None:
            ax.axhline(limit, label=f'limit +-{limit:g}', **LIMIT_STYLE)
            ax.axhline(-limit, **LIMIT_STYLE)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc='best', fontsize=8)
    axes[-1, 0].set_xlabel('t [s]')
    axes[0, 0].set_title(title)
    fig.tight_layout()
    return fig


def snapshot_times(t: np.ndarray, X: np.ndarray, settings: Settings,
                   n: int = SNAPSHOTS) -> np.ndarray:
    """Pick n poses evenly spread over the motion (start to 1 s after reaching): indices."""
    from arm2dof_mpc.runs.results import reach_time

    ok = np.all(np.isfinite(X[:, :2]), axis=1)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return idx
    tt, XX = t[idx], X[idx]
    tr = reach_time(tt, XX, settings.xf)
    t_end = tt[-1] if tr is None else min(tt[-1], tr + 1.0)
    want = np.linspace(tt[0], t_end, n)
    picks = np.unique([idx[np.argmin(np.abs(tt - w))] for w in want])
    return picks


def _draw_objects(ax, settings: Settings) -> None:
    from matplotlib.patches import Circle
    for cx, cy, r in settings.obstacles:
        ax.add_patch(Circle((cx, cy), r, facecolor='0.8', edgecolor='0.3'))


def _snapshot_figure(plt, t, X, settings: Settings, title: str):
    """
    Draw the motion in the plane as the paper's Fig. 3 does, axes in metres.

    The objects (with the controller's margin dotted), the target, the tip's path and eight
    arm poses, both coloured by time.
    """
    from matplotlib.patches import Circle

    arm = arm_params(settings.arm)
    picks = snapshot_times(t, X, settings, n=SNAPSHOTS)
    ok = np.flatnonzero(np.all(np.isfinite(X[:, :2]), axis=1))
    end = picks[-1] if len(picks) else (ok[-1] if ok.size else 0)
    ok = ok[ok <= end]
    reach = arm.l1 + arm.l2
    lim = max(reach, *(np.hypot(o[0], o[1]) + o[2] for o in settings.obstacles)) + 0.2
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    for cx, cy, r in settings.obstacles:
        ax.add_patch(Circle((cx, cy), r, facecolor='0.8', edgecolor='0.3'))
        ax.add_patch(Circle((cx, cy), r + settings.problem.obstacle_margin, fill=False,
                            color='0.4',
                            linestyle=':', linewidth=1.0))
    cmap = plt.get_cmap('viridis')
    t_end = float(t[end]) if len(t) else 1.0
    norm = plt.Normalize(vmin=float(t[0]) if len(t) else 0.0, vmax=max(t_end, 1e-9))
    if ok.size > 1:
        tips = np.array([model.tip(x[0], x[1], arm) for x in X[ok]])
        ax.scatter(tips[:, 0], tips[:, 1], c=t[ok], cmap=cmap, norm=norm, s=4, zorder=2)
    for i in picks:
        _draw_arm(ax, X[i], arm, settings.problem.link_points, color=cmap(norm(t[i])))
        tx, ty = model.tip(X[i][0], X[i][1], arm)
        ax.annotate(f'{t[i]:.1f} s', (tx, ty), textcoords='offset points', xytext=(4, 4),
                    fontsize=7, color=cmap(norm(t[i])))
    goal = model.tip(settings.xf[0], settings.xf[1], arm)
    ax.plot(*goal, marker='*', color='tab:red', markersize=12, linestyle='none',
            label='target tip')
    ax.plot(0, 0, 'ko', markersize=4)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=norm)
    fig.colorbar(sm, ax=ax, label='t [s]')
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='lower left', fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def _draw_arm(ax, x, arm, n_points: int, color: Any) -> None:
    ex, ey = model.elbow(x[0], arm)
    pts = np.array(model.link2_points(x[0], x[1], arm, n_points))
    ax.plot([0, ex], [0, ey], color=color, linewidth=2.5, zorder=3)
    ax.plot(pts[:, 0], pts[:, 1], color=color, linewidth=2.5, zorder=3)
    ax.plot(pts[:, 0], pts[:, 1], '.', color='k', markersize=3, zorder=4)


def _solve_figure(plt, t, times: dict, slack, settings: Settings, prefix: str):
    """
    Compute time per sample against the deadline; the largest slack below when there is one.

    `times` maps a label to its per-sample milliseconds: the solve time, or with the
    advanced-step scheme the feedback time (measurement to torque) and the preparation.
    """
    rows = 2 if slack is not None and np.any(np.isfinite(slack)) else 1
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.8 * rows), sharex=True, squeeze=False)
    ax = axes[0, 0]
    ax.axhline(settings.timing.deadline * 1e3,
               label=f'deadline {settings.timing.deadline * 1e3:g} ms',
               **LIMIT_STYLE)
    finite = np.concatenate([v[np.isfinite(v)] for v in times.values()])
    parts = []
    for (label, ms), color in zip(times.items(), ('tab:blue', 'tab:orange')):
        ax.plot(t, ms, '.-', color=color, markersize=3, linewidth=0.8, label=label)
        fin = ms[np.isfinite(ms)]
        if fin.size:   # (a run whose every sample lacks this time: nothing to summarise)
            parts.append(f'{label.split(" (")[0]} median {np.median(fin):.2f}, '
                         f'max {fin.max():.1f} ms')
    top = max(settings.timing.deadline * 1e3, float(finite.max()) if finite.size else 0.0)
    positive = finite[finite > 0]
    if positive.size:  # log scale: 0.1 ms against a 100 ms deadline stays readable
        ax.set_yscale('log')
        ax.set_ylim(positive.min() / 2, top * 2)
    else:
        ax.set_ylim(0, top * 1.1)
    ax.set_ylabel('time [ms]')
    ax.set_title(prefix + 'compute time per sample\n' + '; '.join(parts), fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    if rows == 2:
        axes[1, 0].plot(t, slack, color='tab:purple')
        axes[1, 0].set_ylabel('slack [m | rad/s]')
        axes[1, 0].set_title('largest slack of the softened constraints (clearance [m], '
                             'speed [rad/s])', fontsize=9)
        axes[1, 0].grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel('t [s]')
    fig.tight_layout()
    return fig


def _compute_times(columns: Mapping[str, Any]) -> dict:
    """Return the per-sample times to plot: feedback + preparation (advanced-step) or solve."""
    def finite(name):
        v = _col(columns, name)
        return v if v is not None and np.any(np.isfinite(v)) else None

    feedback, preparation = finite('feedback_ms'), finite('preparation_ms')
    if feedback is not None and preparation is not None:
        # 0: the plan solved when the controller was built (no preparation of its own)
        preparation = np.where(preparation > 0, preparation, np.nan)
        return {'feedback (measurement to torque)': feedback,
                'preparation (between samples)': preparation}
    solve = finite('solve_ms')
    return {} if solve is None else {'solve time': solve}


def plot_run(columns: Mapping[str, Any], settings: Settings, out_dir: str | Path,
             title: str = '', failed: str | None = None) -> list[Path]:
    """
    Write every figure the columns allow into out_dir; returns their paths.

    `failed`: why the run failed (e.g. the solver status); every title then starts with
    FAILED, so no figure of a failed run looks like a valid one.
    """
    plt = pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = _col(columns, 't')
    if t is None:
        raise ConfigError('trajectory has no column t')
    for name in STATE + ('tau1', 'tau2'):
        if _col(columns, name) is None:
            raise ConfigError(f'trajectory has no numeric column {name}')
    X = np.stack([_col(columns, n) for n in STATE], axis=1)
    if failed:
        title = f'FAILED ({failed}): {title}' if title else f'FAILED ({failed})'
    prefix = f'{title}: ' if title else ''
    paths: list[Path] = []

    def save(fig, name):
        path = out / name
        # the run's title (FAILED ... for a failed run) also in the PNG's Title text chunk
        fig.savefig(path, dpi=110, metadata={'Title': title or name})
        plt.close(fig)
        paths.append(path)

    save(_state_figure(plt, columns, t, STATE[:2], ['theta1 [rad]\n(target +- pi)',
                                                    'theta2 [rad]\n(target +- pi)'],
                       prefix + 'joint angles', target=settings.xf[:2]), 'angles.png')
    save(_state_figure(plt, columns, t, STATE[2:], ['omega1 [rad/s]', 'omega2 [rad/s]'],
                       prefix + 'joint speeds', limit=settings.problem.omega_max), 'speeds.png')

    fig, axes = plt.subplots(2, 1, figsize=(8, 5.2), sharex=True)
    for ax, name in zip(axes, ('tau1', 'tau2')):
        ax.step(t, _col(columns, name), where='post', color='tab:blue', label='applied')
        ax.axhline(settings.problem.tau_max, label=f'limit +-{settings.problem.tau_max:g}',
                   **LIMIT_STYLE)
        ax.axhline(-settings.problem.tau_max, **LIMIT_STYLE)
        ax.set_ylabel(f'{name} [N m]')
        ax.grid(True, alpha=0.3)
        ax.legend(loc='best', fontsize=8)
    axes[0].set_title(prefix + 'joint torques')
    axes[-1].set_xlabel('t [s]')
    fig.tight_layout()
    save(fig, 'torques.png')

    times = _compute_times(columns)
    if times:
        save(_solve_figure(plt, t, times, _col(columns, 'slack'), settings, prefix),
             'solve_time.png')

    save(_snapshot_figure(plt, t, X, settings, prefix + 'arm snapshots'), 'snapshots.png')
    return paths


def plot_replay(columns: Mapping[str, Any], reference: Mapping[str, Any], settings: Settings,
                out_dir: str | Path, title: str = '') -> Path:
    """replay.png: angles of the open-loop replays (nominal_*, noisy_*) against the plan."""
    plt = pyplot()
    t = _col(columns, 't')
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.2), sharex=True)
    for j, (ax, name) in enumerate(zip(axes, STATE[:2])):
        centre = settings.xf[j]
        ax.plot(_col(reference, 't'), _around(_col(reference, name), centre), color='tab:blue',
                linewidth=2.0, label='optimised (RK4 at dt)')
        ax.plot(t, _around(_col(columns, f'nominal_{name}'), centre), color='tab:orange',
                linestyle='--', label=f'plant (RK4 at {settings.plant.plant_dt:g} s)')
        noisy = _around(_col(columns, f'noisy_{name}'), centre)
        if noisy is not None:
            ax.plot(t, noisy, color='tab:red', linewidth=1.0,
                    label=f'plant, noisy x0 (std {settings.plant.noise_std[0]:g})')
        ax.axhline(settings.xf[STATE.index(name)], color='tab:green', linestyle=':')
        ax.set_ylabel(f'{name} [rad]\n(target +- pi)')
        ax.grid(True, alpha=0.3)
        ax.legend(loc='best', fontsize=8)
    axes[0].set_title((f'{title}: ' if title else '') + 'open-loop torques replayed on the plant')
    axes[-1].set_xlabel('t [s]')
    fig.tight_layout()
    path = Path(out_dir) / 'replay.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------
# reading a run back
# ---------------------------------------------------------------------------

def load_source(source: str | Path, config: str | Path | None = None
                ) -> tuple[dict[str, np.ndarray], Settings]:
    """
    Trajectory columns and settings of a run folder, a trajectory.csv, or a rosbag2 bag.

    A directory holding `metadata.yaml` is a rosbag2 bag and is read by
    `arm2dof_mpc.runs.bag.read_run(path)`, which returns `(columns, summary)`. The settings are,
    in order: `config`, the run folder's `parameters.yaml` (next to the bag or the CSV), the
    defaults.
    """
    src = Path(source)
    settings = None
    if not src.exists():
        raise ConfigError(f'{src}: no such run folder, trajectory.csv or bag')
    if src.is_dir() and (src / 'metadata.yaml').is_file():
        try:
            from arm2dof_mpc.runs.bag import read_run
        except ImportError as exc:
            raise ConfigError(f'{src}: reading a rosbag2 bag needs arm2dof_mpc.runs.bag '
                              f'({exc})') from None
        columns, _summary = read_run(src)  # (columns, summary); settings from parameters.yaml
    else:
        csv_path = src / 'trajectory.csv' if src.is_dir() else src
        if not csv_path.is_file():
            raise ConfigError(f'{src}: holds neither trajectory.csv nor a rosbag2 bag '
                              f'(metadata.yaml)')
        try:
            columns = read_trajectory(csv_path)
        except (IndexError, ValueError) as exc:
            raise ConfigError(f'{csv_path}: not a trajectory.csv ({exc})') from None
    if config is not None:
        settings = load_settings(config)
    elif settings is None:
        params = find_run_parameters(src if src.is_dir() else src.parent)
        settings = load_settings(params) if params is not None else Settings()
    return columns, settings
