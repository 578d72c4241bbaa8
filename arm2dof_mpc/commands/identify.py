# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""`arm2dof identify SOURCE... --out FILE`: the arm's inertias from recorded runs, as a file."""

from __future__ import annotations

import argparse
from pathlib import Path
import sys
from typing import Any

from arm2dof_mpc.commands.cli import add_set_argument, Command, load_config
from arm2dof_mpc.config import ARM_NAMES
from arm2dof_mpc.control.estimation.identification import CHI2_4_95, FITTED, identify, segments_of
from arm2dof_mpc.control.model import ArmParams
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.plotting import load_source
from arm2dof_mpc.runs.run_folder import find_run_parameters, write_parameter_file

__all__ = ['COMMAND']

UNITS = {'m2': 'kg', 'lc2': 'm', 'I1': 'kg m^2', 'I2': 'kg m^2'}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `arm2dof identify`."""
    parser.add_argument('sources', nargs='+', metavar='SOURCE',
                        help='run folders (trajectory.csv), trajectory.csv files or rosbag2 '
                             'bags (their /joint_states with efforts) of the arm; one arm is '
                             'fitted to all of them')
    parser.add_argument('--out', required=True, metavar='FILE',
                        help='parameter file to write: the parameters with the fitted ones')
    parser.add_argument('--config', metavar='FILE', default=None,
                        help="the arm's parameter file (default: the first run's "
                             'parameters.yaml)')
    add_set_argument(parser)
    parser.add_argument('--force', action='store_true', help='replace an existing --out file')


def run(args: argparse.Namespace) -> int:
    """Fit, print the table, write the parameter file."""
    out = Path(args.out)
    if out.exists() and not (args.force and out.is_file()):
        raise ConfigError(f'--out {out}: exists (choose a new name, or --force to replace a '
                          'file)')
    config = args.config or find_run_parameters(args.sources[0])
    if config is None:
        raise ConfigError(f'{args.sources[0]}: no parameters.yaml beside the run; give the '
                          "arm's parameter file with --config")
    settings = load_config(config, args.set)
    segments = []
    for source in args.sources:
        segments += segments_of(_columns(source, config))
    print(f'identify: fitting {", ".join(FITTED)} to {len(args.sources)} run(s) with the arm '
          f'of {config}...', file=sys.stderr, flush=True)
    result = identify(segments, settings)
    _print_table(result)
    fitted = {n: float(f'{v:.5g}') for n, v in result.values.items()}
    written = settings.replace(**fitted, **_pinned_plant(settings))
    write_parameter_file(out, written, _header(args.sources, result))
    print(f'wrote {out}: the parameters with the fitted {", ".join(FITTED)} (use it: '
          f'arm2dof simulate --config {out} ..., or mpc_node --ros-args --params-file {out})')
    return 0


def _columns(source: str, config: str) -> dict[str, Any]:
    """Return a bag's measurements and efforts (as a real arm records them), or a run's."""
    if (Path(source) / 'metadata.yaml').is_file():
        from arm2dof_mpc.runs.bag import measured_run

        return measured_run(source)
    return load_source(source, config)[0]


def _print_table(result: Any) -> None:
    print(f'identify: {result.intervals} sample intervals in {result.segments} segment(s)')
    print(f'{"parameter":<10} {"file":>9} {"fitted":>9} {"std":>8}')
    for name in FITTED:
        print(f'{name + " [" + UNITS[name] + "]":<10} {result.file_values[name]:9.4f} '
              f'{result.values[name]:9.4f} {result.std[name]:8.4f}')
    drop = result.misfit_file - result.misfit
    verdict = ('the runs contradict the file' if result.contradicts_file else
               'the file fits the runs as well as chance allows: keep it')
    print(f'misfit {result.misfit:.1f} fitted, {result.misfit_file:.1f} with the file '
          f'(drop {drop:.1f}; > {CHI2_4_95} contradicts the file at 5 %): {verdict}')


def _pinned_plant(settings: Any) -> dict[str, float]:
    """plant.* of the runs' simulated arm, set outright so that it stays the same arm."""
    if settings.plant.plant_urdf:   # a user's URDF is the simulated arm: unchanged by the fit
        return {}
    arm = ArmParams(**settings.plant_arm())
    return {f'plant.{n}': float(getattr(arm, n)) for n in ARM_NAMES}


def _header(sources: list[str], result: Any) -> str:
    fitted = ', '.join(f'{n} = {result.values[n]:.4g} +- {result.std[n]:.2g}' for n in FITTED)
    return (f'arm2dof_mpc: parameters with {", ".join(FITTED)} fitted by `arm2dof identify` to '
            f'{" ".join(map(str, sources))}\n{fitted}\n'
            'plant.*: the simulated arm of those runs, set outright (simulate / sim_node only)')


COMMAND = Command('identify', "the arm's inertias (m2, lc2, I1, I2) fitted to recorded runs",
                  add_arguments, run)
