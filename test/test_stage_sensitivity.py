# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The feedback law's stage-wise sensitivity against the dense KKT solve, on closed-loop solutions.

The law's path (control/feedback/sensitivity.py) against the dense KKT solve in NLP order
(test/dense_sensitivity.py), on the preparations of swing-ups and a holding run; and its
verdicts (regular, a minimum) against a sound second-order test.
"""

from __future__ import annotations

import math

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.feedback.feedback_law import ActiveSet, FeedbackLaw, WEAK_TOL
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.runs.simulation import simulate
import casadi as ca
from conftest import CONFIG
from dense_sensitivity import dense_reference
import numpy as np
import pytest

RTOL = 1e-8
SAMPLES = 200
# closed-loop runs whose preparations are the samples: (file, overrides, seconds, seed)
RUNS = [
    ('default.yaml', {}, 8.0, 3),                                     # swing-up, far
    ('near_obstacles.yaml', {}, 7.0, 3),                              # swing-up, near
    ('default.yaml', {'initial_state': [math.pi, 0.0, 0.0, 0.0]}, 5.0, 3),   # holding
]
NX = 4


def rel_err(a, b) -> float:
    """Return max |a - b| relative to max |b| (0 when both are 0)."""
    scale = np.abs(b).max()
    return 0.0 if scale == 0 and np.abs(a).max() == 0 else float(
        np.abs(a - b).max() / max(scale, 1e-300))


def minimum_type(H: np.ndarray, J: np.ndarray) -> bool:
    """
    Tell whether [H J'; J 0] has the inertia of a minimum: J full row rank, Z' H Z > 0.

    (The inertia is (n, m, 0) exactly then; Gould 1985.) Both tests are relative to the
    matrices' own scales: counting eigenvalues of the whole KKT matrix against one
    tolerance is not scale-invariant. A square J_AF with sigma_min = 3e-3 next to Hessian
    entries of 2e5 (the near objects, 125 rows on 125 free variables: the active set fixes
    the whole plan) has a KKT eigenvalue of 1.5e-7 = -sigma^2 / h, below 1e-12 * 2.5e5,
    although the matrix is regular (condition 2e3 of J_AF) and the solve is exact.
    """
    m = J.shape[0]
    if m:
        _, sv, Vt = np.linalg.svd(J)
        if sv.size < m or sv.min() <= 1e-10 * sv.max():
            return False
        Z = Vt[m:].T
    else:
        Z = np.eye(H.shape[0])
    if Z.shape[1] == 0:
        return True
    ev = np.linalg.eigvalsh(Z.T @ H @ Z)
    return bool(ev.min() > 1e-12 * max(1.0, float(np.abs(H).max())))


def stage_reference(law, w, lam_x, lam_g, p) -> dict:
    """Return the law's stage-wise active set, verdict, S and multiplier sensitivities."""
    g = law.stage.evaluate(w, p, lam_g)
    act = ActiveSet.of(law.stage, w, lam_x, lam_g, g, WEAK_TOL)
    sol = law.stage.solve(w, lam_x, lam_g, act)
    return {'ok': sol.ok, 'why': sol.why, 'S': sol.S, 'dlam_g': sol.dlam_g,
            'dlam_w': sol.dlam_w, 'residual': sol.residual, 'act': act}


def compare(law, w, lam_x, lam_g, p) -> dict:
    """Compare the stage-wise path with dense at one solution."""
    ref = dense_reference(law, w, lam_x, lam_g, p)
    ocp = law.ocp
    H, J, F, A = ref['H'], ref['J'], ref['F'], ref['A']
    out = {'dense_ok': ref['ok'], 'minimum': minimum_type(H[np.ix_(F, F)], J[np.ix_(A, F)])}
    # ---- the law's path ----
    st = stage_reference(law, w, lam_x, lam_g, p)
    out.update(ok=st['ok'], why=st['why'])
    if st['ok']:
        out['err'] = {k: rel_err(st[k], ref[k]) for k in ('S', 'dlam_g', 'dlam_w')}
        u0 = np.arange(ocp.u_index[0].start, ocp.u_index[0].stop)
        K = law.prepare(w, lam_x, lam_g, p).K      # relative to S (u_0 fixed: K = 0)
        out['err']['K'] = float(np.abs(K - ref['S'][u0]).max() / np.abs(ref['S']).max())
    # ---- what was active ----
    labels = ocp.g_labels()
    act = np.flatnonzero(ref['active_g'])
    out['speed_rows'] = sum(labels[i][2][0] == 'speed' for i in act)
    out['clearance_rows'] = sum(labels[i][2][0] == 'clearance' for i in act)
    fixed = ref['fixed_w']
    u_fixed = np.array([fixed[sl] for sl in ocp.u_index])
    out['torque_bounds'] = int(u_fixed.sum())
    out['u0_bounds'] = int(u_fixed[0].sum())
    out['free_slacks'] = int(sum((~fixed[sl]).sum() for sl in ocp.s_index[1:]))
    return out


# ---------------------------------------------------------------------------
# prepared solutions from closed-loop runs
# ---------------------------------------------------------------------------
@pytest.fixture(scope='module')
def prepared():
    """(law, w, lam_x, lam_g, p) of every preparation of the RUNS (deterministic)."""
    out = []
    original = FeedbackLaw.prepare

    def recording(self, w, lam_x, lam_g, p, factorisation=None):
        out.append((self, *(np.array(a, float) for a in (w, lam_x, lam_g, p))))
        return original(self, w, lam_x, lam_g, p, factorisation)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(FeedbackLaw, 'prepare', recording)
        for name, over, seconds, seed in RUNS:
            s = load_settings(CONFIG / name, deterministic=True, **over)
            simulate(s, seed=seed, duration=seconds)
    return out


@pytest.mark.slow
def test_sensitivity_equals_dense_on_closed_loop_solutions(prepared):
    """S, the held multipliers' and the fixed bounds' sensitivities equal dense to 1e-8."""
    assert len(prepared) >= SAMPLES
    kinds = ('torque_bounds', 'u0_bounds', 'speed_rows', 'clearance_rows', 'free_slacks')
    counts = dict.fromkeys(kinds, 0)
    worst = dict.fromkeys(('S', 'dlam_g', 'dlam_w', 'K'), 0.0)
    degenerate = 0
    for law, w, lam_x, lam_g, p in prepared[:SAMPLES]:
        res = compare(law, w, lam_x, lam_g, p)
        # the stage-wise verdict is the sound one; the dense solve (np.linalg.solve) says ok
        # wherever the LU finishes, also without LICQ (then its S is one of many)
        assert res['ok'] == res['minimum'], res
        if not res['minimum']:
            assert 'LICQ' in res['why'], res['why']
            degenerate += 1
            continue
        for k, v in res['err'].items():
            worst[k] = max(worst[k], v)
        for k in counts:
            counts[k] += res[k] > 0
    print(f'\n{SAMPLES} solutions ({degenerate} without LICQ): worst relative error {worst}; '
          f'solutions with {counts}')
    assert degenerate < SAMPLES // 20
    assert all(v < RTOL for v in worst.values()), worst
    # each kind of active constraint occurs (the free slacks are a bonus: measured noise
    # beyond a limit at the first node)
    for kind in ('torque_bounds', 'u0_bounds', 'speed_rows', 'clearance_rows'):
        assert counts[kind] > 0, (kind, counts)


@pytest.mark.slow
def test_stage_data_equals_the_dense_matrices(prepared):
    """The KKT matrix assembled from the node blocks holds the dense H and J."""
    for law, w, lam_x, lam_g, p in prepared[::25]:
        ref = dense_reference(law, w, lam_x, lam_g, p)
        st = law.stage
        st.evaluate(w, p, lam_g)
        kkt = st.kkt
        kkt.assemble(st.data.out, np.ones(kkt.ng), np.ones(kkt.nb))
        M = ca.DM(kkt.sp, kkt.M).full()
        nw, ng = kkt.nw, kkt.ng
        scale = np.abs(ref['H']).max()
        np.testing.assert_allclose(M[:nw, :nw], ref['H'], rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(M[nw:nw + ng, :nw], ref['J'], rtol=0, atol=1e-13)
        np.testing.assert_allclose(M[:nw, nw:nw + ng], ref['J'].T, rtol=0, atol=1e-13)
        ri = st.ineq_rows
        np.testing.assert_allclose(st.g[ri], ref['g'][ri], rtol=0, atol=1e-12)


def test_minimum_criterion_is_scale_invariant():
    """A regular KKT matrix with a tiny eigenvalue from its scaling is still a minimum."""
    H = np.diag([2e5, 1.0])
    J = np.array([[3e-3, 0.0], [0.0, 1.0]])            # square: the rows fix everything
    M = np.block([[H, J.T], [J, np.zeros((2, 2))]])
    ev = np.linalg.eigvalsh(M)
    assert np.abs(ev).min() < 1e-12 * np.abs(ev).max()   # the old test called it singular
    assert minimum_type(H, J)
    assert not minimum_type(np.diag([1.0, -1.0]), np.array([[1.0, 0.0]]))   # saddle
    assert not minimum_type(H, np.array([[1.0, 1.0], [2.0, 2.0]]))         # no LICQ


# ---------------------------------------------------------------------------
# a torque-rate weight: u_{k-1} couples the stages
# ---------------------------------------------------------------------------
@pytest.fixture(scope='module')
def rate_problem():
    """Build a controller with a torque-rate weight (r_rate != 0) and its feedback law."""
    s = load_settings(CONFIG / 'default.yaml', deterministic=True, r_rate=[0.5, 0.5],
                      solve_budget=10.0, deadline=10.0)
    ctrl = MpcController(s)
    return ctrl, FeedbackLaw(ctrl.ocp)


@pytest.mark.parametrize('x', [[0.0, 0.0, 0.0, 0.0], [2.0152, -2.3113, 2.4922, -1.9412],
                               [math.pi + 0.02, -0.01, 0.05, -0.1],
                               [math.pi, 0.0, 3.5, -3.5]],
                         ids=['torque-bound', 'swing', 'holding', 'speeding'])
def test_rate_weight(rate_problem, x):
    """
    With r_rate != 0 the stage-wise solve gives the dense result.

    'speeding' starts beyond the speed limit: node 1 cannot meet it, its slack is free and
    the active speed rows are mixed rows (state and slack) there.
    """
    ctrl, law = rate_problem
    ctrl.reset()
    step = ctrl.solve(np.array(x))
    assert step.success and ctrl.solution is not None
    sol = ctrl.solution
    res = compare(law, sol.w, sol.lam_x, sol.lam_g, sol.p)
    assert res['ok'], res['why']
    assert all(v < RTOL for v in res['err'].values()), res['err']
    if x == [0.0, 0.0, 0.0, 0.0]:
        assert res['torque_bounds'] > 0
    if x[2] > 3.0:
        assert res['free_slacks'] > 0
