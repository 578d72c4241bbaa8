# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Holding quality on held-out seeds (issue 12): 10 s runs that start at the target.

`arm2dof sweep --start target` of the default (noise-aware) and the paper configurations,
seeds 1000..1199 (never used in tuning): falls (an angle error beyond 0.5 rad after the
reach), holding RMS > 0.15 rad, both with binomial 95 % intervals, the share of samples at
the torque limit. The default sweep runs with 1 and with 2 workers: the wall times, and
whether the rows are identical (they must be).
Usage: python benchmarks/bench_holding.py [--seeds 1000..1199] [--out DIR]
"""

from __future__ import annotations

from pathlib import Path

from arm2dof_mpc.runs.sweep import (case_cells, format_value, read_results, table_head, table_row,
                                    TIMING_COLUMNS)
from sweeps import falls_per_minute, out_folder, sweep, sweep_parser


def _rows(out: Path) -> list:
    return sorted(({k: v for k, v in r.items() if k not in TIMING_COLUMNS}
                   for r in read_results(out)), key=lambda r: (int(r['case']), int(r['seed'])))


def main() -> int:
    """Print the table."""
    ap = sweep_parser(__doc__)
    ap.add_argument('--seeds', default='1000..1199')
    args = ap.parse_args()
    out = out_folder(args, 'holding')
    print(f'# holding, 10 s from the target, seeds {args.seeds}, noise std 0.25, 10 Hz '
          f'(sweeps in {out})')
    print(table_head(['config', 'runs', 'falls', 'RMS > 0.15 rad', 'RMS median / p95',
                      'at torque limit', 'max true omega median / p95', 'time in box']))
    walls = {}
    for cfg, workers in (('default.yaml', 2), ('default.yaml', 1), ('paper.yaml', 2)):
        name = f'{cfg[:-5]}-w{workers}'
        table, wall = sweep(out / name, cfg, args.seeds, 'target', workers=workers)
        walls[name] = wall
        if workers == 1:
            continue
        r = table[0]
        c = case_cells(r)
        omega = (f'{format_value(r["omega_median"], ".2f")} / '
                 f'{format_value(r["omega_p95"], ".2f")}')
        print(table_row([cfg, *(c[k] for k in ('runs', 'falls', 'rms_high', 'rms', 'saturation')),
                         omega, format_value(r['box_mean'], '.2f')]), flush=True)
    same = _rows(out / 'default-w1') == _rows(out / 'default-w2')
    print(f'\nwall time of the default sweep: 1 worker {walls["default-w1"]:.0f} s, 2 workers '
          f'{walls["default-w2"]:.0f} s; rows identical (outside the wall-time columns): '
          f'{"yes" if same else "NO"}')
    k, minutes, rate = falls_per_minute(out / 'default-w2')
    print(f'default sweep: {k} falls in {minutes:.1f} min after the reach = {rate:.2f} per minute '
          '(the rate the soak of bench_faults.py is compared with)')
    return 0 if same else 1


if __name__ == '__main__':
    raise SystemExit(main())
