# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Advanced-step feedback: K against finite differences, QP path, bounds, prototype loop."""

import math

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.feedback.feedback_law import FeedbackLaw
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.solvers.nlp import NlpSolver
from conftest import CONFIG
from dense_sensitivity import dense_prepare, exact_qp
import numpy as np
import pytest

NO_BUDGET = {'solve_budget': 10.0, 'deadline': 10.0, 'deterministic': True}
HOLD = np.array([math.pi + 0.02, -0.01, 0.05, -0.1])
# noise-free swing-up states (simulate, seed 0) at t = 1.0 s and t = 0
SWING_FAR = np.array([2.0152, -2.3113, 2.4922, -1.9412])
SWING_NEAR = np.array([2.0139, -2.2925, 2.4669, -1.5696])
HANGING = np.zeros(4)   # u_0 = (+10, 1.09): the shoulder torque at its bound


class Problem:
    """A controller's NLP with tight IPOPT solvers and a feedback law."""

    def __init__(self, cfg, **over):
        self.s = load_settings(cfg, **dict(NO_BUDGET, **over))
        self.ctrl = MpcController(self.s)
        self.ocp = self.ctrl.ocp
        self.cold = NlpSolver(self.ocp, 'ipopt', warm=False, tol=1e-10, max_iter=1000)
        self.warm = NlpSolver(self.ocp, 'ipopt', warm=True, tol=1e-10, max_iter=1000)
        self.law = FeedbackLaw(self.ocp)

    def solve(self, x, guess=None):
        p = self.ctrl.parameters(np.asarray(x, float))
        if guess is None:
            res = self.cold.solve(self.ctrl.cold_guess(x), p)
        else:
            w0 = guess.w.copy()
            w0[self.ocp.x_index[0]] = x
            res = self.warm.solve(w0, p, guess.lam_x, guess.lam_g)
        assert res.success, res.status
        return res, p

    def u0(self, res):
        return self.ocp.unpack(res.w)[1][0]

    def prepared(self, x):
        res, p = self.solve(x)
        return res, self.law.prepare(res.w, res.lam_x, res.lam_g, p)


@pytest.fixture(scope='module')
def far():
    """Build the far-object MPC problem (paper weights)."""
    return Problem(CONFIG / 'paper.yaml')


@pytest.fixture(scope='module')
def near():
    """Build the near-object MPC problem (paper weights)."""
    return Problem(CONFIG / 'paper_near_obstacles.yaml')


def _fd_gain(prob, x, res, h=1e-5):
    K = np.zeros((2, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        up = prob.u0(prob.solve(x + e, res)[0])
        um = prob.u0(prob.solve(x - e, res)[0])
        K[:, j] = (up - um) / (2 * h)
    return K


@pytest.mark.slow
@pytest.mark.parametrize('case, x', [('far', HOLD), ('far', SWING_FAR), ('near', SWING_NEAR),
                                     ('far', HANGING)],
                         ids=['holding', 'swing-far', 'swing-near', 'torque-bound'])
def test_gain_matches_finite_differences(case, x, request):
    """K = du0/dx_init from the KKT system equals central differences of tight re-solves."""
    prob = request.getfixturevalue(case)
    res, prep = prob.prepared(x)
    assert prep.ok
    np.testing.assert_allclose(prep.u0, prob.u0(res), atol=1e-12)
    K_fd = _fd_gain(prob, x, res)
    scale = max(1.0, np.abs(K_fd).max())
    assert np.abs(prep.K - K_fd).max() < 1e-5 * scale, (prep.K, K_fd)
    if case == 'far' and x is HANGING:
        # the shoulder torque sits at +tau_max: fixed in the KKT system, its gain row is 0
        assert prep.u0_at_bound[0] and np.abs(prep.K[0]).max() < 1e-9 * scale


@pytest.mark.parametrize('x', [HOLD, SWING_FAR], ids=['holding', 'swing-far'])
def test_prediction_error_shrinks_quadratically(far, x):
    """|u_resolve(x + h d) - (u0* + K h d)| ~ h^2 where the active set does not change."""
    res, prep = far.prepared(x)
    d = np.array([0.6, -0.4, 0.5, 0.5])
    d /= np.linalg.norm(d)
    hs = np.array([4e-3, 2e-3, 1e-3, 5e-4])
    err = np.array([np.abs(far.u0(far.solve(x + h * d, res)[0])
                           - (prep.u0 + prep.K @ (h * d))).max() for h in hs])
    slope = np.polyfit(np.log(hs), np.log(err), 1)[0]
    assert 1.7 < slope < 2.3, (err, slope)


def test_linear_and_qp_paths_agree_without_active_set_change(far):
    """The exact-Hessian QP's du0 is K dx while the active set stays (small dx); dx 0: u0*."""
    res, prep = far.prepared(HOLD)
    dx = 1e-4 * np.array([1.0, -1.0, 2.0, 1.0])
    u, info = far.law.feedback(prep, HOLD + dx)
    assert info['path'] == 'linear'
    np.testing.assert_allclose(u, prep.u0 + prep.K @ dx, atol=1e-12)
    np.testing.assert_allclose(exact_qp(far.law, prep, HOLD + dx), u, atol=1e-5)
    # at dx = 0 the linear law, the law's (Gauss-Newton) QP and the exact one give u0*
    u0, info0 = far.law.feedback(prep, HOLD)
    np.testing.assert_allclose(u0, prep.u0, atol=1e-12)
    np.testing.assert_allclose(far.law.solve_qp(prep, HOLD), prep.u0, atol=1e-5)
    np.testing.assert_allclose(exact_qp(far.law, prep, HOLD), prep.u0, atol=1e-5)


def test_qp_path_follows_the_bound(far):
    """A large estimate change that drives the linear law beyond the bound runs the QP."""
    res, prep = far.prepared(HOLD)
    x_hat = HOLD + np.array([0.03, 0.03, 0.1, 0.2])
    u, info = far.law.feedback(prep, x_hat)
    assert info['path'] == 'qp' and info['reason'] == 'linear law reaches a bound'
    u_ref = far.u0(far.solve(x_hat, res)[0])
    u_clip = np.clip(info['u_lin'], -10, 10)
    assert np.abs(u - u_ref).max() < 0.05
    assert np.abs(u - u_ref).max() < 0.1 * np.abs(u_clip - u_ref).max()
    assert np.all(np.abs(u) <= far.s.problem.tau_max)


def test_bound_at_prediction_runs_the_qp(far):
    """u_0 at a torque bound at x_pred: the QP decides (the linear law cannot leave it)."""
    res, prep = far.prepared(HANGING)
    u, info = far.law.feedback(prep, HANGING + np.array([0.05, -0.05, 0.2, 0.2]))
    assert info['path'] == 'qp' and info['reason'] == 'bound at x_pred'
    assert np.all(np.abs(u) <= far.s.problem.tau_max)


def test_torque_always_finite_and_bounded(far):
    """Whatever the estimate (far off, non-finite), the torque is finite and within bounds."""
    res, prep = far.prepared(HOLD)
    rng = np.random.default_rng(0)
    for dx in list(rng.normal(0, [0.5, 0.5, 3, 3], (10, 4))) + [np.array([np.nan, 0, 0, 0])]:
        u, info = far.law.feedback(prep, HOLD + dx)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= far.s.problem.tau_max), info


def test_failed_qp_falls_back_to_the_clipped_linear_law(far):
    """HPIPM fails (its Hessian made non-finite): the clipped linear law, flagged as such."""
    res, prep = far.prepared(HOLD)
    x_hat = HOLD + np.array([0.03, 0.03, 0.1, 0.2])
    prep.box = None                       # no QP in u_0 alone: HPIPM decides
    # the QP data come with the preparation: a feedback costs at most one HPIPM call
    assert prep.stage_qp is not None and prep.t_qp_data_s > 0.0
    u_qp, info = far.law.feedback(prep, x_hat)
    assert info['path'] == 'qp' and info['qp_method'] == 'hpipm', info
    assert np.abs(u_qp - exact_qp(far.law, prep, x_hat)).max() < 0.1   # Gauss-Newton: close
    prep.h_nz = np.full_like(prep.h_nz, np.nan)
    far.law.qp(prep.stage_qp.rate).loaded = None   # HPIPM's data loaded again from prep
    u, info = far.law.feedback(prep, x_hat)
    assert info['path'] == 'clip' and 'QP failed' in info['reason'], info
    np.testing.assert_allclose(u, np.clip(info['u_lin'], -10, 10))


def test_feedback_qp_loaded_at_preparation_equals_a_full_solve(far):
    """The QP loaded while preparing, solved with x'_0 = dx, is the QP solved from its data."""
    res, prep = far.prepared(SWING_FAR)
    _, other = far.prepared(HOLD)            # loads its own QP into the same HPIPM
    fqp = far.law.qp(prep.stage_qp.rate)
    qp, hp = fqp.stage_qp, fqp.hpipm
    u0_idx = far.law.u0_idx
    rng = np.random.default_rng(3)
    for dx in rng.normal(0, [0.05, 0.05, 0.3, 0.3], (4, 4)):
        du0, why = fqp.solve(prep, dx)                    # reloads prep's QP, then x'_0 only
        assert why == '' and fqp.loaded is prep
        d = qp.qp_data                                     # the same QP through solve()
        lbx, ubx = prep.lbx.copy(), prep.ubx.copy()
        lbx[qp.zx0] = ubx[qp.zx0] = dx
        d['lbx'][:], d['ubx'][:] = lbx, ubx
        status, _ = hp.solve()
        assert status == 0
        np.testing.assert_allclose(du0, hp.dz[qp.z_of_w[u0_idx]], atol=1e-9)


def test_hpipm_int_options_go_as_int():
    """The int options of HPIPM (warm start, predictor-corrector, Riccati variant) as c_int."""
    import ctypes

    from arm2dof_mpc.control.solvers.hpipm import option_value
    for name in ('iter_max', 'warm_start', 'pred_corr', 'ric_alg'):
        v = option_value(name, 1)
        assert isinstance(v, ctypes.c_int) and v.value == 1
    assert isinstance(option_value('mu0', 10), ctypes.c_double)


def test_weak_and_active_set_bookkeeping(near):
    """Near objects mid swing: clearance / speed rows active, sizes consistent."""
    res, prep = near.prepared(SWING_NEAR)
    assert prep.n_active_rows > 0
    assert prep.kkt_size == near.ocp.nw - prep.n_fixed + prep.n_active_rows + int(
        np.sum(near.ocp.lbg == near.ocp.ubg))


# ---------------------------------------------------------------------------
# the stage-wise sensitivity (the default) against the dense one; the QP in u_0 alone
# ---------------------------------------------------------------------------
@pytest.mark.parametrize('case, x', [('far', HOLD), ('far', SWING_FAR), ('near', SWING_NEAR),
                                     ('far', HANGING)],
                         ids=['holding', 'swing-far', 'swing-near', 'torque-bound'])
def test_stage_sensitivity_equals_the_dense_one(case, x, request):
    """K, S and the linear path's verdicts of the two methods agree at a solution."""
    prob = request.getfixturevalue(case)
    res, p = prob.solve(x)
    a = prob.law.prepare(res.w, res.lam_x, res.lam_g, p)
    b = dense_prepare(prob.law, res.w, res.lam_x, res.lam_g, p)
    assert a.ok and b.ok and a.kkt_size == b.kkt_size
    np.testing.assert_allclose(a.S, b.S, rtol=0, atol=1e-9 * np.abs(b.S).max())
    np.testing.assert_array_equal(a.u0_at_bound, b.u0_at_bound)
    rng = np.random.default_rng(3)
    for dx in rng.normal(0, [2e-3, 2e-3, 1e-2, 1e-2], (20, 4)):
        ua, ia = prob.law.feedback(a, x + dx)
        ub, ib = prob.law.feedback(b, x + dx)
        assert (ia['path'] == 'linear') == (ib['path'] == 'linear'), (ia, ib)
        if ia['path'] == 'linear':
            np.testing.assert_allclose(ua, ub, atol=1e-9)


@pytest.mark.parametrize('x, dx', [
    (HANGING, [0.01, -0.01, 0.03, 0.03]),       # the shoulder torque at its bound, stays
    (HANGING, [-0.01, 0.0, -0.05, 0.0]),        # ... pushed the other way
    (HOLD, [0.03, 0.03, 0.1, 0.2]),             # the linear law beyond a bound
], ids=['at-bound', 'at-bound-far', 'reaches-bound'])
def test_first_stage_qp_equals_the_exact_qp_over_the_horizon(far, x, dx):
    """A switching torque bound of u_0 answered on the factorisation: the horizon's exact QP."""
    res, p = far.solve(x)
    prep = far.law.prepare(res.w, res.lam_x, res.lam_g, p)
    u, info = far.law.feedback(prep, x + np.array(dx))
    assert info['path'] == 'qp' and info['qp_method'] == 'first stage', info
    u_qp = exact_qp(far.law, prep, x + np.array(dx))
    np.testing.assert_allclose(u, u_qp, atol=1e-5)
    assert np.all(np.abs(u) <= far.s.problem.tau_max)


def test_box_qp_matches_brute_force():
    """The 2-torque box QP in the forces: the minimiser of the convex QP in du_0."""
    from arm2dof_mpc.control.feedback.sensitivity import box_qp

    rng = np.random.default_rng(1)
    for _ in range(200):
        L = rng.normal(size=(2, 2))
        Hr = L @ L.T + 0.05 * np.eye(2)          # reduced Hessian of the QP in du_0
        K_f = -np.linalg.inv(Hr)
        lam = rng.normal(0, 2, 2) * (rng.random(2) < 0.5)
        Kdx = rng.normal(0, 3, 2)
        lo, hi = -rng.uniform(0, 3, 2), rng.uniform(0, 3, 2)
        du, f = box_qp(Kdx, K_f, lam, lo, hi)
        # du_0 = Kdx + K_f f minimises 1/2 du' Hr du + c' du with c = Hr (K_f lam - Kdx)
        c = Hr @ (K_f @ lam - Kdx)
        grid = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 201),
                                    np.linspace(lo[1], hi[1], 201)), -1).reshape(-1, 2)
        cost = 0.5 * np.einsum('ni,ij,nj->n', grid, Hr, grid) + grid @ c
        best = grid[np.argmin(cost)]
        assert 0.5 * du @ Hr @ du + c @ du <= cost.min() + 1e-9
        assert np.abs(du - best).max() < 0.05
        np.testing.assert_allclose(du, np.clip(Kdx + K_f @ f, lo, hi), atol=1e-9)
