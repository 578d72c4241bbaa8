# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The `arm2dof` command line: `cli.main([...])` in this process, its output captured.

The installed console script itself is run as a subprocess where that is what is tested:
one open-loop run (`far_run`), `arm2dof record` (it installs signal handlers), and
test_install.py's `--help`.
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
import re
import subprocess

from conftest import CONVERGED, venv_bin
import pytest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / 'config' / 'default.yaml'
NEAR = ROOT / 'config' / 'near_obstacles.yaml'
FIGURES = ['angles.png', 'speeds.png', 'torques.png', 'snapshots.png']


def arm2dof(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the installed console script as a subprocess; text output captured."""
    env = dict(os.environ, MPLBACKEND='Agg')
    return subprocess.run([venv_bin('arm2dof'), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT)


def edited(tmp_path: Path, key: str, value: str | None, extra: str = '') -> Path:
    """Copy of default.yaml with `key` set to `value` (None: removed), plus extra lines."""
    text = re.sub(rf'^    {key}: .*$', '' if value is None else f'    {key}: {value}',
                  DEFAULT.read_text(), flags=re.M)
    path = tmp_path / 'params.yaml'
    path.write_text(text + extra)
    return path


@pytest.fixture(scope='module')
def far_run(tmp_path_factory):
    """`arm2dof open-loop --replay` on the far objects: (completed process, run folder)."""
    out = tmp_path_factory.mktemp('cli') / 'run'
    return arm2dof('open-loop', '--config', DEFAULT, '--out', out, '--replay'), out


@pytest.mark.slow
def test_open_loop_writes_the_run_folder(far_run):
    """Exit 0; summary.json with the design keys, trajectory.csv of 101 rows, the figures."""
    proc, out = far_run
    assert proc.returncode == 0, proc.stderr
    assert 'Traceback' not in proc.stderr
    s = json.loads((out / 'summary.json').read_text())
    for key in ('success', 'reach_time_s', 'rms_error_after_reach_rad', 'min_clearance_m',
                'max_abs_omega', 'max_abs_tau', 'solve_time_s', 'iterations', 'status',
                'guess', 'replay_final_error_nominal_rad', 'replay_final_error_noisy_rad'):
        assert key in s, key
    assert s['success'] is True and s['status'] in CONVERGED
    with open(out / 'trajectory.csv', newline='') as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:7] == ['t', 'theta1', 'theta2', 'omega1', 'omega2', 'tau1', 'tau2']
    assert len(rows) == 1 + 101
    assert rows[-1][5:7] == ['', ''] and all(c != '' for c in rows[-2][:7])
    for name in FIGURES + ['replay.png']:
        assert (out / name).stat().st_size > 1000, name
    assert (out / 'parameters.yaml').is_file()


@pytest.mark.slow
def test_plot_remakes_the_figures_from_a_run_folder(cli, far_run, tmp_path):
    """`arm2dof plot RUN --out DIR` writes the figures and prints their paths."""
    _, out = far_run
    proc = cli('plot', out, '--out', tmp_path / 'figs')
    assert proc.returncode == 0, proc.stderr
    for name in FIGURES:
        assert (tmp_path / 'figs' / name).is_file()
        assert name in proc.stdout


def _assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert 'Traceback' not in proc.stderr + proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith('arm2dof: error: ')
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.mark.parametrize('case,key,value,needles', [
    ('unknown key', 'm1', None, ['params.yaml', 'mass_1']),
    ('negative mass', 'm2', '-1.0', ['params.yaml', 'm2']),
    ('zero radius', 'obstacle_r', '[0.5, 0.0]', ['params.yaml', 'obstacle_r']),
    ('negative radius', 'obstacle_r', '[-0.5, 0.5]', ['params.yaml', 'obstacle_r']),
    ('list length', 'target', '[3.14, 0.0]', ['params.yaml', 'target']),
    ('lc1 > l1', 'lc1', '2.0', ['params.yaml', 'lc1']),
    ('not a number', 'tau_max', 'lots', ['params.yaml', 'tau_max']),
])
def test_bad_parameter_file(cli, tmp_path, case, key, value, needles):
    """Each bad value: one line naming the file and the key, exit 2, no traceback."""
    extra = '    mass_1: 1.0\n' if case == 'unknown key' else ''
    path = edited(tmp_path, key, value, extra)
    _assert_one_line_error(cli('open-loop', '--config', path, '--out', tmp_path / 'o'),
                           *needles)
    assert not (tmp_path / 'o' / 'summary.json').exists()


def test_missing_parameter_file(cli, tmp_path):
    """A parameter file that does not exist is named."""
    _assert_one_line_error(
        cli('open-loop', '--config', tmp_path / 'nothere.yaml', '--out', tmp_path / 'o'),
        'nothere.yaml', 'not found')


def test_malformed_yaml(cli, tmp_path):
    """Broken YAML: file and line, one line."""
    path = tmp_path / 'broken.yaml'
    path.write_text('/**:\n  ros__parameters:\n    m1: [1.0\n')
    _assert_one_line_error(cli('open-loop', '--config', path, '--out', tmp_path / 'o'),
                           'broken.yaml', 'YAML')


def test_unwritable_out(cli, tmp_path):
    """--out below a regular file cannot be created: named, one line."""
    blocker = tmp_path / 'a_file'
    blocker.write_text('')
    _assert_one_line_error(cli('open-loop', '--config', DEFAULT, '--out', blocker / 'run'),
                           '--out', 'a_file')


@pytest.mark.parametrize('args,needle', [
    (['open-loop', '--out', 'x'], '--config'),
    (['open-loop', '--config', str(DEFAULT), '--out', 'x', '--guess', 'spiral'], 'spiral'),
    (['no-such-command'], 'no-such-command'),
    (['plot', 'no/such/run', '--out', 'x'], 'no/such/run'),
])
def test_bad_command_line(cli, args, needle):
    """Missing or wrong arguments: one line, exit 2."""
    _assert_one_line_error(cli(*args), needle)


def test_plot_of_a_folder_without_a_run(cli, tmp_path):
    """A folder with neither trajectory.csv nor a bag is named."""
    _assert_one_line_error(cli('plot', tmp_path, '--out', tmp_path / 'figs'),
                           str(tmp_path), 'trajectory.csv')


@pytest.mark.slow
def test_every_guess_failing_still_writes_the_summary(cli, tmp_path):
    """Iteration limit too small for any guess: exit 1, success false, status, one line."""
    out = tmp_path / 'run'
    proc = cli('open-loop', '--config', DEFAULT, '--out', out, '--max-iter', '2',
               '--no-plots')
    assert proc.returncode == 1
    assert 'Traceback' not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    s = json.loads((out / 'summary.json').read_text())
    assert s['success'] is False and s['status'] == 'Maximum_Iterations_Exceeded'
    assert s['guess'] is None and len(s['attempts']) == 6
    assert s['status'] in proc.stderr and 'summary' in proc.stderr


@pytest.mark.slow
def test_infeasible_near_objects_from_the_linear_guess(cli, tmp_path):
    """Only the linear guess on the near objects: IPOPT fails, exit 1, summary written."""
    out = tmp_path / 'run'
    proc = cli('open-loop', '--config', NEAR, '--out', out, '--guess', 'linear',
               '--no-plots')
    assert proc.returncode == 1, proc.stderr
    s = json.loads((out / 'summary.json').read_text())
    assert s['success'] is False and s['status'] not in CONVERGED
    assert (out / 'trajectory.csv').is_file()


def test_object_over_the_target(cli, tmp_path):
    """An object covering the target tip: exit 1 with the reason, no solve needed."""
    path = tmp_path / 'p.yaml'
    text = DEFAULT.read_text()
    text = re.sub(r'^    obstacle_x: .*$', '    obstacle_x: [0.0, 1.75]', text, flags=re.M)
    text = re.sub(r'^    obstacle_y: .*$', '    obstacle_y: [2.0, -1.75]', text, flags=re.M)
    path.write_text(text)
    proc = cli('open-loop', '--config', path, '--out', tmp_path / 'run', '--no-plots')
    assert proc.returncode == 1
    assert 'target' in proc.stderr and 'inside an object' in proc.stderr
    s = json.loads((tmp_path / 'run' / 'summary.json').read_text())
    assert s['success'] is False


@pytest.mark.slow
def test_run_commands_refuse_a_non_empty_out_unless_forced(cli, tmp_path):
    """A folder holding files is refused (one line, exit 2, untouched); --force runs there."""
    out = tmp_path / 'run'
    out.mkdir()
    (out / 'summary.json').write_text('{"from": "an earlier run"}')
    (out / 'notes.txt').write_text('mine')
    args = ['simulate', '--config', DEFAULT, '--duration', '0.5', '--no-plots', '--out', out]
    _assert_one_line_error(cli(*args), '--out', 'not empty', '--force')
    assert (out / 'summary.json').read_text() == '{"from": "an earlier run"}'
    for verb in (['open-loop', '--config', DEFAULT, '--no-plots'],
                 ['demo', '--config', DEFAULT, '--duration', '1']):
        _assert_one_line_error(cli(*verb, '--out', out), '--out', 'not empty')
    proc = cli(*args, '--force')
    assert proc.returncode in (0, 1), proc.stderr
    s = json.loads((out / 'summary.json').read_text())
    assert 'reach_time_s' in s and (out / 'notes.txt').read_text() == 'mine'


def test_record_refuses_an_existing_bag_unless_forced(tmp_path):
    """An existing bag folder is refused; --force replaces a bag, never other data."""
    from arm2dof_mpc.runs.bag import replace_bag

    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'metadata.yaml').write_text('rosbag2_bagfile_information: {}\n')
    _assert_one_line_error(arm2dof('record', '--out', bag), 'exists already')
    replace_bag(bag)
    assert not bag.exists()
    data = tmp_path / 'data'
    data.mkdir()
    (data / 'keep.txt').write_text('x')
    with pytest.raises(OSError, match='not a rosbag2 bag'):
        replace_bag(data)
    assert (data / 'keep.txt').is_file()


@pytest.mark.slow
def test_failed_open_loop_is_marked_and_consistent(cli, tmp_path):
    """An infeasible solve: every figure title says FAILED, no trajectory metric claims success."""
    from PIL import Image

    out = tmp_path / 'run'
    proc = cli('open-loop', '--config', NEAR, '--out', out, '--guess', 'linear')
    assert proc.returncode == 1, proc.stderr
    s = json.loads((out / 'summary.json').read_text())
    assert s['success'] is False and s['reach_time_s'] is None
    assert s['min_clearance_m'] is None and 'reach_time_s' in s['last_iterate']
    assert s['figures']
    for name in s['figures']:
        title = Image.open(out / name).info['Title']
        assert title.startswith(f'FAILED ({s["status"]})'), (name, title)
    figs = tmp_path / 'figs'
    assert cli('plot', out, '--out', figs).returncode == 0
    assert Image.open(figs / 'angles.png').info['Title'].startswith('FAILED')


def test_simulate_set_over_the_file(cli, tmp_path):
    """--set KEY=VALUE over the file: parameters.yaml, summary.json and the run change."""
    from arm2dof_mpc.config import load_parameter_file, Settings

    base = ['simulate', '--config', DEFAULT, '--duration', '1', '--no-plots',
            '--set', 'deterministic=true']
    sets = ['plant.m2=1.5', 'horizon=30', 'estimator=none', 'q_diag=[1e3,1e3,0.1,0.1]']
    runs = {}
    for name, sets in (('file', []), ('set', sets)):
        out = tmp_path / name
        proc = cli(*base, *[a for s in sets for a in ('--set', s)], '--out', out)
        assert proc.returncode in (0, 1) and 'Traceback' not in proc.stderr, proc.stderr
        with open(out / 'trajectory.csv', newline='') as fh:
            rows = list(csv.DictReader(fh))
        runs[name] = (load_parameter_file(out / 'parameters.yaml'),
                      json.loads((out / 'summary.json').read_text()), rows)
    file_values = dict(load_parameter_file(DEFAULT), deterministic=True)
    expected = Settings.from_dict(dict(file_values, **{
        'plant.m2': 1.5, 'horizon': 30, 'estimator': 'none', 'q_diag': [1e3, 1e3, 0.1, 0.1]}))
    assert Settings.from_dict(runs['set'][0]) == expected  # and nothing else changed
    assert Settings.from_dict(runs['file'][0]) == Settings.from_dict(file_values)
    assert runs['file'][1]['estimator'] == 'ekf' and runs['set'][1]['estimator'] == 'none'
    first = [float(runs[n][2][0]['theta1']) for n in runs]
    last = [float(runs[n][2][-1]['theta1']) for n in runs]
    assert first[0] == first[1] and abs(last[0] - last[1]) > 1e-3, (first, last)


@pytest.mark.parametrize('command', ['simulate', 'demo'])
@pytest.mark.parametrize('sets,needles', [
    (['plant.m2=-1'], ['--set plant.m2', 'allowed: > 0', '[kg]']),
    (['horizon=2.5'], ['--set horizon', 'not an integer', 'allowed: integer >= 1']),
    (['plant.mm2=1.2'], ['--set plant.mm2', 'unknown parameter', 'did you mean plant.m2?']),
    (['solver=bogus'], ['--set solver', 'allowed: one of ipopt']),
    (['plant.m2=0.8,1.2'], ['plant.m2=0.8,1.2', 'one expected', 'arm2dof sweep']),
    (['horizon'], ['horizon', 'KEY=VALUE']),
    (['horizon=30', 'horizon=40'], ['--set horizon', 'given twice']),
    (['lc2=1.5'], ['--set lc2=1.5', 'lc2 = 1.5 must be <= l2']),
])
def test_bad_set_is_one_line(cli, tmp_path, command, sets, needles):
    """A bad --set key or value: one line naming the parameter and its range, exit 2."""
    out = tmp_path / 'run'
    proc = cli(command, '--config', DEFAULT, '--duration', '1', '--out', out,
               *[a for s in sets for a in ('--set', s)])
    _assert_one_line_error(proc, *needles)
    assert not out.exists()
