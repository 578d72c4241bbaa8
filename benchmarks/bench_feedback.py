# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
r"""
Feedback and preparation times of the advanced-step scheme in process (issues 13, 20).

`simulate` of seeds 0..9 per parameter file (default: far and near objects at 10 Hz, the
paper's noise) per back-end: the feedback time (measurement in, torque out: the sensitivity
or QP correction) median / p99 / max over all samples, the share of samples on each path
(the QP path split into the QP in u_0 alone, `first stage`, and HPIPM over the horizon), and
the preparation (the NLP solve for the predicted state plus the sensitivity) median / p95 /
max with its overruns (beyond 0.6 / rate_hz), and the optimiser's iterations; the
on-arrival scheme's solve time next to it, from the same run of this script.

50 Hz with the 2 s horizon (issue 20), one 60 s run from hanging (swing-up, then holding):
    python benchmarks/bench_feedback.py --configs rate_50hz --seeds 1 --duration 60 \\
        --solvers ipopt --schemes advanced-step
(config/rate_50hz.yaml compiles its functions on the first start: minutes, then cached.)
Usage: python benchmarks/bench_feedback.py [--configs default,near_obstacles] [--seeds 10]
    [--solvers ipopt,rti] [--schemes advanced-step,on-arrival] [--duration 10]
    [--start hanging|target] [--deterministic] [--estimators torque-error,plain]
    [--sensor-rates 0,20]
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.feedback.feedback_law import FeedbackLaw
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.runs.simulation import simulate
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _stats(a: np.ndarray, q: float) -> str:
    a = a[np.isfinite(a)]
    if not a.size:
        return '-'
    return f'{np.median(a):.3f} / {np.percentile(a, q):.3f} / {a.max():.3f}'


class QpMethods:
    """Count how the feedback law's QP path was answered (first stage or HPIPM), and why."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self._original = FeedbackLaw.feedback

    def __enter__(self) -> QpMethods:
        counts, original = self.counts, self._original

        def feedback(law, sens, x_hat):
            u, info = original(law, sens, x_hat)
            if info['path'] in ('qp', 'clip'):
                m = info.get('qp_method', 'hpipm') if info['path'] == 'qp' else 'clip'
                key = f'{m} ({info["reason"].split(";")[0]})'
                counts[key] = counts.get(key, 0) + 1
            return u, info

        FeedbackLaw.feedback = feedback
        return self

    def __exit__(self, *exc) -> None:
        FeedbackLaw.feedback = self._original


def _config(name: str) -> Path:
    path = Path(name)
    return path if path.suffix else ROOT / 'config' / f'{name}.yaml'


# --estimators: the default (the torque-error filter) and the plain state filter alone
ESTIMATORS = {'torque-error': {},
              'plain': {'ekf_torque_error': False, 'omega_backoff': 0.0}}


def run(cfgs: list[str], solver: str, scheme: str, seeds: range, duration: float,
        start: str, deterministic: bool = False, estimator: str = 'torque-error',
        sensor_rate: float = 0.0) -> dict:
    """All samples of the seeds x configs runs of one back-end, scheme, estimator, sensor."""
    fb, prep, iters, paths, overruns, n = [], [], [], {}, 0, 0
    with QpMethods() as qp:
        for cfg in cfgs:
            over = {'solver': solver, 'scheme': scheme, 'sensor_rate_hz': sensor_rate,
                    **ESTIMATORS[estimator]}
            if deterministic:        # no wall-time limit: how long the solves take uncut
                over['deterministic'] = True
            if start == 'target':
                over['initial_state'] = [math.pi, 0.0, 0.0, 0.0]
            s = load_settings(_config(cfg), **over)
            ctrl = MpcController(s)
            for seed in seeds:
                res = simulate(s, seed, duration, controller=ctrl)
                c = res.columns
                fb.append(np.asarray(c['feedback_ms'][:-1], float))
                prep.append(np.asarray(c['preparation_ms'][:-1], float))
                if 'iterations' in c:
                    iters.append(np.asarray(c['iterations'][:-1], float))
                for p in c['path'][:-1]:
                    paths[p] = paths.get(p, 0) + 1
                overruns += res.summary.get('preparation_overruns', 0)
                n += 1
    return {'feedback': np.concatenate(fb), 'preparation': np.concatenate(prep),
            'iterations': np.concatenate(iters) if iters else np.array([]),
            'paths': paths, 'qp': dict(qp.counts), 'overruns': overruns, 'runs': n,
            'rate': s.timing.rate_hz, 'sensor': s.sensor_rate, 'N': s.problem.horizon,
            'jit': s.optimiser.jit}


def _row(solver: str, scheme: str, estimator: str, r: dict) -> str:
    total = sum(r['paths'].values())
    paths = ', '.join(f'{k} {100 * v / total:.1f} %' for k, v in sorted(r['paths'].items()))
    qp = ', '.join(f'{k} {100 * v / total:.1f} %' for k, v in sorted(r['qp'].items())) or '-'
    adv = scheme == 'advanced-step'
    prep = _stats(r['preparation'], 95) if adv else '-'
    it = r['iterations'][np.isfinite(r['iterations'])]
    its = f'{np.median(it):.0f} / {np.percentile(it, 95):.0f} / {it.max():.0f}' if it.size \
        else '-'
    sensor = f', sensor {r["sensor"]:g} Hz' if r['sensor'] != r['rate'] else ''
    return (f'| {solver} | {scheme} | {estimator} | {r["rate"]:g} Hz{sensor}, N = {r["N"]}, '
            f'jit {r["jit"]} | '
            f'{_stats(r["feedback"], 99)} | {paths} | {qp} | {prep} | '
            f'{r["overruns"] if adv else "-"} of {total} | {its} |')


def main() -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--configs', default='default,near_obstacles',
                    help='config/ names or paths, comma separated')
    ap.add_argument('--seeds', type=int, default=10)
    ap.add_argument('--solvers', default='ipopt,rti')
    ap.add_argument('--schemes', default='advanced-step,on-arrival')
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--estimators', default='torque-error',
                    help='torque-error (the default filter and back-off), plain (the state '
                         'filter alone): e.g. torque-error,plain')
    ap.add_argument('--start', choices=('hanging', 'target'), default='hanging')
    ap.add_argument('--sensor-rates', default='0',
                    help='sensor_rate_hz values, comma separated (0: the rate_hz of the file; '
                         'e.g. 0,20: a row each with a sensor twice as fast)')
    ap.add_argument('--deterministic', action='store_true',
                    help='solves limited by iterations only (no wall-time cut): their full '
                         'times; the overruns still count preparations beyond the budget')
    args = ap.parse_args()
    seeds = range(args.seeds)
    cfgs = args.configs.split(',')
    print(f'# advanced-step feedback in process: {", ".join(cfgs)}, seeds 0..{args.seeds - 1}, '
          f'{args.duration:g} s each from {args.start}, noise std 0.25'
          f'{", deterministic (no wall-time cut)" if args.deterministic else ""} '
          f'(ms: median / p99 / max); load average '
          f'{", ".join(f"{v:.2f}" for v in os.getloadavg())}')
    print('| back-end | scheme | estimator | rate | feedback ms (median / p99 / max) | paths '
          '| QP path by | preparation ms (median / p95 / max) | overruns '
          '| iterations (median / p95 / max) |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    for solver in args.solvers.split(','):
        for scheme in args.schemes.split(','):
            for est in args.estimators.split(','):
                for sensor in (float(v) for v in args.sensor_rates.split(',')):
                    r = run(cfgs, solver, scheme, seeds, args.duration, args.start,
                            args.deterministic, est, sensor)
                    print(_row(solver, scheme, est, r), flush=True)
    print(f'(load average at the end: {", ".join(f"{v:.2f}" for v in os.getloadavg())})')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
