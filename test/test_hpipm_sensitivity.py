# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The feedback law's sensitivity from the converged SQP's last HPIPM factorisation.

On closed-loop solutions of the `sqp` controller (config/rate_20hz.yaml):
- HPIPM's forward sensitivity (HpipmQp.sensitivity) against central differences of the same
  QP solved again with x_init moved;
- the law's sensitivity from that factorisation (StageSensitivity.solve_factorised) against
  the stage-wise KKT system with the same Hessian (Gauss-Newton: the stage data with the
  rows' multipliers at 0 in the Hessian) and the same active set: S, the held rows'
  multiplier sensitivities and the check rows (CasADi's order and signs);
- in the closed loop, the `sqp` controller's preparations take their K from HPIPM, IPOPT's
  from the KKT system; a factorisation whose QP was solved again is not used.
"""

from __future__ import annotations

import math

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.feedback.feedback_law import ActiveSet, WEAK_TOL
from arm2dof_mpc.control.loop import advanced_step
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.solvers.rti import QpFactorisation, StageQp
from arm2dof_mpc.runs.simulation import simulate
from conftest import CONFIG
import numpy as np
import pytest

pytestmark = pytest.mark.slow

# HPIPM to 1e-10 for the references (the controller's QPs stop at 1e-6)
TIGHT = {'res_g_max': 1e-10, 'res_b_max': 1e-10, 'res_d_max': 1e-10, 'res_m_max': 1e-10,
         'iter_max': 200}
EPS = 1e-6           # [rad, rad/s] the central differences' step in x_init


def rel_err(a, b) -> float:
    """Return max |a - b| relative to max |b|."""
    return float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-300))


def preparations(config: str, seconds: float, record) -> None:
    """Run a deterministic closed loop of `config`; record(solution, sens) per preparation."""
    s = load_settings(CONFIG / config, deterministic=True)
    real = advanced_step.AdvancedStep._sensitivity

    def capture(solution):
        sens = real(solution)
        record(solution, sens)
        return sens

    advanced_step.AdvancedStep._sensitivity = staticmethod(capture)
    try:
        simulate(s, seed=1000, duration=seconds)
    finally:
        advanced_step.AdvancedStep._sensitivity = staticmethod(real)


@pytest.fixture(scope='module')
def closed_loop():
    """Solutions (w, lam_x, lam_g, p, law) of a noisy 20 Hz sqp swing-up, and the paths."""
    solutions, sources = [], []

    def record(solution, sens):
        sources.append((sens.source, bool(sens.u0_at_bound.any()),
                        solution.factorisation is not None))
        solutions.append((solution.w.copy(), solution.lam_x.copy(), solution.lam_g.copy(),
                          solution.p.copy(), solution.variant.law()))

    preparations('rate_20hz.yaml', 4.0, record)
    return solutions[1::3], sources


def factorised_at(qp: StageQp, w, lam_x, lam_g, p) -> QpFactorisation:
    """Solve the QP linearised at the solution itself (dz = 0): its factorisation."""
    z = qp.to_z(w)
    lam_c, lam_z = qp.to_stage_multipliers(lam_x, lam_g)
    lbz, ubz = qp.bounds(p)
    _, c = qp.linearise(z, p, lam_c, lam_z, (lbz, ubz))
    assert qp.solve_qp(z, c, lbz, ubz) is None
    return QpFactorisation.of(qp, c.copy())


@pytest.fixture(scope='module')
def tight_qp(closed_loop):
    """Build a StageQp of the controller's problem with HPIPM's tolerances at 1e-10."""
    law = closed_loop[0][0][4]
    return StageQp(law.ocp, False, 'gauss-newton', 'hpipm', TIGHT, False)


def test_hpipm_sensitivity_equals_differences_of_the_qp(closed_loop, tight_qp):
    """The primal sensitivity against the QP's own differences (its multipliers: below)."""
    qp, hp = tight_qp, tight_qp.hpipm
    errs = []
    for w, lam_x, lam_g, p, _ in closed_loop[0][:8]:
        factorised_at(qp, w, lam_x, lam_g, p)
        d = qp.qp_data
        dz = hp.sensitivity(np.eye(qp.nx_stage[0])[:, qp.zx0])[0]
        for j, zj in enumerate(qp.zx0):
            out = []
            for sign in (1.0, -1.0):
                lo, hi = d['lbx'][zj], d['ubx'][zj]
                d['lbx'][zj] += sign * EPS
                d['ubx'][zj] += sign * EPS
                status, _ = hp.solve()
                assert status == 0, status
                out.append(hp.dz.copy())
                d['lbx'][zj], d['ubx'][zj] = lo, hi
            errs.append(rel_err(dz[:, j], (out[0] - out[1]) / (2 * EPS)))
    # the sensitivity is the linear system of the last IPM iteration, the differences are
    # between converged solutions: a row near its bound weighs a little differently
    assert max(errs) < 2e-3, errs


def test_factorised_law_equals_the_kkt_system_with_its_hessian(closed_loop, tight_qp):
    """
    Compare S, the held rows' multipliers and the check rows with the KKT system's.

    S on every sample without a weakly active row; the multipliers and the check rows where
    u_0 is inside its bounds (the linear law's case: at a bound the KKT way's rows are those
    of u_0 free with forces, the factorised ones of u_0 held).
    """
    s_err, m_err, c_err = [], [], []
    for w, lam_x, lam_g, p, law in closed_loop[0]:
        st = law.stage
        fac = factorised_at(tight_qp, w, lam_x, lam_g, p)
        act = ActiveSet.of(st, w, lam_x, lam_g, st.rows_of(fac).copy(), WEAK_TOL)
        if act.n_weak:
            continue      # a weakly active row: the barrier holds part of it, the KKT none
        got = st.solve_factorised(w, lam_x, lam_g, act, fac)
        st.evaluate(w, p, np.zeros_like(lam_g))      # the Gauss-Newton Hessian
        ref = st.solve(w, lam_x, lam_g, act)
        assert got.ok and ref.ok
        assert not np.any(got.chk_f)
        s_err.append(rel_err(got.S, ref.S))
        if act.act_w[st.u0].any():
            continue
        # the rows held but the init rows (HPIPM gives them no multiplier sensitivity: 0)
        held = np.setdiff1d(np.concatenate([st.eq_rows, st.ineq_rows[act.act_g]]),
                            st.init_rows)
        m_err.append(rel_err(got.dlam_g[held], ref.dlam_g[held]))
        assert got.chk_x.shape == ref.chk_x.shape
        c_err.append(rel_err(np.c_[got.chk_x, got.chk_b], np.c_[ref.chk_x, ref.chk_b]))
    assert len(s_err) >= 20 and len(c_err) >= 10, (len(s_err), len(c_err))
    # the IPM's barrier terms of the inactive rows: measured <= 2e-4 (S), 4e-5, 2e-5
    assert max(s_err) < 1e-3 and max(m_err) < 1e-3 and max(c_err) < 1e-3, (
        max(s_err), max(m_err), max(c_err))


def test_sqp_prepares_from_its_factorisation(closed_loop):
    """With u_0 inside its bounds from HPIPM's factorisation; at a bound the KKT way."""
    sources = closed_loop[1]
    # the first plan comes from IPOPT's setup solve (no factorisation)
    assert sources[0] == ('kkt', True, False)
    inside = [src for src, at, fac in sources if fac and not at]
    at_bound = [src for src, at, fac in sources if at]
    assert inside and set(inside) == {'hpipm'}
    assert at_bound and set(at_bound) == {'kkt'}
    assert len(inside) >= 0.5 * len(sources)


def test_ipopt_prepares_from_the_kkt_system():
    sources = []
    preparations('default.yaml', 1.0, lambda solution, sens: sources.append(sens.source))
    assert sources and set(sources) == {'kkt'}


def test_a_factorisation_solved_over_is_not_used():
    """Another solve on the same QP invalidates a factorisation: the law takes the KKT way."""
    s = load_settings(CONFIG / 'rate_20hz.yaml', deterministic=True,
                      initial_state=[math.pi, 0.0, 0.0, 0.0])
    mpc = MpcController(s)
    x = np.asarray(s.x0, float)
    mpc.solve(x)                               # the first sample: warm from the set-up plan
    step = mpc.solve(x + np.array([0.01, 0.0, 0.0, 0.0]))
    sol = mpc.solution
    assert step.success and sol.factorisation is not None and sol.factorisation.valid()
    law = sol.variant.law()
    fresh = law.prepare(sol.w, sol.lam_x, sol.lam_g, sol.p, sol.factorisation)
    assert fresh.source == 'hpipm'             # holding: u_0 inside its bounds
    mpc.solve(x + np.array([0.02, 0.0, 0.0, 0.0]))     # the same QP solved again
    assert not sol.factorisation.valid()
    stale = law.prepare(sol.w, sol.lam_x, sol.lam_g, sol.p, sol.factorisation)
    assert stale.source == 'kkt'
    # the solution's torque either way, and K within the Gauss-Newton Hessian's difference
    # (measured 5e-5 relative)
    np.testing.assert_allclose(fresh.u0, stale.u0, atol=1e-12)
    assert np.abs(fresh.K - stale.K).max() <= 1e-3 * np.abs(stale.K).max()
