# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The advanced-step measurement-to-command path as one CasADi function call.

On the usual sample of the advanced-step scheme the measurement z at time t meets a
prediction and a plan made between the samples (ControlLoop.prepare): the EKF prediction to
t moved by the time offset eps (`Lookahead.at`), the correction with z, the prediction over
the expected delay (`Lookahead.delayed`), the linear feedback u_0* + K dx of the prepared
sensitivity, the torque-error conversion of the command (`AdvancedStep._to_input`), the
one-step speed check (`SafetyMonitor.whip_speed`) and the supervisor's innovation test:

    (z, eps | look, plan) -> (z_hat, P_hat, nis, nis_angles, z_solve, dx, u_lin, u, whip, speed)

`ArrivalPath` evaluates that function (compiled with `jit`, else interpreted) through a
FunctionBuffer bound once; the data of the prepared sample are written into its input arrays
by `arm` right after the preparation, off the path. Its estimate (the EKF correction, the
delay prediction) serves every sample it was evaluated on; its torque only where the
general path would take the linear law with nothing else to decide (no jump, no torque bound
near, no active-set change predicted, no whip, no safe stop): elsewhere the general feedback
goes on from its estimate. A sample it was not armed for (the first one, a late or early
measurement, another torque in force) goes the general way. Both give the same closed loop
(test_scheme.py: test_arrival_path_gives_the_general_paths_closed_loop).
"""

from __future__ import annotations

import math

from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import NU, NX
from arm2dof_mpc.control.mpc.warm_start import JUMP_ANGLE, JUMP_SPEED
from arm2dof_mpc.control.solvers import jit_cache
import casadi as ca
import numpy as np

__all__ = ['ArrivalPath', 'arrival_function']

ANGLES = (0, 1)   # the components of the supervisor's innovation test (NIS_COMPONENTS)
OUTPUTS = ('z_hat', 'P_hat', 'innovation', 'nis', 'nis_angles', 'z_solve', 'dx', 'u', 'speed',
           'error', 'ok')


def arrival_function(n: int, R: np.ndarray, arm: model.ArmParams, period: float,
                     tau_max: float) -> ca.Function:
    """
    Return the path's function for a filter state of n values (x, then d, then g).

    Inputs: z (4), eps (1), look = [x_t0, P_t0, rate, process noise per second, x_d, A_d,
    rate_d, delayed], plan = [turns, x_pred, u0*, K, d_plan, g_plan, convert, trip_speed
    (inf: none), u_limit]; the outputs (OUTPUTS) stacked in one vector (matrices
    column-major). `ok` is 1 where the linear law holds as far as the function can tell: no
    jump (AdvancedStep.feedback), |u_lin| below u_limit (FeedbackLaw), the measured speeds
    and the one-step speeds within trip_speed (SafetyMonitor); the active-set rows are the
    caller's.
    """
    z = ca.SX.sym('z', NX)
    eps = ca.SX.sym('eps')
    xl, Pl, rl, Qr = ca.SX.sym('x0', n), ca.SX.sym('P0', n, n), ca.SX.sym('r', n), \
        ca.SX.sym('Q_rate', n, n)
    xd, Ad, rd, delayed = ca.SX.sym('xd', n), ca.SX.sym('Ad', n, n), ca.SX.sym('rd', n), \
        ca.SX.sym('delayed')
    turns, x_pred, u0 = ca.SX.sym('turns', NU), ca.SX.sym('x_pred', NX), ca.SX.sym('u0', NU)
    K, d_plan = ca.SX.sym('K_gain', NU, NX), ca.SX.sym('d_plan', NU)
    g_plan = ca.SX.sym('g_plan', NU)
    convert, trip, u_limit = ca.SX.sym('convert'), ca.SX.sym('trip'), ca.SX.sym('u_limit')
    look = ca.vertcat(xl, ca.vec(Pl), rl, ca.vec(Qr), xd, ca.vec(Ad), rd, delayed)
    plan = ca.vertcat(turns, x_pred, u0, ca.vec(K), d_plan, g_plan, convert, trip, u_limit)
    Rm = ca.DM(R)
    # Lookahead.at: the prediction moved by eps (no process noise backwards in time)
    x_t = xl + rl * eps
    P_t = Pl + Qr * ca.fmax(eps, 0)
    nis_angles, innov, z_hat, P_hat, nis = _corrected(z, x_t, P_t, Rm)
    # Lookahead.delayed: on by the expected delay along the prepared Jacobian
    z_solve = ca.if_else(delayed > 0, xd + Ad @ (z_hat - xl - rl * eps) + rd * eps, z_hat)
    # AdvancedStep.feedback: FeedbackLaw.feedback's linear law in the plan's angles
    dx = z_solve[:NX] - ca.vertcat(turns, ca.SX.zeros(NX - NU)) - x_pred
    u_lin = u0 + K @ dx
    # AdvancedStep._to_input: the torque errors estimated since the preparation cancelled
    d_now = z_solve[NX:NX + NU] if n > NX else ca.SX.zeros(NU)
    g_now = z_solve[NX + NU:NX + 2 * NU] if n > NX + NU else ca.SX.zeros(NU)
    u_conv = ca.fmin(ca.fmax(((1 + g_plan) * u_lin + d_plan - d_now) / (1 + g_now), -tau_max),
                     tau_max)
    u = ca.if_else(convert > 0, u_conv, u_lin)
    # SafetyMonitor.whip_speed: one explicit step from x_hat under the torque the arm gets
    x4 = z_hat[:NX]
    a1, a2 = model.accelerations(x4, (1 + g_now) * u + d_now, arm, ca)
    whip = ca.fmax(ca.fabs(x4[2] + period * a1), ca.fabs(x4[3] + period * a2))
    speed = ca.fmax(ca.fabs(z[2]), ca.fabs(z[3]))
    # advanced_step.jumped: the angles wrapped to [-pi, pi), as Python's % does
    wrapped = [dx[k] + math.pi - 2 * math.pi * ca.floor((dx[k] + math.pi) / (2 * math.pi))
               - math.pi for k in (0, 1)]
    jump = ca.logic_or(ca.fmax(ca.fabs(wrapped[0]), ca.fabs(wrapped[1])) > JUMP_ANGLE,
                       ca.fmax(ca.fabs(dx[2]), ca.fabs(dx[3])) > JUMP_SPEED)
    ok = ca.logic_and(ca.logic_and(speed <= trip, whip <= trip), ca.logic_and(
        ca.logic_not(jump), ca.fmax(ca.fabs(u_lin[0]), ca.fabs(u_lin[1])) < u_limit))
    out = ca.vertcat(z_hat, ca.vec(P_hat), innov, nis, nis_angles, z_solve, dx, u, speed,
                     ca.norm_2(dx), ok)
    return ca.Function('arrival', [z, eps, look, plan], [out], ['z', 'eps', 'look', 'plan'],
                       ['out'])


def _corrected(z: ca.SX, x_t: ca.SX, P_t: ca.SX, Rm: ca.DM) -> tuple:
    """Return the innovation test over the angles and the EKF correction of (x_t, P_t)."""
    n = x_t.shape[0]
    # StateEstimator.innovation_nis over the angles, in closed form
    i, j = ANGLES
    ri, rj = z[i] - x_t[i], z[j] - x_t[j]
    a, b = P_t[i, i] + Rm[i, i], P_t[i, j] + Rm[i, j]
    c, d = P_t[j, i] + Rm[j, i], P_t[j, j] + Rm[j, j]
    nis_angles = (d * ri * ri - (b + c) * ri * rj + a * rj * rj) / (a * d - b * c)
    # StateEstimator.correct: H = [I 0], the Joseph form
    innov = z - x_t[:NX]
    S = P_t[:NX, :NX] + Rm
    sol = ca.solve(S, ca.horzcat(P_t[:NX, :], innov))
    Kg = sol[:, :n].T
    IK = ca.SX.eye(n)
    IK[:, :NX] = IK[:, :NX] - Kg
    P_hat = IK @ P_t @ IK.T + Kg @ Rm @ Kg.T
    return nis_angles, innov, x_t + Kg @ innov, P_hat, ca.dot(innov, sol[:, n])


class ArrivalPath:
    """The function of one loop, its arrays bound once, and what it is armed for."""

    def __init__(self, n: int, R: np.ndarray, arm: model.ArmParams, period: float,
                 tau_max: float, jit: bool = False) -> None:
        self.n = n
        fn = arrival_function(n, R, arm, period, tau_max)
        self.fn = jit_cache.function(fn) if jit else fn
        self.z, self.eps = np.zeros(NX), np.zeros(1)
        self.look, self.plan = np.zeros(fn.nnz_in(2)), np.zeros(fn.nnz_in(3))
        self.out = np.zeros(fn.nnz_out(0))
        self.buf, self.trigger = self.fn.buffer()
        for k, a in enumerate((self.z, self.eps, self.look, self.plan)):
            self.buf.set_arg(k, memoryview(a))
        self.buf.set_res(0, memoryview(self.out))
        sizes = (n, n * n, NX, 1, 1, n, NX, NU, 1, 1, 1)
        ends = np.cumsum(sizes)
        # where each of OUTPUTS is in an evaluation (scalars by index, the rest by slice)
        self.at = {name: (int(e - k) if k == 1 else slice(int(e - k), int(e)))
                   for name, k, e in zip(OUTPUTS, sizes, ends)}
        self.token: tuple | None = None     # what it was armed for (the loop's objects)
        self.last: tuple | None = None      # (z, t, u_t, Arrival) of the last evaluation

    def arm(self, token: tuple, look: list, plan: list) -> None:
        """Take the data of the prepared sample (concatenated input pieces); token: its key."""
        self.look[:] = np.concatenate(look)
        self.plan[:] = np.concatenate(plan)
        self.token, self.last = token, None

    def disarm(self) -> None:
        """Nothing prepared (the sample was taken, the loop reset)."""
        self.token = self.last = None

    def evaluate(self, z: np.ndarray, eps: float) -> np.ndarray | None:
        """
        Return the outputs for the measurement z, eps [s] after the prepared time.

        A copy of the output vector (`at` says where each output is); None where any is
        not finite.
        """
        self.z[:] = z
        self.eps[0] = eps
        self.trigger()
        out = self.out
        return out.copy() if np.isfinite(out).all() else None
