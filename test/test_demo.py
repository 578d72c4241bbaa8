# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""`arm2dof demo` end to end: three ROS 2 processes, the bag, the run folder, its animation."""

from __future__ import annotations

import csv
import json
import re
import signal

from arm2dof_mpc.config import Settings
from arm2dof_mpc.ros.messages import stamp_to_ns
from arm2dof_mpc.ros.processes import ChildProcess, script
from arm2dof_mpc.ros.recorder import parse_counts
from arm2dof_mpc.runs.bag import read_messages, read_overlays, read_run, topic_counts
from arm2dof_mpc.runs.results import TRUE_COLUMNS
from arm2dof_mpc.topics import (COMMANDS, DIAG_KEYS, DIAG_NAME, DIAGNOSTICS, GROUND_TRUTH,
                                JOINT_STATES, MPC_MARKERS, RECORDED_TOPICS, SIM_MARKERS)
import numpy as np
from PIL import Image, ImageSequence
import pytest
from ros_probe import CONFIG, isolated_env, private_domain

DEMO_TIMEOUT = 300.0  # [s] a 10 s run plus start-up and stop on a loaded 2-core machine
DEMO_SETS = ('--set', 'deadline=0.12', '--set', 'command_timeout=0.6')  # mpc, sim
DURATION = 10.0      # [s] of samples the demo runs for


@pytest.fixture(scope='module')
def demo_run(tmp_path_factory):  # noqa: D103 (a fixture)
    """
    Run `arm2dof demo --config config/default.yaml --duration 10` once for this module.

    With two --set values that change no control: one read by mpc_node, one by sim_node.
    """
    tmp = tmp_path_factory.mktemp('demo')
    out = tmp / 'run'
    child = ChildProcess('demo', [script('arm2dof'), 'demo', '--config', str(CONFIG),
                                  '--duration', f'{DURATION:g}', '--out', str(out),
                                  *DEMO_SETS],
                         isolated_env(private_domain()), tmp / 'demo.log')
    try:
        code = child.wait(DEMO_TIMEOUT)
    finally:
        if child.alive():
            child.stop(signal.SIGINT, timeout=60.0)  # the demo stops its own children
        child.close()
    assert code is not None, 'arm2dof demo did not finish:\n' + child.output()
    return code, child.output(), out


@pytest.mark.ros
@pytest.mark.slow
def test_demo_exits_cleanly(demo_run):
    """Status 0, every child ended with 0, progress up to the end, where the outputs are."""
    code, log, out = demo_run
    assert code == 0, log
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['exit_codes'] == {'sim_node': 0, 'mpc_node': 0, 'record': 0}, summary
    for what in ('bag', 'summary', 'figures'):
        assert f'demo: {what}' in log
    # a line per second of samples (one can be skipped when the monitor was held up): their
    # times increase, and the last is the end of the run
    progress = [float(re.match(r'demo: t = *([0-9.]+)', ln).group(1))
                for ln in log.splitlines() if ln.startswith('demo: t = ')]
    assert progress and progress == sorted(set(progress)), log
    assert progress[-1] >= DURATION - 0.5 / Settings().timing.rate_hz, log


@pytest.mark.ros
@pytest.mark.slow
def test_swing_up_quality(demo_run):
    """The true arm reaches the target within the run and stays clear of the objects."""
    _, log, out = demo_run
    s = json.loads((out / 'summary.json').read_text())
    # reached during the run; how fast (within 3 s for 98 % of held-out seeds in simulate)
    # is bench_swingup's figure, and through ROS it depends on the machine's load
    assert s['success'] and s['reach_time_s'] <= s['duration_s'], s
    assert s['min_clearance_m'] >= 0.0, s
    # the run folder keeps the samples up to the requested duration: the last one kept is
    # within half a period of it at most, and the bag holds a later sample (the run lasted)
    half = 0.5 / Settings().timing.rate_hz
    assert s['duration_s'] <= DURATION + half, s
    stamps = sorted(stamp_to_ns(m.header.stamp)
                    for _, m in read_messages(out / 'bag', [GROUND_TRUTH])[GROUND_TRUTH])
    assert stamps[-1] > s['t0_stamp_ns'] + (s['duration_s'] + half) * 1e9, s
    for key in ('rms_error_after_reach_rad', 'max_abs_omega', 'max_abs_tau', 'solve_ms_median',
                'solve_ms_p95', 'solve_ms_max', 'deadline_misses', 'solver_failures'):
        assert key in s, key
    assert s['max_abs_tau'] <= 10.0 + 1e-9


@pytest.mark.ros
@pytest.mark.slow
def test_bag_opens_and_matches_recorder(demo_run):
    """The bag holds every topic, and its counts are the ones the recorder reported."""
    _, _, out = demo_run
    bag = out / 'bag'
    counts = topic_counts(bag)
    printed = parse_counts((out / 'logs' / 'record.log').read_text())
    assert counts == printed, (counts, printed)
    assert set(counts) == set(RECORDED_TOPICS)
    assert all(n > 0 for n in counts.values()), counts
    msgs = read_messages(bag)
    assert {t: len(v) for t, v in msgs.items()} == counts


@pytest.mark.ros
@pytest.mark.slow
def test_rate_and_one_command_per_measurement(demo_run):
    """/joint_states at 10 Hz; each solve of the run on its own measurement, none twice."""
    _, _, out = demo_run
    msgs = read_messages(out / 'bag', [JOINT_STATES, DIAGNOSTICS])
    stamps = np.array(sorted(stamp_to_ns(m.header.stamp) for _, m in msgs[JOINT_STATES]))
    # the sample period: a late timer tick on a loaded machine moves single spacings, the
    # median stays the period (the sim runs at rate_hz, not at a multiple or a fraction)
    period = 1e9 / Settings().timing.rate_hz
    assert np.median(np.diff(stamps)) == pytest.approx(period, rel=0.1)
    s = json.loads((out / 'summary.json').read_text())
    window = (s['t0_stamp_ns'] - period / 2, s['t0_stamp_ns'] + s['duration_s'] * 1e9
              + period / 2)
    solves = [st for _, arr in msgs[DIAGNOSTICS] for st in arr.status if st.name == DIAG_NAME
              and window[0] <= _measurement_stamp(st) <= window[1]]
    assert solves and s['commands'] > 0  # (one command per solve: test_diagnostics_keys)
    # a solve on a measurement (not coasting on the prediction) answers one real sample,
    # never one twice; samples it skipped were dropped (depth-1 queue) or rejected, counted
    measured = [_measurement_stamp(st) for st in solves if _value(st, 'coasted') == 'false']
    assert measured and len(set(measured)) == len(measured)
    assert set(measured) <= set(stamps.tolist())


@pytest.mark.ros
@pytest.mark.slow
def test_diagnostics_keys(demo_run):
    """One controller status per command, each with the documented diagnostics keys."""
    _, _, out = demo_run
    msgs = read_messages(out / 'bag', [DIAGNOSTICS, COMMANDS])
    statuses = [st for _, arr in msgs[DIAGNOSTICS] for st in arr.status if st.name == DIAG_NAME]
    # one status per solve, each after its command (the last command may lack its status:
    # mpc_node was stopped in between)
    assert statuses and 0 <= len(msgs[COMMANDS]) - len(statuses) <= 1, (
        len(msgs[COMMANDS]), len(statuses))
    for st in statuses:
        keys = {kv.key for kv in st.values}
        assert set(DIAG_KEYS) <= keys, set(DIAG_KEYS) - keys


@pytest.mark.ros
def test_set_values_reach_both_nodes(demo_run):
    """--set over the file: in parameters.yaml, mpc_node's diagnostics and sim_node's log."""
    from arm2dof_mpc.config import load_parameter_file

    _, _, out = demo_run
    used = load_parameter_file(out / 'parameters.yaml')
    assert used['deadline'] == 0.12 and used['command_timeout'] == 0.6
    deadlines = {kv.value for _, arr in read_messages(out / 'bag', [DIAGNOSTICS])[DIAGNOSTICS]
                 for st in arr.status if st.name == DIAG_NAME
                 for kv in st.values if kv.key == 'deadline_ms'}
    assert deadlines == {'120'}, deadlines
    assert 'command timeout 0.6 s' in (out / 'logs' / 'sim_node.log').read_text()


@pytest.mark.ros
@pytest.mark.slow
def test_run_folder(demo_run):
    """trajectory.csv starts with the true columns; measurement, estimate, solve columns; PNGs."""
    _, _, out = demo_run
    with open(out / 'trajectory.csv', newline='') as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:7] == TRUE_COLUMNS
    for name in ('meas_theta1', 'est_theta1', 'solve_ms', 'solver_status', 'slack'):
        assert name in header
    summary = json.loads((out / 'summary.json').read_text())
    assert len(rows) - 1 == summary['samples'] > 0  # one row per ground-truth sample kept
    assert float(rows[1][0]) == 0.0
    assert rows[-1][header.index('tau1')] == ''  # nothing is applied after the last sample
    pngs = sorted(p.name for p in out.glob('*.png'))
    assert {'angles.png', 'torques.png'} <= set(pngs), pngs
    assert (out / 'parameters.yaml').is_file()


@pytest.mark.ros
@pytest.mark.slow
def test_bag_holds_the_markers(demo_run):
    """Both marker topics are in the bag, in frame world, with the documented entries."""
    demo_bag = demo_run[2]
    msgs = read_messages(demo_bag / 'bag', [SIM_MARKERS, MPC_MARKERS, DIAGNOSTICS])
    s = Settings()
    n = len(read_run(demo_bag / 'bag')[0]['t'])
    assert len(msgs[SIM_MARKERS]) >= n  # with history: from the first sample on
    # one plan marker per solve (a solve publishes its markers before its status)
    solves = sum(st.name == DIAG_NAME for _, arr in msgs[DIAGNOSTICS] for st in arr.status)
    assert solves > 0 and 0 <= len(msgs[MPC_MARKERS]) - solves <= 1, (
        len(msgs[MPC_MARKERS]), solves)
    for _, arr in msgs[SIM_MARKERS]:
        assert len(arr.markers) == 2 + len(s.problem.obstacle_r)
        assert {m.header.frame_id for m in arr.markers} == {'world'}
    drawn = 0
    for _, arr in msgs[MPC_MARKERS]:
        assert [m.ns for m in arr.markers] == ['plan']
        assert arr.markers[0].header.frame_id == 'world'
        # the plan's tip path, or (a sample without a plan: the safe stop braking, a loaded
        # machine's fallbacks) the plan marker deleted
        if arr.markers[0].action == 2:   # Marker.DELETE
            assert len(arr.markers[0].points) == 0
        else:
            assert len(arr.markers[0].points) == s.problem.horizon + 1
            drawn += 1
    assert drawn > 0


@pytest.mark.ros
@pytest.mark.slow
def test_animation_from_the_bag(demo_run, cli, tmp_path):
    """`arm2dof plot BAG --animate`: one frame per sample from t = 0 to the end, with plans."""
    demo_bag = demo_run[2]
    figs = tmp_path / 'figs'
    done = cli('plot', demo_bag / 'bag', '--out', figs, '--animate')
    assert done.returncode == 0, done.stderr
    gif = figs / 'animation.gif'
    assert str(gif) in done.stdout
    columns, summary = read_run(demo_bag / 'bag')
    with Image.open(gif) as im:
        frames = list(ImageSequence.Iterator(im))
        assert len(frames) == len(columns['t'])  # every sample of the run: the whole swing-up
        total_ms = sum(f.info.get('duration', 0) for f in frames)
    t = np.asarray(columns['t'])
    assert t[0] == 0.0 and t[-1] >= DURATION - 0.2
    assert total_ms == pytest.approx(t[-1] * 1e3, rel=0.15)  # played in real time
    # (test_swing_up_quality asserts the reach; the animation the frames of whatever happened)
    overlays = read_overlays(demo_bag / 'bag', summary, t, Settings())
    # a predicted path on every frame of a sample the controller solved on (a sample it
    # dropped on a loaded machine has none); the last plan may lack its status (mpc_node
    # stopped in between)
    with_plan = [p is not None for p in overlays['plans']]
    # every sample answered from a prepared plan (the linear or QP feedback) shows that plan;
    # a sample braked by the safe stop or left without a usable plan (a loaded machine's
    # failed solves) has its plan marker deleted, and no frame shows a plan that was not sent
    solved = [bool(v) for v in columns['solver_status']]
    prepared = [p in ('linear', 'qp') for p in columns['path']]
    assert sum(with_plan) > 0
    assert not [k for k, v in enumerate(prepared) if v and not with_plan[k]]
    assert sum(p and not v for p, v in zip(with_plan, solved)) <= 1


# the two refusals below happen before anything starts: in this process, without the ros
# marker (conftest makes a ROS child process started from them an error)

def test_demo_bad_config_is_one_line(cli, tmp_path):
    """A bad parameter file: one line naming the parameter, status 2, nothing started."""
    bad = tmp_path / 'bad.yaml'
    bad.write_text(CONFIG.read_text().replace('tau_max: 10.0', 'tau_max: -1.0'))
    done = cli('demo', '--config', bad, '--out', tmp_path / 'run')
    lines = (done.stdout + done.stderr).strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and 'tau_max' in lines[0], lines
    assert not (tmp_path / 'run' / 'bag').exists()


def test_demo_refuses_existing_bag(cli, tmp_path):
    """A run folder that already holds a bag is not overwritten."""
    (tmp_path / 'run' / 'bag').mkdir(parents=True)
    done = cli('demo', '--config', CONFIG, '--out', tmp_path / 'run')
    lines = (done.stdout + done.stderr).strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and 'not empty' in lines[0], lines
    assert list((tmp_path / 'run' / 'bag').iterdir()) == []


@pytest.mark.ros
def test_demo_refuses_a_domain_with_another_system(tmp_path):
    """A foreign /joint_states publisher in the domain: one line, exit 2, no result written."""
    from ros_probe import Probe
    from sensor_msgs.msg import JointState

    domain = private_domain()
    probe = Probe(domain, name='someone_elses_arm')
    try:
        probe.node.create_publisher(JointState, JOINT_STATES, 10)
        probe.spin_for(0.5)
        out = tmp_path / 'run'
        child = ChildProcess('demo', [script('arm2dof'), 'demo', '--config', str(CONFIG),
                                      '--duration', '3', '--out', str(out)],
                             isolated_env(domain), tmp_path / 'demo.log')
        code = child.wait(120.0)
        if code is None:
            child.stop(signal.SIGINT, timeout=60.0)
        child.close()
    finally:
        probe.close()
    lines = [ln for ln in child.output().splitlines() if ln.startswith('arm2dof: error')]
    assert code == 2, child.output()
    assert len(lines) == 1 and f'ROS_DOMAIN_ID={domain} is in use' in lines[0], child.output()
    assert JOINT_STATES in lines[0]  # (the node's name may not be discovered yet)
    assert not [p for p in out.rglob('*') if p.is_file()], list(out.rglob('*'))


def _value(status, key: str) -> str | None:
    return next((kv.value for kv in status.values if kv.key == key), None)


def _measurement_stamp(status) -> int:
    return int(_value(status, 'measurement_stamp'))
