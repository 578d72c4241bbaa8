# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
HPIPM called directly: the stage-wise QP of a `StageLayout`, its memory created once.

CasADi's `conic('hpipm')` creates HPIPM's solution and workspace memory on every call and
converts the sparse matrices each time: at N = 100 that took 1.5 ms of a 2.0 ms RTI step,
HPIPM's own work a fraction of it. This module loads the HPIPM library that CasADi ships
(`casadi/libhpipm.so`, with its BLASFEO) through ctypes, creates the dimensions, QP, solution,
options and workspace once per layout, and moves the data with one numpy gather per call:

    the QP data vector  [H nonzeros, g, J nonzeros, lba, uba, lbx, ubx, 0]
        -> HPIPM's stage arrays (A, B, b, Q, S, R, q, r, bounds, C, D, lg, ug; column-major)
        -> d_ocp_qp_set_all, d_ocp_qp_ipm_solve, d_ocp_qp_sol_get_all (one ctypes call each)
        -> dz, lam_a, lam_x in CasADi's order and signs (the same as `conic` returns).

The QP is CasADi's: min 1/2 dz' H dz + g' dz, lba <= J dz <= uba, lbx <= dz <= ubx, with J's
rows [gap_0, path_0, gap_1, path_1, ...] and a gap row A x'_k + B u'_k - x'_{k+1} (= b as an
equality). Infinite bounds: a variable with no finite bound is left out of HPIPM's box
constraints; the infinite side of a one-sided bound (and of a path row) is +-QP_INF.

Sensitivities (`sensitivity`): HPIPM's forward sensitivity (`d_ocp_qp_ipm_sens_frw`) solves
the KKT system of the last IPM iteration again for other right-hand sides (one backward and
one forward Riccati pass each, on the factorisation the solve left in the workspace, the
inequalities in it through their barrier terms): here the directions of stage 0's state
bounds (x_init).
"""

from __future__ import annotations

import ctypes
import os

from arm2dof_mpc.control.problem.stage_layout import StageLayout
from arm2dof_mpc.errors import SolverError
import casadi as ca
import numpy as np

__all__ = ['HpipmQp', 'library', 'MODES', 'option_value']

MODES = {'speed_abs': 0, 'speed': 1, 'balance': 2, 'robust': 3}
_TOLERANCES = {'res_g_max': 'tol_stat', 'res_b_max': 'tol_eq', 'res_d_max': 'tol_ineq',
               'res_m_max': 'tol_comp'}
# the options HPIPM takes as int (the others as double)
_INT_OPTIONS = ('iter_max', 'warm_start', 'pred_corr', 'ric_alg')
_LIB = None
_SIGNATURES = {   # argument kinds ('i' int, 'p' pointer) of the functions used
    'd_ocp_qp_dim_memsize': 'i', 'd_ocp_qp_dim_create': 'ipp', 'd_ocp_qp_dim_set_all': 'p' * 7,
    'd_ocp_qp_memsize': 'p', 'd_ocp_qp_create': 'ppp', 'd_ocp_qp_set_all': 'p' * 27,
    'd_ocp_qp_sol_memsize': 'p', 'd_ocp_qp_sol_create': 'ppp', 'd_ocp_qp_sol_get_all': 'p' * 12,
    'd_ocp_qp_ipm_arg_memsize': 'p', 'd_ocp_qp_ipm_arg_create': 'ppp',
    'd_ocp_qp_ipm_arg_set_default': 'ip', 'd_ocp_qp_ipm_ws_memsize': 'pp',
    'd_ocp_qp_ipm_ws_create': 'pppp', 'd_ocp_qp_ipm_solve': 'pppp',
    'd_ocp_qp_ipm_get_status': 'pp', 'd_ocp_qp_ipm_get_iter': 'pp',
    'd_ocp_qp_seed_memsize': 'p', 'd_ocp_qp_seed_create': 'ppp', 'd_ocp_qp_seed_set_zero': 'p',
    'd_ocp_qp_seed_set_seed_lbx': 'ipp', 'd_ocp_qp_seed_set_seed_ubx': 'ipp',
    'd_ocp_qp_ipm_sens_frw': 'ppppp', 'd_ocp_qp_set_lbx': 'ipp', 'd_ocp_qp_set_ubx': 'ipp',
    'd_ocp_qp_sol_get_u': 'ipp',
    **{f'd_ocp_qp_ipm_get_max_res_{n}': 'pp' for n in ('stat', 'eq', 'ineq', 'comp')},
    **{f'd_ocp_qp_ipm_arg_set_{n}': 'pp' for n in (
        'mu0', 'iter_max', 'tol_stat', 'tol_eq', 'tol_ineq', 'tol_comp', 'alpha_min',
        'reg_prim', 'warm_start', 'pred_corr', 'ric_alg')},
}


def library() -> ctypes.CDLL:
    """Load the HPIPM library CasADi ships (once) and return it."""
    global _LIB
    if _LIB is None:
        path = os.path.join(os.path.dirname(ca.__file__), 'libhpipm.so')
        try:
            lib = ctypes.CDLL(path)
        except OSError as exc:
            raise SolverError(f'cannot load HPIPM from CasADi ({path}): {exc}') from None
        for name in ('d_ocp_qp_dim_memsize', 'd_ocp_qp_memsize', 'd_ocp_qp_sol_memsize',
                     'd_ocp_qp_ipm_arg_memsize', 'd_ocp_qp_ipm_ws_memsize',
                     'd_ocp_qp_seed_memsize', 'd_ocp_qp_seed_strsize',
                     'd_ocp_qp_dim_strsize', 'd_ocp_qp_strsize', 'd_ocp_qp_sol_strsize',
                     'd_ocp_qp_ipm_arg_strsize', 'd_ocp_qp_ipm_ws_strsize'):
            getattr(lib, name).restype = ctypes.c_size_t
        for name, args in _SIGNATURES.items():   # every argument declared: no truncation
            fn = getattr(lib, name)
            fn.argtypes = [ctypes.c_int if a == 'i' else ctypes.c_void_p for a in args]
            if not name.endswith('size'):
                fn.restype = None
        lib.d_ocp_qp_seed_strsize.argtypes = []
        _LIB = lib
    return _LIB


class _Blocks:
    """A flat float64 array cut into named stage blocks, with pointer tables for HPIPM."""

    def __init__(self) -> None:
        self.size = 0
        self.blocks: dict[str, list[tuple[int, int]]] = {}

    def add(self, name: str, k: int, n: int) -> int:
        """Reserve n entries for block `name` of stage k; return the offset."""
        off, n = int(self.size), int(n)
        self.blocks.setdefault(name, []).append((off, n))
        self.size = off + n
        return off

    def finish(self) -> None:
        """Allocate the data (one spare zero entry at the end) and the pointer tables."""
        self.data = np.zeros(self.size + 1)
        base = self.data.ctypes.data
        self.tables = {}
        for name, parts in self.blocks.items():
            table = (ctypes.c_void_p * len(parts))(*[base + 8 * off for off, _ in parts])
            self.tables[name] = table

    def ptr(self, name: str) -> int:
        """Address of the pointer table of block `name` (one pointer per stage)."""
        return ctypes.addressof(self.tables[name])


class HpipmQp:
    """
    HPIPM on one stage-wise layout with fixed sparsities of H and J.

    `solve(data)` takes the QP data vector (`data_slices` tells where each part goes: fill
    it in place, e.g. as a CasADi FunctionBuffer's outputs) and returns HPIPM's status and
    iteration count; the solution is in `dz`, `lam_a` and `lam_x` (CasADi's order and signs).
    """

    def __init__(self, layout: StageLayout, H_sp: ca.Sparsity, J_sp: ca.Sparsity,
                 options: dict, bounded: np.ndarray) -> None:
        self.lib = library()
        self.layout = layout
        N = self.N = layout.N
        nx = np.array(layout.nx_stage, np.int32)
        nu = np.array(list(layout.nu_stage) + [0], np.int32)
        ng = np.array(layout.ng_stage, np.int32)
        self.nz, self.nc = layout.nz, layout.nc
        # ---- z and c positions of each stage ----
        zx, zu, crow_gap, crow_path = [], [], [], []
        z = c = 0
        for k in range(N + 1):
            zx.append(np.arange(z, z + nx[k]))
            z += nx[k]
            zu.append(np.arange(z, z + nu[k]))
            z += nu[k]
            if k < N:
                crow_gap.append(np.arange(c, c + nx[k + 1]))
                c += nx[k + 1]
            crow_path.append(np.arange(c, c + ng[k]))
            c += ng[k]
        assert z == self.nz and c == self.nc, 'layout is not stage-wise'
        bounded = np.asarray(bounded, bool)
        bx = [np.flatnonzero(bounded[zx[k]]).astype(np.int32) for k in range(N + 1)]
        bu = [np.flatnonzero(bounded[zu[k]]).astype(np.int32) for k in range(N + 1)]
        _check_structure(H_sp, J_sp, zx, zu, crow_gap, crow_path, N)
        self._gather(H_sp, J_sp, zx, zu, crow_gap, crow_path, bx, bu)
        # integer arrays: box indices, empty soft-constraint data
        self._ints = [bx, bu]
        self._empty = np.zeros(1)
        self._empty_i = np.zeros(1, np.int32)
        self._tables = [(ctypes.c_void_p * (N + 1))(*[a.ctypes.data for a in arrs]) for arrs in (
            bx, bu, [self._empty] * (N + 1), [self._empty_i] * (N + 1))]
        self.idxbx, self.idxbu, self.none, self.none_i = (
            ctypes.addressof(t) for t in self._tables)
        self._create(nx, nu, np.array([len(a) for a in bx], np.int32),
                     np.array([len(a) for a in bu], np.int32), ng, options)
        self._solution(nx, nu, ng, bx, bu, zx, zu, crow_gap, crow_path)
        self.solves = 0            # IPM runs so far, solve or solve_x0 (a factorisation's id)
        self.factorised = False    # the last solve left an IPM factorisation (sensitivity)
        self.bx0 = bx[0]           # the bounded entries of x'_0 (positions in the stage)
        self.zu0 = zu[0]           # z indices of u'_0 (HPIPM's stage-0 control, in order)
        self.u0 = np.zeros(max(1, nu[0]))    # u'_0 of the last solve_x0
        self._x0 = np.zeros(max(1, self.bx0.size))   # x'_0's bounded entries (one call's)
        self._sens = None          # seed and sensitivity memory (created on first use)

    # ---- the data vector and the gather map to HPIPM's arrays ----
    def _gather(self, H_sp, J_sp, zx, zu, crow_gap, crow_path, bx, bu) -> None:
        N = self.N
        nH, nJ = H_sp.nnz(), J_sp.nnz()
        sizes = {'h': nH, 'g': self.nz, 'a': nJ, 'lba': self.nc, 'uba': self.nc,
                 'lbx': self.nz, 'ubx': self.nz}
        self.data_slices, off = {}, 0
        for name, n in sizes.items():
            self.data_slices[name] = slice(off, off + n)
            off += n
        self.data = np.zeros(off + 1)          # the last entry stays 0 (absent nonzeros)
        zero = off
        hpos = _positions(H_sp, self.data_slices['h'].start)
        apos = _positions(J_sp, self.data_slices['a'].start)
        sl = self.data_slices
        # ---- HPIPM's arrays and the gather map data -> arrays ----
        blk = _Blocks()
        src: list[np.ndarray] = []
        dst: list[np.ndarray] = []

        def put(name, k, source):
            source = np.asarray(source, np.int64).ravel(order='F')
            off = blk.add(name, k, source.size)
            src.append(source)
            dst.append(np.arange(off, off + source.size))

        def mat(pos, rows, cols):
            return np.array([[pos.get((r, cc), zero) for cc in cols] for r in rows],
                            np.int64).reshape(len(rows), len(cols))

        for k in range(N + 1):
            if k < N:     # b = -lba of the gap rows (negated after the gather)
                put('A', k, mat(apos, crow_gap[k], zx[k]))
                put('B', k, mat(apos, crow_gap[k], zu[k]))
                put('b', k, sl['lba'].start + crow_gap[k])
            else:
                for name in ('A', 'B', 'b'):
                    put(name, k, [])
            put('Q', k, mat(hpos, zx[k], zx[k]))
            put('S', k, mat(hpos, zu[k], zx[k]))
            put('R', k, mat(hpos, zu[k], zu[k]))
            put('q', k, sl['g'].start + zx[k])
            put('r', k, sl['g'].start + zu[k])
            put('lbx', k, sl['lbx'].start + zx[k][bx[k]])
            put('ubx', k, sl['ubx'].start + zx[k][bx[k]])
            put('lbu', k, sl['lbx'].start + zu[k][bu[k]])
            put('ubu', k, sl['ubx'].start + zu[k][bu[k]])
            put('C', k, mat(apos, crow_path[k], zx[k]))
            put('D', k, mat(apos, crow_path[k], zu[k]))
            put('lg', k, sl['lba'].start + crow_path[k])
            put('ug', k, sl['uba'].start + crow_path[k])
        blk.finish()
        self.blk = blk
        self.src = np.concatenate(src)
        self.dst = np.concatenate(dst)
        self.b_dst = np.concatenate([np.arange(blk.blocks['b'][k][0], blk.blocks['b'][k][0]
                                               + len(crow_gap[k])) for k in range(N)])

    def _alloc(self, n: int) -> int:
        """Return the address of n zeroed bytes (and 64 to spare) kept as long as self."""
        buf = ctypes.create_string_buffer(int(n) + 64)
        self._keep.append(buf)
        return ctypes.addressof(buf)

    # ---- HPIPM's structures, created once ----
    def _create(self, nx, nu, nbx, nbu, ng, options: dict) -> None:
        lib, N = self.lib, self.N
        self._dims = [nx, nu, nbx, nbu, ng, np.zeros(N + 1, np.int32)]
        self._keep: list = []
        alloc = self._alloc

        self.dim = alloc(lib.d_ocp_qp_dim_strsize())
        lib.d_ocp_qp_dim_create(N, self.dim, alloc(lib.d_ocp_qp_dim_memsize(N)))
        zeros = self._dims[5].ctypes.data
        # CasADi's HPIPM: (nx, nu, nbx, nbu, ng, ns, dim); soft constraints: none
        lib.d_ocp_qp_dim_set_all(*[a.ctypes.data for a in self._dims[:5]], zeros, self.dim)
        self.qp = alloc(lib.d_ocp_qp_strsize())
        lib.d_ocp_qp_create(self.dim, self.qp, alloc(lib.d_ocp_qp_memsize(self.dim)))
        self.sol = alloc(lib.d_ocp_qp_sol_strsize())
        lib.d_ocp_qp_sol_create(self.dim, self.sol, alloc(lib.d_ocp_qp_sol_memsize(self.dim)))
        self.arg = alloc(lib.d_ocp_qp_ipm_arg_strsize())
        lib.d_ocp_qp_ipm_arg_create(self.dim, self.arg,
                                    alloc(lib.d_ocp_qp_ipm_arg_memsize(self.dim)))
        opts = dict(options)
        lib.d_ocp_qp_ipm_arg_set_default(MODES[opts.pop('mode', 'robust')], self.arg)
        for key, value in opts.items():
            name = _TOLERANCES.get(key, key)
            setter = getattr(lib, f'd_ocp_qp_ipm_arg_set_{name}', None)
            if setter is None:
                raise SolverError(f'HPIPM has no option {key!r}')
            value = option_value(name, value)
            setter(ctypes.addressof(value), self.arg)
        self.ws = alloc(lib.d_ocp_qp_ipm_ws_strsize())
        lib.d_ocp_qp_ipm_ws_create(self.dim, self.arg, self.ws,
                                   alloc(lib.d_ocp_qp_ipm_ws_memsize(self.dim, self.arg)))
        self._status = ctypes.c_int(0)
        self._iter = ctypes.c_int(0)
        self._status_p = ctypes.addressof(self._status)
        self._iter_p = ctypes.addressof(self._iter)
        b = self.blk
        self._set_args = [b.ptr(n) for n in ('A', 'B', 'b', 'Q', 'S', 'R', 'q', 'r')] + [
            self.idxbx, b.ptr('lbx'), b.ptr('ubx'), self.idxbu, b.ptr('lbu'), b.ptr('ubu'),
            b.ptr('C'), b.ptr('D'), b.ptr('lg'), b.ptr('ug'),
            self.none, self.none, self.none, self.none, self.none_i, self.none_i, self.none,
            self.none, self.qp]   # Zl Zu zl zu idxs idxs_rev ls us (no soft constraints)

    # ---- the solution: HPIPM's arrays -> dz, lam_a, lam_x ----
    def _solution(self, nx, nu, ng, bx, bu, zx, zu, crow_gap, crow_path) -> None:
        N = self.N
        out = _Blocks()
        dz_src = np.zeros(self.nz, np.int64)
        lam_a_pos = np.zeros(self.nc, np.int64)   # +entry
        lam_a_neg = np.zeros(self.nc, np.int64)   # -entry
        lam_x_pos = np.zeros(self.nz, np.int64)
        lam_x_neg = np.zeros(self.nz, np.int64)
        spare = []                                 # filled with the zero index at the end
        for k in range(N + 1):
            o = out.add('u', k, nu[k])
            dz_src[zu[k]] = np.arange(o, o + nu[k])
            o = out.add('x', k, nx[k])
            dz_src[zx[k]] = np.arange(o, o + nx[k])
        for name in ('ls', 'us'):
            for k in range(N + 1):
                out.add(name, k, 0)
        for k in range(N + 1):
            n = nx[k + 1] if k < N else 0
            o = out.add('pi', k, n)
            if k < N:
                lam_a_pos[crow_gap[k]] = np.arange(o, o + n)
                spare.append((lam_a_neg, crow_gap[k]))
        nb = [len(bu[k]) + len(bx[k]) for k in range(N + 1)]
        for name, (pos_arr, neg_arr) in (('lam_lb', (None, lam_x_neg)),
                                         ('lam_ub', (lam_x_pos, None))):
            for k in range(N + 1):
                o = out.add(name, k, nb[k])
                # HPIPM orders a stage's box constraints [u bounds, x bounds]
                z_idx = np.concatenate([zu[k][bu[k]], zx[k][bx[k]]]).astype(np.int64)
                arr = pos_arr if pos_arr is not None else neg_arr
                arr[z_idx] = np.arange(o, o + nb[k])
        for name, arr in (('lam_lg', lam_a_neg), ('lam_ug', lam_a_pos)):
            for k in range(N + 1):
                o = out.add(name, k, ng[k])
                arr[crow_path[k]] = np.arange(o, o + ng[k])
        for name in ('lam_ls', 'lam_us'):
            for k in range(N + 1):
                out.add(name, k, 0)
        out.finish()
        zero = out.size
        # entries never written keep index 0 from np.zeros: point them at the spare zero
        bounded_z = np.zeros(self.nz, bool)
        for k in range(N + 1):
            bounded_z[zu[k][bu[k]]] = True
            bounded_z[zx[k][bx[k]]] = True
        lam_x_pos[~bounded_z] = zero
        lam_x_neg[~bounded_z] = zero
        gap = np.concatenate(crow_gap) if N else np.zeros(0, np.int64)
        lam_a_neg[gap] = zero
        self.out = out
        self.dz_src, self.lam_a_pos, self.lam_a_neg = dz_src, lam_a_pos, lam_a_neg
        self.lam_x_pos, self.lam_x_neg = lam_x_pos, lam_x_neg
        self._get_args = [self.sol] + [out.ptr(n) for n in (
            'u', 'x', 'ls', 'us', 'pi', 'lam_lb', 'lam_ub', 'lam_lg', 'lam_ug', 'lam_ls',
            'lam_us')]
        self.dz = np.zeros(self.nz)
        self.lam_a = np.zeros(self.nc)
        self.lam_x = np.zeros(self.nz)

    def load(self) -> None:
        """Move the QP in `data` into HPIPM's QP (what `solve` does before its IPM)."""
        blk = self.blk
        blk.data[self.dst] = self.data[self.src]
        blk.data[self.b_dst] *= -1.0
        self.lib.d_ocp_qp_set_all(*self._set_args)

    def solve(self) -> tuple[int, int]:
        """Solve the QP in `data`; (HPIPM status (0: converged), IPM iterations)."""
        self.load()
        self._ipm()
        self.lib.d_ocp_qp_sol_get_all(*self._get_args)
        o = self.out.data
        np.take(o, self.dz_src, out=self.dz)
        np.subtract(o[self.lam_a_pos], o[self.lam_a_neg], out=self.lam_a)
        np.subtract(o[self.lam_x_pos], o[self.lam_x_neg], out=self.lam_x)
        return self._status.value, self._iter.value

    def solve_x0(self, x0: np.ndarray) -> tuple[int, int]:
        """
        Solve the loaded QP again with x'_0 fixed at x0 (CasADi's order); status, iterations.

        Only stage 0's state bounds change in HPIPM's QP (not in `data`); the solution's u'_0
        is in `u0` (dz, lam_a and lam_x are not updated). For a QP that `load` or `solve`
        put into HPIPM and nothing loaded since: the feedback law's QP, whose data are loaded
        while the sample is prepared.
        """
        lib, v = self.lib, self._x0
        v[:self.bx0.size] = x0[self.bx0]
        lib.d_ocp_qp_set_lbx(0, v.ctypes.data, self.qp)
        lib.d_ocp_qp_set_ubx(0, v.ctypes.data, self.qp)
        self._ipm()
        lib.d_ocp_qp_sol_get_u(0, self.sol, self.u0.ctypes.data)
        return self._status.value, self._iter.value

    def _ipm(self) -> None:
        lib = self.lib
        lib.d_ocp_qp_ipm_solve(self.qp, self.sol, self.arg, self.ws)
        lib.d_ocp_qp_ipm_get_status(self.ws, self._status_p)
        lib.d_ocp_qp_ipm_get_iter(self.ws, self._iter_p)
        self.solves += 1
        # an IPM iteration factorised the KKT system (its last one stays in the workspace;
        # a solve that returns before the first iteration leaves none)
        self.factorised = self._iter.value > 0

    # ---- sensitivities of the last solve (its factorisation) ----
    def _sens_memory(self) -> dict:
        if self._sens is None:
            lib, alloc = self.lib, self._alloc
            seed = alloc(lib.d_ocp_qp_seed_strsize())
            lib.d_ocp_qp_seed_create(self.dim, seed, alloc(lib.d_ocp_qp_seed_memsize(self.dim)))
            sol = alloc(lib.d_ocp_qp_sol_strsize())
            lib.d_ocp_qp_sol_create(self.dim, sol, alloc(lib.d_ocp_qp_sol_memsize(self.dim)))
            out = _Blocks()
            out.blocks, out.size = self.out.blocks, self.out.size
            out.finish()
            args = [sol] + [out.ptr(n) for n in (
                'u', 'x', 'ls', 'us', 'pi', 'lam_lb', 'lam_ub', 'lam_lg', 'lam_ug', 'lam_ls',
                'lam_us')]
            self._sens = {'seed': seed, 'sol': sol, 'out': out, 'args': args}
        return self._sens

    def sensitivity(self, dx0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Forward sensitivities of the last solution: (dz, dlam_a, dlam_x), one column each.

        dx0 (nx0, m): directions of stage 0's state bounds (both sides move: x_init), in
        CasADi's order and signs (as `solve`'s dz, lam_a, lam_x). Only valid while
        `factorised` and before the next solve.
        """
        if not self.factorised:
            raise SolverError('HPIPM sensitivity: the last solve left no factorisation')
        lib, m = self.lib, self._sens_memory()
        seed, sol, out, vx = m['seed'], m['sol'], m['out'], self._x0
        cols = dx0.shape[1]
        dz = np.empty((self.nz, cols))
        dlam_a = np.empty((self.nc, cols))
        dlam_x = np.empty((self.nz, cols))
        o = out.data
        for j in range(cols):
            lib.d_ocp_qp_seed_set_zero(seed)
            vx[:self.bx0.size] = dx0[self.bx0, j]   # the bounded entries of x'_0, in HPIPM's order
            lib.d_ocp_qp_seed_set_seed_lbx(0, vx.ctypes.data, seed)
            lib.d_ocp_qp_seed_set_seed_ubx(0, vx.ctypes.data, seed)
            lib.d_ocp_qp_ipm_sens_frw(self.qp, seed, sol, self.arg, self.ws)
            lib.d_ocp_qp_sol_get_all(*m['args'])
            dz[:, j] = o[self.dz_src]
            dlam_a[:, j] = o[self.lam_a_pos] - o[self.lam_a_neg]
            dlam_x[:, j] = o[self.lam_x_pos] - o[self.lam_x_neg]
        return dz, dlam_a, dlam_x

    def residuals(self) -> np.ndarray:
        """Return the residuals of HPIPM's last solve: (primal, dual, complementarity)."""
        vals = {}
        for n in ('stat', 'eq', 'ineq', 'comp'):
            v = ctypes.c_double(np.nan)
            getattr(self.lib, f'd_ocp_qp_ipm_get_max_res_{n}')(self.ws, ctypes.addressof(v))
            vals[n] = v.value
        return np.array([max(vals['eq'], vals['ineq']), vals['stat'], vals['comp']])


def option_value(name: str, value) -> ctypes.c_int | ctypes.c_double:
    """Return an HPIPM option's value as its setter takes it (int or double)."""
    return ctypes.c_int(int(value)) if name in _INT_OPTIONS else ctypes.c_double(float(value))


def _positions(sp: ca.Sparsity, start: int) -> dict:
    """(row, col) -> index in the data vector of every structural nonzero."""
    rows, cols = sp.get_triplet()
    return {(r, c): start + i for i, (r, c) in enumerate(zip(rows, cols))}


def _check_structure(H_sp, J_sp, zx, zu, crow_gap, crow_path, N) -> None:
    """Refuse a QP whose H couples stages or whose rows reach past their stage."""
    stage_z = np.zeros(sum(len(a) for a in zx) + sum(len(a) for a in zu), int)
    for k in range(N + 1):
        stage_z[zx[k]] = k
        stage_z[zu[k]] = k
    rows, cols = H_sp.get_triplet()
    if np.any(stage_z[rows] != stage_z[cols]):
        raise SolverError('HPIPM QP: the Hessian couples two stages')
    stage_c = np.zeros(sum(len(a) for a in crow_gap) + sum(len(a) for a in crow_path), int)
    is_gap = np.zeros(stage_c.size, bool)
    for k in range(N + 1):
        if k < N:
            stage_c[crow_gap[k]] = k
            is_gap[crow_gap[k]] = True
        stage_c[crow_path[k]] = k
    rows, cols = J_sp.get_triplet()
    rows, cols = np.asarray(rows), np.asarray(cols)
    sk, ck = stage_c[rows], stage_z[cols]
    ok = (ck == sk) | (is_gap[rows] & (ck == sk + 1) & np.isin(cols, np.concatenate(zx)))
    if not np.all(ok):
        raise SolverError('HPIPM QP: a constraint row reaches past its stage')
