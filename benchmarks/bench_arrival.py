# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The node's measurement-to-command work in process, on a core that idles between samples.

mpc_node's path without DDS: a JointState in (`read_joint_state`), the MeasurementSupervisor
and the ControlLoop sample, the torque into the preallocated command message; then, as the
node does after publishing, the advanced-step preparation, and the process sleeps until the
next sample (`--idle`, default one period: caches and branch predictors go cold as in the
node, where the same work takes about 3x its back-to-back time). Seeds alternate between the
arrival path (loop/arrival.py) and every sample the general way, in the same run. Prints
median / p99 / max [ms] per mode, overall and per feedback path.
Usage: python benchmarks/bench_arrival.py [--config FILE] [--seeds 3] [--duration 10]
    [--idle SECONDS]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import time

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.control.loop.control_loop import ControlLoop
from arm2dof_mpc.control.loop.supervisor import MeasurementSupervisor
from arm2dof_mpc.ros.messages import arrays_to_joint_state, read_joint_state, torque_to_command
from arm2dof_mpc.sim.plant import make_plant
from arm2dof_mpc.topics import JOINT_NAMES
import numpy as np
from std_msgs.msg import Float64MultiArray

ROOT = Path(__file__).resolve().parents[1]
DELAY = 0.0015   # [s] measurement stamp -> command, as in the node (the plant's torque switch)


def run(s, seed: int, duration: float, idle: float, arrival: bool) -> list[tuple[str, float]]:
    """(path, ms) of every sample of one run from hanging."""
    loop = ControlLoop(s)
    if not arrival:
        loop.arrival = None
    sup = MeasurementSupervisor.from_settings(loop, s)
    plant = make_plant(s, seed)
    cmd = Float64MultiArray(data=[0.0, 0.0])
    period_ns = int(round(1e9 / s.timing.rate_hz))
    out = []
    for k in range(int(round(duration * s.timing.rate_hz))):
        stamp = 10**10 + k * period_ns
        msg = arrays_to_joint_state(plant.measure(), plant.u, stamp)
        t0 = time.perf_counter()
        x, effort, stamp_ns = read_joint_state(msg, JOINT_NAMES)
        solved = sup.measurement(x, effort, stamp_ns, stamp + 500_000)
        torque_to_command(solved.sample.step.u, cmd)
        ms = (time.perf_counter() - t0) * 1e3
        out.append((solved.sample.step.path, ms))
        plant.advance(DELAY)
        plant.set_torque(solved.sample.step.u)
        sup.published(solved, stamp + int(DELAY * 1e9))
        loop.prepare((stamp_ns + period_ns) * 1e-9)
        plant.advance(1.0 / s.timing.rate_hz - DELAY)
        left = idle - (time.perf_counter() - t0)
        if left > 0:
            time.sleep(left)
    return out


def _stats(v: list[float]) -> str:
    a = np.asarray(v, float)
    return f'{np.median(a):.3f} / {np.percentile(a, 99):.3f} / {a.max():.3f}' if a.size else '-'


def main() -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--config', default=str(ROOT / 'config' / 'default.yaml'))
    ap.add_argument('--seeds', type=int, default=3)
    ap.add_argument('--duration', type=float, default=10.0)
    ap.add_argument('--idle', type=float, default=None,
                    help='seconds from one sample to the next (default: the period)')
    args = ap.parse_args()
    s = load_settings(args.config)
    idle = 1.0 / s.timing.rate_hz if args.idle is None else args.idle
    rows: dict[bool, list[tuple[str, float]]] = {True: [], False: []}
    for seed in range(args.seeds):
        for arrival in (True, False):
            rows[arrival] += run(s, seed, args.duration, idle, arrival)[1:]  # (the first)
    print(f'# measurement -> command in process, {Path(args.config).name}, seeds '
          f'0..{args.seeds - 1} x {args.duration:g} s, {idle * 1e3:g} ms from sample to sample '
          f'(ms: median / p99 / max); load average '
          f'{", ".join(f"{v:.2f}" for v in os.getloadavg())}')
    paths = sorted({p for r in rows.values() for p, _ in r})
    print('| mode | all samples | ' + ' | '.join(paths) + ' |')
    print('|---|---|' + '---|' * len(paths))
    for arrival, name in ((True, 'arrival path'), (False, 'general path only')):
        r = rows[arrival]
        cells = [f'{_stats([ms for p, ms in r if p == path])} ({sum(p == path for p, _ in r)})'
                 for path in paths]
        print(f'| {name} | {_stats([ms for _, ms in r])} | ' + ' | '.join(cells) + ' |')
    print(f'(load average at the end: {", ".join(f"{v:.2f}" for v in os.getloadavg())})')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
