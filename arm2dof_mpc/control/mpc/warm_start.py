# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Where each MPC solve starts: the shifted previous solution, a resumed iterate, or cold.

`WarmStarts` keeps the guesses of one controller: the last good solution shifted by a stage
(primal and dual), the last iterate of a failed solve (so that solves cut short by their
budget still make progress from sample to sample), and the plan solved from the start state
when the controller was built. `is_jump` is the one test of "the state is too far from where
a guess begins" (the MPC's cold start and the advanced-step scheme's solve on arrival).
"""

from __future__ import annotations

from arm2dof_mpc.control.model import NU, wrap_angle
from arm2dof_mpc.control.problem.transcription import MultipleShooting
from arm2dof_mpc.control.solvers.result import SolveResult
import numpy as np

__all__ = ['WarmStarts', 'Guess', 'is_jump', 'cold_guess', 'JUMP_ANGLE', 'JUMP_SPEED']

# a state this far from the start of the warm start (e.g. the arm was reset) is solved cold
JUMP_ANGLE = 0.5   # [rad]
JUMP_SPEED = 3.0   # [rad/s]

Guess = tuple  # (w, lam_x, lam_g): a primal-dual starting point of one problem


def is_jump(x: np.ndarray, x_ref: np.ndarray) -> bool:
    """Tell whether x is beyond JUMP_ANGLE (wrapped) or JUMP_SPEED from x_ref."""
    d = np.asarray(x, float) - np.asarray(x_ref, float)
    d_angle = np.abs(wrap_angle(d[:2])).max()
    return bool(d_angle > JUMP_ANGLE or np.abs(d[2:]).max() > JUMP_SPEED)


def cold_guess(ocp: MultipleShooting, x: np.ndarray) -> np.ndarray:
    """
    Cold start: the state held at x over the horizon, zero torque.

    (A straight-line interpolation to the target converges faster from mid-swing states
    but drags the straight arm through near objects into a local minimum with slack.)
    """
    N = ocp.dims.N
    X = np.tile(np.asarray(x, float), (N + 1, 1))
    return ocp.pack(X, np.zeros((N, NU)), np.zeros(N + 1))


class WarmStarts:
    """The starting points of one controller's solves, and which one the next solve takes."""

    def __init__(self, cold_after: int) -> None:
        self.cold_after = int(cold_after)   # failures in a row before a cold start
        self.initial: Guess | None = None    # solved from the start state at build time
        self.reset()

    def reset(self) -> None:
        """Back to the plan solved at build time (if any); no resumed iterate."""
        self.warm: Guess | None = self.initial   # the last good solve, shifted
        self.resume: np.ndarray | None = None     # the last failed iterate, shifted

    def forget(self) -> None:
        """Drop the warm start and the resumed iterate (their angles no longer apply)."""
        self.warm = self.resume = None

    def choose(self, ocp: MultipleShooting, x: np.ndarray, failures: int
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, bool]:
        """(w0, lam_x0, lam_g0, cold) for a solve from x after `failures` failures in a row."""
        cold = (self.warm is None or failures >= self.cold_after
                or is_jump(x, self.warm[0][ocp.x_index[0]]))
        if cold:
            resume, self.resume = self.resume, None
            w0 = (resume if resume is not None and not is_jump(x, resume[ocp.x_index[0]])
                  else cold_guess(ocp, x))
            lam_x0 = lam_g0 = None
        else:
            w0, lam_x0, lam_g0 = self.warm
        w0 = w0.copy()
        w0[ocp.x_index[0]] = x
        return w0, lam_x0, lam_g0, cold

    def accepted(self, ocp: MultipleShooting, res: SolveResult) -> None:
        """Start the next solve from a usable solution, shifted by one stage."""
        self.resume = None
        self.warm = ocp.shift(res.w, res.lam_x, res.lam_g)

    def taken(self, ocp: MultipleShooting, guess: Guess) -> None:
        """Move on from a stored solution used as a solve (the build-time plan)."""
        self.warm = ocp.shift(*guess)

    def failed(self, ocp: MultipleShooting, res: SolveResult) -> None:
        """Resume the next cold start at a failed solve's last iterate (when finite)."""
        if np.all(np.isfinite(res.w)):
            self.resume = ocp.shift(res.w)[0]

    def aged(self, ocp: MultipleShooting) -> None:
        """Keep the warm start moving with time (a sample passed without a usable solve)."""
        if self.warm is not None:
            self.warm = ocp.shift(*self.warm)

    def moved(self, old: MultipleShooting, new: MultipleShooting) -> None:
        """Carry the guesses over to another problem (the multipliers mapped)."""
        if old is new:
            return
        for name in ('warm', 'initial'):
            guess = getattr(self, name)
            if guess is not None:
                w, lam_x, lam_g = guess
                setattr(self, name, (w, lam_x, new.map_lam_g(lam_g, old)))

    @property
    def at_initial(self) -> bool:
        """Tell whether the next warm start is still the plan solved at build time."""
        return self.initial is not None and self.warm is self.initial
