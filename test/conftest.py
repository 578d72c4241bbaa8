# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Shared test fixtures."""

import os
from pathlib import Path
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'
# arm2dof_tools (the fault harness, the README generator) is development tooling next to the
# package, not installed with it; appended, so that an installed arm2dof_mpc still comes first
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))


@pytest.fixture
def default_config():
    """Path of the far-object parameter file."""
    return CONFIG / 'default.yaml'


@pytest.fixture
def near_config():
    """Path of the near-object parameter file."""
    return CONFIG / 'near_obstacles.yaml'


def venv_bin(name: str) -> str:
    """Path of an installed executable of the package, found as `ros2 run` finds it."""
    from arm2dof_mpc.ros.processes import script

    return script(name)


os.environ.setdefault('MPLBACKEND', 'Agg')


def pytest_configure(config):
    """Silence a third-party warning (lark, imported by the ROS wheels) on every run."""
    config.addinivalue_line(
        'filterwarnings', 'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')
