# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The stage-wise layout of a MultipleShooting problem: the order HPIPM and a Riccati pass want.

HPIPM wants stage k to hold a state x'_k and a control u'_k, the dynamics as
x'_{k+1} = A x'_k + B u'_k + b and every other constraint of stage k as C x'_k + D u'_k, so
the stage-wise vector z orders the NLP's variables w as

    x'_k = [x_k, u_{k-1} (only with a torque-rate weight, k >= 1), s_N (k = N)]
    u'_k = [u_k, s_k, s_N copy (k = N - 1)]

with copy rows u_k - u'_{k+1} = 0 and s_N copy - s_N = 0 next to the gap rows (the casadi
HPIPM interface allows no control on stage N, and the rate term couples u_{k-1} and u_k
across stages). The initial-state constraint x_0 = x_init (and the open loop's terminal
x_k = x_target) become bounds on those states. `StageLayout` holds the index maps between w
and z, the NLP constraints g and the stage-wise rows c, and the bounds in z order; the RTI
QP (control/solvers/rti.py) and the feedback law (control/feedback/feedback_law.py) use it.

`NodeIndex` is the other stage-wise view, per node and of constant shape: the NLP indices of
x_k, u_k, s_k and of node k's gap, path and init rows (the stage data of the feedback law's
sensitivity, control/solvers/stage_kkt.py, and the stage-wise arrays of a Riccati pass).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.problem.transcription import MultipleShooting
import casadi as ca
import numpy as np

__all__ = ['StageLayout', 'NodeIndex', 'node_index']


class StageLayout:
    """Index maps between the NLP (w, g) and the stage-wise order (z, c) of one problem."""

    def __init__(self, ocp: MultipleShooting, rate: bool) -> None:
        self.ocp = ocp
        self.rate = rate          # the torque-rate weight couples u_{k-1} and u_k: copies
        self.N = ocp.dims.N
        self._variables()
        self._rows()
        self._fixed_and_bounds()

    # ---- variable order ----
    def _variables(self) -> None:
        """Index maps between the NLP decision vector w and the stage-wise QP vector z."""
        ocp, N, ns = self.ocp, self.N, self.ocp.ns
        w_of_z = []            # NLP index of every z entry (-1: a copy)
        copy_of = {}           # z index of a copy -> z index of the original
        nx, nu = [], []
        self.zu_prev = {}      # k -> z indices of u_{k-1} on stage k
        self.zs_N: list[int] = []   # z indices of s_N on stage N (none: unsoftened)
        zu = {}
        pending = []           # copies whose original comes later in z

        def add(indices) -> list[int]:
            start = len(w_of_z)
            w_of_z.extend(indices)
            return list(range(start, len(w_of_z)))

        for k in range(N + 1):
            # ---- stage state ----
            n0 = len(w_of_z)
            add(range(ocp.x_index[k].start, ocp.x_index[k].stop))
            if self.rate and k >= 1:
                self.zu_prev[k] = add([-1] * NU)
                for a, b in zip(self.zu_prev[k], zu[k - 1]):
                    copy_of[a] = b
            if ns and k == N:
                self.zs_N = add(range(ocp.s_index[N].start, ocp.s_index[N].stop))
            nx.append(len(w_of_z) - n0)
            if k == N:
                break
            # ---- stage control ----
            n0 = len(w_of_z)
            zu[k] = add(range(ocp.u_index[k].start, ocp.u_index[k].stop))
            if ns:
                add(range(ocp.s_index[k].start, ocp.s_index[k].stop))
            if ns and k == N - 1:
                pending = add([-1] * ns)
            nu.append(len(w_of_z) - n0)
        for a, b in zip(pending, self.zs_N):
            copy_of[a] = b
        self.nz = len(w_of_z)
        w_of_z = np.array(w_of_z, int)
        self.z_orig = np.flatnonzero(w_of_z >= 0)          # z entries that are NLP entries
        self.w_of_z = w_of_z[self.z_orig]                    # ... and their NLP indices
        self.z_of_w = np.empty(ocp.nw, int)
        self.z_of_w[self.w_of_z] = self.z_orig
        self.copy_dst = np.array(sorted(copy_of), int)
        self.copy_src = np.array([copy_of[a] for a in self.copy_dst], int)
        self.nx_stage, self.nu_stage = nx, nu

    # ---- constraint rows: stage k = [gap_k, copy rows], [path_k] ----
    def _rows(self) -> None:
        """Index maps between the NLP constraints g and the QP rows c (x_0, x_N: bounds)."""
        ocp, N, nx = self.ocp, self.N, self.nx_stage
        rows = []              # NLP g row of every QP row (-1: a copy row)
        ng = []
        for k in range(N + 1):
            blk = ocp.g_blocks[k]
            if k < N:
                rows.extend(range(blk['gap'].start, blk['gap'].stop))
                rows.extend([-1] * (nx[k + 1] - NX))
            n = 0
            if 'path' in blk:
                rows.extend(range(blk['path'].start, blk['path'].stop))
                n += blk['path'].stop - blk['path'].start
            ng.append(n)
        self.ng_stage = ng
        rows = np.array(rows, int)
        self.nc = len(rows)
        self.c_orig = np.flatnonzero(rows >= 0)
        self.g_of_c = rows[self.c_orig]

    # ---- states fixed by bounds: x_0 (init rows), terminal nodes (terminal rows) ----
    def _fixed_and_bounds(self) -> None:
        """Find the states the QP fixes by bounds; the NLP's bounds in QP order."""
        ocp = self.ocp
        fixed_rows, fixed_z, self.terminal_z = [], [], []
        for k, blk in enumerate(ocp.g_blocks):
            for key in ('init', 'terminal'):
                if key in blk:
                    fixed_rows.extend(range(blk[key].start, blk[key].stop))
                    zk = self.z_of_w[ocp.x_index[k]]
                    fixed_z.extend(zk)
                    if key == 'terminal':
                        self.terminal_z.extend(zk)
        self.fixed_rows = np.array(fixed_rows, int)
        self.fixed_z = np.array(fixed_z, int)
        self.terminal_z = np.array(self.terminal_z, int)
        self.zx0 = self.z_of_w[ocp.x_index[0]]
        self.w_fixed = self.w_of_z[np.searchsorted(self.z_orig, self.fixed_z)]   # their w
        # ---- bounds: the NLP's (x_0 is fixed per call by the initial-state bound) ----
        self.lbz = np.full(self.nz, -math.inf)
        self.ubz = np.full(self.nz, math.inf)
        self.lbz[self.z_orig] = ocp.lbw[self.w_of_z]
        self.ubz[self.z_orig] = ocp.ubw[self.w_of_z]
        self.lbc = np.zeros(self.nc)
        self.ubc = np.zeros(self.nc)
        self.lbc[self.c_orig] = ocp.lbg[self.g_of_c]
        self.ubc[self.c_orig] = ocp.ubg[self.g_of_c]

    def copy_residuals(self, z: ca.SX) -> ca.SX:
        """Copy rows (copy - original), in the order they appear in the gap blocks."""
        # each stage's copy rows follow its gap rows in the order of x'_{k+1}
        res = []
        for k in range(1, self.N + 1):
            if k in self.zu_prev:
                for a in self.zu_prev[k]:
                    src = int(self.copy_src[np.searchsorted(self.copy_dst, a)])
                    res.append(z[src] - z[a])
            if k == self.N:
                for b in self.zs_N:
                    dst = int(self.copy_dst[self.copy_src == b][0])
                    res.append(z[dst] - z[b])
        return ca.vertcat(*res) if res else ca.SX(0, 1)

    # ---- conversions ----
    def to_z(self, w: np.ndarray) -> np.ndarray:
        """Stage-wise QP vector from the NLP decision vector (copies filled in)."""
        z = np.empty(self.nz)
        z[self.z_orig] = w[self.w_of_z]
        z[self.copy_dst] = z[self.copy_src]
        return z

    def violation(self, c: np.ndarray) -> np.ndarray:
        """Violation of every QP row (>= 0)."""
        return np.maximum(self.lbc - c, 0) + np.maximum(c - self.ubc, 0)

    def bounds(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lbz, ubz) for parameters p: the NLP's bounds, x_0 = x_init, terminal x = x_target."""
        layout = self.ocp.layout
        lbz, ubz = self.lbz.copy(), self.ubz.copy()
        lbz[self.zx0] = ubz[self.zx0] = layout.get(p, 'x_init')
        if self.terminal_z.size:                                # x_target (open loop)
            lbz[self.terminal_z] = ubz[self.terminal_z] = np.tile(
                layout.get(p, 'x_target'), self.terminal_z.size // NX)
        return lbz, ubz

    def to_stage_multipliers(self, lam_x: np.ndarray | None, lam_g: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
        """(lam_c, lam_z) from the NLP's multipliers (x_0's bounds carry the init rows')."""
        lam_g = np.asarray(lam_g, float).ravel()
        lam_c = np.zeros(self.nc)
        lam_c[self.c_orig] = lam_g[self.g_of_c]
        lam_z = np.zeros(self.nz)
        if lam_x is not None:
            lam_z[self.z_orig] = np.asarray(lam_x, float).ravel()[self.w_of_z]
        # the fixed states' bounds carry their init / terminal rows' multipliers
        lam_z[self.fixed_z] = lam_g[self.fixed_rows]
        return lam_c, lam_z

    def to_w(self, z: np.ndarray) -> np.ndarray:
        """NLP decision vector from a stage-wise vector (copies dropped)."""
        w = np.empty(self.ocp.nw)
        w[self.w_of_z] = z[self.z_orig]
        return w


@dataclass(frozen=True)
class NodeIndex:
    """NLP indices per node (numpy int arrays; -1 where a node lacks the entry)."""

    x: np.ndarray          # (N+1, NX) x_k
    u: np.ndarray          # (N, NU) u_k
    s: np.ndarray          # (N+1, ns) the slacks s_k (speed, clearance); (N+1, 0) unsoftened
    init: np.ndarray       # (NX,) rows x_0 - x_init
    gap: np.ndarray        # (N, NX) rows F(x_k, u_k) - x_{k+1}
    path: np.ndarray       # (N+1, n_path) path rows of node k (-1: none at node k)
    path_nodes: np.ndarray  # nodes with path rows

    @property
    def N(self) -> int:
        """Return the horizon."""
        return self.u.shape[0]


def node_index(ocp: MultipleShooting) -> NodeIndex:
    """Return the per-node indices of a MultipleShooting problem."""
    N = ocp.dims.N

    def rng(sl: slice) -> np.ndarray:
        return np.arange(sl.start, sl.stop)

    path = -np.ones((N + 1, ocp.n_path), int)
    for k, blk in enumerate(ocp.g_blocks):
        if 'path' in blk:
            path[k] = rng(blk['path'])
    s = (np.array([rng(sl) for sl in ocp.s_index], int) if ocp.ns
         else np.zeros((N + 1, 0), int))
    return NodeIndex(x=np.array([rng(sl) for sl in ocp.x_index]),
                     u=np.array([rng(sl) for sl in ocp.u_index]), s=s,
                     init=rng(ocp.g_blocks[0]['init']),
                     gap=np.array([rng(ocp.g_blocks[k]['gap']) for k in range(N)]),
                     path=path, path_nodes=np.flatnonzero(path[:, 0] >= 0))
