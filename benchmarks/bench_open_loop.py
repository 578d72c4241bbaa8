# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Open-loop OCP solve time (far and near objects, each guess strategy) against the paper."""

from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import time

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control import open_loop
ROOT = Path(__file__).resolve().parents[1]
PAPER_S = 51.6     # [s] the paper's open-loop solve
TARGET_S = 0.5     # [s] target for the far-object median on a 2-core machine
CASES = (('far', ROOT / 'config' / 'default.yaml'),
         ('near', ROOT / 'config' / 'near_obstacles.yaml'))


def bench(settings, guesses, repeats: int, problem) -> dict:
    """Repeated solves on one built problem; times of the solver calls only."""
    times, iters, res = [], [], None
    for _ in range(repeats):
        res = open_loop.solve_open_loop(settings, guesses, problem=problem)
        times.append(res.solve_s)
        iters.append(res.iterations)
    return {'res': res, 'times': times, 'iters': iters}


def main(argv=None) -> int:
    """Print one line per case and guess; exit 1 if a default solve fails."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--repeats', type=int, default=7)
    ap.add_argument('--all-guesses', action='store_true',
                    help='also time each strategy alone (fewer repeats)')
    args = ap.parse_args(argv)
    print(f'open-loop OCP: N = 100, dt = 0.1 s, IPOPT (mumps), {args.repeats} solves per row; '
          f'paper: {PAPER_S} s')
    print(f'{"case":5} {"guesses":13} {"status":28} {"guess used":12} {"cost":>8} '
          f'{"its":>9} {"median s":>9} {"min s":>7} {"max s":>7} {"x faster":>8}')
    failed = False
    far_median = None
    for case, cfg in CASES:
        settings = load_settings(cfg)
        t0 = time.perf_counter()
        problem = open_loop.build_problem(settings)
        build = time.perf_counter() - t0
        rows = [('auto', None, args.repeats)]
        if args.all_guesses:
            rows += [(g, [g], max(1, args.repeats // 3)) for g in open_loop.GUESS_NAMES]
        for label, guesses, n in rows:
            b = bench(settings, guesses, n, problem)
            res = b['res']
            med = statistics.median(b['times'])
            its = f'{min(b["iters"])}-{max(b["iters"])}'
            print(f'{case:5} {label:13} {res.status[:28]:28} {str(res.guess):12} '
                  f'{res.cost:8.2f} {its:>9} {med:9.3f} {min(b["times"]):7.3f} '
                  f'{max(b["times"]):7.3f} {PAPER_S / med:8.0f}')
            if guesses is None:
                failed |= not res.success
                if case == 'far':
                    far_median = med
        print(f'{case:5} (building the transcription and IPOPT solver once: {build:.2f} s)')
    if far_median is not None:
        verdict = 'met' if far_median < TARGET_S else 'NOT met'
        print(f'far median {far_median:.3f} s against the target {TARGET_S} s: {verdict} '
              f'({PAPER_S / far_median:.0f} x faster than the paper)')
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
