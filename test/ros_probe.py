# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Test helpers: an isolated DDS domain, child nodes, and an in-process probe node."""

from __future__ import annotations

from pathlib import Path
import signal
import sys
import time
from typing import Any, Callable

from arm2dof_mpc.ros.probe_node import ProbeNode
from arm2dof_mpc.ros.processes import child_env, ChildProcess, DDS_ENV, reserve_domain, script
from rclpy.qos import QoSProfile, ReliabilityPolicy

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'default.yaml'


def private_domain() -> int:
    """Reserve a random domain id for one test, held by this process (see reserve_domain)."""
    return reserve_domain()


def isolated_env(domain_id: int) -> dict[str, str]:
    """Environment for children and for this process's probe: SHM, localhost, own domain."""
    env = child_env(domain_id=domain_id)
    env.update(DDS_ENV)
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def start_node(name: str, args: list[str], env: dict[str, str], tmp_path: Path
               ) -> ChildProcess:
    """Start a console script like a user does: `name --ros-args ...`."""
    # the package's nodes unblock the stop signals once their handlers are in (none is lost)
    return ChildProcess(name, [script(name), *args], env, tmp_path / f'{name}.log',
                        hold_signals=True)


def refused_start(name: str, params: Path, tmp_path: Path, timeout: float
                  ) -> tuple[int, list[str], str]:
    """Start node `name` on a parameter file it must refuse: (exit code, ERROR lines, output)."""
    import pytest

    child = start_node(name, ['--ros-args', '--params-file', str(params)],
                       isolated_env(private_domain()), tmp_path)
    code = child.wait(timeout)
    if code is None:
        child.stop(signal.SIGKILL)
        child.close()
        pytest.fail(f'{name} kept running on a parameter file it must refuse')
    child.close()
    out = child.output()
    return code, [ln for ln in out.splitlines() if 'ERROR' in ln], out


def start_module(name: str, module: str, args: list[str], env: dict[str, str], tmp_path: Path
                 ) -> ChildProcess:
    """Start `python -m module args` (for tools without a console script)."""
    return ChildProcess(name, [sys.executable, '-m', module, *args], env,
                        tmp_path / f'{name}.log')


class Probe(ProbeNode):
    """A node in the test process on the test's private domain, recording what arrives."""

    def __init__(self, domain_id: int, name: str = 'test_probe') -> None:
        # DDS reads these when the participant is made; restored in close() so that they do
        # not leak into other tests of the session
        super().__init__(name, domain_id, env=dict(DDS_ENV, ROS_DOMAIN_ID=str(domain_id)))
        self.received: dict[str, list[tuple[float, Any]]] = {}

    def subscribe(self, msg_type: Any, topic: str, depth: int = 1000) -> list:
        """Record (arrival monotonic time, msg) of every message on topic."""
        store: list[tuple[float, Any]] = self.received.setdefault(topic, [])
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(msg_type, topic,
                                      lambda m: store.append((time.monotonic(), m)), qos)
        return store

    def spin_for(self, seconds: float) -> None:
        """Process callbacks for a while."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def spin_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Process callbacks until predicate() holds or timeout passes."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 10.0) -> Any:
        """Call a service and wait for the answer (None on timeout)."""
        client = self.node.create_client(srv_type, name)
        try:
            if not self.spin_until(client.service_is_ready, timeout):
                return None
            future = client.call_async(request)
            self.spin_until(future.done, timeout)
            return future.result() if future.done() else None
        finally:
            self.node.destroy_client(client)


def stop(child: ChildProcess, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
    """Stop a child with sig (SIGKILL after timeout); its exit status."""
    return child.stop(sig, timeout)
