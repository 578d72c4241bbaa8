# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""MeasurementSupervisor and FailureInjector without ROS: rejects, coasting, stop, resets."""

from __future__ import annotations

import math

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.loop.control_loop import ControlLoop
from arm2dof_mpc.control.loop.supervisor import (COASTING, ERROR, MEASURED, MeasurementSupervisor,
                                                 OK, REJECT_KINDS, STOPPED, WARN)
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.solvers.factory import FailureInjector
from arm2dof_mpc.errors import ConfigError, MessageError
from arm2dof_mpc.ros.messages import ns_to_stamp, read_joint_state
import numpy as np
import pytest
from sensor_msgs.msg import JointState

T_NS = 100_000_000  # one sample period at 10 Hz [ns]
T0 = 1_700_000_000 * 1_000_000_000  # an epoch stamp [ns]
ZERO = np.zeros(2)


@pytest.fixture(scope='module')
def loop():
    """Build one ControlLoop (the solver build is the slow part) for the module."""
    return ControlLoop(Settings())


@pytest.fixture
def sup(loop):
    """Return a fresh supervisor on the shared, reset loop."""
    loop.reset()
    return MeasurementSupervisor.from_settings(loop, Settings())


def _feed(sup, k, x=None, rng=np.random.default_rng(0)):
    """Measurement k of an arm at rest at x0 (noise 0.25), arriving 2 ms after its stamp."""
    z = rng.normal(0.0, 0.25, 4) if x is None else np.asarray(x, float)
    stamp = T0 + k * T_NS
    return sup.measurement(z, ZERO, stamp, stamp + 2_000_000)


def _js(**kw) -> JointState:
    msg = JointState(name=['joint1', 'joint2'], position=[0.1, 0.2], velocity=[0.3, 0.4],
                     effort=[1.0, 2.0])
    for key, value in kw.items():
        setattr(msg, key, value)
    msg.header.stamp = ns_to_stamp(T0)
    return msg


@pytest.mark.parametrize('changes, kind', [
    ({'name': ['joint1', 'joint1']}, 'duplicate_names'),
    ({'name': ['a', 'b']}, 'missing_joints'),
    ({'name': ['joint1']}, 'missing_joints'),
    ({'position': [0.1]}, 'position_count'),
    ({'velocity': [0.1, 0.2, 0.3]}, 'velocity_count'),
    ({'effort': [1.0]}, 'effort_count'),
    ({'position': [math.nan, 0.0]}, 'nonfinite'),
    ({'velocity': [0.0, -math.inf]}, 'nonfinite'),
])
def test_read_joint_state_kinds(changes, kind):
    """Each structural defect has its own kind, one of REJECT_KINDS."""
    with pytest.raises(MessageError) as info:
        read_joint_state(_js(**changes))
    assert info.value.kind == kind and kind in REJECT_KINDS


def test_read_joint_state_reorders_and_ignores_extra_joints():
    """Names in another order are reordered; a third joint is ignored."""
    msg = _js(name=['joint2', 'gripper', 'joint1'], position=[0.2, 9.0, 0.1],
              velocity=[0.4, 9.0, 0.3], effort=[2.0, 9.0, 1.0])
    x, effort, stamp = read_joint_state(msg)
    assert np.allclose(x, [0.1, 0.2, 0.3, 0.4]) and np.allclose(effort, [1.0, 2.0])
    assert stamp == T0


def test_bad_values_rejected_without_solving(sup, loop):
    """Absurd values, future, stale and duplicate stamps: rejected, counted, no solve."""
    _feed(sup, 0)
    solves = loop.controller.solves
    for x, stamp, kind in (([1e9, 0, 0, 0], T0 + T_NS, 'absurd'),
                           ([0, 0, 0, 0], T0 + 10 * T_NS, 'future'),
                           ([0, 0, 0, 0], T0 - T_NS, 'stale'),
                           ([0, 0, 0, 0], T0, 'stale'),
                           ([0, 0, math.nan, 0], T0 + T_NS, 'nonfinite')):
        with pytest.raises(MessageError) as info:
            sup.measurement(np.array(x, float), ZERO, stamp, T0 + T_NS)
        assert info.value.kind == kind
    assert loop.controller.solves == solves
    assert sup.rejected['absurd'] == 1 and sup.rejected['future'] == 1
    assert sup.rejected['stale'] == 2 and sup.rejected['nonfinite'] == 1
    level, message = sup.status(T0 + T_NS)
    assert level == WARN and 'stale 2' in message
    assert sup.status(T0 + 60 * T_NS)[0] == OK  # the warning ends
    assert {e.key for e in sup.take_events()} >= {'reject-absurd', 'reject-stale'}
    # the next good sample is used; the rejected ones do not count as dropped
    assert not _feed(sup, 1).coasted and sup.dropped == 0


def test_coast_then_stop_then_resume(sup, loop):
    """Missing samples: coast on the prediction, stop past the gap, resume re-initialised."""
    for k in range(5):
        solved = _feed(sup, k)
        sup.published(solved, solved.stamp_ns + 10_000_000)
    last_arrival = T0 + 4 * T_NS + 2_000_000
    assert sup.tick(last_arrival + T_NS) is None  # one period: not overdue yet
    coasts = []
    for i in range(2, 6):
        now = last_arrival + i * T_NS
        solved = sup.tick(now)
        assert solved is not None and solved.coasted, i
        assert solved.stamp_ns == T0 + 4 * T_NS + i * T_NS
        assert np.all(np.isfinite(solved.sample.step.u))
        sup.published(solved, now + 5_000_000)
        coasts.append(solved)
    assert sup.mode == COASTING and sup.status(now)[0] == WARN
    assert sup.tick(last_arrival + 6 * T_NS) is None  # past max_measurement_gap 0.5 s
    assert sup.mode == STOPPED and not sup.commanding
    level, message = sup.status(last_arrival + 7 * T_NS)
    assert level == ERROR and 'cannot control' in message
    assert sup.tick(last_arrival + 8 * T_NS) is None and sup.outages == 1
    solved = _feed(sup, 30)
    assert sup.resets['resume'] == 1 and sup.mode == MEASURED and not solved.coasted
    assert sup.coast_solves == 4 and sup.dropped == 0
    assert [e.key for e in sup.take_events()][-3:] == ['coasting', 'stopped', 'reset-resume']


def test_rejected_sample_replaced_by_a_coast_solve(sup):
    """Right after a rejected sample the node may coast at once (0.5 periods), not before."""
    solved = _feed(sup, 0)
    sup.published(solved, T0 + 10_000_000)
    arrival = T0 + T_NS + 2_000_000
    with pytest.raises(MessageError):
        sup.measurement(np.array([1e9, 0, 0, 0]), ZERO, T0 + T_NS, arrival)
    assert sup.tick(arrival) is None  # the default: 1.5 periods
    coast = sup.tick(arrival, 0.5)
    assert coast is not None and coast.coasted and sup.coast_solves == 1
    sup.published(coast, arrival + 10_000_000)
    assert sup.tick(arrival + 20_000_000, 0.5) is None  # a flood: not closer than 0.5 periods


def test_dropped_samples_counted(sup):
    """A stamp two periods after the previous one: one sample was dropped."""
    _feed(sup, 0)
    _feed(sup, 1)
    _feed(sup, 3)
    _feed(sup, 7)
    assert sup.dropped == 4 and sup.values(T0)['measurements_dropped'] == 4


def test_jump_detected_after_three_outliers(sup, loop):
    """An arm that jumped (plant reset): two outliers rejected, the third resets the loop."""
    for k in range(10):
        _feed(sup, k)
    moved = [math.pi, 0.0, 0.0, 0.0]
    for k in (10, 11):
        with pytest.raises(MessageError, match='far outside the prediction') as info:
            _feed(sup, k, moved)
        assert info.value.kind == 'outlier'
    solved = _feed(sup, 12, moved)
    assert sup.resets['jump'] == 1 and sup.rejected['outlier'] == 2
    assert np.allclose(solved.sample.x_hat, moved)  # re-initialised from the measurement
    # a single outlier between good samples is only rejected
    for k in range(13, 20):
        _feed(sup, k, moved)
    with pytest.raises(MessageError):
        _feed(sup, 20, [0.0, 0.0, 0.0, 0.0])
    _feed(sup, 21, moved)
    assert sup.resets['jump'] == 1 and sup.rejected['outlier'] == 3


def test_clock_going_back_resumes_after_the_gap(sup):
    """Stamps that went back for good: rejected as stale until the gap, then a resume."""
    for k in range(100, 105):
        _feed(sup, k)
    for k in (0, 1, 2):
        with pytest.raises(MessageError):
            _feed(sup, k)
    assert sup.rejected['stale'] == 3 and sup.resets['resume'] == 0
    sup.tick(T0 + 104 * T_NS + 600_000_000)  # past max_measurement_gap
    assert sup.mode == STOPPED
    _feed(sup, 3)
    assert sup.resets['resume'] == 1 and sup.mode == MEASURED


def test_values_have_every_kind(sup):
    """The diagnostics carry a counter for every kind, zeros included."""
    values = sup.values(T0)
    assert all(values[f'rejected_{k}'] == 0 for k in REJECT_KINDS)
    assert values['mode'] == 'waiting' and sup.status(T0)[0] == WARN


def test_test_hooks_from_the_environment():
    """ARM2DOF_MPC_TEST_HOOKS: off when unset, the values when set, a clear error when bad."""
    assert not FailureInjector.from_env({}).active
    inj = FailureInjector.from_env({FailureInjector.ENV: 'failures=10, after=40'})
    assert (inj.count, inj.after, inj.delay, inj.active) == (10, 40, 0.0, True)
    assert FailureInjector.from_env({FailureInjector.ENV: 'delay=0.03'}).delay == 0.03
    for bad in ('failures=1.5', 'after=-1', 'delay', 'speed=2', 'failures=x'):
        with pytest.raises(ConfigError, match=FailureInjector.ENV):
            FailureInjector.from_env({FailureInjector.ENV: bad})


@pytest.mark.slow
def test_failure_injector(monkeypatch):
    """Solves 3..5 report failure (fallback, finite bounded torque), then the solver recovers."""
    # no wall-time failure on a loaded machine
    monkeypatch.setenv(FailureInjector.ENV, 'failures=3,after=2')
    s = Settings(deadline=5.0, solve_budget=5.0, deterministic=True)
    mpc = MpcController(s)
    inj = mpc.injector
    steps = [mpc.solve(np.zeros(4)) for _ in range(8)]
    assert [st.fallback for st in steps] == [False, False, True, True, True, False, False,
                                             False]
    assert all(st.status == FailureInjector.STATUS for st in steps[2:5])
    assert all(np.all(np.isfinite(st.u)) and np.all(np.abs(st.u) <= s.problem.tau_max)
               for st in steps)
    assert inj.injected == 3 and mpc.fallbacks == 3 and mpc.consecutive_failures == 0


@pytest.mark.slow
def test_injected_failures_survive_a_live_problem_change(monkeypatch):
    """An object moved within reach at run time switches problems; injection goes on."""
    monkeypatch.setenv(FailureInjector.ENV, 'failures=3,after=2')
    s = Settings(deadline=5.0, solve_budget=5.0, deterministic=True)
    mpc = MpcController(s)
    first = [mpc.solve(np.zeros(4)) for _ in range(2)]
    old_ocp = mpc.ocp
    near = np.array([[1.45, 1.45, 0.5], [1.45, -1.45, 0.5]])
    mpc.set_problem(obstacles=near)  # what `ros2 param set /arm2dof_mpc obstacle_x` does
    assert mpc.ocp is not old_ocp  # a left-out point came within reach: the other problem
    steps = [mpc.solve(np.zeros(4)) for _ in range(4)]
    assert [st.fallback for st in first + steps] == [False, False, True, True, True, False]
    assert all(st.status == FailureInjector.STATUS for st in steps[:3])
    assert mpc.injector.injected == 3


@pytest.mark.slow
def test_used_up_plan_gives_zero_torque(monkeypatch):
    """Failing for longer than the horizon: the plan's torques, then zero (not its last one)."""
    monkeypatch.setenv(FailureInjector.ENV, 'failures=23,after=1')
    s = Settings(deadline=5.0, solve_budget=5.0, deterministic=True, fallback_cold_start=1000)
    mpc = MpcController(s)
    first = mpc.solve(np.zeros(4))
    steps = [mpc.solve(np.zeros(4)) for _ in range(s.problem.horizon + 3)]
    assert all(st.fallback for st in steps)
    np.testing.assert_allclose(steps[0].u, first.U[1])
    np.testing.assert_allclose(steps[s.problem.horizon - 2].u, first.U[s.problem.horizon - 1])
    for st in steps[s.problem.horizon - 1:]:
        np.testing.assert_array_equal(st.u, [0.0, 0.0])


@pytest.mark.slow
def test_cold_start_resumes_from_the_failed_iterate():
    """Solves cut short (15 iterations) on a spinning arm still converge over a few samples."""
    from arm2dof_mpc.runs.simulation import simulate

    s = Settings(initial_state=[-2.0, 1.0, -9.0, 5.0], max_iter=15, deadline=5.0,
                 solve_budget=5.0, deterministic=True)
    summary = simulate(s, 0, 8.0).summary
    # starting every cold solve afresh from the held state failed 72 of 80 solves
    assert summary['solver_failures'] < 30, summary


def test_overrun_solve_torque_switch_after_the_next_sample(loop):
    """A command published after the next sample was taken acts only from its publication."""
    loop.reset()
    est = loop.estimator
    z = np.array([math.pi - 0.1, 0.05, 0.3, -0.2])
    sample = loop.sample(z, 10.0, np.array([1.0, -1.0]))
    z_k = est.z.copy()    # the filter state: the arm's state and the torque error
    u_old, u_new = np.array([1.0, -1.0]), np.asarray(sample.step.u, float)
    loop.published(sample, 10.15)  # 150 ms: after the next sample at 10.1

    def ahead(z, u, dt):
        return est.propagate(z, u, dt)[0]

    np.testing.assert_allclose(loop.coast(10.1), est.state_part(ahead(z_k, u_old, 0.1)))
    mid = ahead(z_k, u_old, 0.15)
    np.testing.assert_allclose(loop.coast(10.2), est.state_part(ahead(mid, u_new, 0.05)))
    # the sample at 10.1 is fused at 10.1 (the switch still pending), then the switch applies
    loop.sample(est.state_part(ahead(z_k, u_old, 0.1)), 10.1, u_old)
    assert loop.t_est == 10.1 and [p[0] for p in loop.pending] == [10.15]
    np.testing.assert_allclose(loop.u_applied, u_old)


@pytest.mark.slow
def test_without_a_plan_the_fallback_brakes_excess_speed(monkeypatch):
    """Every solve failing on a spinning arm: torques against the excess speed, energy falls."""
    from arm2dof_mpc import model
    from arm2dof_mpc.sim.plant import make_plant

    s = Settings(deadline=5.0, solve_budget=5.0, deterministic=True,
                 initial_state=[-2.0, 1.0, -9.0, 5.0],
                 noise_std=[0.0] * 4)
    monkeypatch.setenv(FailureInjector.ENV, 'failures=1000')
    mpc = MpcController(s)
    np.testing.assert_array_equal(mpc.brake(np.array([0.0, 0.0, 2.0, -2.4])), [0.0, 0.0])
    np.testing.assert_allclose(mpc.brake(np.array([0.0, 0.0, 3.5, -4.5])), [-5.0, 10.0])
    mpc.starts.initial = None
    mpc.reset()
    plant = make_plant(s)
    e0 = model.energy(plant.x, arm_params(s.arm))
    for _ in range(30):
        step = mpc.solve(plant.x)
        assert step.fallback and np.all(np.abs(step.u) <= s.problem.tau_max)
        assert float(step.u @ plant.x[2:]) <= 0.0  # never pushes along the motion
        plant.set_torque(step.u)
        plant.advance(0.1)
    assert model.energy(plant.x, arm_params(s.arm)) < e0 - 10.0  # [J]


@pytest.mark.slow
def test_wound_up_angles_are_not_unwound():
    """Link 2 wound up by ten turns (a free fall): the MPC holds it up, it does not unwind."""
    from arm2dof_mpc.runs.simulation import simulate

    turns = -20 * math.pi
    s = Settings(initial_state=[math.pi, turns, 0.0, 0.0], noise_std=[0.0] * 4, deadline=5.0,
                 solve_budget=5.0, deterministic=True)
    mpc = MpcController(s)
    step = mpc.solve(np.array([math.pi, turns + 0.05, 0.0, 0.0]))
    assert step.success and abs(step.X[0][1] - (turns + 0.05)) < 1e-9  # the caller's angles
    res = simulate(s, 0, 3.0, controller=mpc)
    theta2 = np.asarray(res.columns['theta2'], float)
    assert np.all(np.abs(theta2 - turns) < 0.5), theta2  # stays at its turn, upright
    assert res.summary['reach_time_s'] == 0.0
