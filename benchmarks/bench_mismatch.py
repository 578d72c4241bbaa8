# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The arm the controller really controls (issue 19): exact, mismatched and stressed plants.

Every row is an `arm2dof sweep` (deterministic runs, 10 s, held-out seeds never used in
tuning) of config/default.yaml (far objects) or near_obstacles.yaml, the plant differing
from the controller's model by plant-only values the controller is not told (`plant.*`):
masses, link 2's length with its centre of mass, a tip payload, viscous and Coulomb joint
friction, a lower torque limit. Holding rows start at the target; the oracle rows give the
controller the true values (masses, a payload, the torque limit, joint friction). Through
MuJoCo: `plant_engine=mujoco` (the package's URDF).
For each row: success (reached), reach <= 3 s and <= 4 s, falls, runs inside an object,
the TRUE speed: share of samples above omega_max (and between the samples, looked at every
25 ms), its largest value (runs without a fall within 2.75 rad/s; every run within 8 rad/s),
safe stops. Rates with binomial 95 % intervals. Figures only from the sweep files (kept in
--out, resumable).
Usage: python benchmarks/bench_mismatch.py [--swing-seeds 1000..1099] [--hold-seeds
       1000..1199] [--mismatch-hold-seeds 1000..1099] [--mujoco-seeds 1000..1019]
       [--only exact,mismatch,hold,oracle,stress,mujoco] [--workers 2] [--out DIR]
       [--against EARLIER_OUT] [--set KEY=VALUE ...]
--set (repeatable, the sweep's syntax) applies to every row, e.g. --set sensor_rate_hz=20 for
the same tables with a sensor twice as fast as the controller.
With --against (the --out of an earlier run, e.g. before a change), a last table compares
each row run by run on the seeds both have: runs that reach within 4 s only before (lost) or
only after (won), and before -> after of the mean reach time, the runs with a fall, the runs
inside an object and the speed excess (paired: the same noise, so small changes show).
"""

from __future__ import annotations

import math
from pathlib import Path

from arm2dof_mpc.runs.sweep import format_rate, read_results, wilson
import numpy as np
from sweeps import out_folder, sweep, sweep_parser

# (row label, --set values) of one sweep each
MISMATCH = [
    ('m2 x0.8', ['plant.m2=0.8']), ('m2 x1.2', ['plant.m2=1.2']),
    ('m1 x0.8', ['plant.m1=0.8']), ('m1 x1.2', ['plant.m1=1.2']),
    ('l2 + lc2 x0.8', ['plant.l2+plant.lc2=[0.8,0.4]']),
    ('l2 + lc2 x1.2', ['plant.l2+plant.lc2=[1.2,0.6]']),
    ('payload 0.2 kg', ['plant.payload=0.2']),
    ('viscous 0.1', ['plant.viscous_friction=[0.1,0.1]']),
    ('viscous 0.2', ['plant.viscous_friction=[0.2,0.2]']),
    ('Coulomb 0.2', ['plant.coulomb_friction=[0.2,0.2]']),
    ('Coulomb 0.5', ['plant.coulomb_friction=[0.5,0.5]']),
    ('torque limit 9 N m', ['plant.tau_max=9.0']),
]
HOLD = MISMATCH[:4]
# the same controller told the true values (masses): no plant-only value left
ORACLE = [('m2 0.8 (told)', ['m2=0.8']), ('m2 1.2 (told)', ['m2=1.2']),
          ('m1 0.8 (told)', ['m1=0.8']), ('m1 1.2 (told)', ['m1=1.2'])]
# swing-up only: the rows that reach slowest, told what the arm carries and what it can give
ORACLE_SWING = ORACLE + [('payload 0.2 kg (told)', ['payload=0.2']),
                         ('torque limit 9 N m (told)', ['tau_max=9.0']),
                         ('viscous 0.1 (told)', ['viscous_friction=[0.1,0.1]']),
                         ('viscous 0.2 (told)', ['viscous_friction=[0.2,0.2]']),
                         ('Coulomb 0.2 (told)', ['coulomb_friction=[0.2,0.2]']),
                         ('Coulomb 0.5 (told)', ['coulomb_friction=[0.5,0.5]'])]
STRESS = [('m2 x1.5', ['plant.m2=1.5']), ('viscous 0.5', ['plant.viscous_friction=[0.5,0.5]']),
          ('Coulomb 1.0', ['plant.coulomb_friction=[1.0,1.0]']),
          ('payload 0.5 kg', ['plant.payload=0.5'])]
MUJOCO = [('MuJoCo exact', ['plant_engine=mujoco']),
          ('MuJoCo m2 x0.8', ['plant_engine=mujoco', 'plant.m2=0.8']),
          ('MuJoCo viscous 0.1', ['plant_engine=mujoco', 'plant.viscous_friction=[0.1,0.1]'])]
SPEED_OK = 2.75      # [rad/s] the largest true speed of a run without a fall
RUNAWAY = 8.0        # [rad/s] no run of a mismatched or stressed plant beyond this


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _rate(flags) -> str:
    flags = list(flags)
    k, n = int(sum(flags)), len(flags)
    lo, hi = wilson(k, n)
    return format_rate((k, k / n if n else math.nan, lo, hi))


def row(label: str, out: Path, cfg: str, seeds: str, start: str, sets: list[str],
        workers: int) -> None:
    """Run one sweep and print its table row."""
    sweep(out, cfg, seeds, start, sets, workers=workers)
    rs = read_results(out)
    reach = np.array([_num(r['reach_time_s']) for r in rs])
    falls = np.array([_num(r['falls']) for r in rs])
    falls = np.nan_to_num(falls, nan=0.0)
    w = np.array([_num(r['max_abs_omega']) for r in rs])
    wb = np.array([_num(r.get('max_abs_omega_between')) for r in rs])
    wb = np.where(np.isfinite(wb), wb, w)
    clear = np.array([_num(r['min_clearance_m']) for r in rs])
    exc = np.array([_num(r['omega_excess_share']) for r in rs])
    excb = np.array([_num(r.get('omega_excess_between_share')) for r in rs])
    stops = int(np.nansum([_num(r.get('safe_stops')) for r in rs]))
    calm = w[falls == 0]
    r3 = np.nan_to_num(reach, nan=np.inf) <= 3.0 + 1e-9
    r4 = np.nan_to_num(reach, nan=np.inf) <= 4.0 + 1e-9
    print(f'| {label} | {len(rs)} | {_rate(np.isfinite(reach))} | '
          f'{_rate(r3) if start == "hanging" else "-"} | '
          f'{_rate(r4) if start == "hanging" else "-"} | {_rate(falls > 0)} | '
          f'{int(np.sum(clear < 0))} | '
          f'{100 * np.nanmean(exc):.2f} / {100 * np.nanmean(excb):.2f} | '
          f'{_rate(calm <= SPEED_OK) if calm.size else "-"} | {np.nanmax(wb):.2f} | '
          f'{int(np.sum(wb > RUNAWAY))} | {stops} |', flush=True)


def folder_name(group: str, label: str) -> str:
    """Return the sweep folder of a row (`group-label`, spaces and slashes as _)."""
    return f'{group}-{label}'.replace(' ', '_').replace('/', '_')


def _by_seed(folder: Path) -> dict:
    return {int(r['seed']): r for r in read_results(folder)}


def paired(label: str, before: Path, after: Path) -> str | None:
    """Return one row comparing two sweeps of the same row run by run (None: nothing to pair)."""
    try:
        a, b = _by_seed(before), _by_seed(after)
    except (FileNotFoundError, OSError, ValueError):
        return None
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None

    def col(rs, key, fill=math.nan):
        v = np.array([_num(rs[s][key]) for s in seeds])
        return np.where(np.isfinite(v), v, fill)

    ta, tb = col(a, 'reach_time_s', np.inf), col(b, 'reach_time_s', np.inf)
    lost = int(np.sum((ta <= 4.0 + 1e-9) & (tb > 4.0 + 1e-9)))
    won = int(np.sum((tb <= 4.0 + 1e-9) & (ta > 4.0 + 1e-9)))
    dur = col(a, 'duration_s', 10.0)
    mean = (f'{np.mean(np.minimum(ta, dur)):.2f} -> {np.mean(np.minimum(tb, dur)):.2f}'
            if np.any(ta > 0) else '-')
    fa, fb = np.sum(col(a, 'falls', 0.0) > 0), np.sum(col(b, 'falls', 0.0) > 0)
    ca, cb = np.sum(col(a, 'min_clearance_m') < 0), np.sum(col(b, 'min_clearance_m') < 0)
    ea, eb = 100 * np.nanmean(col(a, 'omega_excess_share')), 100 * np.nanmean(
        col(b, 'omega_excess_share'))
    return (f'| {label} | {len(seeds)} | {lost} / {won} | {mean} | {fa} -> {fb} | '
            f'{ca} -> {cb} | {ea:.2f} -> {eb:.2f} |')


PAIRED_HEADER = ('| plant | runs paired | reach <= 4 s lost / won | mean reach s (never: the '
                 'length of the run) | runs with a fall | runs inside an object | true speed '
                 '> omega_max, % of samples |\n|---|---|---|---|---|---|---|')


HEADER = ('| plant | runs | success | reach <= 3 s | reach <= 4 s | runs with a fall | '
          'runs inside an object | true speed > omega_max, % of samples (at / between) | '
          'runs without a fall within 2.75 rad/s | largest true speed | runs > 8 rad/s | '
          'safe stops |\n|---|---|---|---|---|---|---|---|---|---|---|---|')


def main() -> int:
    """Print the tables."""
    ap = sweep_parser(__doc__)
    ap.add_argument('--swing-seeds', default='1000..1099')
    ap.add_argument('--hold-seeds', default='1000..1199')
    ap.add_argument('--mismatch-hold-seeds', default='1000..1099')
    ap.add_argument('--mujoco-seeds', default='1000..1019')
    ap.add_argument('--only', default='exact,mismatch,hold,oracle,stress,mujoco')
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--against', default=None,
                    help='an earlier --out: compare every row run by run with it')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='a parameter over every row (repeatable), e.g. sensor_rate_hz=20')
    args = ap.parse_args()
    out = out_folder(args, 'mismatch')
    only = args.only.split(',')
    sw, hd, mh = args.swing_seeds, args.hold_seeds, args.mismatch_hold_seeds
    print(f'# the controller on arms unlike its model; sweeps in {out}; 10 s runs, 10 Hz, '
          'noise std 0.25, default configuration (advanced-step, torque-error EKF)'
          + (f'; over every row: {" ".join(args.set)}' if args.set else ''))
    groups = {
        'exact': ('## exact model', [
            ('far, swing-up', 'default.yaml', sw, 'hanging', []),
            ('near, swing-up', 'near_obstacles.yaml', sw, 'hanging', []),
            ('far, holding', 'default.yaml', hd, 'target', [])]),
        'mismatch': ('## mismatched plant, far, swing-up', [
            (label, 'default.yaml', sw, 'hanging', sets) for label, sets in MISMATCH]),
        'hold': ('## mismatched plant, far, holding (beside the oracle: the true values told)', [
            (label, 'default.yaml', mh, 'target', sets) for label, sets in HOLD + ORACLE]),
        'oracle': ('## the same controller told the true values, far, swing-up (what the '
                   'physics allows)', [
                       (label, 'default.yaml', sw, 'hanging', sets)
                       for label, sets in ORACLE_SWING]),
        'stress': ('## stress rows, far, swing-up', [
            (label, 'default.yaml', sw, 'hanging', sets) for label, sets in STRESS]),
        'mujoco': ('## through MuJoCo (plant_engine: mujoco, urdf/arm2dof.urdf), far, swing-up', [
            (label, 'default.yaml', args.mujoco_seeds, 'hanging', sets)
            for label, sets in MUJOCO]),
    }
    done = []
    for name in only:
        title, rows = groups[name]
        print(f'\n{title}\n{HEADER}', flush=True)
        for label, cfg, seeds, start, sets in rows:
            folder = out / folder_name(name, label)
            row(label, folder, cfg, seeds, start, [*sets, *args.set], args.workers)
            done.append((f'{name}: {label}', folder))
    if args.against:
        print(f'\n## run by run against {args.against} (before -> after)\n{PAIRED_HEADER}')
        for label, folder in done:
            line = paired(label, Path(args.against) / folder.name, folder)
            print(line if line else f'| {label} | 0 | - | - | - | - | - |', flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
