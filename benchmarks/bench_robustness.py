# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Robustness (issue 12): holding and swing-up rates when the plant or the sensors differ.

One `arm2dof sweep` per row group, on config/default.yaml (held-out seeds): the plant's m2
and l2 (with lc2) x0.8 / x1.2 (plant.*: the controller keeps its model), a plant-only
torque limit of 8 N m, an input delay of 0 / 10 / 25 ms the controller does not know of,
the noise std 0.1 .. 0.3 (the EKF told the same), and the sample rate 10 / 20 / 50 Hz with
the horizon kept at 2 s (solving on arrival: see GROUPS). Every figure comes from the sweep
files (kept in --out, resumable).
Usage: python benchmarks/bench_robustness.py [--hold-seeds 1000..1099]
       [--swing-seeds 1000..1049] [--only NAME,...] [--out DIR]
"""

from __future__ import annotations


from arm2dof_mpc.runs.sweep import case_cells, format_value, table_head, table_row
from sweeps import out_folder, sweep, sweep_parser

NOISE = ','.join(f'[{v},{v},{v},{v}]' for v in (0.1, 0.2, 0.25, 0.3))
GROUPS = {
    'mass': ['plant.m2=0.8,1.2'],
    # a uniform link 2, 20 % shorter or longer: its centre of mass moves with it
    'length': ['plant.l2+plant.lc2=[0.8,0.4],[1.2,0.6]'],
    'torque': ['plant.tau_max=8.0'],
    'delay': ['plant.input_delay=0.0,0.01,0.025'],
    'noise': [f'noise_std={NOISE}'],
    # on-arrival: at 50 Hz with N = 100 the advanced-step preparation (dense KKT
    # sensitivity, 40-150 ms) would make this row take over an hour; the two schemes hold
    # alike (bench_scheme.py), and a deterministic sweep has no real time to miss
    'rate': ['rate_hz+dt+horizon=[10,0.1,20],[20,0.05,40],[50,0.02,100]', 'scheme=on-arrival'],
}


def main() -> int:
    """Print the table."""
    ap = sweep_parser(__doc__)
    ap.add_argument('--hold-seeds', default='1000..1099')
    ap.add_argument('--swing-seeds', default='1000..1049')
    ap.add_argument('--only', default=','.join(GROUPS))
    args = ap.parse_args()
    out = out_folder(args, 'robustness')
    print(f'# robustness, config/default.yaml (far objects): holding seeds {args.hold_seeds}, '
          f'swing-up seeds {args.swing_seeds}, 10 s runs (sweeps in {out})')
    print(table_head(['change', 'holding: falls', 'RMS > 0.15', 'swing-up: success',
                      'reach <= 3 s', 'falls', 'min clearance m (runs < 0)',
                      'max true omega p95']))
    for name in args.only.split(','):
        sets = GROUPS[name]
        hold = sweep(out / f'{name}-hold', 'default.yaml', args.hold_seeds, 'target', sets)[0]
        swing = sweep(out / f'{name}-swing', 'default.yaml', args.swing_seeds, 'hanging',
                      sets)[0]
        for h, s in zip(hold, swing):
            label = ', '.join(f'{k} = {v}' for k, v in h['values'].items())
            hc, sc = case_cells(h), case_cells(s)
            print(table_row([label, hc['falls'], hc['rms_high'], sc['success'], sc['reach_fast'],
                             sc['falls'], sc['clearance'], format_value(s['omega_p95'], '.2f')]),
                  flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
