# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Where the advanced-step preparation's time goes at 50 Hz with the 2 s horizon (issue 20).

config/rate_50hz.yaml (N = 100, dt = 0.02 s), `simulate` from hanging (swing-up, then
holding) with deterministic solves (limited by iterations, not cut by the 12 ms budget, so
that every preparation shows its full cost), per optimiser variant: `exact` (IPOPT, exact
Hessian: what `hessian: auto` takes at N = 100), `gauss-newton` (IPOPT with the constant cost
Hessian, the rescue to the exact one after 15 iterations), each interpreted or compiled
(`jit`), and `fatrop` (the structure-exploiting interior point method, for scale). Per
preparation: the warm solve's iterations and wall time, split into the CasADi function
evaluations IPOPT reports and the rest (its linear solver MUMPS and its own work), and the
feedback law's sensitivity. A compiled variant needs its functions in the jit cache
(compiled on the first use: 10-15 minutes per solver at N = 100 on the 2-core machine).
`sqp` is the configuration itself (the converged SQP, compiled per node: the feedback law's
sensitivity from its last HPIPM factorisation), `sqp-kkt` the same with the sensitivity from
the stage-wise KKT system of the exact Hessian (what IPOPT's solutions get).
Wall times on a shared machine: the load average is printed.
Usage: python benchmarks/bench_preparation.py [--duration 6] [--variants exact,exact-jit,...]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import time

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.feedback.feedback_law import FeedbackLaw
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.solvers import nlp as nlp_module, rti
from arm2dof_mpc.runs.simulation import simulate
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'rate_50hz.yaml'
VARIANTS = {'exact': {'hessian': 'exact', 'jit': False},
            'exact-jit': {'hessian': 'exact', 'jit': True},
            'gauss-newton': {'hessian': 'gauss-newton', 'jit': False},
            'gauss-newton-jit': {'hessian': 'gauss-newton', 'jit': True},
            'fatrop': {'solver': 'fatrop', 'jit': False},
            'sqp': {}, 'sqp-kkt': {'kkt': True}}
EVALS = ('t_wall_nlp_f', 't_wall_nlp_g', 't_wall_nlp_grad_f', 't_wall_nlp_jac_g',
         't_wall_nlp_hess_l')


class Recorder:
    """Record every NLP solve's statistics and every sensitivity's time while inside."""

    def __init__(self, kkt: bool = False) -> None:
        self.solves: list[dict] = []
        self.sens: list[float] = []
        self.kkt = kkt      # the SQP's factorisations refused: the KKT way

    def __enter__(self) -> Recorder:
        self._solve, self._prepare = nlp_module.NlpSolver.solve, FeedbackLaw.prepare
        self._sqp, self._valid = rti.RtiSolver.solve, rti.QpFactorisation.valid
        solve, prepare, sqp, rec = self._solve, self._prepare, self._sqp, self

        def recorded_solve(solver, *a, **k):
            res = solve(solver, *a, **k)
            st = solver.solver.stats()
            rec.solves.append({'iter': res.iterations, 'wall': 1e3 * res.wall_s,
                               'evals': 1e3 * sum(float(st.get(e, 0.0)) for e in EVALS)})
            return res

        def recorded_sqp(solver, *a, **k):
            res = sqp(solver, *a, **k)
            rec.solves.append({'iter': res.iterations, 'wall': 1e3 * res.wall_s,
                               'evals': np.nan})
            return res

        def recorded_prepare(law, *a, **k):
            sens = prepare(law, *a, **k)
            rec.sens.append(1e3 * sens.t_s)
            return sens

        nlp_module.NlpSolver.solve = recorded_solve
        rti.RtiSolver.solve = recorded_sqp
        FeedbackLaw.prepare = recorded_prepare
        if self.kkt:
            rti.QpFactorisation.valid = lambda fac: False
        return self

    def __exit__(self, *exc) -> None:
        nlp_module.NlpSolver.solve, FeedbackLaw.prepare = self._solve, self._prepare
        rti.RtiSolver.solve, rti.QpFactorisation.valid = self._sqp, self._valid


def measure(name: str, duration: float, seed: int) -> dict:
    """Run one variant; return its preparations' figures."""
    over = dict(VARIANTS[name])
    kkt = over.pop('kkt', False)
    s = load_settings(CONFIG, deterministic=True, **over)
    with Recorder(kkt) as rec:
        t0 = time.perf_counter()
        ctrl = MpcController(s)
        t_build = time.perf_counter() - t0
        n0 = len(rec.solves)
        res = simulate(s, seed, duration, controller=ctrl)
    prep = np.asarray(res.columns['preparation_ms'][:-1], float)
    prep = prep[np.isfinite(prep)]
    solves = rec.solves[n0:]
    it = np.array([r['iter'] for r in solves], float)
    wall = np.array([r['wall'] for r in solves])
    ev = np.array([r['evals'] for r in solves])
    per = np.maximum(it, 1)
    return {'name': name, 'build': t_build, 'prep': prep, 'iter': it, 'wall': wall,
            'eval_it': ev / per, 'rest_it': (wall - ev) / per,
            'sens': np.array(rec.sens[-len(prep):]) if rec.sens else np.array([]),
            'overruns': int(np.sum(prep > 1e3 * s.preparation_time)), 'n': prep.size,
            'budget': 1e3 * s.preparation_time, 'reach': res.summary.get('reach_time_s'),
            'held': res.summary.get('held')}


def _q(a: np.ndarray, *qs) -> str:
    a = a[np.isfinite(a)]
    if not a.size:
        return '-'
    return ' / '.join(f'{np.percentile(a, q):.2f}' for q in qs)


def main() -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--duration', type=float, default=6.0)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--variants', default='sqp,sqp-kkt,exact,gauss-newton,fatrop')
    args = ap.parse_args()
    load = ', '.join(f'{v:.2f}' for v in os.getloadavg())
    print(f'# preparation at 50 Hz, N = 100 ({CONFIG.name}), {args.duration:g} s from hanging, '
          f'seed {args.seed}, deterministic solves; wall ms median / p95 (p50 / p95 / max for '
          f'the preparation); load average {load}')
    print('| variant | preparation (solve + sensitivity) | > budget | solve | iterations '
          '| per iteration: function evaluations | per iteration: linear solver + IPOPT | '
          'sensitivity | reach s, held |')
    print('|---|---|---|---|---|---|---|---|---|')
    for name in args.variants.split(','):
        r = measure(name, args.duration, args.seed)
        print(f'| {name} | {_q(r["prep"], 50, 95, 100)} | {r["overruns"]} of {r["n"]} '
              f'(> {r["budget"]:g} ms) | {_q(r["wall"], 50, 95)} | {_q(r["iter"], 50, 95)} | '
              f'{_q(r["eval_it"], 50, 95)} | {_q(r["rest_it"], 50, 95)} | '
              f'{_q(r["sens"], 50, 95)} | {r["reach"]}, {r["held"]} |', flush=True)
    print(f'(load average at the end: {", ".join(f"{v:.2f}" for v in os.getloadavg())})')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
