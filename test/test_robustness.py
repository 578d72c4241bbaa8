# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""An arm unlike its model: plant-only effects, the torque-error estimate, back-offs, safe stop."""

from __future__ import annotations

import dataclasses
import math

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.estimation.estimator import StateEstimator, TorqueErrorModel
from arm2dof_mpc.control.loop.safety import SafetyLimits, SafetyMonitor
from arm2dof_mpc.control.model import arm_params, ArmParams
from arm2dof_mpc.control.mpc.controller import MpcController, nominal_problem
from arm2dof_mpc.control.problem.transcription import OcpDims
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.sim.plant import make_plant, plant_arm
from conftest import CONFIG
import numpy as np
import pytest

UPRIGHT = [math.pi, 0.0, 0.0, 0.0]
EXACT = {'noise_std': [0.0] * 4}


# ---- plant-only effects ----

def test_viscous_and_coulomb_friction_brake_a_free_arm():
    """With plant friction a free swing loses energy: -b omega and -c sign(omega) per joint."""
    s = Settings(initial_state=[1.0, 0.5, 0.0, 0.0], **EXACT)
    free = make_plant(s)
    e0 = model.energy(free.x)
    free.advance(2.0)
    assert abs(model.energy(free.x) - e0) < 1e-6   # no friction: energy kept (RK4, 1 ms)
    for change in ({'plant.viscous_friction': [0.2, 0.2]}, {'plant.coulomb_friction': [0.3, 0.3]}):
        p = make_plant(s.replace(**change))
        p.advance(2.0)
        assert model.energy(p.x) < e0 - 0.1, change


def test_friction_acts_as_a_joint_torque():
    """One short step: the friction plant equals the model with -b omega - c sign(omega) added."""
    b, c = np.array([0.1, 0.2]), np.array([0.3, 0.5])
    s = Settings(initial_state=[0.3, -0.4, 1.5, -2.0], plant_dt=1e-4, **EXACT).replace(
        **{'plant.viscous_friction': list(b), 'plant.coulomb_friction': list(c)})
    p = make_plant(s)
    p.set_torque([1.0, -0.5])
    h = 1e-4
    x = p.advance(h)
    x0 = np.array(s.problem.initial_state)
    tau = np.array([1.0, -0.5]) - b * x0[2:] - c * np.sign(x0[2:])
    ref = model.rk4_step(x0, tau, h)
    # the friction torque follows omega within the step: O(b h |qdd|) apart
    np.testing.assert_allclose(x, ref, atol=1e-6)


def test_payload_is_a_point_mass_at_the_tip():
    """plant.payload m_p: link 2 of mass m2 + m_p, its centre and inertia moved to the tip."""
    s = Settings().replace(**{'plant.payload': 0.5})
    arm = plant_arm(s)
    assert arm.m2 == pytest.approx(1.5)
    assert arm.lc2 == pytest.approx((0.5 + 0.5) / 1.5)
    assert arm.I2 == pytest.approx(1 / 3 + 0.5)
    # at rest upright-sideways: the gravity torque of link 2 grows by m_p g l2
    x = np.array([math.pi / 2, 0.0, 0.0, 0.0])
    g_plain = model.bias_forces(x, ArmParams(), np)[1]
    g_payload = model.bias_forces(x, arm, np)[1]
    assert g_payload - g_plain == pytest.approx(0.5 * 9.81 * 1.0)
    assert 'plant.payload' in s.mismatched


def test_a_known_payload_is_the_controllers_model_and_the_plants_arm():
    """A known payload: the controller plans with the loaded arm, the plant carries it too."""
    s = Settings(**EXACT).replace(payload=0.2)
    loaded = ArmParams().with_payload(0.2)
    assert arm_params(s.arm) == loaded
    assert plant_arm(s) == loaded
    assert s.mismatched == []
    # the filter's one-step prediction is the plant's step (the same arm; plant RK4 at 1 ms)
    s = s.replace(initial_state=[1.0, -0.5, 0.5, 0.0])
    plant, est = make_plant(s), StateEstimator.from_settings(s)
    plant.set_torque([1.0, -0.5])
    x = plant.advance(0.1)
    z = est.propagate(np.r_[s.problem.initial_state, np.zeros(est.n - 4)], [1.0, -0.5], 0.1)[0]
    np.testing.assert_allclose(z[:4], x, atol=1e-5)
    # told on top of a plant-only payload: the plant carries both
    both = plant_arm(s.replace(**{'plant.payload': 0.3}))
    assert both.m2 == pytest.approx(1.5) and both.I2 == pytest.approx(1 / 3 + 0.5)


def test_a_known_friction_is_the_controllers_model_and_the_plants_arm():
    """viscous_friction / coulomb_friction: planned and estimated with, simulated (sharp)."""
    s = Settings(**EXACT).replace(viscous_friction=[0.2, 0.1], coulomb_friction=[0.3, 0.0])
    arm = arm_params(s.arm)
    assert arm.viscous == (0.2, 0.1) and arm.coulomb == (0.3, 0.0)
    plant = make_plant(s)
    assert plant.engine.viscous == pytest.approx((0.2, 0.1))
    assert plant.engine.coulomb == pytest.approx((0.3, 0.0))
    assert plant_arm(s).viscous == (0.0, 0.0) and s.mismatched == []
    # the model's friction torque: -b omega - c tanh(omega / 0.2) on each joint
    x = np.array([0.3, -0.4, 1.5, -1.0])
    f = model.friction_torques(x, arm, np)
    assert f[0] == pytest.approx(0.2 * 1.5 + 0.3 * math.tanh(1.5 / 0.2))
    assert f[1] == pytest.approx(0.1 * -1.0)
    # the filter's one-step prediction is the plant's step (viscous: the same torque)
    s = s.replace(coulomb_friction=[0.0, 0.0], initial_state=[1.0, -0.5, 0.5, 0.0])
    plant, est = make_plant(s), StateEstimator.from_settings(s)
    plant.set_torque([1.0, -0.5])
    x = plant.advance(0.1)
    z = est.propagate(np.r_[s.problem.initial_state, np.zeros(est.n - 4)], [1.0, -0.5], 0.1)[0]
    np.testing.assert_allclose(z[:4], x, atol=1e-5)
    # plant-only friction comes on top of the known one
    both = make_plant(s.replace(**{'plant.viscous_friction': [0.1, 0.1]})).engine
    assert both.viscous == pytest.approx((0.3, 0.2))


def test_moments_of_inertia_are_the_controllers_and_the_plants():
    """I1, I2 set the arm's inertias (unset: uniform rods); plant.I1 / I2 the plant's only."""
    s = Settings(**EXACT).replace(I1=0.3, I2=0.45)
    arm = arm_params(s.arm)
    assert (arm.I1, arm.I2) == (0.3, 0.45)
    assert plant_arm(s) == arm and s.mismatched == []
    x, u = np.array([0.3, -0.7, 1.0, 0.5]), np.array([1.0, -2.0])
    assert not np.allclose(model.forward_dynamics(x, u, arm), model.forward_dynamics(x, u))
    # unset: the rod of the plant's own mass; a plant-only inertia leaves the controller's
    assert plant_arm(Settings().replace(**{'plant.m2': 1.2})).I2 == pytest.approx(0.4)
    s = Settings().replace(**{'plant.I2': 0.5})
    assert plant_arm(s).I2 == 0.5 and arm_params(s.arm).I2 == pytest.approx(1 / 3)
    assert 'plant.I2' in s.mismatched
    # the pivot's inertia includes m lc^2: less is no arm
    with pytest.raises(ConfigError, match=r'I2 = 0.2 must be >= m2 lc2\^2 = 0.25'):
        Settings.from_dict({'I2': 0.2})
    with pytest.raises(ConfigError, match=r'plant.I1 = 0.1 must be >= plant.m1'):
        Settings.from_dict({'plant.I1': 0.1})


def test_peak_speed_between_the_samples():
    """track_peak keeps the largest true speed between two reads, not only at the samples."""
    s = Settings(initial_state=[2.5, 0.0, 0.0, 0.0], **EXACT)
    p = make_plant(s, track_peak=True)
    p.advance(1.6)                       # a free swing through the bottom and up again
    peak = p.take_peak()
    ref = make_plant(s)                  # the same swing looked at every 25 ms
    speeds = [np.abs(ref.advance(0.025)[2:]).copy() for _ in range(64)]
    np.testing.assert_allclose(peak, np.max(speeds, axis=0), rtol=1e-9)
    assert peak[0] > np.abs(p.x[2]) + 0.5          # faster in between than at the end
    np.testing.assert_array_equal(p.take_peak(), np.abs(p.x[2:]))   # read again: from now on


# ---- the torque-error estimate ----

def _dims(n_obstacles: int) -> OcpDims:
    """Return a 5-interval transcription's dims with n objects (P = 5, one RK4 step)."""
    return OcpDims(N=5, dt=0.1, n_obstacles=n_obstacles, link_points=5, rk4_steps=1)


def _limits(**kw) -> SafetyLimits:
    """Return the default file's safe-stop limits with some changed."""
    return dataclasses.replace(SafetyLimits.from_settings(Settings()), **kw)


def _ekf(**kw):
    return StateEstimator(ArmParams(), 0.1, 'ekf', [0.05] * 4, [5e-4, 5e-4, 5e-3, 5e-3],
                          torque_error=dataclasses.replace(
                              TorqueErrorModel.from_settings(Settings()), **kw))


def test_torque_error_estimate_finds_a_constant_disturbance():
    """A constant joint torque the model does not have is found by the torque-error states."""
    s = Settings(initial_state=UPRIGHT, noise_std=[0.05] * 4).replace(
        **{'plant.torque_disturbance': [0.8, -0.5]})
    plant = make_plant(s, seed=3)
    est = _ekf()
    u = np.zeros(2)
    for _ in range(80):
        est.update(plant.measure(), u)
        # a stabilising torque (the model's, and against the estimated error)
        x = est.x
        u = np.clip(-est.tau_error - 30 * (model.wrap_angle(x[:2] - s.xf[:2]))
                    - 8 * x[2:], -10, 10)
        plant.set_torque(u)
        plant.advance(0.1)
    # the torque the arm gets for the last command, as the estimate explains it
    got = est.estimate.torque_to_arm(u) - u
    np.testing.assert_allclose(got, [0.8, -0.5], atol=0.25)


def test_torque_error_noise_is_the_swing_std_far_and_the_hold_std_near():
    """The torque error's std per sample: std far from the target, hold_std near, blended."""
    te = dataclasses.replace(TorqueErrorModel.from_settings(Settings()), std=(0.2, 0.2),
                             hold_std=(0.01, 0.01), near=0.3)
    np.testing.assert_allclose(np.diag(te.noise(0.1, 0.1, np.zeros(4))), 0.2 ** 2)
    np.testing.assert_allclose(np.diag(te.noise(0.1, 0.1, UPRIGHT)), 0.01 ** 2)
    half = np.array(UPRIGHT, float) + [0.45, 0.0, 0.0, 0.0]     # 1.5 near: halfway
    np.testing.assert_allclose(np.diag(te.noise(0.1, 0.1, half)), 0.105 ** 2)
    np.testing.assert_allclose(np.diag(te.noise(0.05, 0.1, np.zeros(4))), 0.2 ** 2 / 2)


def test_torque_error_off_is_the_plain_filter():
    """Without the torque-error states the filter is the 4-state EKF (tau_error zero)."""
    plain = StateEstimator(ArmParams(), 0.1, 'ekf', 0.25)
    assert plain.n == 4
    plain.correct(np.array([0.1, 0.0, 0.2, 0.0]))
    np.testing.assert_array_equal(plain.tau_error, [0.0, 0.0])
    assert plain.estimate.P.shape == (4, 4)


def test_torque_error_reverts_and_is_limited():
    """Unobserved, the torque error relaxes to zero; it never exceeds its limit."""
    est = _ekf(tau_revert=1.0, limit=2.0, gain_revert=2.0, gain_limit=0.3)
    est.correct(np.zeros(4))
    est.z[4:] = [3.0, -1.0, 0.2, 0.9]
    z, A = est.propagate(est.z, np.zeros(2), 0.5)
    assert abs(z[4]) <= 2.0 + 1e-12 and abs(z[7]) <= 0.3 + 1e-12
    np.testing.assert_allclose(z[5], -math.exp(-0.5), rtol=1e-9)
    np.testing.assert_allclose(z[6], 0.2 * math.exp(-0.25), rtol=1e-9)
    assert A[5, 5] == pytest.approx(math.exp(-0.5))


def test_mpc_plans_with_the_torque_error():
    """Holding upright with a known torque error d, the first torque cancels it: u0 = -d."""
    s = load_settings(CONFIG / 'default.yaml', initial_state=UPRIGHT, deterministic=True,
                      omega_backoff=0.0)
    from arm2dof_mpc.control.estimation.estimate import Estimate

    mpc = MpcController(s)
    for d in ([0.0, 0.0], [1.5, -0.7]):
        mpc.reset()
        for _ in range(3):
            step = mpc.solve(Estimate(np.array(UPRIGHT), None, np.array(d)))
        assert step.success
        np.testing.assert_allclose(step.U[0], -np.array(d), atol=0.05)


def test_cost_hessian_fields_are_read_off_the_cost():
    """The cached Gauss-Newton Hessian is keyed by what the cost's Hessian depends on."""
    from arm2dof_mpc.control.problem.transcription import MultipleShooting

    ocp = MultipleShooting(ArmParams(), _dims(2), 10.0)
    lay = ocp.layout
    fields = {name for name in lay.shapes if ocp.hessian_mask[lay.mask(name)].any()}
    # the weights, and the input gain the torque weight is on ((1 + g) u + d); not the
    # state, the torque offset (a linear term) or the bounds
    assert {'Q', 'R', 'tau_gain'} <= fields
    assert not fields & {'x_init', 'u_prev', 'tau_offset', 'backoff'}, fields


def test_speed_backoff_follows_the_estimate_covariance():
    """The planned speeds are kept omega_backoff standard deviations inside the limit."""
    from arm2dof_mpc.control.estimation.estimate import Estimate

    s = load_settings(CONFIG / 'default.yaml', deterministic=True, omega_backoff=2.0,
                      obstacle_backoff=0.0)
    mpc = MpcController(s)
    P = np.diag([1e-3, 1e-3, 0.2 ** 2, 0.1 ** 2])
    b = mpc.backoffs(Estimate(np.zeros(4), P))
    rows = mpc.ocp.path_rows
    assert rows[:4] == [('speed', i) for i in range(4)]
    np.testing.assert_allclose(b[1:, :2], 0.4)
    np.testing.assert_allclose(b[1:, 2:4], 0.2)
    assert np.all(b[0] == 0) and np.all(b[:, 4:] == 0)
    assert mpc.backoffs(Estimate(np.zeros(4))) is None   # no covariance, no back-off
    step = mpc.solve(Estimate(np.zeros(4), P))           # swing-up from hanging
    assert step.success
    assert np.max(np.abs(step.X[1:, 2])) <= s.problem.omega_max - 0.4 + 1e-3
    assert np.max(np.abs(step.X[1:, 3])) <= s.problem.omega_max - 0.2 + 1e-3


def test_first_plan_backs_off_by_the_prior():
    """The plan solved before the first measurement keeps the prior's speed std inside too."""
    def first_speeds(**kw):
        s = load_settings(CONFIG / 'default.yaml', deterministic=True, obstacle_backoff=0.0,
                          ekf_prior_std=[0.02, 0.02, 0.1, 0.1], **kw)
        mpc = MpcController(s)
        step, _ = mpc.start_plan()
        return s, mpc, np.abs(step.X[1:, 2:4])

    s, mpc, speeds = first_speeds(omega_backoff=1.0)
    np.testing.assert_allclose(np.sqrt(np.diag(mpc.prior.P))[2:], 0.1)
    assert speeds.max() <= s.problem.omega_max - 0.1 + 1e-3
    _, _, plain = first_speeds(omega_backoff=0.0)   # without a back-off it rides the limit
    assert plain.max() >= s.problem.omega_max - 1e-3


def test_clearance_backoff_follows_the_angle_covariance():
    """Each clearance row is kept obstacle_backoff standard deviations of it further out."""
    from arm2dof_mpc.control.estimation.estimate import Estimate

    s = load_settings(CONFIG / 'near_obstacles.yaml', deterministic=True, omega_backoff=0.0,
                      obstacle_backoff=2.0)
    mpc = MpcController(s)
    points = mpc.ocp.dims.points

    def clearances(theta):
        return np.array(model.clearances(theta[0], theta[1], arm_params(s.arm), s.obstacles,
                                         s.problem.link_points, np, points=points))

    x = np.array([2.3, -1.2, 0.0, 0.0])     # link 2 0.2-0.5 m from the upper object
    assert 0.15 < clearances(x).min() < 0.6
    P = np.diag([0.03 ** 2, 0.02 ** 2, 0.1, 0.1])
    P[0, 1] = P[1, 0] = -0.5 * 0.03 * 0.02
    b = mpc.backoffs(Estimate(x, P))
    h = 1e-6
    J = np.column_stack([(clearances(x[:2] + h * e) - clearances(x[:2] - h * e)) / (2 * h)
                         for e in np.eye(2)])
    sigma = np.sqrt(np.einsum('ij,jk,ik->i', J, P[:2, :2], J))
    np.testing.assert_allclose(b[1:, 4:], np.tile(2.0 * sigma, (s.problem.horizon, 1)), rtol=1e-6)
    assert np.all(b[0] == 0) and np.all(b[:, :4] == 0)
    # in a solve the rows are linearised at the warm start's states, and the plan keeps them:
    # from a noise-free swing-up's state where link 2 passes the object on the margin
    x = np.array([3.1418, -1.5158, 1.2637, 2.3737])
    step = mpc.solve(Estimate(x, P))
    assert step.success
    backoff = mpc.ocp.layout.get(mpc.solution.p, 'backoff').reshape(s.problem.horizon + 1, -1)
    assert np.all(backoff[1:, 4:] > 0)
    planned = np.array([clearances(xk) for xk in step.X[1:]])
    room = planned - s.problem.obstacle_margin - backoff[1:, 4:]
    slack = mpc.ocp.unpack(mpc.solution.w)[2][1:, 1]        # the clearance slack
    assert np.all(room + slack[:, None] >= -1e-6)
    assert np.min(room + slack[:, None]) < 1e-4               # held on the margin + back-off
    # without the back-off the same plan comes closer than that
    plain = MpcController(s.replace(obstacle_backoff=0.0)).solve(Estimate(x, P))
    closer = np.array([clearances(xk) for xk in plain.X[1:]]) - s.problem.obstacle_margin
    assert np.min(closer - backoff[1:, 4:]) < -0.01


def test_speed_and_clearance_rows_have_their_own_slack():
    """A speed the plan cannot meet does not relax the clearances, nor the reverse."""
    import casadi as ca
    from arm2dof_mpc.control.problem.transcription import MultipleShooting

    ocp = MultipleShooting(ArmParams(), _dims(2), 10.0)
    assert ocp.ns == 2
    for k in range(1, 6):
        rows = ocp.g[ocp.g_blocks[k]['path'].start:ocp.g_blocks[k]['path'].stop]
        J = np.array(ca.evalf(ca.jacobian(rows, ocp.w[ocp.s_index[k]])))
        kinds = [r[0] for r in ocp.path_rows]
        np.testing.assert_array_equal(J, [[1.0, 0.0] if kind == 'speed' else [0.0, 1.0]
                                          for kind in kinds])
    # the cost prices both alike (the exact L1 penalty)
    X, U = np.zeros((6, 4)), np.zeros((5, 2))
    f = ca.Function('f', [ocp.w, ocp.p], [ocp.f])
    prob = nominal_problem(load_settings(CONFIG / 'default.yaml')).replace(
        x_init=np.zeros(4), Q=np.zeros(4), R=np.zeros(2))
    p = ocp.parameters(prob)
    S = np.zeros((6, 2))
    S[3] = [0.2, 0.05]
    cost = float(f(ocp.pack(X, U, S), p)) - float(f(ocp.pack(X, U), p))
    assert cost == pytest.approx(prob.slack_weight * 0.25)
    # no objects, no clearance rows: the speed slack only
    assert MultipleShooting(ArmParams(), _dims(0), 10.0).ns == 1


# ---- safe stop ----

def test_safety_monitor_trips_brakes_and_resumes():
    """A runaway speed trips the monitor; the brake opposes the motion; calm again: resume."""
    mon = SafetyMonitor(ArmParams(), 10.0, _limits(trip_speed=5.0, resume_speed=1.0,
                                                   resume_samples=2))
    assert not mon.check(np.array([0, 0, 4.9, 0.0]))
    assert not mon.check(np.array([0, 0, 5.5, 0.0]))      # one sample beyond
    assert mon.check(np.array([0, 0, 5.6, -1.0])) and mon.stops == 1
    u = mon.brake(np.array([0.3, 0.2, 5.6, -1.0]))
    assert u[0] == -10.0 and u[1] > 0 and np.all(np.abs(u) <= 10.0)   # against the motion
    assert mon.check(np.array([0, 0, 0.5, 0.2]))           # calm once: still braking
    assert not mon.check(np.array([0, 0, 0.4, 0.1])) and mon.resumed
    assert mon.check(np.array([0, 0, 9.0, 0.0])) and mon.stops == 2  # 1.5 x: at once


def test_safety_monitor_trips_on_a_torque_that_would_whip_a_link():
    """A torque the model says takes a joint beyond 1.5 trip_speed in a sample: brake now."""
    arm = ArmParams()
    mon = SafetyMonitor(arm, 10.0, _limits(trip_speed=5.0))
    x = np.array([3.5, 0.5, 0.1, 2.1])   # link 1 past upright, link 2 falling

    def one_step(tau):   # the same explicit step, from the model's accelerations
        return np.max(np.abs(x[2:] + 0.1 * np.array(model.accelerations(x, tau, arm, np))))

    resist, fast, whip = np.array([-10.0, -4.26]), np.array([-10.0, 0.0]), np.array([-10.0, 3.0])
    assert mon.whip_speed(x, resist, 0.1) is None and one_step(resist) < 5.0
    w = mon.whip_speed(x, fast, 0.1)                 # beyond 5: the loop solves again ...
    assert 5.0 < w < 7.5 and w == pytest.approx(one_step(fast))
    assert not mon.check_whip(w) and mon.stops == 0  # ... but no stop
    w = mon.whip_speed(x, whip, 0.1)
    assert w > 7.5 and mon.check_whip(w)             # beyond 1.5 x: brake
    assert mon.tripped and mon.stops == 1 and f'{w:.1f} rad/s' in mon.reason
    assert mon.check_whip(None) and mon.stops == 1   # braking: stays, counted once
    off = SafetyMonitor(arm, 10.0, _limits(trip_speed=0.0))
    assert off.whip_speed(x, np.array([-10.0, 10.0]), 0.1) is None


def test_loop_brakes_before_the_torque_whips_link_2():
    """In the loop: the sample whose command would spin link 2 is a brake, counted once."""
    from arm2dof_mpc.control.loop.control_loop import ControlLoop

    s = load_settings(CONFIG / 'default.yaml', deterministic=True, **EXACT,
                      scheme='on-arrival')
    loop = ControlLoop(s)
    x = np.array([3.53, 0.50, 0.12, 2.09])     # link 1 past what 10 N m holds, link 2 falling
    plan = loop.sample(x, 0.0).step            # this plan resists the fall: driven
    assert plan.path == 'solve' and loop.safety.stops == 0
    whip = dataclasses.replace(plan, u=np.array([-10.0, 10.0]))   # a plan that whips it
    loop._step = lambda estimate, z, t: whip
    out = loop.sample(x, 0.1)
    assert out.step.path == 'brake' and loop.safety.stops == 1, out.step.status
    assert 'within a sample' in out.step.status
    np.testing.assert_allclose(out.step.u, loop.safety.brake(x))


def _whipping_loop():
    """Return a loop past its first sample at a falling arm, prepared for t = 0.1 s."""
    from arm2dof_mpc.control.loop.control_loop import ControlLoop

    s = load_settings(CONFIG / 'default.yaml', deterministic=True, **EXACT)
    loop = ControlLoop(s)
    x = np.array([3.53, 0.50, 0.12, 2.09])
    first = loop.sample(x, 0.0)
    loop.published(first, 0.0)
    loop.prepare(0.1)
    feedback = loop.advanced.feedback

    def whipping(estimate, t):             # the prepared feedback, with a torque that whips
        return dataclasses.replace(feedback(estimate, t), u=np.array([-10.0, 10.0]))

    loop.advanced.feedback = whipping
    return loop, x


def _arm_torque(loop, u):
    est = loop.estimator
    return (1.0 + est.tau_gain) * u + est.tau_error   # what the arm gets


def test_a_feedback_correction_that_would_whip_a_link_is_answered_in_bounded_time():
    """Advanced-step: a corrected torque the model says spins link 2 gets a QP step, no solve."""
    loop, x = _whipping_loop()
    solves, arrivals = loop.controller.solves, loop.advanced.arrival_solves
    out = loop.sample(x, 0.1)
    assert out.step.path == 'whip-qp' and loop.advanced.whip_qps == 1
    assert loop.advanced.arrival_solves == arrivals and loop.controller.solves == solves
    assert loop.advanced.paths['whip-qp'] == 1 and loop.safety.stops == 0
    assert np.all(np.abs(out.step.u) <= 10.0) and not np.allclose(out.step.u, [-10.0, 10.0])
    assert loop.safety.whip_speed(loop.estimator.x, _arm_torque(loop, out.step.u), 0.1) is None
    np.testing.assert_array_equal(loop.controller.u_prev, out.step.u)   # noted as applied


def test_a_whip_no_bounded_step_holds_is_solved_on_arrival():
    """When neither the QP step nor any torque within the limits holds it: a solve, counted."""
    loop, x = _whipping_loop()
    loop.advanced.bounded_step = lambda step: None          # no QP step
    loop.safety.speed_limited = lambda *args: None          # no torque within the limits
    before = loop.advanced.arrival_solves
    out = loop.sample(x, 0.1)
    assert out.step.path == 'solve' and loop.advanced.arrival_solves == before + 1
    assert loop.safety.stops == 0 and not np.allclose(out.step.u, [-10.0, 10.0])
    assert loop.safety.whip_speed(loop.estimator.x, _arm_torque(loop, out.step.u), 0.1) is None


def test_speed_limited_is_the_nearest_torque_within_the_limit():
    """SafetyMonitor.speed_limited against a brute-force grid; None where no torque holds."""
    from arm2dof_mpc.control.loop.safety import SafetyMonitor

    s = load_settings(CONFIG / 'default.yaml')
    mon = SafetyMonitor.from_settings(s)
    x = np.array([2.67, -0.2, 0.39, -1.77])
    gain, offset = np.array([1.1, 0.9]), np.array([0.3, -0.2])
    u_ref = np.array([9.97, -2.0])
    u = mon.speed_limited(x, u_ref, gain, offset, 0.1, 2.5)
    grid = np.stack(np.meshgrid(np.linspace(-10, 10, 201), np.linspace(-10, 10, 201)),
                    -1).reshape(-1, 2)

    def speeds(v):
        return mon.whip_speed(x, gain * v + offset, 0.1) or 0.0

    mon.limits = dataclasses.replace(mon.limits, trip_speed=2.5 + 1e-6)   # whip_speed's test
    assert speeds(u_ref) > 2.5 and speeds(u) == 0.0
    ok = np.array([speeds(v) == 0.0 for v in grid])
    nearest = np.min(np.sum((grid[ok] - u_ref) ** 2, 1))
    assert np.sum((u - u_ref) ** 2) <= nearest + 1e-4
    fast = np.array([2.0, 1.0, 0.0, 40.0])   # link 2 far beyond what 10 N m stops in 0.1 s
    assert mon.speed_limited(fast, u_ref, gain, offset, 0.1, 2.5) is None
