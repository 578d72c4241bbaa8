# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""A short `arm2dof demo`: its bag holds the markers, and `arm2dof plot --animate` a GIF of it."""

from __future__ import annotations

import signal

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.ros.markers import sim_markers
from arm2dof_mpc.ros.messages import ns_to_stamp
from arm2dof_mpc.ros.processes import ChildProcess, script
from arm2dof_mpc.runs.bag import objects_per_sample, read_messages, read_overlays, read_run
from arm2dof_mpc.topics import DIAG_NAME, DIAGNOSTICS, MPC_MARKERS, SIM_MARKERS
import numpy as np
from PIL import Image, ImageSequence
import pytest
from ros_probe import CONFIG, isolated_env, private_domain

DURATION = 4.0
TIMEOUT = 240.0  # [s] start-up, 4 s of control and the stop on a loaded 2-core machine


@pytest.fixture(scope='module')
def demo_bag(tmp_path_factory):
    """Run `arm2dof demo --duration 4 --no-plots` once; the run folder."""
    tmp = tmp_path_factory.mktemp('anim')
    out = tmp / 'run'
    child = ChildProcess('demo', [script('arm2dof'), 'demo', '--config', str(CONFIG),
                                  '--duration', str(DURATION), '--no-plots', '--out', str(out)],
                         isolated_env(private_domain()), tmp / 'demo.log')
    try:
        code = child.wait(TIMEOUT)
    finally:
        if child.alive():
            child.stop(signal.SIGINT, timeout=60.0)
        child.close()
    assert code is not None and (out / 'bag' / 'metadata.yaml').is_file(), child.output()
    return out


@pytest.mark.ros
@pytest.mark.slow
def test_bag_holds_the_markers(demo_bag):
    """Both marker topics are in the bag, in frame world, with the documented entries."""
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
def test_animation_from_the_bag(demo_bag, tmp_path):
    """`arm2dof plot BAG --animate`: one frame per sample from t = 0 to the end, with plans."""
    figs = tmp_path / 'figs'
    child = ChildProcess('plot', [script('arm2dof'), 'plot', str(demo_bag / 'bag'), '--out',
                                  str(figs), '--animate'], isolated_env(private_domain()),
                         tmp_path / 'plot.log')
    code = child.wait(180.0)
    child.kill()
    child.close()
    assert code == 0, child.output()
    gif = figs / 'animation.gif'
    assert str(gif) in child.output()
    columns, summary = read_run(demo_bag / 'bag')
    with Image.open(gif) as im:
        frames = list(ImageSequence.Iterator(im))
        assert len(frames) == len(columns['t'])  # every sample of the run: the whole swing-up
        total_ms = sum(f.info.get('duration', 0) for f in frames)
    t = np.asarray(columns['t'])
    assert t[0] == 0.0 and t[-1] >= DURATION - 0.2
    assert total_ms == pytest.approx(t[-1] * 1e3, rel=0.15)  # played in real time
    # (whether the arm reached the top within these 4 s depends on the machine's load: the
    # 10 s demo of test_demo asserts the reach, the animation the frames of whatever happened)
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


def test_objects_per_sample_follow_the_markers():
    """Objects moved at run time take effect from the sample whose markers show them."""
    s = Settings()
    moved = np.array([[0.45, 2.0, 0.4], [1.75, -1.75, 0.5]])
    stamps = np.arange(5, dtype=np.int64) * 100_000_000 + 10**18
    entries = [(0, sim_markers(np.zeros(4), arm_params(s.arm), s.obstacles if k < 3 else moved,
                               ns_to_stamp(int(st)))) for k, st in enumerate(stamps[1:], 1)]
    got = objects_per_sample(entries, stamps, s.obstacles)
    assert np.allclose(got[0], s.obstacles) and np.allclose(got[2], s.obstacles)
    assert np.allclose(got[3], moved) and np.allclose(got[4], moved)
