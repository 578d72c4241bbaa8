# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The paper's open-loop OCP: far and near objects solved, verified from trajectory.csv alone."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control import open_loop
from arm2dof_mpc.runs import open_loop_run
from conftest import CONVERGED
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-6
# the paper's problem, written out here rather than read back from the package
X0 = np.zeros(4)
XF = np.array([math.pi, 0.0, 0.0, 0.0])
TAU_MAX, OMEGA_MAX, DT, N, HOLD = 10.0, 2.5, 0.1, 100, 10
FAR = [(1.75, 1.75, 0.5), (1.75, -1.75, 0.5)]
NEAR = [(1.45, 1.45, 0.5), (1.45, -1.45, 0.5)]


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    """Header and numbers of trajectory.csv (empty cell -> nan), with the csv module only."""
    with open(path, newline='') as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array([[float(c) if c != '' else math.nan for c in r] for r in rows[1:]])


def check_trajectory_csv(path: Path, objects) -> None:
    """Every property of the paper's OCP, checked on the CSV file by hand-written formulas."""
    header, data = read_csv(path)
    assert header[:7] == ['t', 'theta1', 'theta2', 'omega1', 'omega2', 'tau1', 'tau2']
    assert data.shape[0] == N + 1
    t, X, U = data[:, 0], data[:, 1:5], data[:, 5:7]
    np.testing.assert_allclose(t, np.arange(N + 1) * DT, atol=1e-12)
    assert np.all(np.isnan(U[-1])), 'the last node has no torque'
    U = U[:-1]
    assert np.all(np.isfinite(X)) and np.all(np.isfinite(U))
    # start and terminal hold over the last HOLD + 1 nodes
    assert np.max(np.abs(X[0] - X0)) <= TOL
    assert np.max(np.abs(X[N - HOLD:] - XF)) <= TOL
    # bounds
    assert np.max(np.abs(U)) <= TAU_MAX + TOL
    assert np.max(np.abs(X[:, 2:])) <= OMEGA_MAX + TOL
    # clearance of the 6 points of link 2 (elbow .. tip) to each circle, every node
    th1, th12 = X[:, 0], X[:, 0] + X[:, 1]
    for k in range(6):
        px = np.sin(th1) + (k / 5) * np.sin(th12)
        py = -np.cos(th1) - (k / 5) * np.cos(th12)
        for cx, cy, r in objects:
            assert np.min(np.hypot(px - cx, py - cy) - r) >= -TOL
    # each row follows from the previous one by one RK4 step of the model
    for k in range(N):
        nxt = model.rk4_step(X[k], U[k], DT)
        assert np.max(np.abs(nxt - X[k + 1])) <= TOL, f'RK4 gap at node {k}'


@pytest.fixture(scope='module')
def far_run(tmp_path_factory):
    """Open-loop run folder for config/default.yaml (no figures)."""
    out = tmp_path_factory.mktemp('far')
    open_loop_run.run_open_loop(load_settings(ROOT / 'config' / 'default.yaml'), out, plots=False)
    return out


@pytest.fixture(scope='module')
def near_run(tmp_path_factory):
    """Open-loop run folder for config/near_obstacles.yaml (no figures)."""
    out = tmp_path_factory.mktemp('near')
    open_loop_run.run_open_loop(load_settings(ROOT / 'config' / 'near_obstacles.yaml'), out,
                                plots=False)
    return out


@pytest.fixture(scope='module')
def far_solution():
    """Solve the far-object problem once: (settings, OpenLoopResult)."""
    settings = load_settings(ROOT / 'config' / 'default.yaml')
    return settings, open_loop.solve_open_loop(settings)


def test_far_objects_converge(far_run):
    """The far-object problem converges from the first guess to the better local optimum."""
    s = json.loads((far_run / 'summary.json').read_text())
    assert s['success'] is True and s['status'] in CONVERGED
    assert s['guess'] == 'fold-back'
    assert s['cost'] == pytest.approx(700.74, abs=0.05)
    assert s['iterations'] > 0 and s['solve_time_s'] > 0
    assert s['reach_time_s'] is not None and s['reach_time_s'] <= 9.0
    assert s['min_clearance_m'] >= -TOL
    assert s['max_abs_omega'] <= OMEGA_MAX + TOL and s['max_abs_tau'] <= TAU_MAX + TOL


def test_far_solution_from_csv_alone(far_run):
    """Far objects: x0, terminal hold, bounds, clearance and RK4 steps hold in the CSV."""
    check_trajectory_csv(far_run / 'trajectory.csv', FAR)


@pytest.mark.slow
def test_near_solution_from_csv_alone(near_run):
    """Near objects: solved too, and the CSV passes the same checks."""
    s = json.loads((near_run / 'summary.json').read_text())
    assert s['success'] is True
    check_trajectory_csv(near_run / 'trajectory.csv', NEAR)


@pytest.mark.slow
def test_near_homotopy_alone(tmp_path):
    """The homotopy strategy by itself (objects moved in from out of reach) solves near."""
    settings = load_settings(ROOT / 'config' / 'near_obstacles.yaml')
    summary = open_loop_run.run_open_loop(settings, tmp_path, guesses=['homotopy'], plots=False)
    assert summary['success'] is True and summary['guess'] == 'homotopy'
    check_trajectory_csv(tmp_path / 'trajectory.csv', NEAR)


@pytest.mark.slow
def test_linear_guess_fails_on_near_and_says_so():
    """Only the linear interpolation, near objects: no valid solution, a status and a message."""
    settings = load_settings(ROOT / 'config' / 'near_obstacles.yaml')
    res = open_loop.solve_open_loop(settings, guesses=['linear'])
    assert not res.success and res.guess is None
    assert res.status and res.status not in CONVERGED
    assert 'linear' in res.message and '\n' not in res.message


def test_object_over_the_target_is_reported_without_solving():
    """A target inside an object is infeasible on its face: no solve, a clear reason."""
    settings = load_settings(ROOT / 'config' / 'default.yaml').replace(
        obstacle_x=[0.0, 1.75], obstacle_y=[2.0, -1.75], obstacle_r=[0.3, 0.5])
    res = open_loop.solve_open_loop(settings)
    assert not res.success and res.status == open_loop.INFEASIBLE_ENDPOINT
    assert 'target' in res.message and res.iterations == 0


def test_unknown_guess_name():
    """Asking for a guess that does not exist names it."""
    with pytest.raises(open_loop.ConfigError, match="guess 'spiral'"):
        open_loop.solve_open_loop(load_settings(), guesses=['spiral'])


@pytest.mark.parametrize('name', ['fold-back', 'fold-forward', 'fold-back-2s', 'linear'])
def test_guesses_start_and_end_right(name):
    """Every guess starts at x0, ends at the target and keeps the torques within limits."""
    settings = load_settings()
    prob = open_loop.build_problem(settings)
    guess = open_loop.GUESSES[open_loop.GUESS_NAMES.index(name)]
    X, U, _ = prob.ocp.unpack(guess.make(prob))
    np.testing.assert_allclose(X[0], X0, atol=1e-12)
    hold = 0 if name == 'linear' else HOLD  # linear: the plain interpolation to node N
    np.testing.assert_allclose(X[N - hold:], np.tile(XF, (hold + 1, 1)), atol=1e-12)
    assert np.max(np.abs(U)) <= TAU_MAX


def test_check_solution_catches_a_broken_plan(far_solution):
    """check_solution reports a changed torque (RK4 gap) and a speed beyond the limit."""
    settings, res = far_solution
    assert open_loop.check_solution(settings, res.X, res.U) == []
    U = res.U.copy()
    U[20, 0] += 1e-3
    assert any('RK4' in p for p in open_loop.check_solution(settings, res.X, U))
    X = res.X.copy()
    X[30, 2] = OMEGA_MAX + 1e-3
    assert any('omega_max' in p for p in open_loop.check_solution(settings, X, res.U))


def test_replay_with_the_controller_step_reproduces_the_plan(far_solution):
    """Replayed at plant_dt = dt the plant is the OCP's model: same states until drift grows."""
    settings, res = far_solution
    Xr = open_loop_run.replay(settings.replace(plant_dt=DT), res.U)
    np.testing.assert_allclose(Xr[:21], res.X[:21], atol=1e-7)


def test_replay_summary_keys(far_solution):
    """--replay reports the final error from the exact and from noisy initial states."""
    settings, res = far_solution
    keys, cols = open_loop_run.replay_summary(settings, res.U, seeds=2)
    assert keys['replay_plant_dt_s'] == 0.001 and keys['replay_seeds'] == [0, 1]
    for k in ('replay_final_error_nominal_rad', 'replay_final_error_noisy_rad',
              'replay_final_tip_distance_nominal_m', 'replay_final_error_noisy_median_rad'):
        assert math.isfinite(keys[k]) and keys[k] >= 0
    assert len(cols['t']) == N + 1 and 'noisy_theta1' in cols
    # deterministic for a fixed seed
    again, _ = open_loop_run.replay_summary(settings, res.U, seeds=2)
    assert again == keys
