# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""An in-process node on its own rclpy context, watching a system of child processes."""

from __future__ import annotations

import os
from typing import Mapping

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

__all__ = ['ProbeNode']


class ProbeNode:
    """
    A node of this process on a private context and DDS domain, with its own executor.

    Used by `arm2dof demo` (its monitor), the fault witness and the tests' probe. No rclpy
    signal handlers are installed: Ctrl-C stays a KeyboardInterrupt of the caller. `env`
    (e.g. the DDS settings of the children): set in os.environ before the participant is made
    (DDS reads them then) and restored by close().
    """

    def __init__(self, name: str, domain_id: int, env: Mapping[str, str] | None = None) -> None:
        wanted = dict(env or {})
        self._saved_env = {key: os.environ.get(key) for key in wanted}
        os.environ.update(wanted)
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self) -> None:
        """Destroy the node, shut its context down and restore the environment."""
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        for key, value in self._saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
