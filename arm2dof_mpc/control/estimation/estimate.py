# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""What an estimator knows of the arm at one instant, and what every estimator offers the loop."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable, Sequence

from arm2dof_mpc.control.model import NU, NX
import numpy as np

__all__ = ['Estimate', 'Estimator', 'Segments', 'as_estimate']

# [(duration [s], torque [N m])]: the torques that acted over an interval, in order
Segments = Sequence[tuple[float, np.ndarray]]


@dataclass(frozen=True)
class Estimate:
    """
    The estimated state with its covariance (robot_localization's state *with* covariance).

    `P` is None where nothing is known of the uncertainty (a raw measurement): consumers then
    act on the state alone. `tau_error` is the estimated torque acting on the arm besides the
    command [N m] and `tau_gain` the error of the command's gain: the arm gets (1 + tau_gain)
    u + tau_error (both zero when the estimator has no such states). `P_next`: the covariance
    one sample on, where the state's uncertainty meets the constraints of the plan's next node.
    """

    x: np.ndarray                                   # (4,) [rad, rad, rad/s, rad/s]
    P: np.ndarray | None = None                     # (4, 4) covariance of x
    tau_error: np.ndarray = field(default_factory=lambda: np.zeros(NU))  # (2,) [N m]
    # (4, 4) covariance of the state one sample on under the torque acting (the one-step
    # prediction; where the next measurement will find the arm); None: not computed
    P_next: np.ndarray | None = None
    # (2,) the estimated input gain error g: the arm gets (1 + g) u + tau_error
    tau_gain: np.ndarray = field(default_factory=lambda: np.zeros(NU))

    def __post_init__(self) -> None:
        object.__setattr__(self, 'x', np.asarray(self.x, float).reshape(NX))
        if self.P is not None:
            object.__setattr__(self, 'P', np.asarray(self.P, float).reshape(NX, NX))
        object.__setattr__(self, 'tau_error', np.asarray(self.tau_error, float).reshape(NU))
        object.__setattr__(self, 'tau_gain', np.asarray(self.tau_gain, float).reshape(NU))

    def torque_to_arm(self, u) -> np.ndarray:
        """Return the torque the arm gets for the command u: (1 + g) u + d."""
        return (1.0 + self.tau_gain) * np.asarray(u, float) + self.tau_error

    def command_for(self, v) -> np.ndarray:
        """Return the command u that gives the arm the torque v (inverse of torque_to_arm)."""
        return (np.asarray(v, float) - self.tau_error) / (1.0 + self.tau_gain)

    @property
    def std(self) -> np.ndarray:
        """Return the standard deviation per state (nan where the covariance is unknown)."""
        if self.P is None:
            return np.full(NX, np.nan)
        return np.sqrt(np.maximum(np.diag(self.P), 0.0))

    def with_state(self, x: Any) -> Estimate:
        """Return the same estimate moved to another state (e.g. predicted over a delay)."""
        return replace(self, x=x)


def as_estimate(value: Any) -> Estimate:
    """Return an Estimate as it is, or a bare state (4,) as an estimate without covariance."""
    return value if isinstance(value, Estimate) else Estimate(np.asarray(value, float))


@runtime_checkable
class Estimator(Protocol):
    """
    What the control loop needs of an estimator (control/estimation/estimator.py's EKF).

    The filter state z is the arm's state first (`state_part`), then whatever the estimator
    adds (a torque error, an input gain); Pz its covariance.
    """

    mode: str                          # 'ekf' (a filter with a covariance) or 'none'
    z: np.ndarray | None               # None until the first measurement
    Pz: np.ndarray
    last_nis: float | None             # the last correction's normalised innovation
    default_prior: tuple               # (prior, std) that reset() starts from

    @property
    def initialised(self) -> bool:
        """Tell whether a measurement has been taken."""

    def reset(self, prior=None, prior_std=None) -> None:
        """Forget everything (the next measurement initialises)."""

    def correct(self, z) -> np.ndarray:
        """Fuse one measurement; return the new filter state."""

    def predicted(self, segments: Segments) -> tuple[np.ndarray, np.ndarray]:
        """Return the filter state and covariance after `segments`, changing nothing."""

    def advance(self, segments: Segments,
                prediction: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Propagate over `segments` (or take their given prediction)."""

    def propagate(self, z, u, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Return z after dt under torque u, and the Jacobian of that step."""

    def rate(self, z, u) -> np.ndarray:
        """Return dz/dt under torque u."""

    def process_noise(self, h: float, z=None) -> np.ndarray:
        """Return the covariance the process adds over h [s]."""

    def estimate_of(self, z: np.ndarray, Pz: np.ndarray | None = None,
                    u_next: np.ndarray | None = None) -> Estimate:
        """Return filter state z as the Estimate the MPC consumes."""

    def state_part(self, z: np.ndarray) -> np.ndarray:
        """Return the arm's state (4,) of filter state z."""
