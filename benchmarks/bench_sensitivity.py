# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Time per sensitivity and per feedback against N: stage-wise (the default) vs dense (issue 20).

The same 2 s horizon at N = 20, 40, 100, 200 (dt = 2 s / N), far objects, the default
weights. Per N and state (a swing-up state with speed rows active, the hanging start with the
shoulder torque at its bound, a holding state) the NLP is solved tight (cold IPOPT), then at
that solution, in one run:

- preparation (FeedbackLaw.prepare: everything the feedback needs; its QP data for HPIPM are
  built only on the first HPIPM call and shown apart): `dense` (the test reference,
  test/dense_sensitivity.py: the Hessian and Jacobian dense in NLP order, LU, check rows),
  `stage` (the law: node data from one mapped CasADi call, one masked KKT pattern, sparse QR,
  S and check rows stage-wise), `stage jit` (its node functions compiled, as `jit: true`
  runs it), and the parts of `stage jit` (node data / assembly / sparse QR / the rest in
  numpy);
- the relative difference of the stage S to the dense S;
- feedback at a nearby estimate: the linear path (holding state), the QP path at the
  hanging state (the shoulder torque at its bound): the QP in u_0 alone on the
  factorisation (the default) and HPIPM over the horizon, and HPIPM's data (built once per
  prepared solution, on its first call).

CPU time of this process per call, median over repeats [ms]; wall time in brackets for the
preparations (on a shared machine the wall time also holds the other processes). One BLAS
thread (OPENBLAS_NUM_THREADS=1 unless set). The load average is printed before and after.
Usage: python benchmarks/bench_sensitivity.py [--horizons 20,40,100,200] [--repeats 20]
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
import sys
import time

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT / 'test'))  # dense_sensitivity: the test reference, not in the package

from arm2dof_mpc.config import load_settings  # noqa: E402
from arm2dof_mpc.control.feedback.feedback_law import (ActiveSet, FeedbackLaw,  # noqa: E402
                                                       WEAK_TOL)
from arm2dof_mpc.control.mpc.controller import MpcController  # noqa: E402
from arm2dof_mpc.control.solvers.nlp import NlpSolver  # noqa: E402
from dense_sensitivity import dense_prepare, dense_reference  # noqa: E402
import numpy as np  # noqa: E402

CONFIG = ROOT / 'config' / 'default.yaml'
HORIZON = 2.0  # [s]
STATES = {
    'swing': [2.0152, -2.3113, 2.4922, -1.9412],
    'hanging': [0.0, 0.0, 0.0, 0.0],
    'holding': [math.pi + 0.02, -0.01, 0.05, -0.1],
}
DX = {'holding': np.array([2e-3, -2e-3, 5e-3, 5e-3]),      # stays on the linear path
      'hanging': np.array([2e-3, -1e-3, 4e-3, 2e-3])}      # the torque bound: the QP path


def _time(fn, repeats: int) -> tuple[float, float, object]:
    """Return the medians of CPU and wall time [ms] of fn() over repeats, and its result."""
    cpu, wall, out = [], [], None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * float(np.median(cpu)), 1e3 * float(np.median(wall)), out


def _load() -> str:
    return ', '.join(f'{v:.2f}' for v in os.getloadavg())


def problem(N: int) -> dict:
    """Build the controller, a tight cold IPOPT and the two feedback laws for horizon N."""
    dt = HORIZON / N
    s = load_settings(CONFIG, horizon=N, dt=dt, rate_hz=1.0 / dt, deterministic=True,
                      solve_budget=100.0, deadline=100.0)
    ctrl = MpcController(s)
    ocp = ctrl.ocp
    return {'ctrl': ctrl, 'ocp': ocp,
            'cold': NlpSolver(ocp, 'ipopt', warm=False, tol=1e-10, max_iter=3000),
            'stage': FeedbackLaw(ocp), 'jit': FeedbackLaw(ocp, jit=True)}


def parts(law: FeedbackLaw, w, lam_x, lam_g, p, repeats: int) -> dict:
    """CPU ms of the stage path's parts: node data, assembly, sparse QR, the rest."""
    st = law.stage
    t_data, _, g = _time(lambda: st.evaluate(w, p, lam_g), repeats)
    act = ActiveSet.of(st, w, lam_x, lam_g, g, WEAK_TOL)
    a_g = np.zeros(st.ocp.ng)
    a_g[st.eq_rows] = 1.0
    a_g[st.ineq_rows[act.act_g]] = 1.0
    a_b = act.act_w[st.bounded].astype(float)
    a_b[st.b_u0] = 0.0
    t_asm, _, _ = _time(lambda: st.kkt.assemble(st.data.out, a_g, a_b), repeats)
    t_qr, _, _ = _time(lambda: st.kkt.solve(st.rhs), repeats)
    t_all, _, _ = _time(lambda: law.prepare(w, lam_x, lam_g, p), repeats)
    return {'data': t_data, 'assemble': t_asm, 'qr': t_qr,
            'rest': t_all - t_data - t_asm - t_qr}


def feedback_times(pr: dict, w, lam_x, lam_g, p, x, name: str, repeats: int) -> dict:
    """CPU ms of the feedback paths at x + DX[name] (the stage law), HPIPM and its data."""
    law = pr['stage']
    sens = law.prepare(w, lam_x, lam_g, p)
    t_fb, _, (u, info) = _time(lambda: law.feedback(sens, x + DX[name]), repeats)
    out = {'path': info['path'] + (f' ({info["qp_method"]})' if 'qp_method' in info else ''),
           'fb': t_fb}
    if name == 'hanging':
        t_data, _, _ = _time(lambda: law.qp(False).prepare(sens, sens.w, sens.lam_g, sens.p),
                             repeats)
        t_hp, _, u_hp = _time(lambda: law.solve_qp(sens, x + DX[name]), repeats)
        out.update(hpipm=t_hp, hpipm_data=t_data,
                   diff=float(np.abs(u - u_hp).max()) if u_hp is not None else math.nan)
    return out


def measure(N: int, repeats: int) -> list[dict]:
    """Return one row per state: the timings at horizon N."""
    pr = problem(N)
    ctrl, ocp = pr['ctrl'], pr['ocp']
    dense_reps = max(3, repeats * 20 // (N * 4))
    rows = []
    for name, x in STATES.items():
        x = np.array(x, float)
        p = ctrl.parameters(x)
        res = pr['cold'].solve(ctrl.cold_guess(x), p)
        if not res.success:
            rows.append({'N': N, 'state': name, 'failed': res.status})
            continue
        w, lx, lg = res.w, res.lam_x, res.lam_g
        r = {'N': N, 'state': name, 'nw': ocp.nw}
        law = pr['stage']
        r['dense'], r['dense_wall'], sens = _time(lambda: dense_prepare(law, w, lx, lg, p),
                                                  dense_reps)
        r['dense_ok'] = sens.ok
        for key in ('stage', 'jit'):
            law = pr[key]
            r[key], r[key + '_wall'], sens = _time(lambda: law.prepare(w, lx, lg, p), repeats)
            r[key + '_ok'] = sens.ok
        ref = dense_reference(pr['stage'], w, lx, lg, p)
        S = pr['jit'].prepare(w, lx, lg, p).S
        r['err'] = float(np.abs(S - ref['S']).max() / np.abs(ref['S']).max())
        r['rows'], r['fixed'] = int(ref['active_g'].sum()), int(ref['fixed_w'].sum())
        r.update(parts(pr['jit'], w, lx, lg, p, repeats))
        if name in DX:
            r.update(feedback_times(pr, w, lx, lg, p, x, name, repeats))
        rows.append(r)
    return rows


def _print_rows(rows: list[dict], summary: dict) -> None:
    for r in rows:
        if 'failed' in r:
            print(f'| {r["N"]} | {r["state"]} | NLP failed: {r["failed"]} |')
            continue
        summary.setdefault(r['N'], []).append((r['dense'], r['stage'], r['jit'], r['qr']))
        print(f'| {r["N"]} | {r["state"]} | {r["nw"]} | {r["rows"]} / {r["fixed"]} | '
              f'{r["dense"]:.2f} [{r["dense_wall"]:.2f}] | {r["stage"]:.2f} '
              f'[{r["stage_wall"]:.2f}] | {r["jit"]:.2f} [{r["jit_wall"]:.2f}] | '
              f'{r["data"]:.2f} / {r["assemble"]:.2f} / {r["qr"]:.2f} / {r["rest"]:.2f} | '
              f'{r["dense"] / r["jit"]:.0f} | {r["err"]:.1e} |',
              flush=True)


def main() -> int:
    """Print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--horizons', default='20,40,100,200')
    ap.add_argument('--repeats', type=int, default=20)
    args = ap.parse_args()
    horizons = [int(n) for n in args.horizons.split(',')]
    print(f'# sensitivity: stage-wise vs dense, {HORIZON:g} s horizon, dt = {HORIZON:g} s / N, '
          f'far objects; OPENBLAS_NUM_THREADS={os.environ.get("OPENBLAS_NUM_THREADS")}; CPU ms '
          f'per call, median over repeats [wall ms]; load average {_load()}')
    print('| N | state | nw | active rows / fixed | dense | stage | stage jit | stage jit: '
          'node data / assembly / QR / rest | dense / stage jit | S rel. diff |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    summary: dict = {}
    all_rows = []
    for N in horizons:
        rows = measure(N, args.repeats)
        all_rows += rows
        _print_rows(rows, summary)
    print(f'(load average at the end: {_load()})\n')
    print('# feedback (stage law, CPU ms per call): the linear path at the holding state, the QP '
          'path at the hanging state (u_0 at a torque bound)')
    print('| N | holding: path | ms | hanging: path | ms | HPIPM QP instead | HPIPM data '
          '(once per preparation) | QP in u_0 - HPIPM (Gauss-Newton) [N m] |')
    print('|---|---|---|---|---|---|---|---|')
    for N in horizons:
        h = next((r for r in all_rows if r['N'] == N and r['state'] == 'holding'), {})
        q = next((r for r in all_rows if r['N'] == N and r['state'] == 'hanging'), {})
        if 'fb' in h and 'fb' in q:
            print(f'| {N} | {h["path"]} | {h["fb"]:.3f} | {q["path"]} | {q["fb"]:.3f} | '
                  f'{q["hpipm"]:.2f} | {q["hpipm_data"]:.2f} | {q["diff"]:.1e} |')
    print('\n# growth (mean over the states): time / time at the first N, against N / N_0')
    print('| N | N / N_0 | dense | stage | stage jit | sparse QR |')
    print('|---|---|---|---|---|---|')
    n0 = min(summary)
    base = np.mean(summary[n0], axis=0)
    for N in sorted(summary):
        m = np.mean(summary[N], axis=0) / base
        print(f'| {N} | {N / n0:.0f} | ' + ' | '.join(f'{v:.1f}' for v in m) + ' |')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
