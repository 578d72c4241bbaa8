# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The SIGINT/SIGTERM flag of the package's processes (no imports beyond the standard library)."""

from __future__ import annotations

import signal
import threading
from typing import Any

__all__ = ['STOP', 'request_stop', 'install_stop_handlers', 'stop_requested']

STOP = threading.Event()


def request_stop(signum: int, frame: Any) -> None:
    """Set the flag (the signal handler)."""
    STOP.set()


def install_stop_handlers() -> None:
    """
    Make SIGINT and SIGTERM only set the flag at the Python level (call before rclpy.init).

    rclpy 7.1 installs its own C handlers for both signals in `rclpy.init`; they shut the
    context down (so `spin` returns or raises ExternalShutdownException) and then chain to the
    handler that was there before. With Python's defaults that previous handler raises
    KeyboardInterrupt for SIGINT at an arbitrary point (e.g. halfway through writing a bag
    record) and SIGTERM before `rclpy.init` kills the process outright. With this flag
    handler both signals end the process through the same clean path, at any moment.

    Light enough to run before the heavy imports: `arm2dof record` installs it first thing,
    because a SIGINT's KeyboardInterrupt raised inside a third-party import can be swallowed
    by a bare `except` there (seen: the recorder then ran on, ignoring the signal).
    """
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, request_stop)


def stop_requested() -> bool:
    """Tell whether SIGINT or SIGTERM arrived since install_stop_handlers."""
    return STOP.is_set()
