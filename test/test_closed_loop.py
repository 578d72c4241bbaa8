# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Closed loop in one process: convergence, limits, determinism, fallbacks, estimator, errors."""

import math
import re

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.estimation.estimator import StateEstimator
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.problem.transcription import weight_matrix
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.simulation import simulate
from arm2dof_mpc.sim.plant import make_plant
from conftest import CONFIG
import numpy as np
import pytest

# a budget that never triggers, so that runs are deterministic on a loaded machine
# no wall-time limits and no measured timing: the runs do not depend on the machine's load
NO_BUDGET = {'solve_budget': 5.0, 'deadline': 5.0, 'deterministic': True}


@pytest.fixture(scope='module')
def far():
    """Far-object settings and a controller built once for the module."""
    s = load_settings(CONFIG / 'default.yaml', **NO_BUDGET)
    return s, MpcController(s)


@pytest.fixture(scope='module')
def near():
    """Near-object settings and a controller built once for the module."""
    s = load_settings(CONFIG / 'near_obstacles.yaml', **NO_BUDGET)
    return s, MpcController(s)


def _true_states(cols):
    return np.column_stack([cols['theta1'], cols['theta2'], cols['omega1'], cols['omega2']])


@pytest.mark.slow
@pytest.mark.parametrize('case', ['far', 'near'])
def test_noise_free_converges_within_limits(case, request):
    """Without noise the arm reaches the target, holds it, and respects every limit."""
    s, mpc = request.getfixturevalue(case)
    s = s.replace(noise_std=[0.0] * 4)
    res = simulate(s, 0, 5.0, controller=mpc)
    m = res.summary
    assert m['success'] and m['reach_time_s'] <= 3.0
    assert m['rms_error_after_reach_rad'] < 0.05
    X = _true_states(res.columns)
    err = model.wrap_angle(X[-10:, :2] - np.array([math.pi, 0.0]))
    assert np.abs(err).max() < 0.02  # still there at the end
    assert m['min_clearance_m'] >= 0.0
    assert m['max_abs_tau'] <= s.problem.tau_max + 1e-9
    assert m['max_abs_omega'] <= s.problem.omega_max + 0.05
    assert m['solver_failures'] == 0 and m['fallbacks'] == 0


def test_noisy_run_keeps_true_arm_clear_and_bounded(near):
    """With the paper's noise the TRUE link 2 stays clear of the near objects."""
    s, mpc = near
    res = simulate(s, 3, 6.0, controller=mpc)
    m = res.summary
    assert m['success']
    assert m['min_clearance_m'] >= 0.0
    assert m['max_abs_tau'] <= s.problem.tau_max + 1e-9
    tau = np.column_stack([res.columns['tau1'], res.columns['tau2']])[:-1]
    assert np.all(np.isfinite(tau))


def test_deterministic_for_a_seed(far):
    """Two runs with one seed give identical trajectories; another seed differs."""
    s, mpc = far
    a = simulate(s, 5, 3.0, controller=mpc).columns
    b = simulate(s, 5, 3.0, controller=mpc).columns
    c = simulate(s, 6, 3.0, controller=mpc).columns
    for col in ('theta1', 'theta2', 'omega1', 'omega2', 'meas_theta1', 'est_omega2'):
        np.testing.assert_array_equal(a[col], b[col])
    assert not np.array_equal(a['meas_theta1'], c['meas_theta1'])


@pytest.mark.slow
@pytest.mark.parametrize('x', [
    [math.pi / 4, 0.0, 0.0, 0.0],          # tip inside the lower near circle
    [1.0, -0.5, 6.0, -7.0],                # far beyond the speed limit
    [math.pi / 4, 0.1, 4.0, 4.0],          # both at once
])
def test_infeasible_measurement_gives_bounded_torque(near, x):
    """A state inside an object or beyond the speed limit still gives a finite, bounded torque."""
    s, mpc = near
    for warm in (True, False):
        mpc.reset()
        if not warm:
            mpc.starts.forget()
        for _ in range(3):  # a jump, then warm-started solves from there
            step = mpc.solve(np.array(x))
            assert np.all(np.isfinite(step.u))
            assert np.all(np.abs(step.u) <= s.problem.tau_max)
    # the softened problem stays feasible: given the iterations it converges, with slack
    patient = MpcController(s.replace(max_iter=1000))
    patient.starts.forget()
    step = patient.solve(np.array(x))
    assert step.success, step.status
    assert step.slack > 0


def test_forced_solver_failure_falls_back_to_shifted_plan(far):
    """With the iteration cap hit, the controller applies the next torque of its last plan."""
    s, good = far
    good.reset()
    x = np.zeros(4)
    first = good.solve(x)
    assert first.success
    capped = MpcController(s.replace(max_iter=1, fallback_cold_start=2))
    capped.reset()
    capped.starts.warm = good.starts.warm        # same plan as the good controller
    capped.fallback.accept(first.X, first.U)
    x1 = model.rk4_step(x, first.u, s.problem.dt)
    # perturbed: 1 iteration is not enough
    step = capped.solve(x1 + np.array([0.2, -0.2, 0.5, 0.5]))
    assert not step.success and step.fallback
    np.testing.assert_allclose(step.u, first.U[1])
    step2 = capped.solve(x1)
    assert step2.fallback
    np.testing.assert_allclose(step2.u, first.U[2])
    assert capped.fallbacks == 2 and capped.consecutive_failures == 2
    for u in (step.u, step2.u):
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= s.problem.tau_max)


def test_no_plan_and_failure_gives_zero_torque():
    """A failure before any plan exists gives zero torque, never NaN."""
    s = load_settings(CONFIG / 'default.yaml', max_iter=1)
    mpc = MpcController(s)
    mpc.starts.initial = None
    mpc.reset()
    step = mpc.solve(np.array([2.0, 1.0, 2.0, -2.0]))
    assert step.fallback
    np.testing.assert_array_equal(step.u, [0.0, 0.0])
    nan_step = mpc.solve(np.array([math.nan, 0, 0, 0]))
    assert nan_step.fallback and np.all(np.isfinite(nan_step.u))


def test_ekf_beats_raw_measurement(far):
    """On a noisy run the EKF's error is below the raw measurement's, per state."""
    s, mpc = far
    m = simulate(s, 2, 6.0, controller=mpc).summary
    est, meas = np.array(m['est_rms_error']), np.array(m['meas_rms_error'])
    assert np.all(est < meas), (est, meas)
    assert np.all(est[:2] < 0.5 * meas[:2])  # angles: at least halved


def test_estimator_none_passes_measurement_through():
    """Estimator none returns the raw measurement."""
    s = load_settings(CONFIG / 'default.yaml', estimator='none')
    est = StateEstimator.from_settings(s)
    z = np.array([0.3, -0.2, 0.1, 0.4])
    np.testing.assert_array_equal(est.update(z, [1.0, 1.0]), z)
    np.testing.assert_array_equal(est.update(z + 1, [1.0, 1.0]), z + 1)


def test_plant_saturates_and_integrates_finely():
    """The plant clips torques to the limit and integrates more finely than the controller."""
    s = load_settings(CONFIG / 'default.yaml')
    p = make_plant(s)
    np.testing.assert_array_equal(p.set_torque([25.0, -math.inf]), [10.0, 0.0])
    assert p.saturations == 1
    p.reset([1.0, 0.5, 0.0, 0.0])
    p.set_torque([2.0, -1.0])
    x = p.advance(0.1).copy()
    coarse = model.rk4_step([1.0, 0.5, 0.0, 0.0], [2.0, -1.0], 0.1)
    fine = np.array([1.0, 0.5, 0.0, 0.0])
    for _ in range(1000):
        fine = model.rk4_step(fine, [2.0, -1.0], 1e-4)
    assert np.abs(x - fine).max() < 1e-8 < np.abs(coarse - fine).max()


@pytest.mark.parametrize('kw, match', [
    ({'Q': [1.0, 2.0, 3.0]}, 'Q'),
    ({'Q': np.ones((4, 3))}, 'Q'),
    ({'R': [1.0, -1.0]}, 'R'),
    ({'Q': np.diag([1.0, 1.0, -1.0, 1.0])}, 'Q'),
])
def test_weight_matrix_errors(kw, match):
    """Wrong-sized, non-square or negative weights are ConfigErrors naming Q or R."""
    name, value = next(iter(kw.items()))
    n = 4 if name == 'Q' else 2
    with pytest.raises(ConfigError, match=match):
        weight_matrix(value, n, name)


@pytest.mark.parametrize('key, value, match', [
    ('horizon', 0, 'horizon'),
    ('horizon', 2.5, 'horizon'),
    ('q_diag', [1.0, -1.0, 1.0, 1.0], 'q_diag'),
    ('q_diag', [1.0, 1.0, 1.0], 'q_diag'),
    ('r_diag', [0.0, 0.01], 'r_diag'),
    ('solver', 'snopt', 'solver'),
    ('estimator', 'ukf', 'estimator'),
    ('noise_std', [0.25, -0.1, 0.25, 0.25], 'noise_std'),
])
def test_simulate_bad_parameter_exits_with_one_line(cli, tmp_path, key, value, match):
    """`arm2dof simulate` with a bad parameter: non-zero exit, one line naming it."""
    import yaml
    cfg = tmp_path / 'bad.yaml'
    cfg.write_text(yaml.safe_dump({'/**': {'ros__parameters': {key: value}}}))
    p = cli('simulate', '--config', cfg, '--duration', '1', '--out', tmp_path / 'out')
    assert p.returncode != 0
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and match in lines[0] and str(cfg) in lines[0], p.stderr
    assert 'Traceback' not in p.stderr


@pytest.mark.slow
def test_simulate_cli_writes_run_folder(cli, tmp_path):
    """`arm2dof simulate` writes summary, trajectory with all column groups, and figures."""
    out = tmp_path / 'run'
    # deterministic: exit 0 means the arm reached the target, which a wall-time budget cut
    # short on a loaded machine must not decide
    cfg = tmp_path / 'deterministic.yaml'
    cfg.write_text(re.sub(r'^    deterministic: .*$', '    deterministic: true',
                          (CONFIG / 'default.yaml').read_text(), flags=re.M))
    assert '    deterministic: true' in cfg.read_text()
    p = cli('simulate', '--config', cfg, '--seed', '1', '--duration', '5', '--out', out)
    assert p.returncode == 0, p.stderr
    assert 'simulate: t =  1.0 s' in p.stderr and 'simulate: t =  3.0 s' in p.stderr
    import json
    summary = json.loads((out / 'summary.json').read_text())
    for key in ('success', 'reach_time_s', 'rms_error_after_reach_rad', 'min_clearance_m',
                'max_abs_omega', 'max_abs_tau', 'solve_ms_median', 'solve_ms_p95',
                'solve_ms_max', 'deadline_misses', 'solver_failures'):
        assert key in summary
    header = (out / 'trajectory.csv').read_text().splitlines()[0].split(',')
    assert header[:7] == ['t', 'theta1', 'theta2', 'omega1', 'omega2', 'tau1', 'tau2']
    for col in ('meas_theta1', 'est_omega2', 'solve_ms', 'solver_status', 'slack'):
        assert col in header
    assert len((out / 'trajectory.csv').read_text().splitlines()) == 52  # header + 51 samples
    for fig in ('angles.png', 'speeds.png', 'torques.png', 'solve_time.png', 'snapshots.png'):
        assert (out / fig).stat().st_size > 1000


def test_mismatch_reaches_the_plant_not_the_controller():
    """plant.* values change the simulated arm; the MPC's model and limits stay the file's."""
    s = Settings(initial_state=[math.pi, 0.0, 0.0, 0.0], noise_std=[0.0] * 4).replace(
        **{'plant.m2': 1.2, 'plant.l2': 0.8, 'plant.tau_max': 8.0,
           'plant.torque_disturbance': [0.3, 0.0]})
    p = make_plant(s)
    assert (p.engine.arm.m2, p.engine.arm.l2, p.tau_max) == (1.2, 0.8, 8.0)
    np.testing.assert_array_equal(p.set_torque([9.0, -9.0]), [8.0, -8.0])
    mpc = MpcController(s)
    assert mpc.ocp.arm == arm_params(s.arm) and mpc.ocp.arm.m2 == 1.0 and mpc.tau_max == 10.0
    # the disturbance acts on the plant: at rest upright with zero torque, link 1 drifts
    p.reset(s.x0)
    p.set_torque([0.0, 0.0])
    x_dist = p.advance(0.2).copy()
    q = make_plant(s.replace(**{'plant.torque_disturbance': [0.0, 0.0]}))
    q.reset(s.x0)
    q.set_torque([0.0, 0.0])
    assert abs(x_dist[2] - q.advance(0.2)[2]) > 1e-3


def test_input_delay_holds_the_previous_torque():
    """With plant.input_delay a command acts only that long after it was given."""
    s = Settings().replace(**{'plant.input_delay': 0.025})
    p = make_plant(s)
    x0 = np.array([0.5, 0.2, 0.0, 0.0])
    p.reset(x0)
    p.set_torque([2.0, 1.0])
    x = p.advance(0.1).copy()
    ref = make_plant(Settings())
    ref.reset(x0)
    ref.advance(0.025)          # zero torque first
    ref.set_torque([2.0, 1.0])
    np.testing.assert_allclose(x, ref.advance(0.075), atol=1e-9)
    np.testing.assert_array_equal(p.u, [2.0, 1.0])


def test_holding_keys_count_falls_and_box_time():
    """Falls are exits beyond 0.5 rad after the reach; held = reached and no fall."""
    from arm2dof_mpc.runs.results import summarize

    s = Settings()
    t = np.arange(8) * 0.1
    theta1 = np.pi + np.array([1.0, 0.05, 0.6, 0.7, 0.05, 0.0, 0.8, 0.02])
    X = np.column_stack([theta1, np.zeros(8), np.zeros(8), [0, 0, 3.0, 0, 0, 0, 0, 0]])
    tau = np.array([[10.0, 0.0]] + [[1.0, 1.0]] * 6 + [[np.nan, np.nan]])
    out = summarize(t, X, tau, s)
    assert out['reach_time_s'] == pytest.approx(0.1) and out['success']
    assert out['falls'] == 2 and out['held'] is False
    assert out['time_in_box'] == pytest.approx(4 / 7)   # 0.05, 0.05, 0.0, 0.02 of 7 samples
    assert out['torque_saturation'] == pytest.approx(1 / 7)
    assert out['omega_excess_share'] == pytest.approx(1 / 8)
    never = summarize(t, X + [1.0, 0, 0, 0], tau, s)
    assert never['held'] is False and never['falls'] is None
