# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Control latency of the ROS 2 system against a bare relay, measured in the same run.

Per round: the bare reference (two minimal rclpy processes, arm2dof_tools.bare_relay: a
JointState at the config's rate answered by a Float64MultiArray with no computation, the same
QoS and transport), then sim_node, mpc_node and the recorder as real processes (the `arm2dof
demo` machinery, private DDS domain) for 10 s. Both report the measurement stamp -> command
arrival at the sim. Targets (issue 32): median <= bare median + 0.5 ms, p99 <= bare p99 + 2 ms.
`--rate 20` / `--rate 50` take config/rate_20hz.yaml / rate_50hz.yaml (the 2 s horizon at
that rate; 50 Hz is compiled: run `arm2dof simulate` with it once first, so that mpc_node
finds its compiled functions in the cache instead of compiling for minutes).
Figures, not a test: exit 1 only when a run itself fails.
Usage: python benchmarks/bench_latency.py [--rounds 3] [--config FILE | --rate 10|20|50]
    [--duration 10]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import shutil
import sys
import tempfile

from arm2dof_mpc.config import load_settings
from arm2dof_mpc.ros.demo import run_demo
from arm2dof_mpc.runs.bag import read_messages
from arm2dof_mpc.topics import COMMANDS, DIAG_NAME, DIAGNOSTICS, GROUND_TRUTH, SIM_DIAG_NAME
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RATE_CONFIGS = {10: 'default.yaml', 20: 'rate_20hz.yaml', 50: 'rate_50hz.yaml'}
MEDIAN_MARGIN_MS = 0.5   # the system's median may exceed the bare relay's by this (issue 32)
P99_MARGIN_MS = 2.0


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


def bare_relay(seconds: float, rate_hz: float = 10.0) -> np.ndarray:
    """Latencies [ms] of the bare reference: relay and sim processes on a private domain."""
    import json
    import os
    import signal

    from arm2dof_mpc.ros.processes import ChildProcess, child_env, release_domain, reserve_domain

    domain = reserve_domain()
    env = child_env(domain_id=domain)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(ROOT), env.get('PYTHONPATH')]))
    log = Path(tempfile.mkdtemp(prefix='arm2dof_bare_'))
    cmd = [sys.executable, '-m', 'arm2dof_tools.bare_relay']
    relay = ChildProcess('relay', cmd + ['relay'], env, log / 'relay.log')
    try:
        assert relay.wait_for_output('bare relay ready', 60.0), relay.output()
        sim = ChildProcess('sim', cmd + ['sim', str(seconds), str(rate_hz)], env,
                           log / 'sim.log')
        sim.wait(seconds + 60.0)
        sim.close()
        lines = [ln for ln in sim.output().splitlines() if ln.startswith('{')]
        return np.array(json.loads(lines[-1])['latency_ms']) if lines else np.array([])
    finally:
        relay.stop(signal.SIGINT, 20.0)
        release_domain(domain)
        shutil.rmtree(log, ignore_errors=True)


def system_run(settings, duration: float, config: str, record: bool) -> dict:
    """
    One run of the real system: the sim's latency figures and the controller's.

    record: as `arm2dof demo` (with the recorder, figures from the bag); else sim_node and
    mpc_node alone, as the bare pair runs, the figures from their /diagnostics.
    """
    out = Path(tempfile.mkdtemp(prefix='arm2dof_bench_latency_'))
    try:
        if record:
            res = run_demo(settings, duration, out, config_path=config, progress=None,
                           plots=False)
            return {'sim': sim_latency(res.bag), 'summary': res.summary, 'clean': res.clean}
        return _pair_run(config, duration, out)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def _pair_run(config: str, duration: float, out: Path) -> dict:
    """sim_node and mpc_node on a private domain; their statuses through a light probe."""
    import signal
    import time

    from arm2dof_mpc.ros.processes import (ChildProcess, child_env, release_domain,
                                           reserve_domain, script)
    from arm2dof_mpc.topics import MPC_READY, SIM_READY
    from diagnostic_msgs.msg import DiagnosticArray
    import rclpy
    from rclpy.node import Node

    domain = reserve_domain()
    env = child_env(domain_id=domain)
    ros = ['--ros-args', '--params-file', config]
    mpc = ChildProcess('mpc_node', [script('mpc_node'), *ros], env, out / 'mpc.log')
    sim = None
    ctx = rclpy.Context()
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    rclpy.init(context=ctx, domain_id=domain)
    node = Node('latency_probe', context=ctx)
    statuses: dict[str, list] = {SIM_DIAG_NAME: [], DIAG_NAME: []}

    def diag(msg):
        for st in msg.status:
            if st.name in statuses:
                statuses[st.name].append({kv.key: kv.value for kv in st.values})

    node.create_subscription(DiagnosticArray, DIAGNOSTICS, diag, 100)
    try:
        # a compiled configuration with a cold cache compiles first (minutes)
        assert mpc.wait_for_output(MPC_READY, 1800.0), mpc.output()
        sim = ChildProcess('sim_node', [script('sim_node'), *ros], env, out / 'sim.log')
        assert sim.wait_for_output(SIM_READY, 60.0), sim.output()
        end = time.monotonic() + duration + 1.0
        while time.monotonic() < end:
            _spin(node, ctx, 0.05)
        codes = [c.stop(signal.SIGINT, 20.0) for c in (sim, mpc)]
    finally:
        for c in (sim, mpc):
            if c is not None and c.alive():
                c.stop(signal.SIGKILL, 5.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        release_domain(domain)
    last = statuses[SIM_DIAG_NAME][-1] if statuses[SIM_DIAG_NAME] else {}
    keys = ('latency_count', 'latency_median_ms', 'latency_p99_ms', 'latency_max_ms')
    ctl = statuses[DIAG_NAME]
    fb = np.array([float(s['feedback_ms']) for s in ctl if 'feedback_ms' in s])
    summary = {'feedback_ms_median': float(np.median(fb)) if fb.size else float('nan'),
               'feedback_ms_max': float(fb.max()) if fb.size else float('nan'),
               'deadline_misses': int(ctl[-1]['deadline_misses']) if ctl else None}
    return {'sim': {k: float(last[k]) for k in keys if last.get(k)}, 'summary': summary,
            'clean': codes == [0, 0]}


def _spin(node, ctx, seconds: float) -> None:
    from rclpy.executors import SingleThreadedExecutor

    ex = getattr(_spin, 'ex', None)
    if ex is None or ex.context is not ctx:
        ex = _spin.ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
    ex.spin_once(timeout_sec=seconds)


def main(argv=None) -> int:
    """Alternate bare and system runs; one row each, then the comparison."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--config', default=None, help='parameter file (default: by --rate)')
    ap.add_argument('--rate', type=int, choices=sorted(RATE_CONFIGS), default=10,
                    help='the shipped file of this rate (the 2 s horizon)')
    ap.add_argument('--duration', type=float, default=10.0, help='seconds of control')
    ap.add_argument('--rounds', type=int, default=3)
    ap.add_argument('--record', action='store_true',
                    help='run the system as `arm2dof demo` does (with the recorder)')
    args = ap.parse_args(argv)
    if args.config is None:
        args.config = str(ROOT / 'config' / RATE_CONFIGS[args.rate])
    settings = load_settings(args.config)
    print(f'# latency: stamp -> command at the sim [ms]; {args.rounds} rounds of a bare relay '
          f'and the system ({Path(args.config).name}, {settings.optimiser.solver}, '
          f'{settings.timing.scheme}, '
          f'{settings.timing.rate_hz:g} Hz, N = {settings.problem.horizon}, {args.duration:g} s)')
    print('| round | run | median | p99 | max | commands | feedback ms median / max | '
          'deadline misses | reach s | min clearance m |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    bare_all, sys_med, sys_p99, ok = [], [], [], True
    for k in range(args.rounds):
        lat = bare_relay(args.duration, settings.timing.rate_hz)
        bare_all.append(lat)
        print(f'| {k + 1} | bare relay | {np.median(lat):.2f} | {np.percentile(lat, 99):.2f} | '
              f'{lat.max():.2f} | {lat.size} | - | - | - | - |', flush=True)
        r = system_run(settings, args.duration, args.config, args.record)
        s, sim = r['summary'], r['sim']
        ok &= r['clean']
        if sim:
            sys_med.append(sim['latency_median_ms'])
            sys_p99.append(sim['latency_p99_ms'])
        print(f'| {k + 1} | system | {sim.get("latency_median_ms", float("nan")):.2f} | '
              f'{sim.get("latency_p99_ms", float("nan")):.2f} | '
              f'{sim.get("latency_max_ms", float("nan")):.2f} | '
              f'{int(sim.get("latency_count", 0))} | '
              f'{s.get("feedback_ms_median", float("nan")):.2f} / '
              f'{s.get("feedback_ms_max", float("nan")):.2f} | {s.get("deadline_misses")} | '
              f'{s.get("reach_time_s")} | {s.get("min_clearance_m")} |', flush=True)
    bare = np.concatenate(bare_all)
    b_med, b_p99 = float(np.median(bare)), float(np.percentile(bare, 99))
    m_med, m_p99 = float(np.median(sys_med)), float(np.median(sys_p99))
    print(f'\nbare relay (all rounds): median {b_med:.2f} ms, p99 {b_p99:.2f} ms')
    print(f'system (median of the rounds): median {m_med:.2f} ms ({m_med / b_med:.2f} x, '
          f'+{m_med - b_med:.2f} ms, target <= +{MEDIAN_MARGIN_MS:g}), p99 {m_p99:.2f} ms '
          f'(+{m_p99 - b_p99:.2f} ms, target <= +{P99_MARGIN_MS:g})')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
