# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""What every solver back-end returns, and the one method each of them implements."""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, Protocol

import numpy as np

__all__ = ['SolveResult', 'Solver', 'failed_result']


@dataclass
class SolveResult:
    """What one solve returned, whatever the back-end."""

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    cost: float
    status: str
    success: bool          # converged (or acceptable) with finite numbers
    iterations: int
    wall_s: float          # wall time of the solve call [s]
    max_infeasibility: float = math.nan
    # the converged SQP's last QP factorisation (rti.QpFactorisation), for the feedback
    # law's sensitivity; None from every other back-end
    factorisation: Any = None


class Solver(Protocol):
    """A back-end built once on one `MultipleShooting` problem, then solved many times."""

    ocp: object   # the MultipleShooting problem it was built on

    def solve(self, w0: np.ndarray, p: np.ndarray, lam_x0: np.ndarray | None = None,
              lam_g0: np.ndarray | None = None) -> SolveResult:
        """One solve from the guess (w0, lam_x0, lam_g0) with the parameter vector p."""


def failed_result(ocp, status: str, wall_s: float, iterations: int = 0) -> SolveResult:
    """Return a result without a usable solution (NaN primal, zero multipliers)."""
    n = ocp.nw
    return SolveResult(np.full(n, np.nan), np.zeros(n), np.zeros(ocp.ng), math.nan, status,
                       False, iterations, wall_s)
