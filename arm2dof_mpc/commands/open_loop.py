# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""`arm2dof open-loop`: solve the paper's open-loop optimal control problem, write the run."""

from __future__ import annotations

import argparse
import sys

from arm2dof_mpc.commands.cli import Command, load_config
from arm2dof_mpc.control.open_loop import DEFAULT_MAX_ITER, GUESS_NAMES
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.open_loop_run import run_open_loop
from arm2dof_mpc.runs.run_folder import prepare_out_dir

__all__ = ['COMMAND']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `arm2dof open-loop`."""
    parser.add_argument('--config', required=True, metavar='FILE',
                        help='ROS 2 parameter file (e.g. config/default.yaml)')
    parser.add_argument('--out', required=True, metavar='DIR', help='run folder to write')
    parser.add_argument('--replay', action='store_true',
                        help='apply the torques open loop to the finely integrated plant, '
                             'with and without noise on the initial state')
    parser.add_argument('--guess', action='append', choices=GUESS_NAMES, metavar='NAME',
                        help='initial guess to try (repeatable; default: all, in order: '
                             + ', '.join(GUESS_NAMES) + ')')
    parser.add_argument('--max-iter', type=int, default=DEFAULT_MAX_ITER, metavar='N',
                        help=f'IPOPT iteration limit per attempt (default {DEFAULT_MAX_ITER})')
    parser.add_argument('--no-plots', action='store_true', help='skip the figures')
    parser.add_argument('--force', action='store_true',
                        help='replace the run in a non-empty --out (its files only)')


def run(args: argparse.Namespace) -> int:
    """Solve and write the run folder: 0 solved, 1 no valid solution (summary still written)."""
    if args.max_iter < 1:
        raise ConfigError(f'--max-iter = {args.max_iter}: must be >= 1')
    settings = load_config(args.config)
    out = prepare_out_dir(args.out, args.force)
    summary = run_open_loop(settings, out, do_replay=args.replay, guesses=args.guess,
                            max_iter=args.max_iter, plots=not args.no_plots,
                            config_path=str(args.config))
    if not summary['success']:
        print(f'arm2dof: error: open loop failed ({summary["status"]}): {summary["message"]}; '
              f'summary in {out / "summary.json"}', file=sys.stderr)
        return 1
    print(f'open loop: {summary["message"]}; reached at {summary["reach_time_s"]:.1f} s, '
          f'min clearance {summary["min_clearance_m"]:.3f} m')
    if 'replay_final_error_nominal_rad' in summary:
        print(f'replay on the plant (RK4 at {settings.plant.plant_dt:g} s): final angle error '
              f'{summary["replay_final_error_nominal_rad"]:.3g} rad from the exact x0, '
              f'median {summary["replay_final_error_noisy_median_rad"]:.3g} rad with noise '
              f'std {settings.plant.noise_std[0]:g} on x0')
    print(f'wrote {out}: ' + ', '.join(['summary.json', 'trajectory.csv'] + summary['figures']))
    return 0


COMMAND = Command('open-loop', "solve the paper's open-loop optimal control problem",
                  add_arguments, run)
