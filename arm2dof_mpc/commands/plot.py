# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""`arm2dof plot SOURCE --out DIR`: the figures of a run folder, a trajectory.csv or a bag."""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

from arm2dof_mpc.commands.cli import Command
from arm2dof_mpc.runs.plotting import load_source, plot_run
from arm2dof_mpc.runs.run_folder import prepare_out_dir, run_failure

__all__ = ['COMMAND']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `arm2dof plot`."""
    parser.add_argument('source', metavar='SOURCE',
                        help='run folder (with trajectory.csv) or rosbag2 bag folder')
    parser.add_argument('--out', required=True, metavar='DIR', help='folder for the PNGs')
    parser.add_argument('--config', metavar='FILE', default=None,
                        help='parameter file for limits and objects (default: the run '
                             "folder's parameters.yaml, else the defaults)")
    parser.add_argument('--title', default=None, help='figure title prefix')
    parser.add_argument('--animate', action='store_true',
                        help='also write animation.gif: the arm, the objects and (from a bag) '
                             'the predicted tip path, moving')


def run(args: argparse.Namespace) -> int:
    """Write the figures, print their paths."""
    columns, settings = load_source(args.source, args.config)
    out = prepare_out_dir(args.out, empty=False)  # figures only: next to what is there
    title = args.title if args.title is not None else Path(args.source).resolve().name
    for path in plot_run(columns, settings, out, title, failed=run_failure(args.source)):
        print(path)
    if args.animate:
        from arm2dof_mpc.runs.animation import animate_source, frame_indices

        frames = len(frame_indices(len(columns['t'])))
        print(f'plot: writing animation.gif ({frames} frames, about {0.1 * frames:.0f} s)...',
              file=sys.stderr, flush=True)
        print(animate_source(args.source, columns, settings, out, title)['path'])
    return 0


COMMAND = Command('plot', 'figures from a run folder or a rosbag2 bag', add_arguments, run)
