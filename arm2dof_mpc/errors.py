# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The package's exceptions: one home, each with a message a user can act on."""

from __future__ import annotations

__all__ = ['Arm2dofError', 'ConfigError', 'SolverError', 'BagError']


class Arm2dofError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(Arm2dofError, ValueError):
    """A parameter file or a parameter value is wrong; the message names it."""


class SolverError(Arm2dofError, RuntimeError):
    """An optimiser could not be built or returned nothing usable."""


class BagError(Arm2dofError, OSError):
    """A rosbag2 bag cannot be written or read."""
