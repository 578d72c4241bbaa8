# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Parameter files: both shipped configs load, and each kind of bad input names file and key."""

from __future__ import annotations

import math
from pathlib import Path
import re

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.errors import ConfigError
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / 'config' / 'default.yaml'


def edited(tmp_path: Path, key: str, value: str, name: str = 'edited.yaml') -> Path:
    """Copy of default.yaml with the line of `key` set to `value` (None: line removed)."""
    text = DEFAULT.read_text()
    pattern = re.compile(rf'^    {key}: .*$', re.M)
    assert pattern.search(text), key
    text = pattern.sub('' if value is None else f'    {key}: {value}', text)
    path = tmp_path / name
    path.write_text(text)
    return path


def test_default_file_is_the_paper_setting(default_config):
    """config/default.yaml holds exactly the defaults: Table I, far objects."""
    s = load_settings(default_config)
    assert s == Settings()
    assert s.problem.obstacle_x == [1.75, 1.75] and s.problem.obstacle_y == [1.75, -1.75]
    assert s.problem.obstacle_r == [0.5, 0.5]
    assert (s.arm.m1, s.arm.m2, s.arm.l1, s.arm.l2, s.arm.lc1, s.arm.lc2, s.arm.g) == (1.0, 1.0,
                                                                                       1.0, 1.0,
                                                                                       0.5, 0.5,
                                                                                       9.81)
    assert (s.problem.tau_max, s.problem.omega_max, s.problem.dt, s.open_loop.open_loop_steps,
            s.open_loop.terminal_nodes) == (
        10.0, 2.5, 0.1, 100, 10)
    assert s.problem.target[0] == pytest.approx(math.pi)


def test_near_file_moves_only_the_objects(near_config):
    """config/near_obstacles.yaml differs from the defaults only in the object centres."""
    s = load_settings(near_config)
    np.testing.assert_allclose(s.obstacles, [[1.45, 1.45, 0.5], [1.45, -1.45, 0.5]])
    d = Settings().to_dict()
    changed = {k for k, v in s.to_dict().items() if v != d[k]}
    assert changed == {'obstacle_x', 'obstacle_y'}


def test_overrides_win_over_the_file(default_config):
    """Keyword overrides replace file values and are validated too."""
    assert load_settings(default_config, seed=7).plant.seed == 7
    with pytest.raises(ConfigError, match='seed'):
        load_settings(default_config, seed=-1)


def test_unknown_key_names_file_and_key(tmp_path):
    """A misspelt parameter is rejected, naming the file and the key."""
    path = edited(tmp_path, 'm1', None)
    path.write_text(path.read_text() + '    mass_1: 1.0\n')
    with pytest.raises(ConfigError, match=r'edited\.yaml: unknown parameter .mass_1.'):
        load_settings(path)


def test_malformed_yaml_names_file_and_line(tmp_path):
    """Broken YAML gives the file and the line, not a parser traceback."""
    path = tmp_path / 'broken.yaml'
    path.write_text('/**:\n  ros__parameters:\n    m1: [1.0, \n    m2: 1.0\n  x: : :\n')
    with pytest.raises(ConfigError, match=r'broken\.yaml: not valid YAML at line \d+'):
        load_settings(path)


def test_missing_file(tmp_path):
    """A parameter file that does not exist is named."""
    with pytest.raises(ConfigError, match=r'nothere\.yaml: parameter file not found'):
        load_settings(tmp_path / 'nothere.yaml')


def test_not_a_ros2_parameter_file(tmp_path):
    """A flat YAML mapping without `ros__parameters` is rejected with the layout to use."""
    path = tmp_path / 'flat.yaml'
    path.write_text('m1: 1.0\n')
    with pytest.raises(ConfigError, match=r'flat\.yaml: .*ros__parameters'):
        load_settings(path)


@pytest.mark.parametrize('key,value', [('m1', '-1.0'), ('m2', '0.0'), ('l1', '-0.5')])
def test_non_positive_mass_or_length(tmp_path, key, value):
    """Masses and lengths must be > 0; the message names the file, key and range."""
    with pytest.raises(ConfigError, match=rf'edited\.yaml: {key} = .*allowed: > 0'):
        load_settings(edited(tmp_path, key, value))


@pytest.mark.parametrize('value', ['[0.5, 0.0]', '[-0.5, 0.5]'])
def test_non_positive_radius(tmp_path, value):
    """Every object radius must be > 0."""
    with pytest.raises(ConfigError, match=r'edited\.yaml: obstacle_r = .*allowed'):
        load_settings(edited(tmp_path, 'obstacle_r', value))


@pytest.mark.parametrize('key,value,needle', [
    ('target', '[3.14, 0.0, 0.0]', 'target = .*needs 4'),
    ('initial_state', '[0.0, 0.0, 0.0, 0.0, 0.0]', 'initial_state = .*needs 4'),
    ('obstacle_x', '[1.75]', 'obstacle_x, obstacle_y and obstacle_r must have the same length'),
])
def test_wrong_list_length(tmp_path, key, value, needle):
    """Fixed-length lists and the object lists are checked for their length."""
    with pytest.raises(ConfigError, match=rf'edited\.yaml: {needle}'):
        load_settings(edited(tmp_path, key, value))


@pytest.mark.parametrize('key,limit', [('lc1', 'l1'), ('lc2', 'l2')])
def test_centre_of_mass_beyond_link(tmp_path, key, limit):
    """lc1 > l1 (or lc2 > l2) is rejected naming both."""
    with pytest.raises(ConfigError, match=rf'edited\.yaml: {key} = 1\.5 must be <= {limit}'):
        load_settings(edited(tmp_path, key, '1.5'))


@pytest.mark.parametrize('key,value', [('m1', 'heavy'), ('link_points', '2.5'),
                                       ('jit', '3'), ('solver', 'snopt')])
def test_wrong_type_or_choice(tmp_path, key, value):
    """A value of the wrong type or an unknown choice names the key."""
    with pytest.raises(ConfigError, match=rf'edited\.yaml: {key} = '):
        load_settings(edited(tmp_path, key, value))


def test_terminal_nodes_beyond_horizon(tmp_path):
    """The open-loop terminal hold cannot be longer than the horizon."""
    with pytest.raises(ConfigError, match='terminal_nodes = 200 must be <= open_loop_steps'):
        load_settings(edited(tmp_path, 'terminal_nodes', '200'))


def test_plant_values_nest_under_plant_and_default_to_the_model(tmp_path):
    """`plant: {m2: 1.2}` in the file is plant.m2; unset plant values are the controller's."""
    path = tmp_path / 'mismatch.yaml'
    path.write_text(DEFAULT.read_text() + '    plant:\n      m2: 1.2\n      tau_max: 8.0\n'
                    '      input_delay: 0.025\n')
    s = load_settings(path)
    assert s.plant.plant_m2 == 1.2 and s.get('plant.m2') == 1.2 and s.arm.m2 == 1.0
    assert s.plant_arm()['m2'] == 1.2 and s.plant_arm()['l2'] == s.arm.l2
    assert s.plant_torque_limit == 8.0 and s.problem.tau_max == 10.0
    assert s.mismatched == ['plant.m2', 'plant.tau_max', 'plant.input_delay']
    assert Settings().mismatched == []


@pytest.mark.parametrize('yaml, match', [
    ('    plant:\n      m2: -1.0\n', r'plant\.m2 = -1\.0: out of range'),
    ('    plant:\n      lc2: 1.5\n', r'plant\.lc2 = 1\.5 must be <= plant\.l2 = 1'),
    ('    plant:\n      mass: 1.0\n', r"unknown parameter 'plant\.mass'"),
    ('    plant:\n      input_delay: 2.0\n', r'plant\.input_delay = 2\.0: out of range'),
])
def test_bad_plant_value_names_it(tmp_path, yaml, match):
    """A bad plant-only value is refused with its dotted name."""
    path = tmp_path / 'bad.yaml'
    path.write_text(DEFAULT.read_text() + yaml)
    with pytest.raises(ConfigError, match=match):
        load_settings(path)


def test_run_parameters_file_round_trips_nested(tmp_path):
    """parameters.yaml of a run nests plant.* values and loads back to the same settings."""
    from arm2dof_mpc.runs.run_folder import write_run_parameters

    s = Settings().replace(**{'plant.m2': 0.8, 'plant.torque_disturbance': [0.5, -0.5]})
    path = write_run_parameters(tmp_path, s)
    assert '  plant:\n' in path.read_text() and 'plant.m1' not in path.read_text()
    assert load_settings(path) == s
