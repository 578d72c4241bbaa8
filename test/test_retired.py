# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""A retired parameter in a file, --set or a mapping: one error naming it and why it went."""

from __future__ import annotations

import os
from pathlib import Path
import subprocess

from arm2dof_mpc.config import param_specs, RETIRED, Settings
from arm2dof_mpc.errors import ConfigError
from conftest import venv_bin
import pytest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / 'config' / 'default.yaml'
STARTUP = 30.0  # [s] generous: casadi import and DDS discovery on a loaded 2-core machine


def _with(tmp_path: Path, line: str) -> Path:
    """Return a copy of default.yaml with one more parameter line."""
    path = tmp_path / 'old.yaml'
    path.write_text(DEFAULT.read_text().rstrip('\n') + f'\n    {line}\n')
    return path


def test_retired_names_are_not_parameters_and_say_why():
    """Every retired name is gone from the table and has a reason."""
    assert not set(RETIRED) & set(param_specs())
    assert all(len(why) > 20 for why in RETIRED.values())


@pytest.mark.parametrize('name', sorted(RETIRED))
def test_a_mapping_naming_a_retired_parameter_is_refused(name):
    """Settings.from_dict and replace: ConfigError naming the parameter and the reason."""
    for build in (lambda: Settings.from_dict({name: 0.0}, source='old.yaml'),
                  lambda: Settings().replace(**{name: 0.0})):
        with pytest.raises(ConfigError) as info:
            build()
        msg = str(info.value)
        assert f"parameter '{name}' was retired" in msg and RETIRED[name] in msg, msg


def _assert_one_error_line(proc, name: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert 'Traceback' not in proc.stderr + proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith('arm2dof: error: ')
    assert f"parameter '{name}' was retired" in lines[0], lines[0]
    assert 'doc/performance.md' in lines[0], lines[0]


def _arm2dof(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND='Agg')
    return subprocess.run([venv_bin('arm2dof'), *map(str, args)], capture_output=True,
                          text=True, timeout=120, env=env, cwd=ROOT)


def test_simulate_refuses_a_file_with_a_retired_parameter(tmp_path):
    """arm2dof simulate --config FILE: exit 2, one line naming the parameter; --set too."""
    out = tmp_path / 'run'
    old = _with(tmp_path, 'ekf_model_select: 3.0')
    _assert_one_error_line(_arm2dof('simulate', '--config', old, '--duration', '1', '--out', out),
                           'ekf_model_select')
    _assert_one_error_line(_arm2dof('simulate', '--config', DEFAULT, '--duration', '1',
                                    '--set', 'ekf_torque_rel=0.1', '--out', out),
                           'ekf_torque_rel')
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.ros
@pytest.mark.parametrize('node', ['mpc_node', 'sim_node'])
def test_nodes_refuse_a_params_file_with_a_retired_parameter(tmp_path, node):
    """NODE --ros-args --params-file FILE: exit 2, one ERROR line naming the parameter."""
    from ros_probe import refused_start

    params = _with(tmp_path, 'ekf_model_error: 0.4')
    code, errors, out = refused_start(node, params, tmp_path, STARTUP)
    assert code == 2, out
    assert len(errors) == 1 and "parameter 'ekf_model_error' was retired" in errors[0], out
    assert 'Traceback' not in out
