# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
What the optimal control problem takes per solve: one named description and its vector layout.

`ProblemParameters` is every number an OCP solve takes (initial state, previous torque,
target, objects, weights, limits, per-node back-offs, a known torque offset); the structure
(horizon, objects' count, which points are constrained) is fixed when the solver is built.
`ParameterLayout` is the one place that lays those fields out in the NLP's parameter vector
p: the transcription takes its symbols, everybody else packs and reads p through it by field
name. Adding a field touches `ProblemParameters`, `FIELDS` here, the expression that uses
the symbol (`control/problem/transcription.py`) and the code that sets the value; nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
import math
from typing import Any

from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.errors import ConfigError
import casadi as ca
import numpy as np

__all__ = ['ProblemParameters', 'ParameterLayout', 'weight_matrix', 'FIELDS',
           'OMEGA_UNBOUNDED']

OMEGA_UNBOUNDED = 1e6  # [rad/s] the speed limit standing in for "none" (no inf in p)


def weight_matrix(w, n: int, name: str) -> np.ndarray:
    """Diagonal (vector of n) or full (n x n, symmetric PSD) weight as an n x n matrix."""
    a = np.asarray(w, float)
    if a.ndim == 1:
        if a.shape != (n,):
            raise ConfigError(f'{name} must have {n} diagonal entries, got {a.shape[0]}')
        a = np.diag(a)
    elif a.shape != (n, n):
        raise ConfigError(f'{name} must be {n}x{n} (square), got {a.shape[0]}x{a.shape[1]}')
    if not np.all(np.isfinite(a)):
        raise ConfigError(f'{name} has non-finite entries')
    if not np.allclose(a, a.T):
        raise ConfigError(f'{name} must be symmetric')
    if np.linalg.eigvalsh(a).min() < -1e-12:
        raise ConfigError(f'{name} must be positive semi-definite (no negative weights)')
    return a


@dataclass
class ProblemParameters:
    """Every number one solve of the multiple-shooting OCP takes."""

    x_init: np.ndarray                  # (4,) initial state [rad, rad, rad/s, rad/s]
    x_target: np.ndarray                # (4,) target state
    obstacles: np.ndarray               # (n, 3) circles, rows [x, y, r] [m]
    Q: np.ndarray                       # (4, 4) state weight (or its diagonal)
    R: np.ndarray                       # (2, 2) torque weight (or its diagonal)
    slack_weight: float                 # L1 penalty of the softened state constraints
    obstacle_margin: float = 0.0        # [m] link 2 kept this far outside every circle
    omega_limit: float = math.inf       # [rad/s] |omega_i| bound of the planned states
    r_rate: np.ndarray = field(default_factory=lambda: np.zeros(NU))   # weight on u_k - u_k-1
    u_prev: np.ndarray = field(default_factory=lambda: np.zeros(NU))   # [N m] torque before u_0
    # [N m] torque acting on the arm besides the command (an estimated torque error): the
    # plan's dynamics are x_k+1 = F(x_k, u_k + tau_offset); the bounds stay on u_k
    tau_offset: np.ndarray = field(default_factory=lambda: np.zeros(NU))
    # the gain error of the command: the plan's dynamics use (1 + tau_gain) u_k + tau_offset
    tau_gain: np.ndarray = field(default_factory=lambda: np.zeros(NU))
    # (N+1, n_path) per node and path row (the rows of ocp.path_rows, in their units):
    # each row g >= 0 is tightened to g >= backoff (zoRO-style); None: no back-off
    backoff: np.ndarray | None = None

    def replace(self, **changes: Any) -> ProblemParameters:
        """Return a copy with some fields changed."""
        return replace(self, **changes)


# field name -> shape of its symbol in p, as a function of (N, n_obstacles, n_path); the
# order of this table is the order of p
FIELDS: dict[str, Any] = {
    'x_init': lambda N, n, r: (NX, 1),
    'x_target': lambda N, n, r: (NX, 1),
    'obstacles': lambda N, n, r: (3 * n, 1),
    'Q': lambda N, n, r: (NX, NX),
    'R': lambda N, n, r: (NU, NU),
    'obstacle_margin': lambda N, n, r: (1, 1),
    'omega_limit': lambda N, n, r: (1, 1),
    'slack_weight': lambda N, n, r: (1, 1),
    'r_rate': lambda N, n, r: (NU, 1),
    'u_prev': lambda N, n, r: (NU, 1),
    'tau_offset': lambda N, n, r: (NU, 1),
    'tau_gain': lambda N, n, r: (NU, 1),
    'backoff': lambda N, n, r: (r, N + 1),
}


class ParameterLayout:
    """The parameter vector p of one transcription: symbols, slices, packing by field name."""

    def __init__(self, N: int, n_obstacles: int, n_path: int) -> None:
        self.N, self.n_obstacles, self.n_path = int(N), int(n_obstacles), int(n_path)
        self.shapes = {name: shape(self.N, self.n_obstacles, self.n_path)
                       for name, shape in FIELDS.items()}
        self.sym: dict[str, ca.SX] = {name: ca.SX.sym(name, *shape)
                                      for name, shape in self.shapes.items()}
        self._slices: dict[str, slice] = {}
        n = 0
        for name, (rows, cols) in self.shapes.items():
            self._slices[name] = slice(n, n + rows * cols)
            n += rows * cols
        self.size = n
        self.p = ca.vertcat(*(ca.vec(self.sym[name]) for name in FIELDS))
        missing = {f.name for f in fields(ProblemParameters)} ^ set(FIELDS)
        if missing:  # (a field added to one table and not the other)
            raise AssertionError(f'ProblemParameters and FIELDS differ in {sorted(missing)}')

    def path_backoff(self, k: int) -> ca.SX:
        """Back-offs of node k's path rows (a column of n_path symbols)."""
        return self.sym['backoff'][:, k]

    # ---- packing ----
    def pack(self, prob: ProblemParameters) -> np.ndarray:
        """Return the numeric vector p of a problem description (shapes checked)."""
        p = np.empty(self.size)
        for name in FIELDS:
            self.put(p, name, getattr(prob, name))
        return p

    def put(self, p: np.ndarray, name: str, value: Any) -> None:
        """Write one field's value into p (in place)."""
        p[self._slices[name]] = self._values(name, value)

    def get(self, p: np.ndarray, name: str) -> np.ndarray:
        """Return one field's entries of p (a view; matrices column-major as in p)."""
        return np.asarray(p)[self._slices[name]]

    def mask(self, *names: str) -> np.ndarray:
        """Boolean mask of p over the given fields."""
        m = np.zeros(self.size, bool)
        for name in names:
            m[self._slices[name]] = True
        return m

    def _values(self, name: str, value: Any) -> np.ndarray:
        """Return the field's entries in p's order, validated against its shape."""
        rows, cols = self.shapes[name]
        if name == 'obstacles':
            obs = np.asarray(value, float).reshape(-1, 3)
            if obs.shape[0] != self.n_obstacles:
                raise ConfigError(f'the problem was built for {self.n_obstacles} objects, '
                                  f'got {obs.shape[0]}')
            return obs.ravel()
        if name in ('Q', 'R'):
            return weight_matrix(value, rows, name).ravel(order='F')
        if name == 'omega_limit':
            return np.array([value if math.isfinite(value) else OMEGA_UNBOUNDED], float)
        if name == 'backoff':
            if value is None:
                return np.zeros(rows * cols)
            b = np.asarray(value, float)
            if b.shape != (cols, rows):
                raise ConfigError(f'backoff must be (N + 1, rows) = ({cols}, {rows}), '
                                  f'got {b.shape}')
            return b.ravel()    # (N+1, n_path) row-major = the (n_path, N+1) symbol by column
        a = np.asarray(value, float)
        if name == 'r_rate':   # one weight for both joints allowed
            return np.broadcast_to(a, (rows,)).copy()
        return a.reshape(rows * cols)
