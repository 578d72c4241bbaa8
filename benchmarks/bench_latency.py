# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Control latency of the ROS 2 system: measurement stamp to command arrival at the sim.

Runs sim_node, mpc_node and the recorder as real processes (the `arm2dof demo` machinery,
private DDS domain) for 10 s and prints the figures against the targets of issue 4
(median <= 10 ms, p99 <= 30 ms, zero deadline misses). Figures, not a test: exit 1 only when
the run itself fails.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import shutil
import sys
import tempfile

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.ros.demo import run_demo
from arm2dof_mpc.runs.bag import read_messages
from arm2dof_mpc.topics import COMMANDS, DIAG_NAME, DIAGNOSTICS, GROUND_TRUTH
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TARGET_MEDIAN_MS = 10.0
TARGET_P99_MS = 30.0
SIM_DIAG_NAME = 'arm2dof_sim: plant'


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def sim_latency(bag: Path) -> dict[str, float]:
    """Return the sim's own figures (its last status): newest sample stamp to arrival."""
    last = {}
    for _, arr in read_messages(bag, [DIAGNOSTICS])[DIAGNOSTICS]:
        for st in arr.status:
            if st.name == SIM_DIAG_NAME:
                last = {kv.key: kv.value for kv in st.values}
    keys = ('latency_count', 'latency_median_ms', 'latency_p99_ms', 'latency_max_ms')
    return {k: float(last[k]) for k in keys if last.get(k)}


def measurement_age(bag: Path) -> np.ndarray:
    """Sample stamp to its arrival at mpc_node [ms], from the controller's diagnostics."""
    out = []
    for _, arr in read_messages(bag, [DIAGNOSTICS])[DIAGNOSTICS]:
        for st in arr.status:
            if st.name == DIAG_NAME:
                kv = {k.key: k.value for k in st.values}
                try:
                    out.append(float(kv['measurement_age_ms']))
                except (KeyError, ValueError):
                    pass
    return np.array(out)


def recorder_latency(bag: Path) -> np.ndarray:
    """Cross-check [ms]: command receive time at the recorder minus the newest sample stamp."""
    msgs = read_messages(bag, [GROUND_TRUTH, COMMANDS])
    stamps = np.array(sorted(_stamp_ns(m) for _, m in msgs[GROUND_TRUTH]), dtype=np.int64)
    out = []
    for t_ns, _ in msgs[COMMANDS]:
        i = int(np.searchsorted(stamps, t_ns, side='right')) - 1
        if i >= 0:
            out.append((t_ns - int(stamps[i])) * 1e-6)
    return np.array(out)


def _mark(ok: bool) -> str:
    return 'ok' if ok else 'MISSED'


def main(argv=None) -> int:
    """Run once, print one line per figure."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--config', default=str(ROOT / 'config' / 'default.yaml'))
    ap.add_argument('--duration', type=float, default=10.0, help='seconds of control')
    ap.add_argument('--keep', action='store_true', help='keep the run folder and print it')
    args = ap.parse_args(argv)
    settings = load_settings(args.config)
    out = Path(tempfile.mkdtemp(prefix='arm2dof_bench_latency_'))
    try:
        res = run_demo(settings, args.duration, out, config_path=args.config, progress=None,
                       plots=False)
        s = res.summary
        sim = sim_latency(res.bag)
        rec = recorder_latency(res.bag)
        print(f'latency: {args.duration:g} s of control, {Path(args.config).name}, '
              f'{settings.solver}, N = {settings.horizon}, rate {settings.rate_hz:g} Hz; '
              f'exit codes {res.exit_codes}')
        if sim:
            med, p99 = sim['latency_median_ms'], sim['latency_p99_ms']
            print(f'  measurement stamp -> command at sim_node: median {med:6.2f} ms  '
                  f'[{_mark(med <= TARGET_MEDIAN_MS)} target <= {TARGET_MEDIAN_MS:g}]  '
                  f'p99 {p99:6.2f} ms  [{_mark(p99 <= TARGET_P99_MS)} target <= '
                  f'{TARGET_P99_MS:g}]  max {sim["latency_max_ms"]:6.2f} ms  '
                  f'({int(sim["latency_count"])} commands)')
        else:
            print('  measurement stamp -> command at sim_node: no figures from the sim')
        age = measurement_age(res.bag)
        if sim and age.size and 'solve_ms_median' in s:
            rest = sim['latency_median_ms'] - np.median(age) - s['solve_ms_median']
            print(f'  of which (medians): sample stamp -> mpc_node callback {np.median(age):.2f} '
                  f'ms, callback -> command published {s["solve_ms_median"]:.2f} ms, '
                  f'publish -> sim_node callback ~{rest:.2f} ms')
        if rec.size:
            print(f'  (cross-check at the recorder: median {np.median(rec):6.2f} ms, p99 '
                  f'{np.percentile(rec, 99):6.2f} ms, {rec.size} commands)')
        misses = s.get('deadline_misses')
        print(f'  deadline misses: {misses} of {s.get("solves")} solves '
              f'(deadline {settings.deadline * 1e3:g} ms)  [{_mark(misses == 0)} target 0]')
        print(f'  solve time (measurement arrival -> command published): median '
              f'{s.get("solve_ms_median", float("nan")):.2f} ms, p95 '
              f'{s.get("solve_ms_p95", float("nan")):.2f} ms, max '
              f'{s.get("solve_ms_max", float("nan")):.2f} ms')
        print(f'  control: reach {s.get("reach_time_s")} s, min clearance '
              f'{s.get("min_clearance_m")} m, controller joined '
              f'{s.get("control_start_s", 0.0):.1f} s after the first sample')
        if args.keep:
            print(f'  run folder: {out}')
        return 0 if res.clean else 1
    finally:
        if not args.keep:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == '__main__':
    sys.exit(main())
