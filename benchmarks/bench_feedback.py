# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Feedback and preparation times of the advanced-step scheme in process (issue 13).

`simulate` of seeds 0..9 (far and near objects, the paper's noise) per back-end: the
feedback time (measurement in, torque out: the sensitivity or QP correction) median / p99 /
max over all samples, the share of samples on each path, and the preparation (the NLP solve
for the predicted state plus the sensitivity) median / p95 / max with its overruns; the
on-arrival scheme's solve time next to it, from the same run of this script.
Usage: python benchmarks/bench_feedback.py [--seeds 10] [--solvers ipopt,rti] [--duration 10]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.mpc import MpcController
from arm2dof_mpc.runs.simulation import simulate
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {'far': ROOT / 'config' / 'default.yaml',
           'near': ROOT / 'config' / 'near_obstacles.yaml'}


def _stats(a: np.ndarray, q: float) -> str:
    a = a[np.isfinite(a)]
    if not a.size:
        return '-'
    return f'{np.median(a):.3f} / {np.percentile(a, q):.3f} / {a.max():.3f}'


def run(solver: str, scheme: str, seeds: range, duration: float) -> dict:
    """All samples of the seeds x {far, near} runs of one back-end and scheme."""
    fb, prep, paths, overruns, n = [], [], {}, 0, 0
    for case, cfg in CONFIGS.items():
        s = load_settings(cfg, solver=solver, scheme=scheme)
        ctrl = MpcController(s)
        for seed in seeds:
            res = simulate(s, seed, duration, controller=ctrl)
            fb.append(np.asarray(res.columns['feedback_ms'][:-1], float))
            prep.append(np.asarray(res.columns['preparation_ms'][:-1], float))
            for p in res.columns['path'][:-1]:
                paths[p] = paths.get(p, 0) + 1
            overruns += res.summary.get('preparation_overruns', 0)
            n += 1
    return {'feedback': np.concatenate(fb), 'preparation': np.concatenate(prep),
            'paths': paths, 'overruns': overruns, 'runs': n}


def main() -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--seeds', type=int, default=10)
    ap.add_argument('--solvers', default='ipopt,rti')
    ap.add_argument('--duration', type=float, default=10.0)
    args = ap.parse_args()
    seeds = range(args.seeds)
    print(f'# advanced-step feedback in process: seeds 0..{args.seeds - 1} x far/near, '
          f'{args.duration:g} s each, default weights, noise std 0.25 (ms: median / p99 / max)')
    print('| back-end | scheme | feedback ms (median / p99 / max) | paths | preparation ms '
          '(median / p95 / max) | overruns |')
    print('|---|---|---|---|---|---|')
    for solver in args.solvers.split(','):
        for scheme in ('advanced-step', 'on-arrival'):
            r = run(solver, scheme, seeds, args.duration)
            total = sum(r['paths'].values())
            paths = ', '.join(f'{k} {100 * v / total:.0f} %'
                              for k, v in sorted(r['paths'].items()))
            prep = _stats(r['preparation'], 95) if scheme == 'advanced-step' else '-'
            print(f'| {solver} | {scheme} | {_stats(r["feedback"], 99)} | {paths} | {prep} | '
                  f'{r["overruns"] if scheme == "advanced-step" else "-"} |', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
