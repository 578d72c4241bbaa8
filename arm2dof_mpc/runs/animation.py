# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
`arm2dof plot --animate`: the run as a GIF, like the paper's Fig. 3 but moving.

Each frame shows the objects (with the controller's margin dashed), the true arm, the tip's
path so far, the target and, when the source is a bag (or a run folder holding one), the
predicted tip path of the solve on that sample. Written with matplotlib's PillowWriter.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.results import STATE_COLUMNS
import numpy as np

__all__ = ['animate_run', 'animate_source', 'find_bag', 'frame_indices', 'GIF_NAME',
           'MAX_FRAMES']

GIF_NAME = 'animation.gif'
MAX_FRAMES = 200        # longer runs are subsampled evenly (first and last sample kept)


def frame_indices(n: int, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """Return the sample indices shown: all of them, or max_frames spread over the run."""
    if n <= max_frames:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, max_frames)).astype(int))


def find_bag(source: str | Path) -> Path | None:
    """Return the bag of a source: the source itself, its `bag/` folder, or None."""
    src = Path(source)
    for cand in (src, src / 'bag'):
        if cand.is_dir() and (cand / 'metadata.yaml').is_file():
            return cand
    return None


def _tip_paths(plans: Sequence[np.ndarray | None], arm: model.ArmParams) -> list:
    out = []
    for X in plans:
        if X is None or not len(X):
            out.append(None)
            continue
        X = X[np.all(np.isfinite(X[:, :2]), axis=1)]
        out.append(np.column_stack(model.tip(X[:, 0], X[:, 1], arm)) if len(X) else None)
    return out


def animate_run(columns: Mapping[str, Any], settings: Settings, out_path: str | Path,
                title: str = '', plans: Sequence[np.ndarray | None] | None = None,
                objects: Sequence[np.ndarray] | None = None,
                max_frames: int = MAX_FRAMES) -> dict[str, Any]:
    """
    Write the GIF of a run; return {'path', 'frames', 'times'} (times [s] of the frames).

    `plans[k]` are the predicted states (N+1, 4) of the solve on sample k (None: no plan),
    `objects[k]` the objects (n, 3) in force at sample k (default: the settings' objects).
    """
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib.animation import FuncAnimation, PillowWriter
    import matplotlib.pyplot as plt

    t = np.asarray(columns['t'], float)
    X = np.column_stack([np.asarray(columns[n], float) for n in STATE_COLUMNS])
    n = len(t)
    if n == 0:
        raise ConfigError('the run has no samples to animate')
    arm = arm_params(settings.arm)
    if objects is None:
        objects = [settings.obstacles] * n
    paths = _tip_paths(plans, arm) if plans is not None else [None] * n
    frames = frame_indices(n, max_frames)
    ex, ey = model.elbow(X[:, 0], arm)
    tx, ty = model.tip(X[:, 0], X[:, 1], arm)
    reach = arm.l1 + arm.l2
    span = max(reach, *(abs(o[:, :2]).max() + o[:, 2].max() for o in objects)) + 0.2

    fig, ax = plt.subplots(figsize=(5.2, 5.2))
    artists = _scene(ax, settings, arm, span, objects[0], title)
    link1, link2, joints, trace, plan_line, text, circles = artists
    fig.tight_layout()

    def draw(k: int) -> list:
        link1.set_data([0.0, ex[k]], [0.0, ey[k]])
        link2.set_data([ex[k], tx[k]], [ey[k], ty[k]])
        joints.set_data([0.0, ex[k], tx[k]], [0.0, ey[k], ty[k]])
        trace.set_data(tx[:k + 1], ty[:k + 1])
        path = paths[k]
        plan_line.set_data(*(path.T if path is not None else ([], [])))
        for (body, edge), (cx, cy, r) in zip(circles, objects[k]):
            body.center = edge.center = (cx, cy)
            body.set_radius(r)
            edge.set_radius(r + settings.problem.obstacle_margin)
        text.set_text(f't = {t[k]:4.1f} s   theta = ({X[k, 0]:+.2f}, {X[k, 1]:+.2f}) rad')
        return [link1, link2, joints, trace, plan_line, text]

    # real time: each frame lasts as long as the samples it stands for
    dt = float(np.median(np.diff(t[frames]))) if len(frames) > 1 else 0.1
    fps = max(1.0, min(50.0, 1.0 / dt)) if dt > 0 else 10.0
    anim = FuncAnimation(fig, draw, frames=[int(k) for k in frames], blit=False)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(str(out_path), writer=PillowWriter(fps=fps), dpi=80)
    plt.close(fig)
    return {'path': out_path, 'frames': len(frames), 'times': t[frames]}


def _scene(ax: Any, settings: Settings, arm: model.ArmParams, span: float,
           objects: np.ndarray, title: str) -> tuple:
    """Draw the axes, target and objects (with the margin); return the artists to move."""
    from matplotlib.patches import Circle

    ax.set_xlim(-span, span)
    ax.set_ylim(-span, span)
    ax.set_aspect('equal')
    ax.grid(True, alpha=0.3)
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    xf = settings.xf
    gx, gy = model.tip(xf[0], xf[1], arm)
    ax.plot([gx], [gy], marker='*', color='tab:green', markersize=12, linestyle='none',
            label='target')
    trace, = ax.plot([], [], color='tab:blue', linewidth=0.8, alpha=0.5, label='tip path')
    plan_line, = ax.plot([], [], color='tab:green', linestyle='--', linewidth=1.5,
                         label='predicted tip path')
    link1, = ax.plot([], [], color='tab:blue', linewidth=4, solid_capstyle='round')
    link2, = ax.plot([], [], color='tab:orange', linewidth=4, solid_capstyle='round')
    joints, = ax.plot([], [], 'ko', markersize=4)
    text = ax.text(0.02, 0.97, '', transform=ax.transAxes, va='top', fontsize=9)
    circles: list[tuple[Any, Any]] = []
    for cx, cy, r in objects:
        body = Circle((cx, cy), r, color='0.55', alpha=0.6)
        edge = Circle((cx, cy), r + settings.problem.obstacle_margin, fill=False, color='0.4',
                      linestyle=':', linewidth=1.0)
        ax.add_patch(body)
        ax.add_patch(edge)
        circles.append((body, edge))
    ax.legend(loc='lower left', fontsize=7)
    ax.set_title((f'{title}: ' if title else '') + 'swing-up', fontsize=10)
    return link1, link2, joints, trace, plan_line, text, circles


def animate_source(source: str | Path, columns: Mapping[str, Any], settings: Settings,
                   out_dir: str | Path, title: str = '') -> dict[str, Any]:
    """Animate the columns of `source`; with a bag, add its plans and moved objects."""
    plans = objects = None
    bag = find_bag(source)
    if bag is not None:
        from arm2dof_mpc.runs.bag import read_overlays, read_run

        _, summary = read_run(bag, settings)
        overlays = read_overlays(bag, summary, np.asarray(columns['t'], float), settings)
        plans, objects = overlays['plans'], overlays['objects']
    return animate_run(columns, settings, Path(out_dir) / GIF_NAME, title, plans, objects)
