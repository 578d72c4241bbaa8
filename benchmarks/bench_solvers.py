# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Solver back-ends (issue 6) measured in one run on one machine, same scenarios for each.

1. Closed loop (`simulate`, EKF): seeds x {far, near} x {the paper's noise, noise-free} for
   every back-end; per-solve median / p95 / max of the MpcController call and of the
   optimiser alone [ms], deadline misses, failures, fallbacks, success rate, reach time (and
   its largest difference to IPOPT on the same seed), holding error, TRUE min clearance.
2. Open loop (paper III-A, N = 100, hard constraints, terminal hold) per back-end.
3. Scaling: per-solve time for N = 10, 20, 40, 80, 160 with dt = 0.1 s kept (so the horizon
   grows with N), noise-free far-object closed loop, every back-end; the exponent of a
   log-log fit says whether time grows linearly in N.
4. The fastest back-end at rate_hz = 50, dt = 0.02 s, N = 100 (the same 2 s horizon),
   deadline 20 ms, on the closed-loop scenarios of 1.

Runs are interleaved (seed by seed, back-end by back-end) so that the load of a shared
machine falls on all back-ends alike. Figures, not a test: the exit status is 0 unless the
benchmark itself breaks. Writes solvers.md and one CSV per table to --out
(default runs/bench-<timestamp>).
Usage: python benchmarks/bench_solvers.py [--quick] [--out DIR] [--backends ipopt,fatrop,rti]
[--no-jit]
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
import sys
import time

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control import open_loop
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.control.mpc.controller import MpcController
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers.factory import make_solver
from arm2dof_mpc.control.solvers.nlp import NlpSolver
from arm2dof_mpc.runs.simulation import simulate
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {'far': ROOT / 'config' / 'default.yaml',
           'near': ROOT / 'config' / 'near_obstacles.yaml'}
NOISES = {'paper': {}, 'none': {'noise_std': [0.0] * 4}}
FAST = {'rate_hz': 50.0, 'dt': 0.02, 'horizon': 100, 'deadline': 0.02, 'solve_budget': 0.015}
TARGETS = {'ipopt': 'median <= 5 ms, p95 <= 12 ms, max < 40 ms',
           'rti': 'median <= 0.5 ms, max <= 3 ms, reach within 0.3 s of ipopt, clearance >= 0',
           'sqp': "reach within 0.1 s of ipopt (the same solution), median below ipopt's"}


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def variant_settings(backend: str, cfg: Path, **changes) -> Settings:
    """Return the settings of one back-end variant ('rti+jit' = rti with jit = true)."""
    solver, _, jit = backend.partition('+')
    return load_settings(cfg, solver=solver, jit=bool(jit), **changes)


# ---------------------------------------------------------------------------
# 1. closed loop
# ---------------------------------------------------------------------------

def closed_loop(backends: list[str], seeds: list[int], duration: float, changes: dict,
                label: str) -> tuple[list[dict], dict]:
    """Run every back-end on every scenario; return the per-run rows and pooled solve times."""
    runs: list[dict] = []
    pooled: dict = {}
    for case, cfg in CONFIGS.items():
        for noise, nchanges in NOISES.items():
            controllers = {}
            for b in backends:
                t0 = time.perf_counter()
                s = variant_settings(b, cfg, **changes, **nchanges)
                controllers[b] = (s, MpcController(s))
                log(f'{label}: {b} {case} {noise}: controller built in '
                    f'{time.perf_counter() - t0:.1f} s')
            for seed in seeds:
                for b in backends:
                    s, mpc = controllers[b]
                    res = simulate(s, seed, duration, controller=mpc)
                    m = res.summary
                    key = (b, case, noise)
                    bucket = pooled.setdefault(key, {'solve': [], 'opt': []})
                    bucket['solve'].extend(res.columns['solve_ms'][:-1].tolist())
                    bucket['opt'].extend(res.columns['optimizer_ms'][:-1].tolist())
                    runs.append({'backend': b, 'case': case, 'noise': noise, 'seed': seed,
                                 **{k: m.get(k) for k in RUN_KEYS}})
                    log(f'{label}: {b:9s} {case} {noise:5s} seed {seed}: '
                        f'{"ok " if m["success"] else "NO "} reach {m["reach_time_s"]} '
                        f'median {m["solve_ms_median"]:.2f} ms max {m["solve_ms_max"]:.1f} ms '
                        f'fallbacks {m["fallbacks"]}')
    return runs, pooled


RUN_KEYS = ('success', 'reach_time_s', 'rms_error_after_reach_rad', 'min_clearance_m',
            'max_abs_omega', 'solve_ms_median', 'solve_ms_p95', 'solve_ms_max',
            'deadline_misses', 'solver_failures', 'fallbacks')


def summarise(runs: list[dict], pooled: dict, backends: list[str]) -> list[dict]:
    """Return one row per back-end and scenario (and per back-end over all scenarios)."""
    rows = []
    ref = {(r['case'], r['noise'], r['seed']): r['reach_time_s'] for r in runs
           if r['backend'] == 'ipopt'}
    groups = sorted({(r['case'], r['noise']) for r in runs}) + [('all', 'all')]
    for b in backends:
        for case, noise in groups:
            sel = [r for r in runs if r['backend'] == b
                   and (case == 'all' or (r['case'], r['noise']) == (case, noise))]
            if not sel:
                continue
            keys = [k for k in pooled if k[0] == b and (case == 'all' or k[1:] == (case, noise))]
            solve = np.array([v for k in keys for v in pooled[k]['solve']], float)
            opt = np.array([v for k in keys for v in pooled[k]['opt']], float)
            solve, opt = solve[np.isfinite(solve)], opt[np.isfinite(opt)]
            reach = [r['reach_time_s'] for r in sel if r['reach_time_s'] is not None]
            rms = [r['rms_error_after_reach_rad'] for r in sel
                   if r['rms_error_after_reach_rad'] is not None]
            dreach = [abs(r['reach_time_s'] - ref[(r['case'], r['noise'], r['seed'])])
                      for r in sel if r['reach_time_s'] is not None
                      and ref.get((r['case'], r['noise'], r['seed'])) is not None]
            rows.append({
                'backend': b, 'case': case, 'noise': noise, 'runs': len(sel),
                'success': sum(bool(r['success']) for r in sel),
                'solve_med_ms': _pct(solve, 50), 'solve_p95_ms': _pct(solve, 95),
                'solve_max_ms': float(solve.max()) if solve.size else math.nan,
                'opt_med_ms': _pct(opt, 50), 'opt_p95_ms': _pct(opt, 95),
                'opt_max_ms': float(opt.max()) if opt.size else math.nan,
                'misses': sum(r['deadline_misses'] for r in sel),
                'failures': sum(r['solver_failures'] for r in sel),
                'fallbacks': sum(r['fallbacks'] for r in sel),
                'reach_med_s': float(np.median(reach)) if reach else math.nan,
                'reach_max_s': max(reach) if reach else math.nan,
                'dreach_max_s': max(dreach) if dreach else math.nan,
                'rms_med_rad': float(np.median(rms)) if rms else math.nan,
                'rms_max_rad': max(rms) if rms else math.nan,
                'clear_min_m': min(r['min_clearance_m'] for r in sel),
                'omega_max': max(r['max_abs_omega'] for r in sel),
            })
    return rows


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else math.nan


# ---------------------------------------------------------------------------
# 2. open loop
# ---------------------------------------------------------------------------

def open_loop_rows(backends: list[str], repeats: int) -> list[dict]:
    """Solve the paper's open-loop OCP with each back-end (cold solver, guesses in order)."""
    rows = []
    for case, cfg in CONFIGS.items():
        s = load_settings(cfg)
        for b in backends:
            solver_name = b.partition('+')[0]
            t0 = time.perf_counter()
            ocp = MultipleShooting(arm_params(s.arm), open_loop.open_loop_dims(s),
                                   s.problem.tau_max)
            try:
                solver = make_solver(ocp, solver_name, max_iter=open_loop.DEFAULT_MAX_ITER,
                                     warm=False, jit='+jit' in b)
            except Exception as exc:  # a back-end that cannot even be built is a result too
                rows.append({'backend': b, 'case': case, 'success': False,
                             'status': f'build failed: {exc}'})
                continue
            prob = open_loop.OpenLoopProblem(s, arm_params(s.arm), ocp, solver,
                                             time.perf_counter() - t0)
            times, res = [], None
            for _ in range(repeats):
                res = open_loop.solve_open_loop(s, problem=prob)
                times.append(res.solve_s)
            rows.append({'backend': b, 'case': case, 'success': res.success,
                         'status': res.status, 'guess': res.guess,
                         'iterations': res.iterations,
                         'cost': res.cost if math.isfinite(res.cost) else None,
                         'solve_med_s': float(np.median(times)), 'build_s': prob.build_s})
            log(f'open loop: {b} {case}: {res.success} {res.status} '
                f'{float(np.median(times)):.3f} s')
    return rows


# ---------------------------------------------------------------------------
# 3. scaling in N
# ---------------------------------------------------------------------------

def scaling_rows(backends: list[str], horizons: list[int], duration: float) -> list[dict]:
    """Measure the per-solve time against N (dt = 0.1 s kept), noise-free far objects."""
    rows = []
    for N in horizons:
        for b in backends:
            t0 = time.perf_counter()
            s = variant_settings(b, CONFIGS['far'], horizon=N, noise_std=[0.0] * 4)
            mpc = MpcController(s)
            build = time.perf_counter() - t0
            warm_up = 'own' if mpc.starts.initial is not None else warm_up_with_ipopt(mpc)
            res = simulate(s, 0, duration, controller=mpc)
            c = res.columns
            opt = np.asarray(c['optimizer_ms'][:-1], float)
            solve = np.asarray(c['solve_ms'][:-1], float)
            it = np.asarray(c['iterations'][:-1], float)
            rows.append({'backend': b, 'N': N, 'build_s': build, 'warm_up': warm_up,
                         'opt_med_ms': _pct(opt, 50), 'opt_p95_ms': _pct(opt, 95),
                         'opt_max_ms': float(np.nanmax(opt)),
                         'solve_med_ms': _pct(solve, 50),
                         'iter_med': float(np.nanmedian(it)),
                         'success': res.summary['success'],
                         'fallbacks': res.summary['fallbacks']})
            log(f'scaling: {b} N={N}: optimiser median {rows[-1]["opt_med_ms"]:.2f} ms')
    for b in backends:
        sel = [r for r in rows if r['backend'] == b and r['opt_med_ms'] > 0]
        if len(sel) >= 2:
            slope = np.polyfit(np.log([r['N'] for r in sel]),
                               np.log([r['opt_med_ms'] for r in sel]), 1)[0]
            for r in sel:
                r['exponent'] = float(slope)
    return rows


def warm_up_with_ipopt(mpc: MpcController) -> str:
    """
    Give a controller whose own cold solve failed IPOPT's plan from the start state.

    The scaling table measures the per-solve time of warm-started solves; a back-end whose
    cold start fails on a long horizon would otherwise show only fallbacks. (Uses the
    controller's private warm start: a benchmark-only shortcut, said so in the table.)
    """
    s = mpc.settings
    ref = NlpSolver(mpc.ocp, 'ipopt', warm=False, max_iter=3000)
    res = ref.solve(mpc.cold_guess(s.x0), mpc.parameters(s.x0))
    if not res.success:
        return 'failed'
    mpc.starts.initial = (res.w, res.lam_x, res.lam_g)
    mpc.reset()
    return 'ipopt'


# ---------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------

def write_csv(path: Path, rows: list[dict]) -> None:
    """Write one CSV with the union of the rows' keys as header."""
    keys: list[str] = []
    for r in rows:
        keys.extend(k for k in r if k not in keys)
    with open(path, 'w', newline='') as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def md_table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    """Return a Markdown table; cols = (key, header, format)."""
    out = ['| ' + ' | '.join(h for _, h, _ in cols) + ' |',
           '|' + '|'.join('---' for _ in cols) + '|']
    for r in rows:
        cells = []
        for k, _, fmt in cols:
            v = r.get(k)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                cells.append('-')
            elif fmt:
                cells.append(format(v, fmt))
            else:
                cells.append(str(v))
        out.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(out)


CL_COLS = [('backend', 'back-end', ''), ('case', 'objects', ''), ('noise', 'noise', ''),
           ('success', 'reached', 'd'), ('runs', 'runs', 'd'),
           ('solve_med_ms', 'solve median [ms]', '.2f'), ('solve_p95_ms', 'p95', '.2f'),
           ('solve_max_ms', 'max', '.1f'), ('opt_med_ms', 'optimiser median [ms]', '.2f'),
           ('opt_max_ms', 'optimiser max', '.1f'), ('misses', 'deadline misses', 'd'),
           ('failures', 'failures', 'd'), ('fallbacks', 'fallbacks', 'd'),
           ('reach_med_s', 'reach median [s]', '.2f'), ('reach_max_s', 'reach max', '.2f'),
           ('dreach_max_s', '|reach - ipopt| max', '.2f'),
           ('rms_med_rad', 'holding rms median [rad]', '.3f'), ('rms_max_rad', 'rms max', '.3f'),
           ('clear_min_m', 'min clearance [m]', '+.3f'), ('omega_max', 'max |omega|', '.2f')]
OL_COLS = [('backend', 'back-end', ''), ('case', 'objects', ''), ('success', 'valid', ''),
           ('status', 'status', ''), ('guess', 'guess', ''), ('iterations', 'iterations', ''),
           ('cost', 'cost', '.2f'), ('solve_med_s', 'solve [s]', '.3f'),
           ('build_s', 'build [s]', '.2f')]
SC_COLS = [('backend', 'back-end', ''), ('N', 'N', 'd'), ('opt_med_ms', 'optimiser median [ms]',
                                                          '.2f'),
           ('opt_p95_ms', 'p95', '.2f'), ('opt_max_ms', 'max', '.1f'),
           ('solve_med_ms', 'solve median [ms]', '.2f'), ('iter_med', 'iterations', '.0f'),
           ('exponent', 'fit t ~ N^k: k', '.2f'), ('build_s', 'build [s]', '.1f'),
           ('warm_up', 'warm-up', ''),
           ('success', 'reached', ''), ('fallbacks', 'fallbacks', 'd')]


def main(argv: list[str] | None = None) -> int:
    """Run the tables and write them."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--out', default=None, help='output folder (default runs/bench-<time>)')
    ap.add_argument('--quick', action='store_true',
                    help='3 seeds, N up to 80, 2 fast-loop seeds, no JIT variants')
    ap.add_argument('--backends', default='ipopt,fatrop,rti,sqp')
    ap.add_argument('--no-jit', action='store_true',
                    help='skip the ipopt+jit, rti+jit, sqp+jit rows')
    ap.add_argument('--duration', type=float, default=10.0, help='closed-loop seconds')
    ap.add_argument('--sections', default='closed,fast,open,scaling',
                    help='comma list of closed, fast, open, scaling')
    ap.add_argument('--fast-backend', default=None,
                    help='back-end of the 50 Hz run (default: the fastest closed-loop one)')
    args = ap.parse_args(argv)
    sections = set(args.sections.split(','))
    out = Path(args.out or ROOT / 'runs' / time.strftime('bench-%Y%m%d-%H%M%S'))
    out.mkdir(parents=True, exist_ok=True)
    backends = args.backends.split(',')
    if 'ipopt' not in backends:
        backends.insert(0, 'ipopt')       # the reference for the reach-time difference
    jit = not (args.quick or args.no_jit)
    if jit:
        backends += [b + '+jit' for b in ('ipopt', 'rti', 'sqp')
                     if b in backends and b + '+jit' not in backends]
    seeds = list(range(3 if args.quick else 10))
    horizons = [10, 20, 40, 80] if args.quick else [10, 20, 40, 80, 160]
    t_start = time.perf_counter()
    load0 = _load()
    import platform
    md = [
        '# Solver back-ends (benchmarks/bench_solvers.py)',
        '',
        f'Machine: {platform.node()}, {platform.processor() or platform.machine()}, '
        f'{_cpus()} CPUs (shared), Python {platform.python_version()}; '
        f'{time.strftime("%Y-%m-%d %H:%M")}.',
        f'Command: python benchmarks/bench_solvers.py {" ".join(argv or sys.argv[1:])}',
        '',
        '"solve" is the whole MpcController call (what `solve_ms` and the diagnostics '
        'report), "optimiser" the back-end alone. Times pooled over every solve of the '
        f'group; {len(seeds)} seeds per scenario, {args.duration:g} s each, deadline 100 ms. '
        '"+jit": jit = true (compiled once, cached on disk). Targets: '
        + '; '.join(f'{k}: {v}' for k, v in TARGETS.items()) + '.',
        '',
    ]
    runs: list[dict] = []
    fastest = args.fast_backend
    if 'closed' in sections:
        runs, pooled = closed_loop(backends, seeds, args.duration, {}, 'closed loop')
        cl = summarise(runs, pooled, backends)
        write_csv(out / 'closed_loop.csv', cl)
        md += ['## Closed loop (rate 10 Hz, dt 0.1 s, N = 20, EKF)', '', md_table(cl, CL_COLS),
               '']
        overall = [r for r in cl if r['case'] == 'all']
        fastest = fastest or min(overall, key=lambda r: r['solve_med_ms'])['backend']
    if 'fast' in sections:
        fastest = fastest or ('rti+jit' if jit else 'rti')
        fruns, fpooled = closed_loop([fastest], seeds[:2] if args.quick else seeds, 8.0, FAST,
                                     f'50 Hz ({fastest})')
        runs += fruns
        fast = summarise(fruns, fpooled, [fastest])
        write_csv(out / 'fast_loop.csv', fast)
        md += [f'## {fastest} at 50 Hz, dt 0.02 s, N = 100 (2 s horizon), deadline 20 ms', '',
               md_table(fast, CL_COLS), '']
    if runs:
        write_csv(out / 'closed_loop_runs.csv', runs)
    if 'open' in sections:
        ol = open_loop_rows([b for b in backends if '+' not in b], 1 if args.quick else 3)
        write_csv(out / 'open_loop.csv', ol)
        md += ['## Open loop (paper III-A: N = 100, hard limits, terminal hold, cold solve)', '',
               md_table(ol, OL_COLS), '']
    if 'scaling' in sections:
        sc = scaling_rows([b for b in backends if '+' not in b], horizons,
                          4.0 if args.quick else 6.0)
        write_csv(out / 'scaling.csv', sc)
        md += ['## Scaling in N (dt = 0.1 s kept, so the horizon is N x 0.1 s; noise-free, far)',
               '',
               'warm-up "own": the controller\'s own cold solve at construction gave the first '
               'warm start; "ipopt": it failed and IPOPT\'s solution was used instead (the time '
               'of the warm solves is what this table measures).',
               '', md_table(sc, SC_COLS), '']
    md += [f'Total {time.perf_counter() - t_start:.0f} s; load average (1 min) {load0} at the '
           f'start, {_load()} at the end (other work on the machine inflates every time).', '']
    text = '\n'.join(md)
    (out / 'solvers.md').write_text(text)
    print(text)
    print(f'wrote {out}')
    return 0


def _load() -> str:
    import os
    try:
        return f'{os.getloadavg()[0]:.2f}'
    except OSError:
        return '?'


def _cpus() -> int:
    import os
    return os.cpu_count() or 0


if __name__ == '__main__':
    sys.exit(main())
