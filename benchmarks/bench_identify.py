# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The second run: swing-ups with the arm `arm2dof identify` fitted to one recorded run.

For each plant of bench_mismatch.py's mismatch rows (and the exact arm): one 10 s swing-up
of the unknowing controller (config/default.yaml, far objects, the row's plant-only values,
noise seed --id-seed, outside the held-out seeds), `arm2dof identify` on that run (its
parameters.yaml: the simulated arm stays the row's, pinned in the written file), then an
`arm2dof sweep` of the written file over the held-out seeds: the row's table of
bench_mismatch.py, the fitted values, and with --against (an earlier bench_mismatch.py
--out) the run-by-run comparison with the unknowing controller on the same seeds. The
first four rows (bench_mismatch.py's holding rows) are also held from the target with the
fitted file (--hold-seeds; beside bench_mismatch.py's unknowing and told holding rows).
Usage: python benchmarks/bench_identify.py [--seeds 1000..1099] [--hold-seeds 1000..1099]
       [--id-seed 900] [--only LABEL,...] [--workers 2] [--out DIR]
       [--against BENCH_MISMATCH_OUT]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import subprocess
import sys
import tempfile

from arm2dof_mpc.ros.processes import script
from bench_mismatch import folder_name, HEADER, HOLD, MISMATCH, paired, PAIRED_HEADER, row
from sweeps import CONFIG

# the torque limit row is left out: the fit uses the applied torque and finds the arm exact
ROWS = [('exact', [])] + [(label, sets) for label, sets in MISMATCH if 'torque' not in label]


def _folder(label: str) -> str:
    return label.replace(' ', '_').replace('/', '_')


def identified_file(folder: Path, sets: list[str], seed: int) -> Path:
    """Record one unknowing swing-up and fit the arm to it (kept in folder; resumable)."""
    folder.mkdir(parents=True, exist_ok=True)
    run, out = folder / 'identification_run', folder / 'identified.yaml'
    if not (run / 'trajectory.csv').is_file():
        cmd = [script('arm2dof'), 'simulate', '--config', str(CONFIG / 'default.yaml'),
               '--seed', str(seed), '--out', str(run), '--no-plots', '--force']
        for s in sets:
            cmd += ['--set', s]
        subprocess.run(cmd, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not out.is_file():
        done = subprocess.run([script('arm2dof'), 'identify', str(run), '--out', str(out)],
                              check=True, capture_output=True, text=True)
        table = [ln for ln in done.stdout.splitlines() if ln.startswith(('m2', 'lc2', 'I'))]
        (folder / 'fitted.txt').write_text('\n'.join(table) + '\n')
    return out


def main() -> int:
    """Print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--seeds', default='1000..1099')
    ap.add_argument('--hold-seeds', default='1000..1099')
    ap.add_argument('--id-seed', type=int, default=900)
    ap.add_argument('--only', default=None, help='row labels, comma-separated')
    ap.add_argument('--workers', type=int, default=2)
    ap.add_argument('--out', default=None, help='keep the folders here (resumable)')
    ap.add_argument('--against', default=None,
                    help='a bench_mismatch.py --out: the unknowing controller, run by run')
    args = ap.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix='arm2dof_bench_identify_'))
    rows = [r for r in ROWS if args.only is None or r[0] in args.only.split(',')]
    print(f'# swing-ups (far, {args.seeds}) with the arm fitted to one run (seed '
          f'{args.id_seed}) of the unknowing controller; folders in {out}')
    print('\n## fitted (parameter, file, fitted, std)', flush=True)
    files = {}
    for label, sets in rows:
        files[label] = identified_file(out / _folder(label), sets, args.id_seed)
        fitted = (out / _folder(label) / 'fitted.txt').read_text().split('\n')
        print(f'- {label}: ' + '; '.join(' '.join(ln.split()) for ln in fitted if ln),
              flush=True)
    print(f'\n## swing-up with the fitted arm\n{HEADER}', flush=True)
    for label, _sets in rows:
        row(f'{label} (fitted)', out / _folder(label) / 'sweep', str(files[label]),
            args.seeds, 'hanging', [], args.workers)
    holding = [label for label, _sets in rows if label in dict(HOLD)]
    if holding:
        print(f'\n## holding with the fitted arm\n{HEADER}', flush=True)
    for label in holding:
        row(f'{label} (fitted)', out / _folder(label) / 'hold', str(files[label]),
            args.hold_seeds, 'target', [], args.workers)
    if args.against:
        print(f'\n## run by run: unknowing ({args.against}) -> fitted\n{PAIRED_HEADER}')
        pairs = [(label, folder_name('exact', 'far, swing-up') if label == 'exact' else
                  folder_name('mismatch', label), 'sweep') for label, _sets in rows]
        pairs += [(f'{label}, holding', folder_name('hold', label), 'hold')
                  for label in holding]
        for label, group, sub in pairs:
            line = paired(label, Path(args.against) / group,
                          out / _folder(label.split(',')[0]) / sub)
            print(line if line else f'| {label} | 0 | - | - | - | - | - |', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
