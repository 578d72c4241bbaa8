# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Advanced-step against on-arrival (issue 13): the same quality, less delay.

1. Sweeps (held-out seeds) of the default and the paper configuration: 200 holding runs
   and 20 swing-up runs (10 far, 10 near) per case, for advanced-step and on-arrival with
   no delay, and each with the delay it has in the ROS system (--as-delay, --oa-delay:
   stamp -> command medians from bench_latency): falls, success, reach, median holding RMS,
   the smallest TRUE clearance.
2. In process (seeds 0..9, holding and far swing-up, default weights): the feedback torque
   against an exact re-solve at the same estimate (median / p99 / max error [N m], by path)
   and how often the QP path ran.
Usage: python benchmarks/bench_scheme.py [--hold-seeds 1000..1199] [--swing-seeds 1000..1009]
       [--as-delay 0.004] [--oa-delay 0.012] [--skip-accuracy] [--out DIR]
"""

from __future__ import annotations

import math
from pathlib import Path

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.estimation.estimate import as_estimate
from arm2dof_mpc.control.loop import advanced_step as scheme
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.solvers.nlp import NlpSolver
from arm2dof_mpc.runs.simulation import simulate
from arm2dof_mpc.runs.sweep import format_rate, format_value, table_head, table_row
import numpy as np
from sweeps import CONFIG, out_folder, sweep, sweep_parser

CONFIGS = {'default': ('default.yaml', 'near_obstacles.yaml'),
           'paper': ('paper.yaml', 'paper_near_obstacles.yaml')}


def quality(out: Path, args) -> None:
    """Run the sweeps of part 1 and print their table."""
    axis = (f'scheme+transport_delay=[advanced-step,0.0],[on-arrival,0.0],'
            f'[advanced-step,{args.as_delay}],[on-arrival,{args.oa_delay}]')
    print(table_head(['config', 'scheme', 'delay ms', 'holding runs', 'falls', 'RMS median',
                      'swing-up runs', 'success', 'reach <= 3 s', 'reach median s',
                      'min TRUE clearance m (runs < 0)']))
    for name, (far, near) in CONFIGS.items():
        hold = sweep(out / f'{name}-hold', far, args.hold_seeds, 'target', [axis])[0]
        swings = [sweep(out / f'{name}-{cfg[:-5]}-swing', cfg, args.swing_seeds, 'hanging',
                        [axis])[0] for cfg in (far, near)]
        for i, h in enumerate(hold):
            sw = [t[i] for t in swings]
            n = sum(s['n'] for s in sw)
            ok = sum(s['success'][0] for s in sw)
            fast = sum(s['reach_fast'][0] for s in sw)
            neg = sum(s['clearance_negative'] for s in sw)
            clear = min(min(s['clearance_min'] for s in sw), h['clearance_min'])
            reach = np.median([s['reach_median'] for s in sw])
            v = h['values']
            print(table_row([name, v['scheme'], f'{1e3 * v["transport_delay"]:g}', str(h['n']),
                             format_rate(h['falls']), format_value(h['rms_median'], '.4f'),
                             str(n), f'{ok}/{n}', f'{fast}/{n}', format_value(reach, '.2f'),
                             f'{format_value(clear)} ({neg + h["clearance_negative"]})']),
                  flush=True)


def accuracy(seeds: range) -> None:
    """Part 2: the feedback torques against exact re-solves, sample by sample."""
    records: list[tuple[str, float]] = []
    orig = scheme.AdvancedStep.feedback

    def checked(self, x, t):
        step = orig(self, x, t)
        if step.path in ('linear', 'qp', 'clip', 'fallback'):
            mpc = self.controller
            x_c = as_estimate(x).x.copy()
            x_c[:2] -= mpc.turns
            sol = mpc.solution
            if sol is not None:
                w0 = sol.w.copy()
                w0[mpc.ocp.x_index[0]] = x_c
                res = _exact(mpc.ocp).solve(w0, mpc.parameters(x_c), sol.lam_x, sol.lam_g)
                if res.success:
                    u_ref = mpc.ocp.unpack(res.w)[1][0]
                    records.append((step.path, float(np.abs(step.u - u_ref).max())))
        return step

    scheme.AdvancedStep.feedback = checked
    try:
        for start in ('target', 'hanging'):
            over = {'deterministic': True}
            if start == 'target':
                over['initial_state'] = [math.pi, 0.0, 0.0, 0.0]
            s = load_settings(CONFIG / 'default.yaml', **over)
            ctrl = MpcController(s)
            for seed in seeds:
                simulate(s, seed, 10.0, controller=ctrl)
    finally:
        scheme.AdvancedStep.feedback = orig
    err = np.array([e for _, e in records])
    paths = np.array([p for p, _ in records])
    print(f'\n# feedback torque against an exact re-solve at the same estimate (IPOPT tol '
          f'1e-8), seeds {seeds.start}..{seeds.stop - 1} x holding + far swing-up, default '
          f'weights: {err.size} samples')
    print(table_head(['path', 'share', 'error N m median / p99 / max']))
    for p in ['all', *sorted(set(paths))]:
        e = err if p == 'all' else err[paths == p]
        print(table_row([p, f'{100 * e.size / err.size:.1f} %',
                         f'{np.median(e):.2g} / {np.percentile(e, 99):.2g} / {e.max():.2g}']))


_EXACT: dict = {}


def _exact(ocp):
    if id(ocp) not in _EXACT:
        _EXACT[id(ocp)] = NlpSolver(ocp, 'ipopt', warm=True, tol=1e-8, max_iter=500)
    return _EXACT[id(ocp)]


def main() -> int:
    """Print both tables."""
    ap = sweep_parser(__doc__)
    ap.add_argument('--hold-seeds', default='1000..1199')
    ap.add_argument('--swing-seeds', default='1000..1009')
    ap.add_argument('--as-delay', type=float, default=0.004,
                    help='[s] advanced-step: stamp -> command in the ROS system')
    ap.add_argument('--oa-delay', type=float, default=0.012,
                    help='[s] on-arrival: stamp -> command in the ROS system')
    ap.add_argument('--skip-accuracy', action='store_true')
    args = ap.parse_args()
    out = out_folder(args, 'scheme')
    print(f'# advanced-step vs on-arrival: holding seeds {args.hold_seeds}, swing-up seeds '
          f'{args.swing_seeds} far + near, 10 s, noise std 0.25 (sweeps in {out})')
    quality(out, args)
    if not args.skip_accuracy:
        accuracy(range(10))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
