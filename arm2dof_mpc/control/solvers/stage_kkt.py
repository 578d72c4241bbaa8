# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The KKT system of a MultipleShooting NLP at a solution, from stage data, solved sparse.

Stage data (`StageData`). The Hessian of the Lagrangian f + lam_g' g and the constraint
Jacobian come per node from two small CasADi functions, each written once for one node and
mapped over the horizon (one call for all nodes; `jit` compiles one node's code, not the
horizon's):

    gap of node k:   d2 (lam_k' F(x_k, u_k + d)) / d(x_k, u_k)^2 (6 x 6), [A_k B_k] (4 x 6)
    path of node k:  d2 (mu_k' c_k(x_k, s_k)) / d x_k^2 (4 x 4), dc_k / d(x_k, s_k), c_k

(lam_k: the gap rows' multipliers, mu_k the path rows'; F the RK4 step, c_k the speed and
clearance rows, which are linear in s_k). The cost is quadratic: its Hessian is constant for
given weights and evaluated once per weight set (cached).

KKT system (`StageKkt`). With an active set held fixed (masks a_g over the rows, a_b over
the bounded variables: 1 = held as an equality) the linearised KKT system is written in ONE
sparsity pattern for every active set:

    [ H        J' D_g      E' D_b    ] [ dw     ]   [ r_w ]
    [ D_g J    -(I - D_g)  0         ] [ dlam_g ] = [ r_g ]
    [ D_b E    0           -(I - D_b)] [ dlam_b ]   [ 0   ]

(D = diag(a); E picks the bounded variables): a row not held gets the equation dlam = 0.
For the held rows this is the dense KKT matrix in NLP order (the tests' reference,
test/dense_sensitivity.py) with some decoupled unit rows added, so the solutions agree; the
pattern is fixed per problem, so the sparse factorisation's ordering is computed once. The matrix
is stage-banded (each row couples node k with k+1 at most): a sparse QR (CasADi's `qr`
linear solver) costs O(N (nx + nu + n_rows)^3) like a Riccati recursion, in C, for all
right-hand sides at once. Measured at N = 100 (benchmarks/bench_sensitivity.py): the sparse
solve with 6 right-hand sides was 10-30 times faster than a numpy Riccati recursion (Python
overhead per stage; retired, doc/performance.md) and is linear in N where the dense LU is
cubic.

Pure numpy + casadi; no ROS.
"""

from __future__ import annotations

from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.problem.stage_layout import node_index, NodeIndex
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers import jit_cache
import casadi as ca
import numpy as np

__all__ = ['StageData', 'StageKkt', 'LINEAR_SOLVER']

LINEAR_SOLVER = 'qr'   # CasADi's sparse QR: measured faster than its mumps, csparse and ldl
# an R pivot of the equilibrated matrix (entries <= 1) below this declares it singular: then
# its smallest singular value is below QR_EPS (|R_ii| >= sigma_min for a triangular R), and a
# singular matrix (no LICQ: active rows that depend on each other) leaves a pivot at rounding
# level. Measured on 200 closed-loop solutions: regular ones keep |R_ii| above 1e-8
QR_EPS = 1e-10
NZ = NX + NU           # the variables of a gap block: x_k, u_k


class StageData:
    """Lagrangian Hessian blocks, Jacobians and path values per node: one mapped call."""

    def __init__(self, ocp: MultipleShooting, jit: bool = False) -> None:
        if not ocp.ns:
            raise ValueError('the stage-wise sensitivity expects the softened problem '
                             '(slacks on the path rows)')
        self.ocp = ocp
        self.idx: NodeIndex = node_index(ocp)
        self.n_pn = self.idx.path_nodes.size
        self.n_path = ocp.n_path
        gap, path = self._node_functions()
        if jit:   # one node's code compiled (seconds), cached on disk
            gap, path = jit_cache.function(gap), jit_cache.function(path)
        self.fun = self._mapped(gap, path)
        self.buf, self.trigger = self.fun.buffer()
        self.out = np.zeros(self.fun.nnz_out(0))
        self._cost = _cost_hessian(ocp)
        self._cost_p = np.flatnonzero(ocp.hessian_mask)
        self._cost_key: bytes | None = None
        self.cost_nz = np.zeros(self._cost.nnz_out(0))
        self.cost_sp = self._cost.sparsity_out(0)
        self._views()

    # ---- the two node functions, from the transcription's own expressions ----
    def _node_functions(self) -> tuple[ca.Function, ca.Function]:
        ocp, idx = self.ocp, self.idx
        w, p = ocp.w, ocp.p
        # gap rows of node 0, F(x_0, u_0 + d) - x_1 (x_1 enters linearly: -I)
        x, u = w[idx.x[0].tolist()], w[idx.u[0].tolist()]
        z = ca.vertcat(x, u)
        gap = ocp.g[idx.gap[0].tolist()]
        lam = ca.SX.sym('lam', NX)
        H = ca.hessian(ca.dot(lam, gap), z)[0]
        fg = ca.Function('stage_gap', [x, u, lam, p],
                         [ca.densify(H), ca.densify(ca.jacobian(gap, z))])
        # path rows of the last node, its back-off made an input (the other nodes differ
        # from it only there)
        k = int(idx.path_nodes[-1])
        x, s = w[idx.x[k].tolist()], w[idx.s[k].tolist()]
        shift = ca.SX.sym('row_shift', self.n_path)
        rows = ca.substitute(ocp.g[idx.path[k].tolist()], ocp.layout.path_backoff(k), shift)
        mu = ca.SX.sym('mu', self.n_path)
        H = ca.hessian(ca.dot(mu, rows), x)[0]
        fp = ca.Function('stage_path', [x, s, mu, shift, p],
                         [ca.densify(H), ca.densify(ca.jacobian(rows, ca.vertcat(x, s))),
                          rows])
        return fg, fp

    def _mapped(self, gap: ca.Function, path: ca.Function) -> ca.Function:
        """One MX function of (w, p, lam_g): every node's blocks, stacked."""
        ocp, idx, N, pn = self.ocp, self.idx, self.idx.N, self.idx.path_nodes
        w = ca.MX.sym('w', ocp.nw)
        p = ca.MX.sym('p', ocp.n_p)
        lam = ca.MX.sym('lam_g', ocp.ng)

        def cols(v, index):       # index (n, m): m-vectors as m x n columns
            return ca.reshape(v[index.ravel().tolist()], index.shape[1], index.shape[0])

        Hg, Jg = gap.map(N)(cols(w, idx.x[:N]), cols(w, idx.u), cols(lam, idx.gap), p)
        base = int(np.flatnonzero(ocp.layout.mask('backoff'))[0])
        shift = base + pn[:, None] * self.n_path + np.arange(self.n_path)
        Hp, Jp, c = path.map(self.n_pn)(cols(w, idx.x[pn]), cols(w, idx.s[pn]),
                                        cols(lam, idx.path[pn]), cols(p, shift), p)
        out = ca.vertcat(*(ca.vec(a) for a in (Hg, Jg, Hp, Jp, c)))
        return ca.Function('stage_kkt', [w, p, lam], [out])

    def _views(self) -> None:
        """Numpy views of the output buffer: the blocks per node."""
        N, n, m, ns = self.idx.N, self.n_pn, self.n_path, self.ocp.ns
        shapes = {'Hg': (N, NZ, NZ), 'Jg': (N, NZ, NX), 'Hp': (n, NX, NX),
                  'Jp': (n, NX + ns, m), 'c': (n, m)}
        self.offset, pos = {}, 0
        self.view = {}
        for name, shp in shapes.items():
            size = int(np.prod(shp))
            self.offset[name] = pos
            v = self.out[pos:pos + size].reshape(shp)
            # CasADi stacks column-major: (rows x cols) blocks arrive transposed
            self.view[name] = v if name in ('Hg', 'Hp', 'c') else np.swapaxes(v, 1, 2)
            pos += size

    # ------------------------------------------------------------------
    def evaluate(self, w: np.ndarray, p: np.ndarray, lam_g: np.ndarray) -> dict:
        """Return the node blocks at (w, p, lam_g): views valid until the next call."""
        b = self.buf
        for k, a in enumerate((w, p, lam_g)):
            b.set_arg(k, memoryview(a))
        b.set_res(0, memoryview(self.out))
        self.trigger()
        key = p[self._cost_p].tobytes()
        if key != self._cost_key:     # the cost Hessian: constant per weight set
            self.cost_nz = np.array(self._cost(p).nonzeros(), float)
            self._cost_key = key
        return self.view


def _cost_hessian(ocp: MultipleShooting) -> ca.Function:
    """Return the Hessian of the cost over w (full pattern) as a function of p."""
    H = ocp.cost_hessian
    return ca.Function('cost_hessian', [ocp.p], [H])


class StageKkt:
    """The masked KKT matrix of one problem (a fixed sparsity pattern) and its sparse solve."""

    def __init__(self, data: StageData, n_rhs: int) -> None:
        self.data = data
        ocp = data.ocp
        self.nw, self.ng = ocp.nw, ocp.ng
        self.bounded = np.flatnonzero(np.isfinite(ocp.lbw) | np.isfinite(ocp.ubw))
        self.nb = self.bounded.size
        self.n = self.nw + self.ng + self.nb
        rows, cols, src, scl = self._triplets()
        self.sp, mapping = ca.Sparsity.triplet(self.n, self.n, rows.tolist(), cols.tolist(),
                                               True)
        self.dst = np.asarray(mapping, int)
        self.src, self.scl = src, scl
        self.nnz = self.sp.nnz()
        M = ca.MX.sym('M', self.sp)
        R = ca.MX.sym('rhs', self.n, n_rhs)
        X = ca.solve(M, R, LINEAR_SOLVER, {'eps': QR_EPS})
        self.fun = ca.Function('stage_kkt_solve', [M, R], [X, ca.mtimes(M, X) - R])
        self.buf, self.trigger = self.fun.buffer()
        self.X = np.zeros((n_rhs, self.n))           # column-major (n x n_rhs)
        self.res = np.zeros((n_rhs, self.n))
        self.M = np.zeros(self.nnz)                  # the matrix (nonzeros)
        self.Ms = np.zeros(self.nnz)                 # ... equilibrated
        self.D = np.ones(self.n)
        self._values = np.zeros(src.size)
        rows, _ = self.sp.get_triplet()
        self.nz_row = np.asarray(rows, int)
        self.nz_col = np.repeat(np.arange(self.n), np.diff(self.sp.colind()))
        self.col_start = np.asarray(self.sp.colind()[:-1], int)

    # ---- the pattern: (row, column, source, scale) per entry ----
    def _triplets(self):
        """Every entry of the masked KKT matrix with its source and its mask."""
        data, idx = self.data, self.data.idx
        nw, ng = self.nw, self.ng
        N, pn = idx.N, idx.path_nodes
        # source vector: [cost Hessian nonzeros, node blocks (StageData output), 1, -1]
        n_cost = data.cost_sp.nnz()
        off = {k: n_cost + v for k, v in data.offset.items()}
        self.src_one = n_cost + data.out.size
        # scale vector: [1, a_g, a_b, a_g - 1, a_b - 1]
        s_g, s_b = 1, 1 + ng
        d_g, d_b = 1 + ng + self.nb, 1 + 2 * ng + self.nb
        E = []                                           # (rows, cols, src, scl) arrays

        def add(r, c, src, scl, sym=False):
            r, c, src, scl = (a.ravel() for a in np.broadcast_arrays(
                *(np.asarray(a, int) for a in (r, c, src, scl))))
            E.append((r, c, src, scl))
            if sym:
                E.append((c, r, src, scl))

        # ---- H: the cost Hessian, the gap blocks on (x_k, u_k), the path blocks on x_k ----
        cr, cc = data.cost_sp.get_triplet()
        add(cr, cc, np.arange(n_cost), 0)
        z = np.concatenate([idx.x[:N], idx.u], axis=1)               # (N, 6)
        src = off['Hg'] + np.arange(N * NZ * NZ).reshape(N, NZ, NZ)
        add(z[:, :, None], z[:, None, :], src, 0)
        xp = idx.x[pn]
        src = off['Hp'] + np.arange(pn.size * NX * NX).reshape(pn.size, NX, NX)
        add(xp[:, :, None], xp[:, None, :], src, 0)
        # ---- J (masked by a_g), both triangles ----
        init = nw + idx.init
        add(init, idx.x[0], self.src_one, s_g + idx.init, sym=True)
        gap = nw + idx.gap                                            # (N, 4)
        # Jg arrives as (N, 6, 4) in the buffer: entry (k, j, i) = dgap_i / dz_j
        src = off['Jg'] + np.arange(N * NZ * NX).reshape(N, NZ, NX)
        add(gap[:, None, :], z[:, :, None], src, s_g + idx.gap[:, None, :], sym=True)
        add(gap, idx.x[1:], self.src_one + 1, s_g + idx.gap, sym=True)
        prow = idx.path[pn]                                           # (n, m)
        zp = np.concatenate([xp, idx.s[pn]], axis=1)                  # (n, NX + ns)
        src = off['Jp'] + np.arange(pn.size * zp.shape[1] * self.data.n_path).reshape(
            pn.size, zp.shape[1], self.data.n_path)
        add(nw + prow[:, None, :], zp[:, :, None], src, s_g + prow[:, None, :], sym=True)
        # ---- bound rows (masked by a_b), and the unit rows of what is not held ----
        jb = np.arange(self.nb)
        add(nw + ng + jb, self.bounded, self.src_one, s_b + jb, sym=True)
        add(nw + np.arange(ng), nw + np.arange(ng), self.src_one, d_g + np.arange(ng))
        add(nw + ng + jb, nw + ng + jb, self.src_one, d_b + jb)
        return tuple(np.concatenate([e[i] for e in E]) for i in range(4))

    # ------------------------------------------------------------------
    def assemble(self, blocks_out: np.ndarray, a_g: np.ndarray, a_b: np.ndarray) -> None:
        """Fill in the matrix's nonzeros for the stage data and masks (1: held as equality)."""
        src = np.concatenate([self.data.cost_nz, blocks_out, (1.0, -1.0)])
        scl = np.concatenate([(1.0,), a_g, a_b, a_g - 1.0, a_b - 1.0])
        np.multiply(src[self.src], scl[self.scl], out=self._values)
        self.M[:] = np.bincount(self.dst, self._values, minlength=self.nnz)
        # symmetric equilibration D M D (D = 1 / sqrt(the largest entry of each column))
        big = np.maximum.reduceat(np.abs(self.M), self.col_start)
        self.D = 1.0 / np.sqrt(np.where(big > 0, big, 1.0))
        np.multiply(self.M, self.D[self.nz_row] * self.D[self.nz_col], out=self.Ms)

    def solve(self, rhs: np.ndarray) -> tuple[np.ndarray | None, float]:
        """(solution (n, n_rhs), relative residual) of the assembled system; None: singular."""
        R = np.ascontiguousarray(np.asarray(rhs, float).T * self.D)  # column-major, scaled
        b = self.buf
        b.set_arg(0, memoryview(self.Ms))
        b.set_arg(1, memoryview(R.reshape(-1)))
        b.set_res(0, memoryview(self.X.reshape(-1)))
        b.set_res(1, memoryview(self.res.reshape(-1)))
        self.trigger()
        if b.ret() != 0:              # the QR declared the matrix singular (QR_EPS)
            return None, float('inf')
        Y = self.X.T
        scale = max(float(np.abs(Y).max()), float(np.abs(R).max()), 1e-300)
        return Y * self.D[:, None], float(np.abs(self.res).max()) / scale
