# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Shared by the sweep benchmarks: run `arm2dof sweep`, read its cases back (case_table rows)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
import subprocess
import sys
import tempfile
import time

from arm2dof_mpc.config import load_parameter_file
from arm2dof_mpc.ros.processes import script
from arm2dof_mpc.runs.sweep import case_table, plan_sweep, read_results

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'


def sweep(out: Path, config: str, seeds: str, start: str, sets: list[str] = (),
          workers: int = 2, duration: float = 10.0) -> tuple[list[dict], float]:
    """Run (or resume) one sweep through the command line; (its case table, wall seconds)."""
    cmd = [script('arm2dof'), 'sweep', '--config', str(CONFIG / config), '--seeds', seeds,
           '--start', start, '--duration', str(duration), '--workers', str(workers),
           '--out', str(out)]
    for s in sets:
        cmd += ['--set', s]
    t0 = time.monotonic()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=sys.stderr)
    wall = time.monotonic() - t0
    plan = plan_sweep(load_parameter_file(CONFIG / config), list(sets), seeds, start, duration,
                      config=str(CONFIG / config))
    return case_table(plan, read_results(out)), wall


def sweep_parser(doc: str) -> argparse.ArgumentParser:
    """Return a sweep benchmark's argument parser (its docstring's line 2, and --out)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[1])
    ap.add_argument('--out', default=None, help='keep the sweep folders here (resumable)')
    return ap


def out_folder(args: argparse.Namespace, name: str) -> Path:
    """Return the --out folder, or a new temporary one for the benchmark `name`."""
    return Path(args.out or tempfile.mkdtemp(prefix=f'arm2dof_bench_{name}_'))


def falls_per_minute(out: Path) -> tuple[int, float, float]:
    """(falls, minutes after the reach, falls per minute) over the runs of a sweep folder."""
    falls, minutes = 0, 0.0
    for r in read_results(out):
        reach = r.get('reach_time_s')
        if reach in (None, ''):
            continue
        falls += int(float(r['falls']))
        minutes += (float(r['duration_s']) - float(reach)) / 60.0
    return falls, minutes, falls / minutes if minutes else math.nan
