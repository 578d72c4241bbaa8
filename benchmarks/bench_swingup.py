# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Swing-up quality on held-out seeds (issue 12): far and near objects, 10 s from hanging.

`arm2dof sweep --start hanging` of config/default.yaml (far) and near_obstacles.yaml,
seeds 1000..1099: success, reach <= 3 s, holding RMS <= 0.15 rad, falls, all with 95 %
intervals; the smallest TRUE clearance and how many runs went below 0; the true speed and
torque maxima as distributions; the share of samples with a true speed above omega_max.
Usage: python benchmarks/bench_swingup.py [--seeds 1000..1099] [--configs default,paper]
"""

from __future__ import annotations


from arm2dof_mpc.runs.sweep import case_cells, format_rate, format_value, table_head, table_row
from sweeps import out_folder, sweep, sweep_parser

PAIRS = {'default': ('default.yaml', 'near_obstacles.yaml'),
         'paper': ('paper.yaml', 'paper_near_obstacles.yaml')}


def main() -> int:
    """Print the table."""
    ap = sweep_parser(__doc__)
    ap.add_argument('--seeds', default='1000..1099')
    ap.add_argument('--configs', default='default', help='default and/or paper')
    args = ap.parse_args()
    out = out_folder(args, 'swingup')
    print(f'# swing-up, 10 s from hanging, seeds {args.seeds}, noise std 0.25 (sweeps in {out})')
    print(table_head(['config', 'runs', 'success', 'reach <= 3 s', 'RMS <= 0.15', 'falls',
                      'min clearance m (runs < 0)', 'max true omega median / p95 / max',
                      'omega > omega_max', 'max tau', 'reach median / max s']))
    for which in args.configs.split(','):
        for cfg in PAIRS[which]:
            r = sweep(out / cfg[:-5], cfg, args.seeds, 'hanging')[0][0]
            k, p, lo, hi = r['rms_high']
            good = (r['n'] - k, 1 - p, 1 - hi, 1 - lo)
            c = case_cells(r)
            reach = (f'{format_value(r["reach_median"], ".1f")} / '
                     f'{format_value(r["reach_max"], ".1f")}')
            print(table_row([cfg, c['runs'], c['success'], c['reach_fast'], format_rate(good),
                             c['falls'], c['clearance'], c['omega'],
                             f'{c["omega_excess"]} of samples', c['tau_max'], reach]),
                  flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
