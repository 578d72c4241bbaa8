# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The fault matrix of issue 5 on the real ROS 2 system, one line per case, then the soak.

sim_node, mpc_node and the recorder run as processes on a private DDS domain (the
`arm2dof_tools.faults` machinery: mpc_node listens through an in-process relay that can
replace or drop measurements). Each line: the case, what was injected and how many, what the
nodes did (their own counters from /diagnostics), bad commands mpc_node sent (must be 0),
whether the true arm was upright (both angles within 0.6 rad of the target over the whole
second) 3 s after the fault ended, and messages lost in the bag (must be 0). Then the 10 min
soak at 10 Hz (--no-soak to skip): upright throughout, resident memory of each node.
Figures, not a test: exit 1 only when a case broke a must (a crash, a bad command, a lost or
unreadable message, a counter that does not match).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
import signal
import sys
import tempfile
import time

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.solvers.factory import FailureInjector
from arm2dof_mpc.runs.results import FALL_TOL
from arm2dof_mpc.runs.run_folder import write_run_parameters
from arm2dof_mpc.topics import DIAG_NAME, GROUND_TRUTH, JOINT_STATES
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.append(str(ROOT))  # arm2dof_tools: development tooling, not installed with the package

from arm2dof_tools import fault_harness as fh  # noqa: E402,I100


def _say(line: str) -> None:
    print(line, flush=True)


def _params(out: Path, settings: Settings) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    return write_run_parameters(out, settings)


def _start(system: fh.FaultSystem, recorder: bool = False) -> None:
    """Start (the recorder,) mpc_node and sim_node, each once the one before is ready."""
    if recorder:
        system.start_recorder()
    system.start('mpc_node')
    system.start('sim_node')


def _new_part(out: Path, settings: Settings
              ) -> tuple[fh.FaultSystem, list[fh.CaseResult], list[str]]:
    """Return a new system for one part of the matrix, its (empty) results and crashes."""
    return fh.FaultSystem(out, _params(out, settings)), [], []


def _crashes(system: fh.FaultSystem) -> list[str]:
    """Return a line per node that ended although nobody stopped it."""
    return [f'{name} ended with status {inst.child.returncode}'
            for name in ('sim_node', 'mpc_node') for inst in system.instances.get(name, [])
            if inst.stopped is None and not inst.child.alive()]


def _finish(system: fh.FaultSystem, results: list[fh.CaseResult], crashes: list[str]) -> None:
    """Stop the recorder (SIGTERM), count bag losses per case, stop the nodes, note crashes."""
    crashes += _crashes(system)
    if system.instances.get('record'):
        code = system.stop_recorder(signal.SIGTERM)
        readable, found, _ = fh.bag_state(system.bag)
        for res in results:
            if res.window[1] > res.window[0]:
                losses = fh.bag_losses(system, *res.window)
                res.lost = sum(losses.values())
                if res.lost:
                    lost = {k: v for k, v in losses.items() if v}
                    res.notes.append(f'lost per topic: {lost}')
            if not readable:
                res.lost, res.ok = None, False
                res.notes.append(found)
        if code != 0:
            crashes.append(f'recorder ended with status {code}')
    codes = system.close()
    crashes += [f'{n} ended with status {c} on SIGINT' for n, c in codes.items() if c != 0]


def main_system(out: Path, settings: Settings) -> tuple[list[fh.CaseResult], list[str]]:
    """Bad measurements, gaps, bad commands, reset and restarts under one recorder."""
    system, results, crashes = _new_part(out, settings)
    try:
        _start(system)
        system.witness.wait_matched()
        if system.wait_upright(60.0) is None:
            _say('faults: the arm did not swing up before the faults; results below are weak')
        system.start_recorder()  # started after the nodes: must still lose nothing

        def run(fn, *args) -> None:
            if system.wait_upright(40.0) is None:
                _say('faults: (the arm is not upright at the start of the next case)')
            res = fn(system, *args)
            results.append(res)
            _say(f'  ... {res.name}: {res.did}')

        run(fh.quiet_case)
        for fault in fh.MEASUREMENT_FAULTS:
            run(fh.measurement_case, fault)
        run(fh.flood_case)
        run(fh.gap_case, 0.3, settings.supervisor.max_measurement_gap)
        run(fh.gap_case, 1.5, settings.supervisor.max_measurement_gap)
        run(fh.command_case)
        run(fh.reset_case)
        run(fh.mpc_restart_case, settings.plant.command_timeout)
        run(fh.sim_restart_case)
        run(fh.quiet_case)
    finally:
        _finish(system, results, crashes)
        for res in results:
            _say('  ' + res.line())
    return results, crashes


def solver_systems(out: Path, settings: Settings) -> tuple[list[fh.CaseResult], list[str]]:
    """Each solver fault and the load case on its own mpc_node (started with parameters)."""
    cases = [
        ('solver: max_iter 1', 'max_iter = 1 (every solve)', ['-p', 'max_iter:=1'], {}, 8.0,
         False),
        ('solver: budget 0.1 ms', 'solve_budget = 1e-4 s', ['-p', 'solve_budget:=0.0001'], {},
         8.0, False),
        ('solver: 5 failures, recovery', '5 failures after 60 solves (the test hook)', [],
         {FailureInjector.ENV: 'failures=5,after=60'}, 12.0, True),
    ]
    results: list[fh.CaseResult] = []
    crashes: list[str] = []
    for name, injected, args, env, seconds, recover in cases:
        sub = out / name.split(':')[1].strip().replace(' ', '_').replace('.', '')
        system = fh.FaultSystem(sub, _params(sub, settings), mpc_args=args, mpc_env=env)
        case: list[fh.CaseResult] = []
        try:
            _start(system, recorder=True)
            res = fh.solver_case(system, name, injected, seconds, recover)
            case.append(res)
        finally:
            _finish(system, case, crashes)
            for res in case:
                results.append(res)
                _say('  ' + res.line())
    for deadline in (0.02, 0.1):
        results.append(load_case(out / f'load_{deadline:g}', settings, deadline, crashes))
        _say('  ' + results[-1].line())
    return results, crashes


def load_case(out: Path, settings: Settings, deadline: float, crashes: list[str]
              ) -> fh.CaseResult:
    """rate_hz 50 with N = 100 (dt 0.02): slower than the sample rate; no queue may build."""
    s = settings.replace(rate_hz=50.0, horizon=100, dt=0.02, deadline=deadline,
                         solve_budget=min(deadline, settings.optimiser.solve_budget),
                         plant_dt=0.001)
    system = fh.FaultSystem(out, _params(out, s))
    res = fh.CaseResult(f'load: 50 Hz, N = 100, deadline {deadline * 1e3:g} ms',
                        'measurements at 50 Hz', 0)
    case = [res]
    try:
        _start(system, recorder=True)
        t0 = time.monotonic()
        time.sleep(10.0)
        end = time.monotonic()
        res.window = (t0, end)
        st = system.witness.statuses(DIAG_NAME, t0, end)
        kv = [{v.key: v.value for v in s.values} for _, s in st]
        age = np.array([float(k['measurement_age_ms']) for k in kv if k.get('coasted') != 'true'])
        solve = np.array([float(k['solve_time_ms']) for k in kv])
        values = system.mpc_values()
        samples = len(system.witness.messages(JOINT_STATES, t0, end))
        res.count = samples
        misses = int(kv[-1]['deadline_misses']) - int(kv[0]['deadline_misses']) if kv else 0
        half = len(age) // 2
        res.did = (f'{len(st)} solves on {samples} samples, dropped '
                   f'{values.get("measurements_dropped")}, misses {misses}, solve median '
                   f'{np.median(solve):.0f} ms; measurement age median {np.median(age):.0f} / '
                   f'max {age.max():.0f} ms (first half {np.median(age[:half]):.0f}, second '
                   f'{np.median(age[half:]):.0f}: no queue)')
        res.ok = (int(values.get('measurements_dropped', 0)) > 0 and len(st) < samples
                  and np.median(age[half:]) < 3 * np.median(solve) + 40.0)
        res.upright_after = None
        res.bad_commands = system.bad_commands(t0, end)
    finally:
        _finish(system, case, crashes)
    return res


def recorder_cases(out: Path, settings: Settings) -> tuple[list[fh.CaseResult], list[str]]:
    """SIGINT/SIGTERM to the recorder at many moments; bad output paths."""
    system, results, crashes = _new_part(out, settings)
    try:
        _start(system)
        moments = (0.0, 0.05, 0.1, 0.15, 0.25, 0.4, 0.8, 1.5, 3.0, 6.0)
        for i, delay in enumerate(moments):
            for sig in (signal.SIGINT, signal.SIGTERM):
                results.append(fh.recorder_signal_case(system, delay, sig))
                _say('  ' + results[-1].line())
        bag = system.bag  # a complete bag from the last case
        for label, path, prepare in fh.recorder_path_cases(bag, out):
            results.append(fh.recorder_path_case(system, label, path, prepare))
            _say('  ' + results[-1].line())
    finally:
        crashes += _crashes(system)
        codes = system.close()
        crashes += [f'{n} ended with status {c}' for n, c in codes.items()
                    if c != 0 and n != 'record']
    return results, crashes


def _entries(mask: np.ndarray) -> int:
    """How many times a per-sample condition becomes true (a run that starts true counts)."""
    mask = np.asarray(mask, bool)
    return int(np.sum(mask[1:] & ~mask[:-1]) + (mask[0] if mask.size else 0))


def soak(out: Path, settings: Settings, minutes: float) -> tuple[bool, list[str]]:
    """Run the plain system (no relay) for `minutes`; upright throughout, memory flat."""
    system = fh.FaultSystem(out, _params(out, settings), relay=False)
    lines: list[str] = []
    ok = False
    rss: dict[str, list[tuple[float, int]]] = {'sim_node': [], 'mpc_node': [], 'record': []}
    try:
        _start(system, recorder=True)
        t0 = time.monotonic()
        reach = system.wait_upright(60.0, since=t0)
        end = t0 + minutes * 60.0
        next_line = t0 + 60.0
        while time.monotonic() < end:
            for name in rss:
                kib = fh.rss_kib(system.node(name).pid)
                if kib is not None:
                    rss[name].append((time.monotonic() - t0, kib))
            if time.monotonic() >= next_line:
                t = time.monotonic() - t0
                _say(f'  soak: {t / 60:4.1f} min, RSS ' + ', '.join(
                    f'{n} {v[-1][1] / 1024:.1f} MiB' for n, v in rss.items() if v))
                next_line += 60.0
            time.sleep(5.0)
        truth = system.witness.messages(GROUND_TRUTH, reach if reach is not None else end)
        err = np.array([model.angle_errors(m.position, settings.xf)
                        for _, m in truth]).reshape(-1, 2)
        upright = np.all(err < fh.UPRIGHT_TOL, axis=1)
        alive = all(system.node(n).alive() for n in ('sim_node', 'mpc_node'))
        held = bool(truth) and bool(upright.all())
        falls = _entries(np.any(err > 1.0, axis=1))  # [rad] a fall, not a wobble
        # as the holding sweep counts them (the error leaves FALL_TOL = 0.5 rad), per minute
        sweep_falls = _entries(np.any(err > FALL_TOL, axis=1))
        held_min = len(truth) / settings.timing.rate_hz / 60.0
        lines.append(f'soak: {minutes:g} min at {settings.timing.rate_hz:g} Hz, reached after '
                     f'{(reach - t0) if reach else math.nan:.1f} s; after that '
                     f'{len(truth)} samples, {upright.mean() * 100 if truth else 0:.2f} % upright '
                     f'(max angle error {err.max(axis=0).round(3).tolist() if truth else "-"} '
                     f'rad, held throughout: {"yes" if held else "NO"}, falls beyond 1 rad: '
                     f'{falls}; beyond {FALL_TOL:g} rad: {sweep_falls} = '
                     f'{sweep_falls / max(held_min, 1e-9):.2f} per minute), nodes alive: '
                     f'{"yes" if alive else "NO"}, bad commands {system.bad_commands()}')
        mem_ok = True
        for name, series in rss.items():
            v = np.array(series, float)
            if len(v) < 4:
                continue
            base = np.median(v[(v[:, 0] >= 60) & (v[:, 0] < 120), 1]) if minutes > 2 else v[1, 1]
            last = np.median(v[v[:, 0] >= v[-1, 0] - 60.0, 1])
            growth = (last - base) / base * 100
            flat = growth < 5.0 or name == 'record'
            mem_ok = mem_ok and flat
            lines.append(f'soak: RSS {name:<8} start {v[0, 1] / 1024:.1f} MiB, after 1-2 min '
                         f'{base / 1024:.1f} MiB, last minute {last / 1024:.1f} MiB: growth '
                         f'{growth:+.2f} %' + ('' if name != 'record' else ' (the recorder '
                                               'keeps the bag index; not held to 5 %)'))
        ok = held and alive and mem_ok
    finally:
        if system.instances.get('record'):
            system.stop_recorder(signal.SIGTERM)
            readable, found, counts = fh.bag_state(system.bag)
            lines.append(f'soak: bag {found}')
            ok = ok and readable
        system.close()
    return ok, lines


def main(argv=None) -> int:
    """Run the matrix (and the soak); print one line per case."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--config', default=str(ROOT / 'config' / 'default.yaml'))
    ap.add_argument('--out', default=None, help='folder for logs and bags (default: temporary)')
    ap.add_argument('--soak', action=argparse.BooleanOptionalAction, default=True,
                    help='run the 10 min soak after the matrix (default: on)')
    ap.add_argument('--soak-minutes', type=float, default=10.0)
    ap.add_argument('--only', choices=('main', 'solver', 'recorder', 'soak'), nargs='+',
                    help='run only these parts')
    ap.add_argument('--solve-budget', type=float, default=None, metavar='S',
                    help="solve budget [s] (default: the config's deadline, as in "
                         'test/test_faults.py: on a shared machine the 60 ms default makes '
                         'the solver fail by itself and blurs what the faults do)')
    args = ap.parse_args(argv)
    settings = load_settings(args.config)
    settings = settings.replace(solve_budget=args.solve_budget or settings.timing.deadline)
    out = Path(args.out or tempfile.mkdtemp(prefix='bench_faults-'))
    parts = args.only or ['main', 'solver', 'recorder'] + (['soak'] if args.soak else [])
    _say(f'bench_faults: {args.config} with solve_budget {settings.optimiser.solve_budget:g} s, '
         'logs '
         f'and bags in {out}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} '
         f'cores; upright = both angles within {fh.UPRIGHT_TOL:g} rad of the target for the '
         'whole second')
    results: list[fh.CaseResult] = []
    crashes: list[str] = []
    for part, fn in (('main', main_system), ('solver', solver_systems),
                     ('recorder', recorder_cases)):
        if part in parts:
            _say(f'== {part}')
            res, crash = fn(out / part, settings)
            results += res
            crashes += crash
    failed = [r for r in results if not r.ok or r.bad_commands or (r.lost or 0)]
    meas = {f.kind for f in fh.MEASUREMENT_FAULTS if f.kind}
    sim = {key for _, _, key in fh.COMMAND_FAULTS}
    unreadable = sum(1 for r in results if any('UNREADABLE' in n for n in r.notes))
    if results:
        _say(f'== summary: {len(results)} cases; bad-input kinds: {len(meas)} mpc_node '
             f'({", ".join(sorted(meas))}) + {len(sim)} sim_node ({", ".join(sorted(sim))}) '
             f'= {len(meas) + len(sim)}; crashes {len(crashes)}; bad commands '
             f'{sum(r.bad_commands for r in results)}; lost messages '
             f'{sum(r.lost or 0 for r in results)}; unreadable bags {unreadable}; '
             f'cases failing a must: {len(failed)}')
    for line in crashes:
        _say(f'   - crash: {line}')
    for r in failed:
        _say(f'   - {r.name}: {"; ".join(r.notes) or "see its line"}')
    ok = not failed and not crashes
    if 'soak' in parts:
        _say(f'== soak ({args.soak_minutes:g} min)')
        soak_ok, lines = soak(out / 'soak', settings, args.soak_minutes)
        for line in lines:
            _say('  ' + line)
        ok = ok and soak_ok
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
