# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""`arm2dof sweep`: Monte-Carlo / parameter sweeps of `simulate` runs, resumable, on a cluster."""

from __future__ import annotations

import argparse
from concurrent.futures import Executor, ProcessPoolExecutor
import contextlib
import multiprocessing
import os
from pathlib import Path
import shutil
import sys
import time
from typing import Iterator

from arm2dof_mpc.commands.cli import Command
from arm2dof_mpc.config import load_parameter_file
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.sweep import plan_sweep, run_sweep, STARTS

__all__ = ['COMMAND']


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `arm2dof sweep`."""
    parser.add_argument('--config', required=True, metavar='FILE',
                        help='ROS 2 parameter file of every run (e.g. config/default.yaml)')
    parser.add_argument('--seeds', required=True, metavar='A..B',
                        help='noise seeds A to B (inclusive), one run per seed and case')
    parser.add_argument('--start', choices=STARTS, default='hanging',
                        help='hanging: swing-up from initial_state; target: holding runs that '
                             'start at the target (the EKF prior there); default hanging')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=V1,V2,...',
                        help='sweep a parameter over values (repeatable: the cases are the '
                             'product); linked keys: K1+K2=[a1,b1],[a2,b2]; values in YAML, '
                             'e.g. q_diag=[1e3,1e3,0.1,0.1],[1e3,1e2,0.1,0.1]')
    parser.add_argument('--duration', type=float, default=10.0, metavar='T',
                        help='simulated time of each run [s] (default 10)')
    parser.add_argument('--workers', type=int, default=None, metavar='N',
                        help='local worker processes (default: the CPU count)')
    parser.add_argument('--scheduler', metavar='ADDRESS', default=None,
                        help='run on an existing Dask cluster (e.g. tcp://127.0.0.1:8786) '
                             'instead of local processes')
    parser.add_argument('--out', required=True, metavar='DIR',
                        help='sweep folder: results.csv, report.md, rates.png (re-running '
                             'the same sweep there does only the missing runs)')
    parser.add_argument('--force', action='store_true',
                        help='start over in a folder that holds a different sweep')


@contextlib.contextmanager
def executor_for(workers: int | None, scheduler: str | None) -> Iterator[Executor]:
    """Yield a local process pool, or the concurrent.futures executor of a Dask cluster."""
    if scheduler is not None:
        try:
            from dask.distributed import Client
        except ImportError:
            raise ConfigError('--scheduler needs dask.distributed (pip install '
                              '"dask[distributed]")') from None
        try:
            client = Client(scheduler, timeout='10s')
        except OSError as exc:
            raise ConfigError(f'--scheduler {scheduler}: cannot connect ({exc})') from None
        try:
            yield client.get_executor(pure=False)
        finally:
            client.close()
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    if n < 1:
        raise ConfigError(f'--workers = {n}: must be >= 1')
    pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context('spawn'))
    try:
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class _Progress:
    """A progress line on stderr: runs done, rate, estimate of the time left."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def __call__(self, done: int, total: int, per_run: float) -> None:
        now = time.monotonic()
        if done < total and now - self.last < (0.5 if self.tty else 10.0):
            return
        self.last = now
        left = (total - done) * per_run
        width = 30
        bar = '#' * int(width * done / max(total, 1))
        line = (f'sweep: [{bar:<{width}}] {done}/{total} runs, {per_run:.1f} s/run, '
                f'~{left / 60:.1f} min left')
        print(('\r' + line) if self.tty else line, end='' if self.tty else '\n',
              file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Run the sweep: 0 done, 130 interrupted (a valid partial result is kept)."""
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f'--workers = {args.workers}: must be >= 1')
    plan = plan_sweep(load_parameter_file(args.config), args.set, args.seeds, args.start,
                      args.duration, config=str(args.config))
    out = Path(args.out)
    if args.force and out.exists():
        shutil.rmtree(out)
    total = len(plan.runs())
    print(f'sweep: {len(plan.cases)} cases x {len(plan.seeds)} seeds = {total} {args.start} '
          f'runs of {args.duration:g} s into {out}', file=sys.stderr)
    with executor_for(args.workers, args.scheduler) as executor:
        res = run_sweep(plan, out, executor, progress=_Progress())
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print(f'sweep: {res["done"]} of {res["runs"]} runs in {res["results"]}; report '
          f'{res["report"]}')
    if res['interrupted']:
        print('sweep: interrupted; run the same command again to do the missing runs',
              file=sys.stderr)
        return 130
    return 0


COMMAND = Command('sweep', 'Monte-Carlo / parameter sweep of simulate runs (results.csv, '
                  'report.md)', add_arguments, run)
