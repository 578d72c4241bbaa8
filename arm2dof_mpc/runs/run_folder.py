# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Run folders: where runs write (`--out`) and the parameters they used.

A run folder holds summary.json, trajectory.csv, parameters.yaml (the effective parameters
as a ROS 2 parameter file) and figures; a demo's also a rosbag2 bag in `bag/`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from arm2dof_mpc.config import nested
from arm2dof_mpc.errors import ConfigError

__all__ = ['PARAMETERS_FILE', 'RUN_FILES', 'RUN_DIRS', 'prepare_out_dir', 'clear_run',
           'write_run_parameters', 'write_parameter_file', 'find_run_parameters', 'run_failure']

PARAMETERS_FILE = 'parameters.yaml'  # the effective parameters, written into each run folder


# what a run writes into its folder: --force replaces these (and never anything else)
RUN_FILES = ('summary.json', 'trajectory.csv', PARAMETERS_FILE, 'replay.csv', 'animation.gif',
             'angles.png', 'speeds.png', 'torques.png', 'solve_time.png', 'snapshots.png',
             'replay.png')
RUN_DIRS = ('bag', 'logs')


def prepare_out_dir(path: str | os.PathLike, force: bool = False, empty: bool = True) -> Path:
    """
    Create the run folder (and parents) and make sure it is writable; ConfigError if not.

    With `empty` (a run folder), a folder that exists and is not empty is refused (two runs
    would mix their files), unless `force`: then the files of an earlier run there
    (RUN_FILES, RUN_DIRS) are removed and anything else is left alone.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(f'--out {out}: exists and is not a directory')
    if empty and out.is_dir() and any(out.iterdir()):
        if not force:
            raise ConfigError(f'--out {out}: exists and is not empty (choose a new folder, or '
                              '--force to replace the run in it)')
        clear_run(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / '.arm2dof_write_test'
        probe.write_text('')
        probe.unlink()
    except FileExistsError:
        raise ConfigError(f'--out {out}: exists and is not a directory') from None
    except OSError as exc:
        raise ConfigError(f'--out {out}: cannot write there ({exc.strerror or exc})') from None
    return out


def clear_run(out: Path) -> None:
    """Remove the files and folders a run writes (RUN_FILES, RUN_DIRS) from a folder."""
    import shutil

    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    for name in RUN_DIRS:
        if (out / name).is_dir():
            shutil.rmtree(out / name)


def write_run_parameters(out_dir: str | os.PathLike, settings: Any) -> Path:
    """Write the effective parameters as a ROS 2 parameter file into the run folder."""
    return write_parameter_file(Path(out_dir) / PARAMETERS_FILE, settings,
                                'arm2dof_mpc: the parameters this run used')


def write_parameter_file(path: str | os.PathLike, settings: Any, header: str) -> Path:
    """
    Write settings as a ROS 2 parameter file (`header`: its comment lines).

    Every parameter but the unset optional ones (a YAML null is no ROS 2 parameter value).
    """
    import yaml

    path = Path(path)
    values = {n: v for n, v in settings.to_dict().items() if v is not None}
    body = {'/**': {'ros__parameters': nested(values)}}
    comment = ''.join(f'# {line}\n' for line in header.splitlines())
    path.write_text(comment + yaml.safe_dump(body, sort_keys=False, default_flow_style=None))
    return path


def run_failure(source: str | os.PathLike) -> str | None:
    """Why the run of a folder (or of the folder holding a bag or CSV) failed, or None."""
    import json

    src = Path(source)
    for folder in ((src, src.parent) if src.is_dir() else (src.parent,)):
        path = folder / 'summary.json'
        if path.is_file():
            try:
                s = json.loads(path.read_text())
            except (OSError, ValueError):
                return None
            if s.get('success') is False:
                status = s.get('status')
                return status if status and status != 'Solve_Succeeded' else 'target not reached'
            return None
    return None


def find_run_parameters(source: str | os.PathLike) -> Path | None:
    """parameters.yaml of a run folder or of the run folder holding a bag, if any."""
    src = Path(source)
    for folder in (src, src.parent):
        cand = folder / PARAMETERS_FILE
        if cand.is_file():
            return cand
    return None
