# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Closed-loop benchmark (issue 3): seeds x {far, near} with the paper's noise, EKF on/off.

Prints one row per run and one summary row per variant: success, reach time, holding error,
TRUE clearance, speeds, torques, solve times (median/p95/max), deadline misses, failures,
fallbacks. Usage: python benchmarks/bench_closed_loop.py [--seeds 10] [--first-seed 0]
[--duration 10] [--variants ekf,none,noise-free] [--solver ipopt] [--delay 0.0]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import time

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.runs.simulation import simulate
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {'far': ROOT / 'config' / 'default.yaml',
           'near': ROOT / 'config' / 'near_obstacles.yaml'}
VARIANTS = {
    'ekf': {},                                   # the paper's noise, EKF on
    'none': {'estimator': 'none'},               # the paper's noise, raw measurement (paper)
    'noise-free': {'noise_std': [0.0] * 4},
}


def _f(v, fmt='.2f'):
    return '-' if v is None else format(v, fmt)


def main() -> int:
    """Run the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seeds', type=int, default=10, help='number of seeds')
    ap.add_argument('--first-seed', type=int, default=0,
                    help='seeds first-seed .. first-seed + seeds - 1 (default 0)')
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--variants', default='ekf,none,noise-free')
    ap.add_argument('--solver', default='ipopt')
    ap.add_argument('--delay', type=float, default=0.0,
                    help='emulated computation delay [s] (the torque acts that much later)')
    args = ap.parse_args()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    print(f'# closed loop, solver {args.solver}, seeds {seeds.start}..{seeds.stop - 1} x '
          f'far/near, {args.duration:g} s each, emulated delay {args.delay * 1e3:g} ms')
    header = ('variant  case seed  ok  reach_s  rms_rad  clear_m  |w|max  |tau|max  '
              'med_ms  p95_ms  max_ms  miss  fail  fallb')
    totals = []
    for variant in args.variants.split(','):
        print('\n' + header)
        rows, solve_ms = [], []
        t0 = time.perf_counter()
        for case, cfg in CONFIGS.items():
            s = load_settings(cfg, solver=args.solver, **VARIANTS[variant])
            mpc = MpcController(s)
            for seed in seeds:
                res = simulate(s, seed, args.duration, controller=mpc,
                               compute_delay=args.delay)
                m = res.summary
                solve_ms.extend(res.columns['solve_ms'][:-1].tolist())
                rows.append(m)
                print(f'{variant:8s} {case:4s} {seed:4d}  {"yes" if m["success"] else "NO ":3s} '
                      f'{_f(m["reach_time_s"], "7.1f")}  '
                      f'{_f(m["rms_error_after_reach_rad"], "7.3f")}'
                      f'  {_f(m["min_clearance_m"], "+7.3f")}  {m["max_abs_omega"]:6.2f}  '
                      f'{m["max_abs_tau"]:8.2f}  {m["solve_ms_median"]:6.1f}  '
                      f'{m["solve_ms_p95"]:6.1f}  {m["solve_ms_max"]:6.1f}  '
                      f'{m["deadline_misses"]:4d}  {m["solver_failures"]:4d}  {m["fallbacks"]:5d}',
                      flush=True)
        reach = [m['reach_time_s'] for m in rows if m['reach_time_s'] is not None]
        rms = [m['rms_error_after_reach_rad'] for m in rows
               if m['rms_error_after_reach_rad'] is not None]
        s_ms = np.array(solve_ms)
        tot = {
            'variant': variant, 'success': sum(m['success'] for m in rows), 'runs': len(rows),
            'reach_max': max(reach) if reach else None,
            'reach_le_3': sum(r <= 3.0 for r in reach),
            'rms_max': max(rms) if rms else None,
            'rms_le_015': sum(r <= 0.15 for r in rms),
            'clear_min': min(m['min_clearance_m'] for m in rows),
            'omega_max': max(m['max_abs_omega'] for m in rows),
            'tau_max': max(m['max_abs_tau'] for m in rows),
            'med': float(np.median(s_ms)), 'p95': float(np.percentile(s_ms, 95)),
            'max': float(s_ms.max()),
            'miss': sum(m['deadline_misses'] for m in rows),
            'fail': sum(m['solver_failures'] for m in rows),
            'fallbacks': sum(m['fallbacks'] for m in rows),
            'wall_s': time.perf_counter() - t0,
        }
        totals.append(tot)
    print('\n# summary over all runs of a variant (solve times pooled over every solve)')
    print('variant     success  reach<=3s  reach_max  rms<=0.15  rms_max  clear_min  '
          '|w|max  |tau|max  med_ms  p95_ms  max_ms  misses  failures  fallbacks')
    for t in totals:
        print(f'{t["variant"]:10s}  {t["success"]:3d}/{t["runs"]:<3d}  {t["reach_le_3"]:6d}     '
              f'{_f(t["reach_max"], "7.1f")}    {t["rms_le_015"]:6d}   '
              f'{_f(t["rms_max"], "6.3f")}  '
              f'{t["clear_min"]:+8.3f}  {t["omega_max"]:6.2f}  {t["tau_max"]:8.2f}  '
              f'{t["med"]:6.1f}  {t["p95"]:6.1f}  {t["max"]:6.1f}  {t["miss"]:6d}  '
              f'{t["fail"]:8d}  {t["fallbacks"]:9d}')
    print('\n# paper: MPC 140 ms (far) / 170 ms (near) per step, over its own 100 ms deadline')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
