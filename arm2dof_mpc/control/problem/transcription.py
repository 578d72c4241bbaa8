# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Direct multiple-shooting transcription shared by the open-loop problem and the MPC.

Decision vector, stage-wise (the order a structure-exploiting solver expects):
    w = [x_0, u_0, (s_0), x_1, u_1, (s_1), ..., x_N, (s_N)]
Constraints, stage-wise: stage k holds [x_0 - x_init (k = 0)], [path constraints of node k],
[x_{k+1} - F(x_k, u_k)]; the last block holds the path constraints of node N and, for the
open loop, the terminal equality. Path constraints are the speed bounds and the clearance of
the P+1 link-2 points to every object; with `soft=True` each node has a slack s_k >= 0 per
kind of row, s_k = [speed slack (rad/s), clearance slack (m)] (the second only when there is
a clearance row), under an exact L1 penalty. Separate slacks: a speed that the plan cannot
meet (a measured state beyond the limit) does not relax the clearances, and the reverse.

Everything that may change between solves (initial state, target, objects, weights,
margins) is a parameter p of the NLP, so a solver is built once and re-used.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import ArmParams, NU, NX
from arm2dof_mpc.control.problem.parameters import (ParameterLayout, ProblemParameters,
                                                    weight_matrix)
from arm2dof_mpc.errors import ConfigError
import casadi as ca
import numpy as np

__all__ = ['OcpDims', 'MultipleShooting', 'reachable_points', 'weight_matrix',
           'ProblemParameters']


@dataclass(frozen=True)
class OcpDims:
    """The structure of one transcription (fixed when the solver is built)."""

    N: int                          # number of intervals
    dt: float                       # [s] interval length (one RK4 step)
    n_obstacles: int
    link_points: int                # P
    rk4_steps: int                  # RK4 sub-steps per interval (1: the paper's)
    soft: bool = True               # slack on the state constraints
    first_constrained_node: int = 1  # state constraints on nodes first..N
    terminal_nodes: int = 0         # x_k = xf for k = N - terminal_nodes .. N (0: none)
    # per object, the link-2 points (0 = elbow .. P = tip) whose clearance is constrained;
    # None: all of them. `reachable_points` leaves out those that can never come near.
    checked_points: tuple[tuple[int, ...], ...] | None = None

    def __post_init__(self) -> None:
        if self.N < 1:
            raise ConfigError(f'horizon N = {self.N} must be >= 1')
        if not self.dt > 0:
            raise ConfigError(f'dt = {self.dt} must be > 0')
        if self.terminal_nodes > self.N:
            raise ConfigError(f'terminal_nodes = {self.terminal_nodes} must be <= N = {self.N}')
        if self.checked_points is not None and len(self.checked_points) != self.n_obstacles:
            raise ConfigError(f'checked_points: {len(self.checked_points)} entries for '
                              f'{self.n_obstacles} objects')

    @property
    def points(self) -> tuple[tuple[int, ...], ...]:
        """Per object, the indices of the constrained link-2 points."""
        if self.checked_points is None:
            return tuple(tuple(range(self.link_points + 1)) for _ in range(self.n_obstacles))
        return tuple(tuple(sorted(set(c))) for c in self.checked_points)


# a point is left out only when it stays this much further from an object than required
REACH_TOL = 0.05  # [m]


def reachable_points(arm: ArmParams, obstacles, margin: float, n_points: int,
                     tol: float = REACH_TOL) -> tuple[tuple[int, ...], ...]:
    """
    Per object, the link-2 points that can come within `margin` (+ tol) of it in any pose.

    Point i lies at s = i / P along link 2, so at a distance from the shoulder between
    |l1 - s l2| and l1 + s l2, whatever the angles. When the object's circle stays outside
    that annulus by more than margin + tol, the point's clearance constraint can never be
    active: the NLP without it has the same solutions and is smaller (fewer rows for the
    linear solver in every iteration).
    """
    out = []
    for cx, cy, r in np.asarray(obstacles, float).reshape(-1, 3):
        d = math.hypot(cx, cy)
        keep = []
        for i in range(n_points + 1):
            s = i / n_points
            lo, hi = abs(arm.l1 - s * arm.l2), arm.l1 + s * arm.l2
            gap = d - hi if d > hi else (lo - d if d < lo else 0.0)
            if gap - r <= margin + tol:
                keep.append(i)
        out.append(tuple(keep))
    return tuple(out)


class MultipleShooting:
    """The NLP of one horizon: symbolic expressions, bounds, and (un)packing helpers."""

    def __init__(self, arm: ArmParams, dims: OcpDims, tau_max: float) -> None:
        self.arm = arm
        self.dims = dims
        self.tau_max = float(tau_max)
        self.n_path = 4 + sum(len(c) for c in dims.points)
        # slacks per node: one for the speed rows, one for the clearance rows (if any)
        self.ns = (1 + (self.n_path > 4)) if dims.soft else 0
        self._declare_parameters()
        # ---- dynamics: one RK4 interval, F(x, u) ----
        self.F = model.rk4_function(arm, dims.rk4_steps, h=dims.dt)
        self._assemble()

    # ---- parameters: laid out by control/problem/parameters.py ----
    def _declare_parameters(self) -> None:
        """Lay out the parameter vector p and its symbols by field name (`layout.sym[name]`)."""
        self.layout = ParameterLayout(self.dims.N, self.dims.n_obstacles, self.n_path)
        self.p = self.layout.p
        self.n_p = self.layout.size

    # ---- objects and speed bounds (path constraints of one node) ----
    def _path(self, x, s, k: int) -> list:
        """Return node k's g in g >= 0 form: speed bounds (4), then clearances (object-major)."""
        ps = self.layout.sym
        obs, wmax, margin = ps['obstacles'], ps['omega_limit'], ps['obstacle_margin']
        backoff = self.layout.path_backoff(k)
        obstacles = [(obs[3 * j], obs[3 * j + 1], obs[3 * j + 2])
                     for j in range(self.dims.n_obstacles)]
        speed = s[0] if self.ns else 0
        clear = s[self.ns - 1] if self.ns else 0
        g = [wmax - x[2] + speed, wmax + x[2] + speed, wmax - x[3] + speed, wmax + x[3] + speed]
        for c in model.clearances(x[0], x[1], self.arm, obstacles, self.dims.link_points, ca,
                                  eps=1e-12, points=self.dims.points):
            g.append(c - margin + clear)
        return [gi - backoff[i] for i, gi in enumerate(g)]

    def clearance_jacobian(self, theta: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
        """
        Return each clearance row's gradient in the angles at n states: (n, n_clearance, 2).

        theta (n, 2) [rad]; obstacles (n_obstacles, 3) rows [x, y, r]. The rows are the
        path rows after the four speed rows, in their order.
        """
        theta = np.atleast_2d(np.asarray(theta, float))
        n_c = self.n_path - 4
        if n_c == 0:
            return np.zeros((theta.shape[0], 0, 2))
        n = theta.shape[0]
        if getattr(self, '_clear_jac', None) is None:
            x = ca.SX.sym('x', 4)
            c = ca.vertcat(*self._path(x, ca.SX.zeros(self.ns), 1)[4:])
            self._clear_jac = ca.Function(
                'clearance_jacobian', [x[:2], self.layout.sym['obstacles']],
                [ca.jacobian(c, x[:2])])
            self._clear_jac_maps: dict[int, ca.Function] = {}
        if n not in self._clear_jac_maps:    # (built once per n: N in every solve)
            self._clear_jac_maps[n] = self._clear_jac.map(n)
        J = self._clear_jac_maps[n](theta.T, np.asarray(obstacles, float).ravel())
        return np.asarray(J.full()).reshape(n_c, n, 2).transpose(1, 0, 2)

    @property
    def path_rows(self) -> list[tuple]:
        """Return what each path row bounds: ('speed', i) i = 0..3, ('clearance', j, point)."""
        return [('speed', i) for i in range(4)] + [
            ('clearance', j, i) for j, keep in enumerate(self.dims.points) for i in keep]

    # ---- assemble stage-wise ----
    def _assemble(self) -> None:
        """Decision vector, constraints and cost, stage by stage (see the module docstring)."""
        dims, ns, N = self.dims, self.ns, self.dims.N
        x_sym = [ca.SX.sym(f'x_{k}', NX) for k in range(N + 1)]
        u_sym = [ca.SX.sym(f'u_{k}', NU) for k in range(N)]
        s_sym = [ca.SX.sym(f's_{k}', ns) for k in range(N + 1)]
        w, lbw, ubw = [], [], []
        g, lbg, ubg, eq = [], [], [], []
        self.x_index, self.u_index, self.s_index = [], [], []
        self.g_blocks: list[dict[str, slice]] = []

        def add_w(sym, lo, hi, store):
            n0 = sum(v.numel() for v in w)
            w.append(sym)
            lbw.extend(lo)
            ubw.extend(hi)
            store.append(slice(n0, n0 + sym.numel()))

        def add_g(expr, lo, hi, is_eq):
            n0 = len(lbg)
            g.append(expr)
            lbg.extend([lo] * expr.numel())
            ubg.extend([hi] * expr.numel())
            eq.extend([is_eq] * expr.numel())
            return slice(n0, len(lbg))

        inf = math.inf
        first = dims.first_constrained_node
        term_from = N - dims.terminal_nodes if dims.terminal_nodes > 0 else N + 1
        x_init, x_target = self.layout.sym['x_init'], self.layout.sym['x_target']
        # the torque the arm gets: (1 + tau_gain) u_k + tau_offset (estimated errors)
        gain, offset = self.layout.sym['tau_gain'], self.layout.sym['tau_offset']
        for k in range(N + 1):
            add_w(x_sym[k], [-inf] * NX, [inf] * NX, self.x_index)
            if k < N:
                add_w(u_sym[k], [-self.tau_max] * NU, [self.tau_max] * NU, self.u_index)
            if ns:
                add_w(s_sym[k], [0.0] * ns, [inf if k >= first else 0.0] * ns, self.s_index)
            block = {}
            if k == 0:
                block['init'] = add_g(x_sym[0] - x_init, 0.0, 0.0, True)
            if k >= first:
                block['path'] = add_g(ca.vertcat(*self._path(x_sym[k], s_sym[k], k)), 0.0,
                                      inf, False)
            if k >= term_from:
                block['terminal'] = add_g(x_sym[k] - x_target, 0.0, 0.0, True)
            if k < N:
                v = (1 + gain) * u_sym[k] + offset
                block['gap'] = add_g(self.F(x_sym[k], v) - x_sym[k + 1], 0.0, 0.0, True)
            self.g_blocks.append(block)
        self.w = ca.vertcat(*w)
        self.f = self._cost(x_sym, u_sym, s_sym)
        self.g = ca.vertcat(*g)
        self.lbw, self.ubw = np.array(lbw), np.array(ubw)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)
        self.equality = eq
        self.nw = self.w.numel()
        self.ng = self.g.numel()

    # ---- cost ----
    def _cost(self, x_sym: list, u_sym: list, s_sym: list) -> ca.SX:
        """Quadratic tracking, torque and torque-rate cost, exact L1 penalty on the slacks."""
        ps = self.layout.sym
        Q, R, r_rate, u_prev = ps['Q'], ps['R'], ps['r_rate'], ps['u_prev']
        # the torque weight is on the torque the arm gets, (1 + gain) u_k + tau_offset: at
        # the target (no gravity torque upright) the plan then cancels a known torque error
        # fully (offset-free) instead of trading a standing angle error against torque
        d, gain = ps['tau_offset'], ps['tau_gain']
        N, first = self.dims.N, self.dims.first_constrained_node
        J = 0
        for k in range(N + 1):
            dx = x_sym[k] - ps['x_target']
            J += 0.5 * ca.bilin(Q, dx, dx)
            if k < N:
                v = (1 + gain) * u_sym[k] + d
                J += 0.5 * ca.bilin(R, v, v)
                du = u_sym[k] - (u_prev if k == 0 else u_sym[k - 1])
                J += 0.5 * ca.dot(r_rate, du * du)
            if self.ns and k >= first:
                J += ps['slack_weight'] * ca.sum1(s_sym[k])
        return J

    # ------------------------------------------------------------------
    @property
    def nlp(self) -> dict:
        """Return the NLP dictionary for ca.nlpsol."""
        return {'x': self.w, 'p': self.p, 'f': self.f, 'g': self.g}

    def parameters(self, prob: ProblemParameters) -> np.ndarray:
        """Return the numeric parameter vector p of a problem description."""
        return self.layout.pack(prob)

    @property
    def cost_hessian(self) -> ca.SX:
        """Return the cost's Hessian over w (the Gauss-Newton Hessian), built once."""
        if getattr(self, '_cost_hessian', None) is None:
            self._cost_hessian = ca.hessian(self.f, self.w)[0]
        return self._cost_hessian

    @property
    def hessian_mask(self) -> np.ndarray:
        """
        Return the mask of the fields of p the cost's Hessian depends on (read off the cost).

        The Gauss-Newton Hessian is constant for given values of these entries: the feedback
        law and the stage KKT cache it by them. Derived, not listed: a new field in the cost
        (a weight, a gain) is found without anyone remembering to add it.
        """
        if getattr(self, '_hessian_mask', None) is None:
            H = self.cost_hessian
            lay = self.layout
            self._hessian_mask = lay.mask(*(name for name, sym in lay.sym.items()
                                            if ca.depends_on(H, ca.vec(sym))))
        return self._hessian_mask

    def g_labels(self) -> list[tuple]:
        """One label per constraint row: (node, block, row), path rows named by what they bound."""
        path_rows = self.path_rows
        labels = []
        for k, block in enumerate(self.g_blocks):
            for key, sl in sorted(block.items(), key=lambda kv: kv[1].start):
                rows = path_rows if key == 'path' else range(sl.stop - sl.start)
                labels.extend((k, key, r) for r in rows)
        return labels

    def map_lam_g(self, lam_g: np.ndarray | None, other: MultipleShooting) -> np.ndarray | None:
        """Constraint multipliers of `other`'s problem for this one (same rows, new ones 0)."""
        if lam_g is None:
            return None
        old = {lab: i for i, lab in enumerate(other.g_labels())}
        lam_g = np.asarray(lam_g, float)
        return np.array([lam_g[old[lab]] if lab in old else 0.0 for lab in self.g_labels()])

    def pack(self, X: np.ndarray, U: np.ndarray, S: np.ndarray | None = None) -> np.ndarray:
        """Decision vector from states (N+1, 4), controls (N, 2), slacks (N+1, ns) or (N+1,)."""
        w = np.zeros(self.nw)
        for k, sl in enumerate(self.x_index):
            w[sl] = X[k]
        for k, sl in enumerate(self.u_index):
            w[sl] = U[k]
        if self.ns and S is not None:
            for k, sl in enumerate(self.s_index):
                w[sl] = S[k]
        return w

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X (N+1, 4), U (N, 2), S (N+1, ns): speed, clearance slack) from a decision vector."""
        w = np.asarray(w, float).ravel()
        X = np.array([w[sl] for sl in self.x_index])
        U = np.array([w[sl] for sl in self.u_index])
        S = (np.array([w[sl] for sl in self.s_index]) if self.ns
             else np.zeros((self.dims.N + 1, 0)))
        return X, U, S

    def shift(self, w: np.ndarray, lam_x: np.ndarray | None = None,
              lam_g: np.ndarray | None = None):
        """
        Warm start for the next sample: everything moved one stage earlier, last repeated.

        The new last state is the model's step from the old last state under the last torque.
        """
        if not hasattr(self, '_perm_w'):
            self._build_shift()
        w = np.asarray(w, float)
        ws = w[self._perm_w]
        last_x, last_u = self.x_index[-1], self.u_index[-1]
        ws[last_x] = self.F(w[last_x], w[last_u]).full().ravel()
        lxs = None if lam_x is None else np.asarray(lam_x, float)[self._perm_w]
        lgs = None if lam_g is None else np.asarray(lam_g, float)[self._perm_g]
        return ws, lxs, lgs

    def _build_shift(self) -> None:
        """Index maps of `shift`: entry i of the shifted vector is entry perm[i] of the old."""
        perm_w = np.arange(self.nw)
        for index in (self.x_index, self.u_index, self.s_index if self.ns else []):
            for k in range(len(index) - 1):
                perm_w[index[k]] = np.arange(self.nw)[index[k + 1]]
        perm_g = np.arange(self.ng)
        for k in range(self.dims.N):
            nxt = self.g_blocks[k + 1]
            for key, sl in self.g_blocks[k].items():
                if key in nxt and key != 'init':
                    perm_g[sl] = np.arange(self.ng)[nxt[key]]
        self._perm_w, self._perm_g = perm_w, perm_g

    def guess_from_rollout(self, x_init: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Decision vector from simulating the model from x_init under controls U (N, 2)."""
        X = [np.asarray(x_init, float)]
        for k in range(self.dims.N):
            X.append(self.F(X[-1], U[k]).full().ravel())
        return self.pack(np.array(X), U, np.zeros(self.dims.N + 1))
