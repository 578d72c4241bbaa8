# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The package's exceptions: one home, each with a message a user can act on."""

from __future__ import annotations

__all__ = ['Arm2dofError', 'ConfigError', 'SolverError', 'BagError', 'MessageError',
           'last_line']


class Arm2dofError(Exception):
    """Base class of every error this package raises on purpose."""


class ConfigError(Arm2dofError, ValueError):
    """A parameter file or a parameter value is wrong; the message names it."""


class SolverError(Arm2dofError, RuntimeError):
    """An optimiser could not be built or returned nothing usable."""


class BagError(Arm2dofError, OSError):
    """A rosbag2 bag cannot be written or read."""


class MessageError(Arm2dofError, ValueError):
    """A message that cannot be used; `kind` says why (for counting and throttled logging)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def last_line(exc: BaseException) -> str:
    """Return the last non-blank line of an exception's text (CasADi puts the cause there)."""
    lines = [t for t in str(exc).strip().splitlines() if t.strip()]
    return lines[-1] if lines else type(exc).__name__
