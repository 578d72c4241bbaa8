# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Solver back-ends: each controls the arm, RTI agrees with IPOPT and fails honestly."""

import math
from pathlib import Path

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.problem.parameters import ProblemParameters
from arm2dof_mpc.control.problem.transcription import MultipleShooting, OcpDims
from arm2dof_mpc.control.solvers import jit_cache
from arm2dof_mpc.control.solvers.factory import make_solver
from arm2dof_mpc.control.solvers.nlp import FatropOrder, NlpSolver, RescuedSolver
from arm2dof_mpc.control.solvers.rti import RtiSolver
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.simulation import simulate
from conftest import CONVERGED
import numpy as np
import pytest

CONFIG = Path(__file__).resolve().parents[1] / 'config'
# the solver checks run on the paper's weights (no weight schedule: one NLP per run)
NEAR = CONFIG / 'paper_near_obstacles.yaml'
FAR = CONFIG / 'paper.yaml'
NOISE_FREE = {'noise_std': [0.0] * 4}


def _mpc_ocp(cfg):
    """Return the settings of `cfg` and the MPC transcription (every link-2 point)."""
    s = load_settings(cfg)
    dims = OcpDims(N=s.problem.horizon, dt=s.problem.dt, n_obstacles=len(s.problem.obstacle_r),
                   link_points=s.problem.link_points, rk4_steps=s.problem.rk4_steps)
    return s, MultipleShooting(arm_params(s.arm), dims, s.problem.tau_max)


@pytest.fixture(scope='module')
def near_ocp():
    """Build the MPC transcription of the near-object case (with its settings)."""
    return _mpc_ocp(NEAR)


def ocp_clearances(s, x):
    """Return link 2's clearances to the objects at the MPC's points in state x."""
    obstacles = list(zip(s.problem.obstacle_x, s.problem.obstacle_y, s.problem.obstacle_r))
    return model.clearances(x[0], x[1], arm_params(s.arm), obstacles, s.problem.link_points, np)


def _parameters(s, ocp, x, r_rate=(0.0, 0.0)):
    return ocp.parameters(ProblemParameters(
        x_init=x, x_target=s.xf, obstacles=s.obstacles, Q=s.problem.q_diag, R=s.problem.r_diag,
        obstacle_margin=s.problem.obstacle_margin, omega_limit=s.problem.omega_max,
        slack_weight=s.problem.slack_weight, r_rate=np.asarray(r_rate, float)))


@pytest.fixture(scope='module')
def far_ocp():
    """Build the MPC transcription of the far-object case (with its settings)."""
    return _mpc_ocp(FAR)


@pytest.mark.slow
@pytest.mark.parametrize('solver', ['ipopt', 'fatrop', 'rti', 'sqp'])
def test_backend_swings_up_without_noise(solver):
    """Each back-end takes the noise-free arm to the target, clear of the near objects."""
    # deterministic: iteration limits only, so a loaded machine cannot cut a solve short
    s = load_settings(NEAR, solver=solver, deterministic=True, **NOISE_FREE)
    res = simulate(s, 0, 4.0)
    m = res.summary
    assert m['success'], m
    assert m['reach_time_s'] < 3.5
    assert m['rms_error_after_reach_rad'] < 0.05
    assert m['min_clearance_m'] > 0.0
    assert m['max_abs_tau'] <= s.problem.tau_max + 1e-9
    # every solve converged: IPOPT may stop at its acceptable level (seen on a loaded fresh
    # clone: a rescued solve), RTI takes its one step per sample. FATROP (no rescue) may run
    # into its iteration limit in the first samples, while the torque-error estimate settles
    # from its prior: each such solve is a fallback to the previous plan, none later
    status = list(res.columns['solver_status'][:-1])
    t = np.asarray(res.columns['t'][:-1], float)
    late = {st for st, tk in zip(status, t) if solver != 'fatrop' or tk > 0.5}
    assert late <= {*CONVERGED, 'rti_step'}, status
    assert m['solver_failures'] == m['fallbacks'] <= (2 if solver == 'fatrop' else 0)


def test_unknown_backend_is_a_config_error_naming_solver(default_config, near_ocp):
    """An unknown back-end stops at start-up with a message naming `solver`."""
    with pytest.raises(ConfigError, match='solver'):
        load_settings(default_config, solver='snopt')
    with pytest.raises(ConfigError, match=r"solver = 'snopt'.*ipopt, fatrop, rti, sqp"):
        make_solver(near_ocp[1], 'snopt')


@pytest.mark.slow
def test_rti_cold_sqp_matches_ipopt(far_ocp, near_ocp):
    """
    Converge from the hanging arm to IPOPT's solution with RTI's cold SQP (far objects).

    Near the objects the two can end in different local minima (from the hanging arm: two of
    nearly the same cost, 2e-5 apart, whose plans differ by up to 9 N m late in the horizon):
    RTI's must then be a local minimum itself (IPOPT started there stays) and as good.
    """
    s, ocp = near_ocp
    p = _parameters(s, ocp, s.x0)
    X = np.tile(s.x0, (ocp.dims.N + 1, 1))
    w0 = ocp.pack(X, np.zeros((ocp.dims.N, 2)), np.zeros(ocp.dims.N + 1))
    ref = NlpSolver(ocp, 'ipopt', warm=False, max_iter=500).solve(w0, p)
    res = RtiSolver(ocp, warm=False, max_iter=200).solve(w0, p)
    assert ref.success and res.success
    assert res.max_infeasibility < 1e-6
    assert res.cost <= ref.cost * (1 + 1e-4)
    stay = NlpSolver(ocp, 'ipopt', warm=False, tol=1e-10, max_iter=500).solve(res.w, p)
    assert stay.success and stay.cost == pytest.approx(res.cost, rel=1e-6)
    assert np.max(np.abs(ocp.unpack(stay.w)[1] - ocp.unpack(res.w)[1])) < 1e-3
    s, ocp = far_ocp
    p = _parameters(s, ocp, s.x0)
    X = np.tile(s.x0, (ocp.dims.N + 1, 1))
    w0 = ocp.pack(X, np.zeros((ocp.dims.N, 2)), np.zeros(ocp.dims.N + 1))
    ref = NlpSolver(ocp, 'ipopt', warm=False, max_iter=500).solve(w0, p)
    res = RtiSolver(ocp, warm=False, max_iter=200).solve(w0, p)
    assert ref.success and res.success
    assert res.status in CONVERGED
    assert res.cost == pytest.approx(ref.cost, rel=1e-6)
    # the states and the torque applied agree closely; the torques at the horizon's end,
    # where the cost is flattest, to 2e-3 N m (Gauss-Newton SQP stopped at its acceptable
    # level: 1.1e-3 at node 18 of 20, the cost 1e-7 apart)
    (X, U, _), (X_ref, U_ref, _) = ocp.unpack(res.w), ocp.unpack(ref.w)
    assert np.max(np.abs(X - X_ref)) < 1e-4 and np.max(np.abs(U[0] - U_ref[0])) < 1e-4
    assert np.max(np.abs(U - U_ref)) < 2e-3
    assert res.max_infeasibility < 1e-6


def _closed_loop_problems():
    """Return the warm-started IPOPT problems of noisy closed loops: far, near, holding."""
    problems = []
    original = RescuedSolver.solve

    def record(self, w0, p, lam_x0=None, lam_g0=None):
        if lam_g0 is not None:
            problems.append((self.ocp, *(np.array(a, float) for a in (w0, p, lam_x0, lam_g0))))
        return original(self, w0, p, lam_x0, lam_g0)

    runs = [(FAR, {}, 3), (NEAR, {}, 3), (FAR, {'start': 'target'}, 3), (NEAR, {}, 4)]
    try:
        RescuedSolver.solve = record
        for cfg, extra, seed in runs:
            s = load_settings(cfg, deterministic=True, scheme='on-arrival', estimator='ekf',
                              hessian='gauss-newton')
            if extra:
                s = load_settings(cfg, deterministic=True, scheme='on-arrival',
                                  estimator='ekf', hessian='gauss-newton',
                                  initial_state=list(s.xf))
            simulate(s, seed, 5.0)
    finally:
        RescuedSolver.solve = original
    return problems


def _same_solution(ocp, ref, res):
    """u_0 within 1e-4 N m, the costs within 1e-5 relative (+ the slacks' share)."""
    du0 = np.max(np.abs(ocp.unpack(ref.w)[1][0] - ocp.unpack(res.w)[1][0]))
    # HPIPM leaves the slacks some 1e-7 inside their bound 0 (its interior-point
    # tolerance), 40 of them under the L1 weight 1e4: up to 0.004 of cost
    return du0 < 1e-4 and abs(res.cost - ref.cost) <= 1e-5 * ref.cost + 5e-3


@pytest.mark.slow
def test_sqp_finds_ipopts_solution_on_closed_loop_problems():
    """
    `solver: sqp` and IPOPT from the same warm starts of noisy closed loops: the same torque.

    Both at a tight tolerance (1e-8), 200 problems (far, near, holding). Where both converge
    (at least 98 % of them) the applied torque u_0 agrees within 1e-4 N m and the costs
    within 1e-5 relative (+ the slacks' share, below). Near the objects the two may end in
    different local minima from the same start (seen: 3 of 200, 3e-5 to 6e-3 apart in
    cost): there the SQP's point must be a minimum IPOPT keeps when started on it with its
    multipliers. The rest of the plan may differ by some 0.01 N m late in the horizon where
    the cost is flat (Gauss-Newton converges linearly there).
    """
    problems = _closed_loop_problems()
    assert len(problems) >= 200
    solvers, both, other_minimum = {}, 0, 0
    for ocp, w0, p, lam_x, lam_g in problems:
        if id(ocp) not in solvers:
            solvers[id(ocp)] = (NlpSolver(ocp, 'ipopt', warm=True, tol=1e-8, max_iter=500),
                                RtiSolver(ocp, converge=True, tol=1e-8, max_iter=500))
        ipopt, sqp = solvers[id(ocp)]
        ref, res = ipopt.solve(w0, p, lam_x, lam_g), sqp.solve(w0, p, lam_x, lam_g)
        if not (ref.success and res.success):
            continue
        both += 1
        if not _same_solution(ocp, ref, res):
            other_minimum += 1
            ref = ipopt.solve(res.w, p, res.lam_x, res.lam_g)   # a minimum: IPOPT stays
            assert ref.success and _same_solution(ocp, ref, res)
    assert both >= 0.98 * len(problems), both
    assert other_minimum <= 0.02 * len(problems), other_minimum


@pytest.mark.parametrize('hessian', ['gauss-newton', 'exact'])
@pytest.mark.parametrize('rate', [False, True])
def test_per_node_functions_give_the_flat_qp_data(far_ocp, near_ocp, rate, hessian):
    """The compiled path's per-node QP data equal the flat transcription's at random points."""
    import casadi as ca
    from arm2dof_mpc.control.problem.structured import stage_functions
    from arm2dof_mpc.control.solvers.rti import StageQp
    rng = np.random.default_rng(4)
    for _, ocp in (far_ocp, near_ocp):
        flat = StageQp(ocp, rate, hessian, 'hpipm', {}, False)
        lin, fc, H_sp, J_sp = stage_functions(flat, hessian)
        for _ in range(3):
            args = (rng.normal(size=flat.nz), rng.normal(size=ocp.n_p),
                    rng.normal(size=flat.nc))
            H, g, J, c, f = flat.qp_fn(*args)
            h2, g2, j2, c2, f2 = lin(*args)
            assert np.allclose(ca.DM(H_sp, h2).full(), H.full(), rtol=1e-12, atol=1e-9)
            assert np.allclose(ca.DM(J_sp, j2).full(), J.full(), rtol=1e-12, atol=1e-9)
            for a, b in ((g2, g), (c2, c), (f2, f)):
                assert np.allclose(a.full(), b.full(), rtol=1e-12, atol=1e-9)
            f3, c3 = fc(*args[:2])
            assert np.allclose(f3.full(), f.full(), rtol=1e-12) and np.allclose(
                c3.full(), c.full(), atol=1e-9)


def test_sqp_cut_by_its_budget_keeps_a_warm_iterate_and_fails_a_cold_one(near_ocp,
                                                                         monkeypatch):
    """A wall-time cut: the warm SQP's iterate is a usable plan, a cold one's is not."""
    import itertools
    from arm2dof_mpc.control.solvers import rti
    s, ocp = near_ocp
    x1 = np.asarray(s.x0, float) + np.array([0.05, -0.05, 0.1, 0.0])
    w0 = ocp.pack(np.tile(s.x0, (ocp.dims.N + 1, 1)), np.zeros((ocp.dims.N, 2)),
                  np.zeros(ocp.dims.N + 1))
    ref = RtiSolver(ocp, warm=False, max_iter=200).solve(w0, _parameters(s, ocp, s.x0))
    assert ref.success
    w, lam_x, lam_g = ocp.shift(ref.w, ref.lam_x, ref.lam_g)
    p = _parameters(s, ocp, x1)
    clock = itertools.count()          # every reading of the clock is 1 ms later
    monkeypatch.setattr(rti.time, 'perf_counter', lambda: next(clock) * 1e-3)
    solver = RtiSolver(ocp, converge=True, max_wall_time=0.0105, tol=1e-14, max_iter=1000)
    warm = solver.solve(w, p, lam_x, lam_g)
    assert warm.status == 'sqp_truncated' and warm.success and warm.iterations >= 1
    # rows violated less than the start's (x_0 moved by up to 0.1 from the shifted plan's)
    assert warm.max_infeasibility < 0.1
    assert np.all(np.abs(ocp.unpack(warm.w)[1]) <= ocp.tau_max * (1 + 1e-9))
    cold = solver.solve(w0, p)
    assert cold.status == 'Maximum_WallTime_Exceeded' and not cold.success


def test_rti_rate_weight_matches_ipopt(near_ocp):
    """With a torque-rate weight (the stage-coupling term) RTI still finds IPOPT's optimum."""
    s, ocp = near_ocp
    p = _parameters(s, ocp, np.array([0.3, -0.2, 0.5, 0.1]), r_rate=(1.0, 0.5))
    w0 = ocp.guess_from_rollout(p[:4], np.zeros((ocp.dims.N, 2)))
    ref = NlpSolver(ocp, 'ipopt', warm=False, max_iter=500).solve(w0, p)
    res = RtiSolver(ocp, warm=False, max_iter=200).solve(w0, p)
    assert ref.success and res.success
    assert res.cost == pytest.approx(ref.cost, rel=1e-6)


def test_rti_warm_step_is_one_iteration(near_ocp):
    """Given multipliers, a warm RtiSolver takes exactly one SQP step."""
    s, ocp = near_ocp
    p = _parameters(s, ocp, s.x0)
    cold = RtiSolver(ocp, warm=False).solve(ocp.guess_from_rollout(s.x0, np.zeros((20, 2))), p)
    w, lx, lg = ocp.shift(cold.w, cold.lam_x, cold.lam_g)
    x1 = w[ocp.x_index[0]] + 0.01
    w[ocp.x_index[0]] = x1
    res = RtiSolver(ocp).solve(w, _parameters(s, ocp, x1), lx, lg)
    assert res.success and res.iterations == 1 and res.status == 'rti_step'
    assert np.all(np.isfinite(res.w)) and math.isfinite(res.cost)
    U = ocp.unpack(res.w)[1]
    assert np.max(np.abs(U)) <= s.problem.tau_max + 1e-9


def test_rti_qp_failure_is_reported_and_controller_falls_back():
    """A QP stopped after one interior-point iteration: success False, MpcController falls back."""
    s = load_settings(NEAR, solver='rti')
    mpc = MpcController(s)
    broken = RtiSolver(mpc.ocp, qp_options={'iter_max': 1})
    w, lx, lg = mpc.starts.initial
    res = broken.solve(w, mpc.parameters(s.x0), lx, lg)
    assert not res.success
    assert res.status.startswith('QP failed')
    mpc.solve(s.x0)                 # one good step: a plan to fall back on
    mpc.solvers.warm = mpc.solvers.cold = broken
    step = mpc.solve(s.x0)
    assert step.fallback and not step.success
    assert step.status.startswith('QP failed')
    assert np.all(np.isfinite(step.u)) and np.all(np.abs(step.u) <= s.problem.tau_max)


def test_rti_non_finite_input_fails_cleanly(near_ocp):
    """A NaN in the guess gives success False and no exception."""
    s, ocp = near_ocp
    w = np.full(ocp.nw, np.nan)
    res = RtiSolver(ocp).solve(w, _parameters(s, ocp, s.x0))
    assert not res.success


def test_fatrop_order_round_trip(near_ocp):
    """Map FATROP's constraint order and sign back to the transcription's exactly."""
    _, ocp = near_ocp
    order = FatropOrder(ocp)
    v = np.arange(ocp.ng, dtype=float) + 1.0
    assert np.array_equal(order.from_fatrop(order.to_fatrop(v)), v)
    lo, hi = order.bounds(ocp.lbg, ocp.ubg)
    assert np.all(lo <= hi)
    assert sorted(order.perm.tolist()) == list(range(ocp.ng))


def test_jit_without_compiler_runs_interpreted_with_one_warning(monkeypatch, tmp_path, capfd,
                                                                near_ocp):
    """No C compiler on PATH: jit runs interpreted, one warning line, the same solution."""
    monkeypatch.setenv('ARM2DOF_MPC_CACHE', str(tmp_path))   # nothing compiled yet
    monkeypatch.setattr(jit_cache.shutil, 'which', lambda name: None)
    monkeypatch.setattr(jit_cache, '_WARNED', False)
    s, ocp = near_ocp
    p = _parameters(s, ocp, s.x0)
    w0 = ocp.pack(np.tile(s.x0, (ocp.dims.N + 1, 1)), np.zeros((ocp.dims.N, 2)),
                  np.zeros(ocp.dims.N + 1))
    results = [NlpSolver(ocp, 'ipopt', warm=False, jit=True).solve(w0, p),
               RtiSolver(ocp, warm=False, jit=True, max_iter=200).solve(w0, p)]
    reference = NlpSolver(ocp, 'ipopt', warm=False).solve(w0, p)
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if 'no C compiler' in ln]
    assert len(lines) == 1 and 'warning' in lines[0] and 'interpreted' in lines[0], err
    assert all(r.success for r in results)
    assert results[0].cost == pytest.approx(reference.cost, rel=1e-9)
    assert not list(tmp_path.glob('*.casadi'))      # nothing compiled, nothing cached


def test_jit_cache_compiles_once(tmp_path, monkeypatch):
    """A compiled function is stored once and loaded afterwards (same values)."""
    import casadi as ca
    try:
        jit_cache.compiler()
    except ConfigError:
        pytest.skip('no C compiler')
    monkeypatch.setenv('ARM2DOF_MPC_CACHE', str(tmp_path))
    x = ca.SX.sym('x', 2)
    f = ca.Function('square_sum', [x], [ca.sumsqr(x)])
    a = jit_cache.function(f)
    files = list(tmp_path.glob('square_sum-*.casadi'))
    assert len(files) == 1
    b = jit_cache.function(f)
    assert float(a([1.0, 2.0])) == float(b([1.0, 2.0])) == 5.0
    assert list(tmp_path.glob('square_sum-*.casadi')) == files


def test_left_out_points_never_come_near_an_object():
    """reachable_points keeps every point that any pose brings within the margin."""
    from arm2dof_mpc import model
    from arm2dof_mpc.control.problem.transcription import reachable_points

    rng = np.random.default_rng(3)
    angles = rng.uniform(-math.pi, math.pi, (20000, 2))
    for cfg, expect_kept in ((FAR, ((5,), (5,))), (NEAR, ((3, 4, 5), (3, 4, 5)))):
        s = load_settings(cfg)
        kept = reachable_points(arm_params(s.arm), s.obstacles, s.problem.obstacle_margin,
                                s.problem.link_points)
        assert kept == expect_kept
        c = np.array(model.clearances(angles[:, 0], angles[:, 1], arm_params(s.arm), s.obstacles,
                                      s.problem.link_points))  # rows object-major, point-minor
        for j in range(len(s.problem.obstacle_r)):
            for i in range(s.problem.link_points + 1):
                if i not in kept[j]:
                    assert c[j * (s.problem.link_points + 1) + i].min() > s.problem.obstacle_margin
    # an object right at the shoulder is within reach of every point
    s = load_settings(FAR)
    assert reachable_points(arm_params(s.arm), [[0.0, 1.0, 0.3], [1.75, -1.75, 0.5]], 0.1,
                            5)[0] == (
        0, 1, 2, 3, 4, 5)


@pytest.mark.slow
@pytest.mark.parametrize('cfg', [FAR, NEAR])
def test_problem_without_unreachable_points_has_the_same_solution(cfg):
    """The MPC's smaller NLP (left-out points) gives the full NLP's plan, with fewer rows."""
    s = load_settings(cfg)
    mpc = MpcController(s)
    full = mpc.variants.get(mpc.variants.all_points).ocp
    assert mpc.ocp.ng < full.ng
    x = np.array([1.2, -0.6, 2.0, -1.0])
    w0 = mpc.cold_guess(x)
    Q, R = mpc.schedule.weights()
    plans = []
    for ocp in (mpc.ocp, full):
        p = ocp.parameters(mpc.problem.replace(x_init=x, Q=Q, R=R))
        res = make_solver(ocp, 'ipopt', warm=False, tol=1e-9, max_iter=500).solve(w0, p)
        assert res.success, res.status
        plans.append(ocp.unpack(res.w)[1])
    assert np.allclose(plans[0], plans[1], atol=1e-4)


@pytest.mark.slow
def test_gauss_newton_hessian_converges_to_the_exact_hessian_solution(near_ocp):
    """
    Warm-started as in the loop, IPOPT with the cost Hessian only reaches the exact one's plan.

    The state is a noise-free swing-up's where link 2 comes to the object's margin (the
    clearance rows active); the warm start is the plan of the sample before, shifted. (From
    a cold guess near the objects the two Hessians can end in different local minima: cold
    starts use the exact Hessian.)
    """
    s, ocp = near_ocp
    run = simulate(load_settings(NEAR, deterministic=True, **NOISE_FREE), 0, 2.0).columns
    X = np.column_stack([np.asarray(run[c], float)
                         for c in ('theta1', 'theta2', 'omega1', 'omega2')])
    clear = np.array([min(ocp_clearances(s, x)) for x in X])
    k = int(np.argmin(clear))
    assert clear[k] == pytest.approx(s.problem.obstacle_margin, abs=1e-3)   # on the margin
    before = NlpSolver(ocp, 'ipopt', warm=False, tol=1e-8, max_iter=500).solve(
        MpcController(s).cold_guess(X[k - 1]), _parameters(s, ocp, X[k - 1]))
    assert before.success, before.status
    w0 = ocp.shift(before.w)[0]
    p = _parameters(s, ocp, X[k])
    plans = {}
    for hessian in ('exact', 'gauss-newton'):
        res = NlpSolver(ocp, 'ipopt', warm=False, tol=1e-8, max_iter=500,
                        hessian=hessian).solve(w0, p)
        assert res.success, (hessian, res.status)
        plans[hessian] = (ocp.unpack(res.w)[1], res.cost)
    assert np.allclose(plans['exact'][0], plans['gauss-newton'][0], atol=1e-4)
    assert plans['exact'][1] == pytest.approx(plans['gauss-newton'][1], rel=1e-6)
    with pytest.raises(ConfigError, match='hessian'):
        NlpSolver(ocp, 'ipopt', hessian='bfgs')
    # auto: Gauss-Newton on short horizons only (it converges slowly on long ones)
    assert load_settings(FAR).warm_hessian == 'gauss-newton'
    assert load_settings(FAR, horizon=80).warm_hessian == 'exact'
    assert load_settings(FAR, horizon=80, hessian='gauss-newton').warm_hessian == 'gauss-newton'


@pytest.mark.slow
def test_rescued_solver_hands_a_failed_fast_solve_to_the_robust_one(near_ocp):
    """A Gauss-Newton solve cut short is continued with the exact Hessian."""
    from arm2dof_mpc.control.solvers.nlp import RescuedSolver

    s, ocp = near_ocp
    x = np.array([2.6, -0.9, 1.5, 2.0])
    guess = MpcController(s).cold_guess(x)
    p = _parameters(s, ocp, x)
    fast = NlpSolver(ocp, 'ipopt', warm=False, max_iter=1, hessian='gauss-newton')
    rescued = RescuedSolver(fast, NlpSolver(ocp, 'ipopt', warm=False, max_iter=500))
    res = rescued.solve(guess, p)
    assert res.success, res.status
    assert rescued.rescues == 1
    assert res.iterations > 1
    # a fast solve that converges is the answer as it is
    easy = RescuedSolver(NlpSolver(ocp, 'ipopt', warm=False, max_iter=500,
                                   hessian='gauss-newton'), fast)
    assert easy.solve(guess, p).success
    assert easy.rescues == 0
