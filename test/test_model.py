# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Pure-math tests of the arm model: energy, Euler-Lagrange, RK4, kinematics, clearance."""

import math

from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import ArmParams
from arm2dof_mpc.errors import ConfigError
import casadi as ca
import numpy as np
import pytest

PARAMS = [ArmParams(), ArmParams(m1=2.0, m2=0.7, l1=1.3, l2=0.8, lc1=0.4, lc2=0.6, g=9.0)]


def lagrangian_dynamics(p):
    """Independent evaluation: Euler-Lagrange equations by CasADi AD of T - V."""
    q = ca.SX.sym('q', 2)
    qd = ca.SX.sym('qd', 2)
    tau = ca.SX.sym('tau', 2)
    th1, th2 = q[0], q[1]
    # positions of the centres of mass, differentiated by AD for their velocities
    c1 = ca.vertcat(p.lc1 * ca.sin(th1), -p.lc1 * ca.cos(th1))
    e = ca.vertcat(p.l1 * ca.sin(th1), -p.l1 * ca.cos(th1))
    c2 = e + ca.vertcat(p.lc2 * ca.sin(th1 + th2), -p.lc2 * ca.cos(th1 + th2))
    v1 = ca.jtimes(c1, q, qd)
    v2 = ca.jtimes(c2, q, qd)
    # rotational inertia about the centre of mass from the inertia about the pivot
    ic1 = p.I1 - p.m1 * p.lc1 ** 2
    ic2 = p.I2 - p.m2 * p.lc2 ** 2
    T = (0.5 * p.m1 * ca.dot(v1, v1) + 0.5 * ic1 * qd[0] ** 2
         + 0.5 * p.m2 * ca.dot(v2, v2) + 0.5 * ic2 * (qd[0] + qd[1]) ** 2)
    V = p.g * (p.m1 * c1[1] + p.m2 * c2[1])
    L = T - V
    dL_dqd = ca.gradient(L, qd)
    M = ca.jacobian(dL_dqd, qd)
    rhs = tau - ca.jtimes(dL_dqd, q, qd) + ca.gradient(L, q)
    qdd = ca.solve(M, rhs)
    return ca.Function('el', [ca.vertcat(q, qd), tau], [ca.vertcat(qd, qdd)])


@pytest.mark.parametrize('p', PARAMS)
def test_forward_dynamics_matches_euler_lagrange(p):
    """forward_dynamics equals the AD Euler-Lagrange evaluation to 1e-9."""
    el = lagrangian_dynamics(p)
    rng = np.random.default_rng(1)
    for _ in range(200):
        x = rng.uniform([-4, -4, -3, -3], [4, 4, 3, 3])
        u = rng.uniform(-10, 10, 2)
        ref = np.array(el(x, u)).ravel()
        got = model.forward_dynamics(x, u, p)
        assert got.shape == (4,)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize('p', PARAMS)
@pytest.mark.parametrize('x0', [[1.0, -0.5, 0.0, 0.0], [2.5, 1.0, 1.5, -2.0]])
def test_energy_conserved_without_torque(p, x0):
    """Zero torque: relative energy drift < 1e-8 over 5 s with RK4 at 0.1 ms."""
    xs = ca.SX.sym('x', 4)
    step = ca.Function('step', [xs], [model.rk4_expr(xs, ca.DM.zeros(2), 5e-3, p, steps=50)])
    x = np.array(x0)
    e0 = model.energy(x, p)
    scale = abs(e0) + p.m1 * p.g * p.lc1 + p.m2 * p.g * (p.l1 + p.lc2)
    worst = 0.0
    for _ in range(1000):
        x = np.array(step(x)).ravel()
        worst = max(worst, abs(model.energy(x, p) - e0) / scale)
    assert worst < 1e-8
    assert np.abs(x[2:]).max() > 0.1  # it really moved


def test_rk4_converges_to_finer_step():
    """One 0.1 s RK4 step is close to 100 steps of 1 ms (fourth-order error)."""
    p = ArmParams()
    x = np.array([0.5, 0.3, 1.0, -1.0])
    u = np.array([3.0, -2.0])
    coarse = model.rk4_step(x, u, 0.1, p)
    fine = x.copy()
    for _ in range(100):
        fine = model.rk4_step(fine, u, 1e-3, p)
    half = model.rk4_step(model.rk4_step(x, u, 0.05, p), u, 0.05, p)
    err_coarse = np.abs(coarse - fine).max()
    err_half = np.abs(half - fine).max()
    assert err_coarse < 0.05
    assert 8 < err_coarse / err_half < 40  # ~16 for a fourth-order method


def test_equilibria():
    """Hanging and inverted poses are equilibria with zero torque; gravity torque at 90 deg."""
    p = ArmParams()
    np.testing.assert_allclose(model.forward_dynamics([0, 0, 0, 0], [0, 0]), 0, atol=1e-12)
    np.testing.assert_allclose(model.forward_dynamics([math.pi, 0, 0, 0], [0, 0]), 0,
                               atol=1e-12)
    # holding the arm straight out horizontally needs tau = gravity torques
    g1 = p.m1 * p.g * p.lc1 + p.m2 * p.g * (p.l1 + p.lc2)
    g2 = p.m2 * p.g * p.lc2
    np.testing.assert_allclose(model.forward_dynamics([math.pi / 2, 0, 0, 0], [g1, g2]), 0,
                               atol=1e-12)


@pytest.mark.parametrize('th1, th2, elbow, tip', [
    (0.0, 0.0, (0.0, -1.0), (0.0, -2.0)),
    (math.pi, 0.0, (0.0, 1.0), (0.0, 2.0)),
    (math.pi / 2, 0.0, (1.0, 0.0), (2.0, 0.0)),
    (math.pi / 2, math.pi / 2, (1.0, 0.0), (1.0, 1.0)),
    (math.pi / 4, -math.pi / 4, (math.sqrt(0.5), -math.sqrt(0.5)),
     (math.sqrt(0.5), -math.sqrt(0.5) - 1.0)),
])
def test_kinematics_hand_computed(th1, th2, elbow, tip):
    """Elbow, tip and the six link-2 points at hand-computed poses."""
    p = ArmParams()
    np.testing.assert_allclose(model.elbow(th1, p), elbow, atol=1e-12)
    np.testing.assert_allclose(model.tip(th1, th2, p), tip, atol=1e-12)
    pts = model.link2_points(th1, th2, p, 5)
    assert len(pts) == 6
    np.testing.assert_allclose(pts[0], elbow, atol=1e-12)
    np.testing.assert_allclose(pts[-1], tip, atol=1e-12)
    mid = (np.array(elbow) + np.array(tip)) / 2
    np.testing.assert_allclose((np.array(pts[2]) + np.array(pts[3])) / 2, mid, atol=1e-12)


def test_clearance_signs_and_symbolic_agrees():
    """Clearance is negative inside a circle, and the CasADi form equals the numpy one."""
    p = ArmParams()
    obs = np.array([[1.45, -1.45, 0.5], [1.75, 1.75, 0.5]])
    # straight arm at 45 deg below horizontal: tip (1.414, -1.414) is inside the near circle
    c = model.clearances(math.pi / 4, 0.0, p, obs)
    assert len(c) == 12
    assert min(c) < 0
    assert model.min_clearance(np.array([[math.pi / 4, 0.0, 0, 0]]), p, obs) == pytest.approx(
        min(c))
    th = ca.SX.sym('th', 2)
    f = ca.Function('c', [th], [ca.vertcat(*model.clearances(th[0], th[1], p, obs, lib=ca))])
    for q in [(0.3, 1.2), (2.0, -0.7), (math.pi / 4, 0.0)]:
        np.testing.assert_allclose(np.array(f(q)).ravel(), model.clearances(*q, p, obs),
                                   atol=1e-12)
    # hanging straight down: far from both
    assert model.min_clearance(np.zeros((1, 4)), p, obs) > 0.5


@pytest.mark.parametrize('kw, match', [
    ({'m1': -1.0}, 'm1'), ({'l2': 0.0}, 'l2'), ({'lc1': 1.5}, 'lc1'), ({'m2': float('nan')}, 'm2'),
])
def test_bad_arm_params(kw, match):
    """Reject non-physical ArmParams values, naming the field."""
    with pytest.raises(ConfigError, match=match):
        ArmParams(**kw)


def test_wrap_angle():
    """wrap_angle maps onto [-pi, pi)."""
    np.testing.assert_allclose(model.wrap_angle([0, 2 * math.pi, 3 * math.pi / 2, -math.pi]),
                               [0, 0, -math.pi / 2, -math.pi], atol=1e-12)
