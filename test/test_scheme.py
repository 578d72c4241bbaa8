# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The advanced-step scheme in the loop: on-arrival is today's, jumps and overruns handled."""

from __future__ import annotations

import math

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.estimation.estimator import StateEstimator
from arm2dof_mpc.control.loop.control_loop import ControlLoop
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.solvers.factory import FailureInjector
from arm2dof_mpc.runs import results
from arm2dof_mpc.runs.simulation import simulate
from arm2dof_mpc.sim.plant import make_plant
from conftest import CONFIG, ROOT
import numpy as np
import pytest

DETERMINISTIC = {'deterministic': True}


# The reference trajectories (test/data) were recorded before the advanced-step scheme, with
# the weights of their time (the paper's, no schedule), the small EKF process noise and none
# of what came later (no torque-error states, no speed back-off). The near one was recorded
# again when the speed rows and the clearance rows got a slack each (one slack had relaxed
# both): from 1.0 s it moved by up to 5e-3 rad, the far one not beyond the tolerances.
REFERENCE_CASES = [('default', 3), ('near_obstacles', 5)]
REFERENCE_SECONDS = 3.0
# Tolerances against a file recorded on another machine, per column group [rad, rad/s, N m].
# Another CPU (BLAS, libm, vector paths) differs in the last bits: 6e-16..6e-15 rad seen on
# an AMD EPYC. More than that, it may make an MPC solve (optimality tolerance 1e-4) stop at
# another iterate: solving with tolerance 1e-5 or 1e-3 instead moved these trajectories by at
# most 9e-6 rad, 1.9e-4 rad/s, 1.2e-3 N m. A behaviour change moves them far more: 1 % on
# the EKF process noise, on Q or on R, or a 1 ms transport delay, by at least 2.6e-4 rad,
# 2.2e-3 rad/s, 5.5e-2 N m (far objects; near: 1e-2 rad and more). The tolerances sit
# between the two, about 5x from each (2x for the speeds' 1 % change).
REFERENCE_TOL = {'theta': 5e-5, 'omega': 1e-3, 'tau': 1e-2}


def _reference_settings(cfg: str):
    paper = 'paper.yaml' if cfg == 'default' else 'paper_near_obstacles.yaml'
    return load_settings(CONFIG / paper, scheme='on-arrival',
                         ekf_process_std=[0.002, 0.002, 0.02, 0.02], ekf_torque_error=False,
                         omega_backoff=0.0, **DETERMINISTIC)


@pytest.fixture(scope='module')
def reference_run():
    """Simulate each reference case (cfg, seed) once per module: its columns."""
    runs = {}

    def run(cfg: str, seed: int) -> dict:
        if (cfg, seed) not in runs:
            runs[cfg, seed] = simulate(_reference_settings(cfg), seed, REFERENCE_SECONDS).columns
        return runs[cfg, seed]

    return run


def _solve_on_arrival(s, seed: int, duration: float) -> dict[str, np.ndarray]:
    """
    Run the plain loop of the public classes: measure, filter, solve, apply for a period.

    What on-arrival meant before the scheme existed: at t_k the measurement is filtered with
    the torque applied since t_(k-1), the MPC solves from the estimate and its torque acts
    until t_(k+1).
    """
    plant = make_plant(s, seed)
    est = StateEstimator.from_settings(s)
    mpc = MpcController(s)
    T = 1.0 / s.timing.rate_hz
    n = int(round(duration * s.timing.rate_hz))
    rows, estimates = [], []
    u_applied, t_prev = None, None
    for k in range(n + 1):
        t = k * T
        z = plant.measure()
        x = plant.x.copy()
        if k == n:
            rows.append([t, *x, math.nan, math.nan])
            break
        x_hat = est.update(z, u_applied, None if t_prev is None else t - t_prev).copy()
        u_applied = plant.set_torque(mpc.solve(x_hat).u)
        rows.append([t, *x, *u_applied])
        estimates.append(x_hat)
        plant.advance(T)
        t_prev = t
    cols = dict(zip(results.TRUE_COLUMNS, np.array(rows).T))
    cols['est'] = np.array(estimates)
    return cols


def _est(cols) -> np.ndarray:
    return np.column_stack([np.asarray(cols['est_' + c], float)
                            for c in results.STATE_COLUMNS])[:-1]


@pytest.mark.slow
@pytest.mark.parametrize('cfg, seed', REFERENCE_CASES)
def test_on_arrival_is_the_plain_solve_on_arrival_loop(reference_run, cfg, seed):
    """The on-arrival scheme of ControlLoop gives the plain loop's states, torques, estimates."""
    s = _reference_settings(cfg)
    got = reference_run(cfg, seed)
    plain = _solve_on_arrival(s, seed, REFERENCE_SECONDS)
    # the same arithmetic in the same process: the same numbers (1e-9 only spares the last
    # bits a different summation order would give; any behaviour change is >= 2.6e-4 rad)
    for c in results.TRUE_COLUMNS:
        np.testing.assert_allclose(np.asarray(got[c], float), plain[c], rtol=0, atol=1e-9,
                                   equal_nan=True, err_msg=c)
    np.testing.assert_allclose(_est(got), plain['est'], rtol=0, atol=1e-9)
    assert set(got['path'][:-1]) == {'solve'}


@pytest.mark.slow
@pytest.mark.parametrize('cfg, seed', REFERENCE_CASES)
def test_on_arrival_reproduces_the_trajectory_of_before(reference_run, cfg, seed):
    """The on-arrival scheme follows the trajectory recorded before the scheme existed."""
    ref = results.read_trajectory(ROOT / 'test' / 'data' / f'on_arrival_{cfg}_seed{seed}.csv')
    cols = reference_run(cfg, seed)
    np.testing.assert_array_equal(np.asarray(cols['t'], float), ref['t'])
    for c in results.TRUE_COLUMNS[1:]:
        tol = REFERENCE_TOL[c.rstrip('12')]
        np.testing.assert_allclose(np.asarray(cols[c], float), ref[c], rtol=0, atol=tol,
                                   equal_nan=True, err_msg=c)


@pytest.mark.slow
def test_advanced_step_holds_like_on_arrival():
    """Same seed, same noise: the advanced-step loop reaches and holds as the on-arrival one."""
    s = load_settings(CONFIG / 'default.yaml', **DETERMINISTIC)
    a = simulate(s, 2, 4.0)
    b = simulate(s.replace(scheme='on-arrival'), 2, 4.0)
    # the correction is first-order in the state, and a change of the estimated torque error
    # since the preparation is cancelled at the input instead of planned for: the estimates
    # cross the reach box at most two samples apart
    period = 1.0 / s.timing.rate_hz
    assert abs(a.summary['reach_time_s'] - b.summary['reach_time_s']) <= 2.0 * period + 1e-9
    assert abs(a.summary['rms_error_after_reach_rad']
               - b.summary['rms_error_after_reach_rad']) < 0.01
    paths = set(a.columns['path'][:-1])
    assert paths <= {'linear', 'qp', 'clip', 'fallback', 'solve'} and 'linear' in paths
    assert a.summary['arrival_solves'] == 0  # the first sample had the controller's own plan
    fb = np.asarray(a.columns['feedback_ms'][:-1], float)
    assert np.all(np.isfinite(fb)) and a.summary['preparation_failures'] == 0


def _loop():
    s = load_settings(CONFIG / 'default.yaml', initial_state=[math.pi, 0.0, 0.0, 0.0],
                      noise_std=[0.0] * 4, **DETERMINISTIC)
    return s, ControlLoop(s)


@pytest.mark.slow
def test_a_jump_is_solved_on_arrival():
    """A measurement far from the prediction (the arm was reset) is solved on arrival."""
    s, loop = _loop()
    x = s.xf.copy()
    step = loop.sample(x, 0.0).step
    assert step.path in ('linear', 'qp')
    loop.published(_sample(step), 0.001)
    loop.prepare(0.1)
    before = loop.advanced.arrival_solves
    jumped = loop.sample(np.array([math.pi - 1.0, 0.4, 0.0, 0.0]), 0.1).step
    assert jumped.path == 'solve' and loop.advanced.arrival_solves == before + 1
    assert np.all(np.isfinite(jumped.u)) and np.all(np.abs(jumped.u) <= s.problem.tau_max)


def _sample(step):
    from arm2dof_mpc.control.loop.control_loop import LoopSample

    return LoopSample(np.zeros(4), np.zeros(4), 0.0, step)


@pytest.mark.slow
def test_failed_preparation_falls_back_to_the_shifted_plan(monkeypatch):
    """A preparation that fails is counted; the next sample gets the shifted plan, corrected."""
    monkeypatch.setenv(FailureInjector.ENV, 'failures=1,after=2')
    s = load_settings(CONFIG / 'default.yaml', initial_state=[math.pi, 0.0, 0.0, 0.0],
                      noise_std=[0.0] * 4, **DETERMINISTIC)
    loop = ControlLoop(s)
    x, t = s.xf.copy(), 0.0
    paths = []
    for k in range(6):
        step = loop.sample(x, t).step
        paths.append(step.path)
        assert np.all(np.isfinite(step.u)) and np.all(np.abs(step.u) <= s.problem.tau_max)
        loop.published(_sample(step), t + 0.001)
        loop.prepare(t + 0.1)
        t += 0.1
    assert loop.advanced.preparation_failures == 1
    assert 'fallback' in paths and paths.count('fallback') == 1


@pytest.mark.slow
def test_overrunning_preparation_is_counted():
    """A preparation beyond its budget (0.1 ms): counted, the shifted plan, never no torque."""
    s = load_settings(CONFIG / 'default.yaml', preparation_budget=1e-4, deadline=1.0,
                      solve_budget=1.0, noise_std=[0.0] * 4)
    res = simulate(s, 0, 1.0, controller=MpcController(s))
    assert res.summary['preparation_overruns'] >= 5
    assert res.summary['preparation_failures'] >= 5  # the solve ran out of its budget
    assert 'fallback' in set(res.columns['path'][:-1])
    tau = np.column_stack([res.columns['tau1'], res.columns['tau2']])[:-1].astype(float)
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= s.problem.tau_max)


def _runs_with_and_without_arrival_path(monkeypatch, cfg: str, seeds, seconds: float, **over):
    """Simulate each seed with the arrival path, and with every sample the general way."""
    s = load_settings(CONFIG / f'{cfg}.yaml', **DETERMINISTIC, **over)
    taken = []
    fast = ControlLoop._arrival_sample

    def counted(self, z, t, u):
        out = fast(self, z, t, u)
        taken.append(out is not None)
        return out

    monkeypatch.setattr(ControlLoop, '_arrival_sample', counted)
    with_path = [simulate(s, seed, seconds).columns for seed in seeds]
    monkeypatch.setattr(ControlLoop, '_arrival', lambda self, z, t, u: None)
    general = [simulate(s, seed, seconds).columns for seed in seeds]
    return with_path, general, taken


@pytest.mark.parametrize('cfg, over', [('default', {}), ('near_obstacles', {}),
                                       ('default', {'ekf_torque_error': False})],
                         ids=['default', 'near', 'no-torque-error'])
def test_arrival_path_gives_the_general_paths_closed_loop(monkeypatch, cfg, over):
    """The one-call arrival path: the same torques and estimates, on most samples."""
    with_path, general, taken = _runs_with_and_without_arrival_path(
        monkeypatch, cfg, (0, 1), 6.0, **over)
    n = len(with_path) * (len(with_path[0]['t']) - 1)
    taken = taken[:n]      # (the general runs call it too: it returns None there)
    assert sum(taken) > 0.4 * n, f'{sum(taken)} of {n} samples on the arrival path'
    for a, b in zip(with_path, general):
        assert list(a['path'][:-1]) == list(b['path'][:-1])
        for col in ('tau1', 'tau2', 'est_theta1', 'est_theta2', 'est_omega1', 'est_omega2',
                    'est_tau_error1'):
            np.testing.assert_allclose(a[col][:-1].astype(float), b[col][:-1].astype(float),
                                       atol=1e-5, rtol=0, err_msg=col)


def test_arrival_path_innovation_test_equals_the_estimators():
    """The supervisor's innovation test from the arrival path equals the estimator's."""
    s = load_settings(CONFIG / 'default.yaml', **DETERMINISTIC)
    loop = ControlLoop(s)
    plant = make_plant(s, 3)
    T = 1.0 / s.timing.rate_hz
    seen = 0
    for k in range(30):
        t, z = k * T, plant.measure()
        if k:
            fast = loop.innovation_nis(z, t, plant.u, (0, 1))
            u_t = np.asarray(plant.u, float)
            general = loop.estimator.innovation_nis(z, loop._predicted(t, u_t), (0, 1))
            assert fast == pytest.approx(general, rel=1e-9, abs=1e-12)
            seen += loop._arrival(z, t, plant.u) is not None
        sample = loop.sample(z, t, plant.u)
        plant.set_torque(sample.step.u)
        loop.published(sample, t)
        loop.prepare(t + T)
        plant.advance(T)
    assert seen > 10
