# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The ROS 2 system on a loaded machine (issue 13): feedback deadlines, preparation overruns.

`arm2dof demo` runs (sim_node, mpc_node, recorder; swing-up from hanging, then holding)
while --busy CPU-bound processes (default 2: one per core here) compete for the cores. Cases:
the default 10 Hz system, and the fault bench's load case (50 Hz, N = 100, dt 0.02 s, deadline
20 ms), each with the advanced-step and the on-arrival scheme. Per run: feedback time median
/ p99 / max, deadline misses (feedback beyond the deadline), preparation overruns and
failures, fallbacks, reached / held / falls, and whether every process ended cleanly.
Usage: python benchmarks/bench_load.py [--busy 2] [--seeds 1000..1002] [--duration 10]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
from pathlib import Path
import shutil
import tempfile

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.ros.demo import run_demo

ROOT = Path(__file__).resolve().parents[1]
CASES = {
    '10 Hz, N = 20': {},
    '50 Hz, N = 100, deadline 20 ms': {'rate_hz': 50.0, 'dt': 0.02, 'horizon': 100,
                                       'deadline': 0.02, 'solve_budget': 0.02},
}


def _burn() -> None:
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def _seeds(text: str) -> range:
    a, b = text.split('..')
    return range(int(a), int(b) + 1)


def _f(v, fmt: str = '.2f') -> str:
    return '-' if v is None else format(float(v), fmt)


def main() -> int:
    """Print one row per case, scheme and seed."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--busy', type=int, default=2, help='CPU-bound processes beside the system')
    ap.add_argument('--seeds', default='1000..1002')
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--config', default=str(ROOT / 'config' / 'default.yaml'))
    args = ap.parse_args()
    base = load_settings(args.config)
    burners = [mp.get_context('spawn').Process(target=_burn, daemon=True)
               for _ in range(args.busy)]
    for b in burners:
        b.start()
    print(f'# {Path(args.config).name} under load: {args.busy} busy processes on '
          f'{os.cpu_count()} cores, {args.duration:g} s swing-up runs, seeds {args.seeds}')
    print('| case | scheme | seed | feedback median / p99 / max ms | deadline misses | '
          'preparation overruns / failures | fallbacks | reached s / held / falls | clean |')
    print('|---|---|---|---|---|---|---|---|---|')
    all_clean = True
    try:
        for case, changes in CASES.items():
            for scheme in ('advanced-step', 'on-arrival'):
                for seed in _seeds(args.seeds):
                    s = base.replace(seed=seed, scheme=scheme, **changes)
                    out = Path(tempfile.mkdtemp(prefix='arm2dof_bench_load_'))
                    try:
                        res = run_demo(s, args.duration, out, plots=False)
                    finally:
                        shutil.rmtree(out, ignore_errors=True)
                    m = res.summary
                    all_clean = all_clean and res.clean
                    print(f'| {case} | {scheme} | {seed} | {_f(m.get("feedback_ms_median"))} / '
                          f'{_f(m.get("feedback_ms_p99"))} / {_f(m.get("feedback_ms_max"))} | '
                          f'{m.get("deadline_misses")} | {m.get("preparation_overruns", "-")} / '
                          f'{m.get("preparation_failures", "-")} | {m.get("fallbacks", "-")} | '
                          f'{_f(m.get("reach_time_s"), ".1f")} / {m.get("held")} / '
                          f'{m.get("falls")} | {"yes" if res.clean else "NO"} |', flush=True)
    finally:
        for b in burners:
            b.terminate()
            b.join(5.0)
    return 0 if all_clean else 1


if __name__ == '__main__':
    raise SystemExit(main())
