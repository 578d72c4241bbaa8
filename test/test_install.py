# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The executables are found as `ros2 run` finds them: colcon's install/ first, else the venv."""

from __future__ import annotations

import os
from pathlib import Path
import subprocess

from arm2dof_mpc.ros.processes import script
import pytest


@pytest.mark.parametrize('name', ['sim_node', 'mpc_node', 'arm2dof'])
def test_executable_is_the_installed_one(name):
    """Under `colcon test` it is <prefix>/lib/arm2dof_mpc/<name> of the ament index."""
    path = Path(script(name))
    assert path.is_file() and os.access(path, os.X_OK), path
    if os.environ.get('COLCON'):  # set by colcon for the tests it runs
        from ament_index_python.packages import get_package_prefix

        prefix = Path(get_package_prefix('arm2dof_mpc'))
        assert path == prefix / 'lib' / 'arm2dof_mpc' / name


def test_installed_arm2dof_runs():
    """The installed `arm2dof` answers --help with its subcommands."""
    out = subprocess.run([script('arm2dof'), '--help'], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    for verb in ('open-loop', 'simulate', 'record', 'demo', 'plot'):
        assert verb in out.stdout


def test_unknown_executable_says_so():
    """A missing executable is named, with where it was looked for."""
    with pytest.raises(FileNotFoundError, match="'no_such_node'"):
        script('no_such_node')
