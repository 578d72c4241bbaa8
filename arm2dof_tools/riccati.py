# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Stage-wise (Riccati) solver of the equality-constrained KKT system of an optimal control problem.

The independent reference of the feedback law's stage-wise sensitivity (solvers/stage_kkt.py
solves the same system by a sparse factorisation in C; this recursion in numpy checks it and
its second-order verdict, test/test_stage_sensitivity.py). Measured 14-67 ms at N = 100 on
the shared machine, Python overhead per stage (benchmarks/bench_sensitivity.py): too slow for
the feedback law's preparation at 50 Hz, so it lives with the tooling.

The problem (the linearisation of an NLP at a solution with its active set held fixed; every
right-hand side has nd columns, one per direction, e.g. the 4 components of x_init):

    min  sum_{k=0..N} 1/2 [x_k; u_k]' [Q_k S_k'; S_k R_k] [x_k; u_k] + q_k' x_k + r_k' u_k
    s.t. x_0 = x0
         x_{k+1} = A_k x_k + B_k u_k + b_k               k = 0 .. N-1
         C_k x_k + D_k u_k = e_k    on the active rows   k = 0 .. N
         u_k[i] = 0                 where fixed_k[i]     (an active bound fixes an input)

All stages have the same sizes (nx, nu, nc): the last stage has inputs but no dynamics (the
slacks of the last node; pad inputs a stage lacks and mark them fixed), rows not held are
masked out by `active`. A fixed input is taken out by masking (its column of B and D, its
row of S and R zeroed, a 1 on R's diagonal), so the recursion runs on constant shapes.

Pure state constraints. An active row whose inputs are all fixed (a speed at its limit or
link 2 on the margin, with the node's slack at its bound 0: D = 0) cannot be met by the
stage's own inputs. Such rows go back one stage as a constraint-to-go (Laine and Tomlin,
"Efficient computation of feedback control for constrained systems", ICRA 2019, arXiv
1807.00794): stage k collects its own rows and the constraint-to-go of stage k+1
(H_{k+1} x_{k+1} + h_{k+1} = 0, through the dynamics) as

    Nx x + Nu u + n = 0,        Nu = [U_1 U_2] [Sig 0; 0 0] [V_1 V_2]'   (SVD, rank r)
    u = -V_1 Sig^-1 U_1' (Nx x + n) + V_2 y
    H_k = U_2' Nx, h_k = U_2' n      (the rows the inputs of stage k cannot meet: to k-1)

and y minimises the stage's Q-function (its cost plus the value of stage k+1) on the null
space V_2. That reduced Hessian V_2' Quu V_2 must be positive definite: with the Lagrangian
Hessian this is second-order sufficiency, and it holds at every stage exactly when the KKT
matrix has the inertia of a minimum; otherwise the solve reports not ok. Linearly dependent
rows (no LICQ: the KKT matrix is singular) and rows left on x_0 (fixed by x0 already) are
not ok either. Rows that are pure already at their own stage skip the decomposition; mixed
rows are met through Muu^-1 and the Schur complement Nu Muu^-1 Nu' when both are well
conditioned (half the work), by the SVD above otherwise (one row: a Householder reflection).

Work O(N (nx + nu)^3): one pass back (matrices only, no directions), one pass forward for
all directions at once; the per-stage Python work is kept to a few numpy calls (a stage
without rows: 5 products, a hand-written Cholesky of Quu, 3 element-wise calls). The KKT
residual is checked (batched over the stages); above REFINE_RTOL one step of iterative
refinement (a second solve) follows: long horizons with a state row on every node are
ill-conditioned (N = 200, dt = 0.01 s: condition number 7e10, 1.8e-7 off before, 4e-12
after). `first_stage_qp` re-solves stage 0 alone on the factorisation of stages 1..N: the
QP of a torque bound of u_0 that switches.

Multipliers, in the Lagrangian

    L = cost + lam_0' (x0 - x_0) + sum_k lam_{k+1}' (A_k x_k + B_k u_k + b_k - x_{k+1})
             + sum_k mu_k' (C_k x_k + D_k u_k - e_k) + sum_k nu_k' u_k

lam_k is the costate (for k >= 1 the multiplier of the dynamics of stage k-1), mu_k the
multipliers of the active rows (0 on the others), nu_k those of the fixed inputs' bounds
(0 for free inputs). For a multiple-shooting NLP with gap rows F(x_k, u_k) - x_{k+1}, init
rows x_0 - x_init and CasADi's signs (L = f + lam_g' g + lam_x' w) they are the gap
multipliers, the path-row multipliers, the bound multipliers, and minus the init ones.
Along the solution lam_k = P_k x_k + p_k + H_k' xi_k (xi_k: the multiplier of the
constraint-to-go of stage k, carried forward from stage k-1).

Pure numpy; no ROS, no CasADi.
"""

from __future__ import annotations

from dataclasses import dataclass
import itertools
import math

import numpy as np

__all__ = ['StageProblem', 'Solution', 'solve', 'first_stage_qp', 'RANK_RTOL', 'PIVOT_RTOL',
           'SCHUR_RTOL', 'MUU_COND_MAX', 'REFINE_RTOL']

# a singular value below RANK_RTOL * (the rows' scale) counts as zero: which directions of
# the inputs the rows fix, and whether the rows handed back are linearly independent
RANK_RTOL = 1e-10
# a Cholesky pivot of the reduced Hessian below PIVOT_RTOL * (its largest diagonal entry)
# counts as not positive definite
PIVOT_RTOL = 1e-13
# rows are met through Muu^-1 (range space) only when the Schur complement's pivots exceed
# SCHUR_RTOL * |Nu|^2 |Muu^-1|; else the SVD decides the rank (null space)
SCHUR_RTOL = 1e-6
# ... and when |Muu| |Muu^-1| (a condition estimate) stays below MUU_COND_MAX
MUU_COND_MAX = 1e6
# a solution whose relative KKT residual exceeds REFINE_RTOL gets up to MAX_REFINE steps of
# iterative refinement (one more solve each): measured, the closed-loop solutions at N = 20
# come out below 3e-17; the hanging start at N = 200 (dt = 0.01 s, a speed row on every node
# with the shoulder torque at its bound, KKT condition number 7e10) at 2e-11, u 1.8e-7 off
# the dense solution; after one step 3e-11 off
REFINE_RTOL = 1e-14
MAX_REFINE = 2


@dataclass
class StageProblem:
    """
    The stage data of one KKT system (N + 1 stages; numpy arrays, float unless said).

    Q (N+1, nx, nx), S (N+1, nu, nx), R (N+1, nu, nu): blocks of the (Lagrangian) Hessian over
    (x_k, u_k); A (N, nx, nx), B (N, nx, nu): dynamics; C (N+1, nc, nx), D (N+1, nc, nu): the
    rows that may be held (None: none); active (N+1, nc) bool: the rows held (None: all);
    fixed (N+1, nu) bool: inputs fixed by an active bound (None: none).
    """

    Q: np.ndarray
    S: np.ndarray
    R: np.ndarray
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray | None = None
    D: np.ndarray | None = None
    active: np.ndarray | None = None
    fixed: np.ndarray | None = None

    @property
    def N(self) -> int:
        """Return the horizon (stages 0 .. N)."""
        return self.Q.shape[0] - 1

    @property
    def nx(self) -> int:
        """Return the size of each stage's state."""
        return self.Q.shape[1]

    @property
    def nu(self) -> int:
        """Return the number of inputs of each stage (fixed ones included)."""
        return self.S.shape[1]


@dataclass
class Solution:
    """The KKT solution, stacked per stage (nd columns each), and whether it was computed."""

    ok: bool
    why: str = ''                        # why not (empty when ok)
    x: np.ndarray | None = None          # (N+1, nx, nd) states
    u: np.ndarray | None = None          # (N+1, nu, nd) inputs (0 where fixed)
    lam: np.ndarray | None = None        # (N+1, nx, nd) costates (see the module docstring)
    mu: np.ndarray | None = None         # (N+1, nc, nd) multipliers of the rows (0: not held)
    nu: np.ndarray | None = None         # (N+1, nu, nd) multipliers of the fixed inputs
    K: np.ndarray | None = None          # (N+1, nu, nx) feedback gains u_k = K_k x_k + k_k
    n_state_rows: int = 0                # rows handed to the stage before (constraint-to-go)
    residual: float = math.nan           # relative KKT residual (see _residuals)
    refinements: int = 0                 # iterative-refinement steps taken
    P: np.ndarray | None = None          # (N+1, nx, nx) value Hessians of the stages
    H1: np.ndarray | None = None         # (m, nx) constraint-to-go of stage 1 (None: none)


class _NotOk(Exception):
    """The KKT system has no unique minimum-type solution (the message says why)."""


def solve(prob: StageProblem, x0, q=None, r=None, b=None, e=None) -> Solution:
    """
    Solve the KKT system for the initial state(s) x0 (nx, nd) and the right-hand sides.

    q (N+1, nx, nd), r (N+1, nu, nd), b (N, nx, nd), e (N+1, nc, nd): the linear terms, the
    dynamics offsets and the rows' right-hand sides (None: zero). With all of them None (the
    sensitivity to x_init) the backward pass carries matrices only.
    """
    x0 = np.asarray(x0, float)
    if x0.ndim == 1:
        x0 = x0[:, None]
    try:
        sol = _solve(prob, x0, q, r, b, e)
        for _ in range(MAX_REFINE):
            res, rel = _residuals(prob, x0, sol, q, r, b, e)
            sol.residual = rel
            if rel <= REFINE_RTOL:
                break
            # iterative refinement: the KKT system for the correction has the residuals as
            # its right-hand sides (same matrices: same rank and curvature decisions)
            d = _solve(prob, np.zeros_like(x0), *res)
            for name in ('x', 'u', 'lam', 'mu', 'nu'):
                getattr(sol, name).__iadd__(getattr(d, name))
            sol.refinements += 1
        else:
            sol.residual = _residuals(prob, x0, sol, q, r, b, e)[1]
        return sol
    except _NotOk as exc:
        return Solution(False, str(exc))


def first_stage_qp(prob: StageProblem, sol: Solution, x0, lb, ub, g=None, fixed=None):
    """
    Solve the QP in u_0 alone, the rest of the active set held: (u_0, bound multipliers).

    min 1/2 [x0; u]' M_0 [x0; u] + g' u  s.t.  H_1 (A_0 x0 + B_0 u) = 0,  lb <= u <= ub,
    u[fixed] = 0, with M_0 = W_0 + [A_0 B_0]' P_1 [A_0 B_0]: stage 0's Hessian blocks and the
    value of stages 1..N from the factorisation `sol` (P_1 and the constraint-to-go H_1 do
    not depend on stage 0's active set). For a deviation QP at a solution, x0 is the
    deviation of the initial state, g the gradient of the Lagrangian without the bound terms
    at u_0 (minus the NLP's bound multipliers: nonzero where a bound of u_0 was active),
    lb / ub the bounds' distances. The active bounds are enumerated (3^n_boxed small
    equality-constrained solves at most, fewest active first): a torque bound of u_0 that
    switches costs microseconds instead of a QP over the horizon. None when no combination
    satisfies the KKT conditions (then the QP of the whole horizon decides).
    """
    x0 = np.asarray(x0, float).reshape(-1)
    nx, nu = prob.nx, prob.nu
    W = np.empty((nx + nu, nx + nu))
    W[:nx, :nx], W[nx:, :nx], W[:nx, nx:], W[nx:, nx:] = (
        prob.Q[0], prob.S[0], prob.S[0].T, prob.R[0])
    AB = np.concatenate([prob.A[0], prob.B[0]], axis=1)
    M = W + AB.T @ sol.P[1] @ AB
    Huu = M[nx:, nx:]
    gu = M[nx:, :nx] @ x0 + (0.0 if g is None else np.asarray(g, float))
    E = np.zeros((0, nu)) if sol.H1 is None else sol.H1 @ prob.B[0]
    f = np.zeros(0) if sol.H1 is None else -(sol.H1 @ (prob.A[0] @ x0))
    fixed = np.zeros(nu, bool) if fixed is None else np.asarray(fixed, bool)
    lb, ub = np.asarray(lb, float), np.asarray(ub, float)
    boxed = [i for i in range(nu) if not fixed[i]]
    ne = E.shape[0]
    tol = 1e-9 * max(1.0, float(np.abs(Huu).max()) * max(1.0, float(np.abs(ub - lb).max())))
    tol_nu = 1e-9 * max(1.0, float(np.abs(gu).max()))

    def attempt(combo):
        held = ([(i, 0) for i in range(nu) if fixed[i]]
                + [(i, v) for i, v in zip(boxed, combo) if v])
        idx = [i for i, _ in held]
        m = ne + len(idx)
        A_eq = np.concatenate([E, np.eye(nu)[idx]])
        if m > nu or (m and np.linalg.svd(A_eq, compute_uv=False)[-1] <= 1e-10 * max(
                1.0, float(np.abs(A_eq).max()))):
            return None, None                  # rows that depend on each other: no LICQ
        K = np.zeros((nu + m, nu + m))
        K[:nu, :nu] = Huu
        K[nu:, :nu] = A_eq
        K[:nu, nu:] = A_eq.T
        val = [0.0 if v == 0 else (lb[i] if v < 0 else ub[i]) for i, v in held]
        rhs = np.concatenate([-gu, f, val])
        try:
            z = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            return None, None
        u, nu_b = z[:nu], z[nu + ne:]
        lo = [i for i in boxed if i not in idx and u[i] < lb[i] - tol]
        hi = [i for i in boxed if i not in idx and u[i] > ub[i] + tol]
        # upper bounds keep nu >= 0, lower ones nu <= 0 (L = ... + nu' u)
        wrong = [i for j, (i, v) in enumerate(held) if v * nu_b[j] < -tol_nu]
        if lo or hi or wrong:
            return None, (lo, hi, wrong)
        # a minimum: the Hessian positive definite on the rows' null space (KKT inertia)
        if np.count_nonzero(np.linalg.eigvalsh(K) > 0) != nu:
            return None, None
        out = np.zeros(nu)
        out[idx] = nu_b
        return (u, out), None

    # first the bounds held at the base point (g != 0 there), with the violated ones added
    # (a few solves); then every combination, fewest active first
    gb = (np.zeros(nu) if g is None else np.asarray(g, float))[boxed]
    small = 1e-9 * max(1.0, float(np.abs(gb).max(initial=0.0)))
    combo = [0 if abs(gi) <= small else (1 if gi < 0.0 else -1) for gi in gb]
    tried = set()
    for _ in range(len(boxed) + 1):
        tried.add(tuple(combo))
        found, change = attempt(combo)
        if found is not None:
            return found
        if change is None:
            break
        lo, hi, wrong = change
        for j, i in enumerate(boxed):
            combo[j] = -1 if i in lo else (1 if i in hi else (0 if i in wrong else combo[j]))
        if tuple(combo) in tried:
            break
    for c in sorted(itertools.product((0, -1, 1), repeat=len(boxed)),
                    key=lambda c: sum(v != 0 for v in c)):
        if c not in tried:
            found, _ = attempt(list(c))
            if found is not None:
                return found
    return None


def _residuals(prob: StageProblem, x0, sol: Solution, q, r, b, e):
    """
    ((q, r, b, e) of the residuals, relative residual) of a solution of the KKT system.

    Relative: max |residual| / (max |data| * max |solution|). x_0 = x0 and the fixed
    inputs hold exactly by construction.
    """
    N = prob.N
    X, U, lam, mu, nu = sol.x, sol.u, sol.lam, sol.mu, sol.nu
    St = np.swapaxes(prob.S, 1, 2)
    rx = np.matmul(prob.Q, X) + np.matmul(St, U) - lam
    ru = np.matmul(prob.S, X) + np.matmul(prob.R, U) + nu
    rx[:N] += np.matmul(np.swapaxes(prob.A, 1, 2), lam[1:])
    ru[:N] += np.matmul(np.swapaxes(prob.B, 1, 2), lam[1:])
    rb = np.matmul(prob.A, X[:N]) + np.matmul(prob.B, U[:N]) - X[1:]
    scale = [np.abs(prob.Q).max(), np.abs(prob.S).max(), np.abs(prob.R).max(),
             np.abs(prob.A).max(), np.abs(prob.B).max()]
    if q is not None:
        rx += q
    if r is not None:
        ru += r
    if b is not None:
        rb += b
    re = None
    if prob.C is not None and prob.C.shape[1]:
        rx += np.matmul(np.swapaxes(prob.C, 1, 2), mu)
        ru += np.matmul(np.swapaxes(prob.D, 1, 2), mu)
        re = np.matmul(prob.C, X) + np.matmul(prob.D, U)
        if e is not None:
            re -= e
        if prob.active is not None:
            re *= prob.active[:, :, None]
        re = -re                      # rows C x + D u = e: the correction's e is -residual
        scale += [np.abs(prob.C).max(), np.abs(prob.D).max()]
    if prob.fixed is not None:
        ru *= ~np.asarray(prob.fixed, bool)[:, :, None]
    worst = max(float(np.abs(a).max()) for a in (rx, ru, rb) + ((re,) if re is not None else ()))
    size = max(float(np.abs(a).max()) for a in (X, U, lam, mu, nu))
    rel = worst / (max(scale) * max(size, 1e-300))
    return (rx, ru, rb, re), rel


def _masked(prob: StageProblem):
    """Hessian blocks and dynamics with the fixed inputs taken out (constant shapes)."""
    N, nx, nu = prob.N, prob.nx, prob.nu
    W = np.empty((N + 1, nx + nu, nx + nu))
    W[:, :nx, :nx] = prob.Q
    if prob.fixed is None or not np.any(prob.fixed):
        free = None
        S, R, B = prob.S, prob.R, prob.B
    else:
        free = ~np.asarray(prob.fixed, bool)
        f = free.astype(float)
        S = prob.S * f[:, :, None]
        R = prob.R * (f[:, :, None] * f[:, None, :])
        R = R + (1.0 - f)[:, :, None] * np.eye(nu)
        B = prob.B * f[:N, None, :]
    W[:, nx:, :nx] = S
    W[:, :nx, nx:] = np.swapaxes(S, 1, 2)
    W[:, nx:, nx:] = R
    AB = np.concatenate([prob.A, B], axis=2)
    return free, W, AB


class _Rows:
    """
    The rows held at one stage, split in two.

    Pure state rows (D = 0 once the fixed inputs are taken out) go straight back to the
    stage before; mixed rows are met by the stage's inputs.
    """

    __slots__ = ('pure', 'C_pure', 'mixed', 'CD_mixed')

    def __init__(self, pure, C_pure, mixed, CD_mixed):
        self.pure, self.C_pure, self.mixed, self.CD_mixed = pure, C_pure, mixed, CD_mixed


def _rows(prob: StageProblem, free) -> dict:
    """Per stage with held rows: their indices and data (fixed inputs' columns zeroed)."""
    out = {}
    if prob.C is None or prob.C.shape[1] == 0:
        return out
    nx = prob.nx
    act = (np.ones(prob.C.shape[:2], bool) if prob.active is None
           else np.asarray(prob.active, bool))
    D = prob.D if free is None else prob.D * free[:, None, :]
    pure_all = ~np.any(D != 0.0, axis=2)
    CD = np.concatenate([prob.C, D], axis=2)
    for k in np.flatnonzero(act.any(axis=1)):
        pure = np.flatnonzero(act[k] & pure_all[k])
        mixed = np.flatnonzero(act[k] & ~pure_all[k])
        out[int(k)] = _Rows(pure, CD[k, pure, :nx], mixed, CD[k, mixed])
    return out


def _solve(prob, x0, q, r, b, e) -> Solution:
    N, nx, nu = prob.N, prob.nx, prob.nu
    nd = x0.shape[1]
    affine = any(v is not None for v in (q, r, b, e))
    free, W, AB = _masked(prob)
    ABt = np.swapaxes(AB, 1, 2)
    rows = _rows(prob, free)
    if affine:
        qr = np.zeros((N + 1, nx + nu, nd))
        if q is not None:
            qr[:, :nx] = q
        if r is not None:
            qr[:, nx:] = r if free is None else r * free[:, :, None]
        b = np.zeros((N, nx, nd)) if b is None else np.asarray(b, float)
        e = None if e is None else np.asarray(e, float)
        p_all = np.empty((N + 1, nx, nd))
        k_all = np.empty((N + 1, nu, nd))
        c_all = np.empty((N, nx, nd))
    P_all = np.empty((N + 1, nx, nx))
    IK = np.zeros((N + 1, nx + nu, nx))       # [I; K_k]: Acl_k = [A_k B_k] [I; K_k]
    IK[:, :nx] = np.eye(nx)
    K_all = IK[:, nx:]
    Acl = np.empty((N, nx, nx))
    # buffers of the stage loop (views made once)
    M = np.empty((nx + nu, nx + nu))
    Mxx, Mux, Muu = M[:nx, :nx], M[nx:, :nx], M[nx:, nx:]
    MuxT = Mux.T
    PAB = np.empty((nx, nx + nu))
    T = np.empty((nx, nx))
    cons = {}              # k -> what the multipliers need of a stage with rows
    Hn = hn = None         # constraint-to-go of stage k+1
    n_state_rows = 0
    for k in range(N, -1, -1):
        # ---- Q-function M = stage Hessian + [A B]' P_{k+1} [A B] (its gradient m) ----
        m = None
        if k < N:
            np.matmul(P_all[k + 1], AB[k], out=PAB)
            np.matmul(ABt[k], PAB, out=M)
            M += W[k]
            if affine:
                m = qr[k] + ABt[k] @ (P_all[k + 1] @ b[k] + p_all[k + 1])
        else:
            M[...] = W[N]
            if affine:
                m = qr[N]
        own = rows.get(k)
        # ---- the mixed rows: own rows with inputs, the constraint-to-go of k+1 ----
        mixed = []
        if own is not None and own.mixed.size:
            mixed.append(own.CD_mixed)
        if Hn is not None:
            mixed.append(Hn @ AB[k])
        kff = p = None
        if not mixed:
            # ---- no rows on the inputs: u = -Muu^-1 (Mux x + m_u) ----
            negMinv = _neg_pd_inverse(Muu, k)
            np.matmul(negMinv, Mux, out=K_all[k])
            np.matmul(MuxT, K_all[k], out=T)
            T += Mxx
            # symmetric again: the antisymmetric part of a rounding error grows like A' E A
            # (|eig A|^2 = 4 per stage holding the arm upright at dt = 0.1 s: 1e-4 at N = 20)
            np.add(T, T.T, out=P_all[k])
            P_all[k] *= 0.5
            if affine:
                kff = negMinv @ m[nx:]
                p = m[:nx] + MuxT @ kff
            Hm = hm = None
            data = None
        else:
            NN = mixed[0] if len(mixed) == 1 else np.concatenate(mixed)
            n = None
            if affine:
                n = []
                if own is not None and own.mixed.size:
                    n.append(-_e_rows(e, k, own.mixed, nd))
                if Hn is not None:
                    n.append(Hn @ b[k] + hn)
                n = n[0] if len(n) == 1 else np.concatenate(n)
            step = _range_space(k, M, m, NN, n, nx) or _null_space(k, M, m, NN, n, nx)
            K, kff, Hm, hm, G, g0, U2 = step
            K_all[k] = K
            Pk = Mxx + MuxT @ K
            Pk += K.T @ (Mux + Muu @ K)
            np.add(Pk, Pk.T, out=P_all[k])
            P_all[k] *= 0.5
            if affine:
                p = m[:nx] + MuxT @ kff + K.T @ (m[nx:] + Muu @ kff)
            data = (G, g0, U2)
        # ---- constraint-to-go of stage k: the pure rows, then what the inputs left ----
        Hk = hk = None
        n_pure = 0 if own is None else own.pure.size
        if n_pure or Hm is not None:
            parts = ([own.C_pure] if n_pure else []) + ([Hm] if Hm is not None else [])
            Hk = parts[0] if len(parts) == 1 else np.concatenate(parts)
            if Hk.shape[0] > nx:
                raise _NotOk(f'stage {k}: {Hk.shape[0]} rows on {nx} states (no LICQ)')
            if float(np.abs(Hk).max(axis=1).min()) <= RANK_RTOL:
                # a (numerically) zero row: what is left of rows that depend on each other
                raise _NotOk(f'stage {k}: linearly dependent constraint rows (no LICQ)')
            if affine:
                parts = ([-_e_rows(e, k, own.pure, nd)] if n_pure else []) + (
                    [hm] if Hm is not None else [])
                hk = parts[0] if len(parts) == 1 else np.concatenate(parts)
            n_state_rows += Hk.shape[0]
        if own is not None or data is not None:
            cons[k] = (data, own, n_pure, Hk)
        if affine:
            p_all[k] = p
            k_all[k] = kff
        if k < N:
            np.matmul(AB[k], IK[k], out=Acl[k])
            if affine:
                c_all[k] = AB[k, :, nx:] @ kff + b[k]
        if k == 1:
            H1 = Hk
        Hn, hn = Hk, hk
    if N == 0:
        H1 = None
    if Hn is not None:
        raise _NotOk(f'{Hn.shape[0]} constraint rows left on x_0, which x0 fixes (no LICQ)')
    # ---- forward: states for all directions at once ----
    X = np.empty((N + 1, nx, nd))
    X[0] = x0
    for k in range(N):
        np.matmul(Acl[k], X[k], out=X[k + 1])
        if affine:
            X[k + 1] += c_all[k]
    U = np.matmul(K_all, X)
    if affine:
        U += k_all
    if free is not None:
        U *= free[:, :, None]          # exactly 0 (the masked law gives 0 up to rounding)
    lam = np.matmul(P_all, X)
    if affine:
        lam += p_all
    # ---- multipliers of the rows, stage by stage where there are rows ----
    nc = 0 if prob.C is None else prob.C.shape[1]
    mu = np.zeros((N + 1, nc, nd))
    xi = None                          # multiplier of the constraint-to-go of stage k
    for k in sorted(cons):
        data, own, n_pure, Hk = cons[k]
        if Hk is not None:
            lam[k] += Hk.T @ xi
            if n_pure:
                mu[k, own.pure] = xi[:n_pure]
        xi_next = None
        if data is not None:
            G, g0, U2 = data
            nu_m = G @ X[k]
            if g0 is not None:
                nu_m += g0
            if U2 is not None:
                nu_m += U2 @ xi[n_pure:]
            n_mixed = 0 if own is None else own.mixed.size
            if n_mixed:
                mu[k, own.mixed] = nu_m[:n_mixed]
            xi_next = nu_m[n_mixed:]
        xi = xi_next
    # ---- multipliers of the fixed inputs: their rows of the stationarity conditions ----
    nu_ = np.zeros((N + 1, nu, nd))
    if free is not None:
        g = np.matmul(prob.S, X) + np.matmul(prob.R, U)
        if affine and r is not None:
            g += r
        g[:N] += np.matmul(np.swapaxes(prob.B, 1, 2), lam[1:])
        if nc:
            g += np.matmul(np.swapaxes(prob.D, 1, 2), mu)
        nu_ = -g * ~free[:, :, None]
    return Solution(True, '', X, U, lam, mu, nu_, K_all, n_state_rows, P=P_all, H1=H1)


def _range_space(k, M, m, NN, n, nx):
    """
    Meet mixed rows Nx x + Nu u + n = 0 through Muu^-1 (range space), or return None.

    Taken when Muu and Nu Muu^-1 Nu' are positive definite and well conditioned (the usual
    case: half the work of the null-space method); otherwise the null space decides.

    nu = S^-1 (Mk x + n - Nu Muu^-1 m_u), S = Nu Muu^-1 Nu', Mk = Nx - Nu Muu^-1 Mux.
    Returns (K, k, None, None, G, g0, None) with the rows' multipliers nu = G x + g0.
    """
    Mux, Muu = M[nx:, :nx], M[nx:, nx:]
    Nx, Nu = NN[:, :nx], NN[:, nx:]
    try:
        negMinv = _neg_pd_inverse(Muu, k)
    except _NotOk:
        return None
    minv = float(np.abs(negMinv).max())
    if minv * float(np.abs(Muu).max()) > MUU_COND_MAX:
        return None                            # Muu^-1 would cost accuracy: null space
    T1 = negMinv @ Nu.T                        # -Muu^-1 Nu'
    S = Nu @ T1
    np.negative(S, out=S)                      # Nu Muu^-1 Nu'
    # accepted only well inside positive definiteness: a pivot below SCHUR_RTOL of the
    # scale leaves the rank decision to the SVD
    ref = max(1.0, float(np.abs(Nu).max())) ** 2 * minv
    try:
        negSinv = _neg_pd_inverse(S, k, ref * SCHUR_RTOL)
    except _NotOk:
        return None
    Kunc = negMinv @ Mux                       # -Muu^-1 Mux
    Mk = Nx + Nu @ Kunc
    G = negSinv @ Mk
    np.negative(G, out=G)                      # nu = G x (+ g0)
    K = Kunc + T1 @ G
    kff = g0 = None
    if m is not None:
        ku = negMinv @ m[nx:]                  # -Muu^-1 m_u
        g0 = -(negSinv @ (n + Nu @ ku))
        kff = ku + T1 @ g0
    return K, kff, None, None, G, g0, None


def _null_space(k, M, m, NN, n, nx):
    """
    Meet mixed rows by the SVD of Nu (null space); pass back what the inputs cannot meet.

    In the inputs' rotated coordinates V' u = [a; y] the rows fix a, y minimises the
    Q-function on the null space (which must be positive definite), and the rows Nu cannot
    meet (U_2' Nx x + U_2' n = 0) go back to stage k-1. Rows that depend on each other leave
    a zero row there (or rows on x_0): not ok.
    """
    Nx, Nu = NN[:, :nx], NN[:, nx:]
    Uu, sig, Vt = _svd_row(Nu[0]) if Nu.shape[0] == 1 else np.linalg.svd(Nu)
    r = int(np.count_nonzero(sig > RANK_RTOL * max(1.0, float(np.abs(NN).max()))))
    Mt = Vt @ M[nx:]                           # rotated rows [V' Mux, V' Muu]
    Mtx, Mtt = Mt[:, :nx], Mt[:, nx:] @ Vt.T
    nu = Mt.shape[0]
    Kt = np.empty((nu, nx))                    # rotated gain [K_a; K_y]
    U1s = Uu[:, :r] / -sig[:r]                 # -U1 S1^-1
    Kt[:r] = U1s.T @ Nx
    if r < nu:
        negMinv = _neg_pd_inverse(Mtt[r:, r:], k)
        Kt[r:] = negMinv @ (Mtx[r:] + Mtt[r:, :r] @ Kt[:r])
    # the multipliers: nu = -U1 S1^-1 V1' grad_u + U2 xi, grad_u = Mux x + Muu u + m_u
    # (rotated: V1' grad_u = the first r rows of Mtx x + Mtt Kt x + ...)
    G = U1s @ (Mtx[:r] + Mtt[:r] @ Kt)
    K = Vt.T @ Kt
    kff = g0 = None
    if m is not None:
        mt = Vt @ m[nx:]
        kt = np.empty((nu, n.shape[1]))
        kt[:r] = U1s.T @ n
        if r < nu:
            kt[r:] = negMinv @ (mt[r:] + Mtt[r:, :r] @ kt[:r])
        kff = Vt.T @ kt
        g0 = U1s @ (mt[:r] + Mtt[:r] @ kt)
    U2 = Uu[:, r:]
    Hm = hm = None
    if U2.shape[1]:
        Hm = U2.T @ Nx
        hm = U2.T @ n if m is not None else None
    return K, kff, Hm, hm, G, g0, (U2 if U2.shape[1] else None)


def _svd_row(a: np.ndarray):
    """SVD (U, s, V') of the 1 x n matrix [a] by a Householder reflection (no LAPACK call)."""
    s = math.sqrt(float(a @ a))
    if s == 0.0:
        return np.ones((1, 1)), np.zeros(1), np.eye(a.size)
    sgn = 1.0 if a[0] >= 0.0 else -1.0
    v = a.copy()
    v[0] += sgn * s
    Vt = np.eye(a.size) - (2.0 / float(v @ v)) * np.outer(v, v)   # H a = -sgn s e_1
    Vt[0] *= -sgn                                                   # first row a / s
    return np.ones((1, 1)), np.array([s]), Vt


def _e_rows(e, k, idx, nd):
    if e is None:
        return np.zeros((idx.size, nd))
    return np.asarray(e, float)[k, idx]


def _neg_pd_inverse(M: np.ndarray, k: int, atol: float = 0.0) -> np.ndarray:
    """
    Minus the inverse of a symmetric positive definite matrix (Cholesky); _NotOk if not PD.

    A pivot at or below max(PIVOT_RTOL * the largest diagonal entry, atol) counts as not
    positive. Sizes 1 to 3 are written out (a LAPACK call costs 10-20 us from numpy).
    """
    n = M.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    if n == 1:
        a = float(M[0, 0])
        if a <= max(PIVOT_RTOL * abs(a), atol, 1e-300):
            raise _NotOk(_NOT_PD.format(k))
        return np.array([[-1.0 / a]])
    if n == 2:
        (a, b), (_, d) = M.tolist()
        tol = max(PIVOT_RTOL * max(abs(a), abs(d)), atol, 1e-300)
        det = a * d - b * b
        if a <= tol or det <= tol * a:
            raise _NotOk(_NOT_PD.format(k))
        return np.array([[-d, b], [b, -a]]) / det
    if n == 3:
        return _neg_pd_inverse3(M, k, atol)
    tol = max(PIVOT_RTOL * float(np.abs(np.diag(M)).max()), atol, 1e-300)
    try:
        L = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        raise _NotOk(_NOT_PD.format(k)) from None
    if np.diag(L).min() ** 2 <= tol:
        raise _NotOk(_NOT_PD.format(k))
    Li = np.linalg.inv(L)
    return -(Li.T @ Li)


_NOT_PD = 'stage {}: reduced Hessian not positive definite (no second-order sufficiency)'


def _neg_pd_inverse3(M: np.ndarray, k: int, atol: float) -> np.ndarray:
    """3 x 3 case of _neg_pd_inverse."""
    (a, b, c), (_, d, e), (_, _, f) = M.tolist()
    tol = max(PIVOT_RTOL * max(abs(a), abs(d), abs(f)), atol, 1e-300)
    if a <= tol:
        raise _NotOk(_NOT_PD.format(k))
    l11 = math.sqrt(a)
    l21, l31 = b / l11, c / l11
    s = d - l21 * l21
    if s <= tol:
        raise _NotOk(_NOT_PD.format(k))
    l22 = math.sqrt(s)
    l32 = (e - l31 * l21) / l22
    s = f - l31 * l31 - l32 * l32
    if s <= tol:
        raise _NotOk(_NOT_PD.format(k))
    i11, i22, i33 = 1.0 / l11, 1.0 / l22, 1.0 / math.sqrt(s)
    # minus (L^-1)' L^-1
    i21 = -l21 * i11 * i22
    i32 = -l32 * i22 * i33
    i31 = -(l31 * i11 + l32 * i21) * i33
    a12 = -(i21 * i22 + i31 * i32)
    a13, a23 = -i31 * i33, -i32 * i33
    return np.array([[-(i11 * i11 + i21 * i21 + i31 * i31), a12, a13],
                     [a12, -(i22 * i22 + i32 * i32), a23],
                     [a13, a23, -i33 * i33]])
