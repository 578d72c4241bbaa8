# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The stage-wise QP data of a MultipleShooting problem from per-node functions.

`MultipleShooting` builds f and g as flat SX expressions, every node written out; compiled,
the derivatives of that unrolled graph at N = 100 are a 20 MB library that gcc -O1 takes
35 s to build, twice per start (two problem variants). Here one node's dynamics, path rows
and cost come with their derivatives as small SX functions, evaluated over the horizon by
`map`; the QP's Hessian, gradient, Jacobian and rows are put together from the nodes' blocks
by constant sparse matrices (a permutation, or a sum where blocks meet: the Hessian's
regularised diagonal). Compiled, the code is the size of one node whatever N.

`stage_functions(layout, hessian)` returns the `lin` (z, p, lam_c) -> (H nonzeros, grad f,
J nonzeros, c, f) and `fc` (z, p) -> (f, c) functions of the stage-wise QP of
control/solvers/rti.py with the sparsities of H and J; equal to the flat ones (test_solvers).
"""

from __future__ import annotations

from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.problem.stage_layout import StageLayout
import casadi as ca
import numpy as np

__all__ = ['stage_functions', 'REGULARISATION']

REGULARISATION = 1e-6   # added to the Hessian's diagonal (slack directions have no curvature)


def node_parameters(ocp) -> np.ndarray:
    """Return the indices of p a node reads: all but the per-node back-offs (passed per node)."""
    return np.flatnonzero(~ocp.layout.mask('backoff'))


def _node_functions(layout: StageLayout, exact: bool) -> dict[str, ca.Function]:
    """One node's rows, cost and their derivatives as SX functions of (node data, p)."""
    ocp = layout.ocp
    ps, ns = ocp.layout.sym, ocp.ns
    # every node reads these (a few dozen): the whole p would be copied into every call
    p = ocp.p[node_parameters(ocp).tolist()]
    x, xn, ub = ca.SX.sym('x', NX), ca.SX.sym('xn', NX), ca.SX.sym('ub', NU)
    u, s = ca.SX.sym('u', NU), ca.SX.sym('s', ns)
    b = ca.SX.sym('b', ocp.n_path)                 # this node's back-offs
    on = ca.SX.sym('on')                            # 1: the node's slacks are in the cost
    lam, mu = ca.SX.sym('lam', NX), ca.SX.sym('mu', ocp.n_path)   # gap, path multipliers
    v = (1 + ps['tau_gain']) * u + ps['tau_offset']
    F = ocp.F(x, v)
    path = ca.substitute(ca.vertcat(*ocp._path(x, s, 1)), ca.vec(ps['backoff'][:, 1]), b)
    dx = x - ps['x_target']
    state = 0.5 * ca.bilin(ps['Q'], dx, dx) + (on * ps['slack_weight'] * ca.sum1(s) if ns
                                               else 0)
    stage = state + 0.5 * ca.bilin(ps['R'], v, v)
    if layout.rate:    # on the stage-local copy ub of u_{k-1}
        stage += 0.5 * ca.dot(ps['r_rate'], (u - ub) ** 2)
    ys, yf = ca.vertcat(x, u, s, ub), ca.vertcat(x, s)
    lag_s = stage + (ca.dot(lam, F) + ca.dot(mu, path) if exact else 0)
    lag_f = state + (ca.dot(mu, path) if exact else 0)
    d = ca.densify      # dense blocks: the assembly indexes them entry by entry
    return {
        'gap': ca.Function('node_gap', [x, u, xn, p], [d(F - xn), d(ca.jacobian(F, x)),
                                                       d(ca.jacobian(F, u))]),
        'path': ca.Function('node_path', [x, s, b, p], [d(path), d(ca.jacobian(path, x)),
                                                        d(ca.jacobian(path, s))]),
        'stage': ca.Function('node_stage', [x, u, s, ub, on, lam, mu, b, p],
                             [d(stage), d(ca.gradient(stage, ys)), d(ca.hessian(lag_s, ys)[0])]),
        'final': ca.Function('node_final', [x, s, on, mu, b, p],
                             [d(state), d(ca.gradient(state, yf)), d(ca.hessian(lag_f, yf)[0])]),
    }


class _Assembly:
    """Entries (row, col) <- value index; one constant sparse matrix from them."""

    def __init__(self) -> None:
        self.rows: list[int] = []
        self.cols: list[int] = []
        self.src: list[int] = []

    def add(self, rows, cols, src) -> None:
        """Entries at (rows[i], cols[i]) take value src[i] (summed where they meet)."""
        rows, cols, src = (np.asarray(a, int).ravel() for a in (rows, cols, src))
        keep = (rows >= 0) & (cols >= 0)
        self.rows += rows[keep].tolist()
        self.cols += cols[keep].tolist()
        self.src += src[keep].tolist()

    def matrix(self, n_rows: int, n_cols: int, n_values: int):
        """(sparsity, M): nonzeros = M @ values, in the sparsity's nonzero order."""
        sp = ca.Sparsity.triplet(n_rows, n_cols, self.rows, self.cols)
        rows, cols = sp.get_triplet()
        where = {rc: i for i, rc in enumerate(zip(rows, cols))}
        nz = [where[rc] for rc in zip(self.rows, self.cols)]
        M = ca.DM(ca.Sparsity.triplet(sp.nnz(), n_values, nz, self.src), 1.0)
        # the same (nonzero, value) twice would be added by the triplet: it never is here
        return sp, M


def _block(zr: np.ndarray, zc: np.ndarray, offset: int, n_nodes: int):
    """Entries of a mapped (len(zr) x len(zc)) block per node: rows, cols, value indices."""
    r, c = len(zr[0]) if n_nodes else 0, len(zc[0]) if n_nodes else 0
    rows = np.array([[zr[k][i] for j in range(c) for i in range(r)] for k in range(n_nodes)])
    cols = np.array([[zc[k][j] for j in range(c) for i in range(r)] for k in range(n_nodes)])
    src = offset + np.arange(n_nodes * r * c)
    return rows, cols, src


def stage_functions(layout: StageLayout, hessian: str):
    """Return (lin, fc, H sparsity, J sparsity) of the stage-wise QP (see the module doc)."""
    return _StageAssembly(layout, hessian).functions()


class _StageAssembly:
    """The z and c positions of every node's data; the symbolic assembly from them."""

    def __init__(self, layout: StageLayout, hessian: str) -> None:
        self.layout, self.fn = layout, _node_functions(layout, hessian == 'exact')
        ocp, N = layout.ocp, layout.N
        self.ocp, self.N, self.ns = ocp, N, ocp.ns

        def z_of(slices):
            return [layout.z_of_w[np.arange(sl.start, sl.stop)] for sl in slices]

        self.zx, self.zu = z_of(ocp.x_index), z_of(ocp.u_index)
        self.zs = z_of(ocp.s_index) if ocp.ns else [np.zeros(0, int)] * (N + 1)
        self.zub = [-np.ones(NU, int)] + [np.asarray(layout.zu_prev.get(k, [-1] * NU))
                                          for k in range(1, N)]
        c_of_g = -np.ones(ocp.ng, int)
        c_of_g[layout.g_of_c] = layout.c_orig

        def rows(k, key):
            sl = ocp.g_blocks[k][key]
            return c_of_g[np.arange(sl.start, sl.stop)]

        self.paths = [k for k, blk in enumerate(ocp.g_blocks) if 'path' in blk]
        self.gap_rows = [rows(k, 'gap') for k in range(N)]
        self.path_rows = [rows(k, 'path') for k in self.paths]

    def _nodes(self, z, p_all, lam_c):
        """Evaluate the node functions over the horizon (symbolically)."""
        ocp, N, lay, fn = self.ocp, self.N, self.ocp.layout, self.fn
        p = p_all[node_parameters(ocp).tolist()]

        def cols(idx):
            return ca.reshape(z[np.concatenate(idx).tolist()], len(idx[0]), len(idx))

        X, U = cols(self.zx), cols(self.zu)
        S = cols(self.zs) if self.ns else ca.MX(0, N + 1)
        u_prev = p_all[np.flatnonzero(lay.mask('u_prev')).tolist()]
        UB = ca.horzcat(u_prev, *[z[self.zub[k].tolist()] if self.layout.rate else u_prev
                                  for k in range(1, N)])
        B = ca.reshape(p_all[np.flatnonzero(lay.mask('backoff')).tolist()], ocp.n_path, N + 1)
        first = ocp.dims.first_constrained_node
        on = ca.DM([[1.0 if k >= first else 0.0 for k in range(N + 1)]])
        LAM = ca.reshape(lam_c[np.concatenate(self.gap_rows).tolist()], NX, N)
        MU = ca.MX.zeros(ocp.n_path, N + 1)
        for k, r in zip(self.paths, self.path_rows):
            MU[:, k] = lam_c[r.tolist()]
        pk = self.paths
        return {'gap': fn['gap'].map(N)(X[:, :N], U, X[:, 1:], p),
                'path': fn['path'].map(len(pk))(X[:, pk], S[:, pk], B[:, pk], p),
                'stage': fn['stage'].map(N)(X[:, :N], U, S[:, :N], UB, on[0, :N], LAM,
                                            MU[:, :N], B[:, :N], p),
                'final': fn['final'](X[:, N], S[:, N], on[0, N], MU[:, N], B[:, N], p)}

    def _rows(self, z, nodes) -> ca.MX:
        """Return the QP rows c: gap values, path values and copy rows in the layout's order."""
        layout, N, n_path = self.layout, self.N, self.ocp.n_path
        copies = layout.copy_residuals(z)
        n_copy, n_p = copies.numel(), len(self.paths)
        parts = [ca.vec(nodes['gap'][0]), ca.vec(nodes['path'][0])]
        parts += [copies] if n_copy else []
        src = np.empty(layout.nc, int)
        src[np.concatenate(self.gap_rows)] = np.arange(NX * N)
        if n_p:
            src[np.concatenate(self.path_rows)] = NX * N + np.arange(n_path * n_p)
        src[np.setdiff1d(np.arange(layout.nc), layout.c_orig)] = (
            NX * N + n_path * n_p + np.arange(n_copy))
        return ca.vertcat(*parts)[src.tolist()]

    def _jacobian(self, nodes):
        """J's nonzeros from the nodes' Jacobian blocks and the constant +-1 entries."""
        layout, N, zx = self.layout, self.N, self.zx
        g, pth = nodes['gap'], nodes['path']
        vals = [ca.vec(g[1]), ca.vec(g[2]), ca.vec(pth[1]), ca.vec(pth[2]), ca.DM([1.0, -1.0])]
        offs = np.cumsum([0] + [v.numel() for v in vals])
        A, pk = _Assembly(), self.paths
        A.add(*_block(self.gap_rows, zx[:N], offs[0], N))
        A.add(*_block(self.gap_rows, self.zu, offs[1], N))
        A.add(*_block(self.path_rows, [zx[k] for k in pk], offs[2], len(pk)))
        if self.ns:
            A.add(*_block(self.path_rows, [self.zs[k] for k in pk], offs[3], len(pk)))
        for k in range(N):                       # -x_{k+1} in the gap rows of node k
            A.add(self.gap_rows[k], zx[k + 1], [offs[4] + 1] * NX)
        _copy_entries(layout, A, offs[4])
        J_sp, MJ = A.matrix(layout.nc, layout.nz, int(offs[-1]))
        return J_sp, ca.mtimes(MJ, ca.vertcat(*vals))

    def _hessian_and_gradient(self, nodes):
        """H's nonzeros (the nodes' blocks, the regularised diagonal) and grad f."""
        layout, N = self.layout, self.N
        stage_vars = [np.concatenate([self.zx[k], self.zu[k], self.zs[k], self.zub[k]
                                      if layout.rate else -np.ones(NU, int)]) for k in range(N)]
        final_vars = np.concatenate([self.zx[N], self.zs[N]])
        (_, gr_s, h_s), (_, gr_f, h_f) = nodes['stage'], nodes['final']
        hv = [ca.vec(h_s), ca.vec(h_f), ca.DM([REGULARISATION])]
        hoffs = np.cumsum([0] + [v.numel() for v in hv])
        Hs, m, mf = _Assembly(), len(stage_vars[0]), len(final_vars)
        for k in range(N):
            Hs.add(*_square(stage_vars[k], hoffs[0] + k * m * m))
        Hs.add(*_square(final_vars, hoffs[1]))
        Hs.add(np.arange(layout.nz), np.arange(layout.nz), [hoffs[2]] * layout.nz)
        H_sp, MH = Hs.matrix(layout.nz, layout.nz, int(hoffs[-1]))
        G = _Assembly()
        G.add(np.concatenate(stage_vars), np.zeros(m * N, int), np.arange(m * N))
        G.add(final_vars, np.zeros(mf, int), m * N + np.arange(mf))
        g_sp, MG = G.matrix(layout.nz, 1, m * N + mf)
        grad = ca.MX.zeros(layout.nz)
        grad[list(g_sp.get_triplet()[0])] = ca.mtimes(MG, ca.vertcat(ca.vec(gr_s), gr_f))
        return H_sp, ca.mtimes(MH, ca.vertcat(*hv)), grad

    def functions(self):
        """(lin, fc, H sparsity, J sparsity): lin (z, p, lam_c) -> (H, grad f, J, c, f)."""
        layout = self.layout
        z, p = ca.MX.sym('z', layout.nz), ca.MX.sym('p', self.ocp.n_p)
        lam_c = ca.MX.sym('lam_c', layout.nc)
        nodes = self._nodes(z, p, lam_c)
        f = ca.sum2(nodes['stage'][0]) + nodes['final'][0]
        c = self._rows(z, nodes)
        J_sp, J_nz = self._jacobian(nodes)
        H_sp, H_nz, grad = self._hessian_and_gradient(nodes)
        # the cost does not depend on the multipliers (only the exact Hessian does)
        f_fc, c_fc = ca.substitute([f, c], [lam_c], [ca.MX.zeros(layout.nc)])
        d = ca.densify      # the outputs' nonzeros are what the buffers read
        fc = ca.Function('rti_fc', [z, p], [d(f_fc), d(c_fc)])
        lin = ca.Function('rti_lin', [z, p, lam_c], [d(e) for e in (H_nz, grad, J_nz, c, f)])
        return lin, fc, H_sp, J_sp


def _square(v: np.ndarray, offset: int):
    """Entries of a dense (len(v) x len(v)) block over the variables v: rows, cols, values."""
    m = len(v)
    grid = np.repeat(v[None, :], m, 0)
    return grid.T.ravel(order='F'), grid.ravel(order='F'), offset + np.arange(m * m)


def _copy_entries(layout: StageLayout, A: _Assembly, off: int) -> None:
    """+1 on the original, -1 on the copy in each copy row (stage_layout.copy_residuals)."""
    copy_rows = np.setdiff1d(np.arange(layout.nc), layout.c_orig)
    pairs = []                        # (original z, copy z) in the order of the copy rows
    for k in range(1, layout.N + 1):
        if k in layout.zu_prev:
            for a in layout.zu_prev[k]:
                pairs.append((int(layout.copy_src[np.searchsorted(layout.copy_dst, a)]), a))
        if k == layout.N:
            for b in layout.zs_N:
                pairs.append((int(layout.copy_dst[layout.copy_src == b][0]), b))
    for row, (orig, copy) in zip(copy_rows, pairs):
        A.add([row, row], [orig, copy], [off, off + 1])
