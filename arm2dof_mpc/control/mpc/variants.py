# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The MPC's problem variants: one NLP per set of constrained link-2 points, built up front.

The clearance of a link-2 point that can never come near an object is left out of the NLP
(`ocp.reachable_points`; far objects: 2 of 12 rows per node remain). The problem with every
point is built too, when different, so that a run-time move of an object within reach of a
left-out point only switches variants; nothing is built while the controller runs. Each
variant owns its transcription, its solvers and (built on first use) the advanced-step
feedback law of that transcription.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.feedback.feedback_law import FeedbackLaw
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.control.problem.transcription import MultipleShooting, OcpDims, reachable_points
from arm2dof_mpc.control.solvers.factory import FailureInjector, mpc_solvers, MpcSolvers
import numpy as np

__all__ = ['Variant', 'ProblemVariants']


@dataclass
class Variant:
    """One transcription of the MPC problem with its solvers."""

    points: tuple[tuple[int, ...], ...]   # per object, the constrained link-2 points
    ocp: MultipleShooting
    solvers: MpcSolvers
    jit: bool = False                     # the feedback law's node functions compiled
    _law: FeedbackLaw | None = field(default=None, repr=False)

    def law(self) -> FeedbackLaw:
        """Return the advanced-step feedback law of this transcription (built once)."""
        if self._law is None:
            self._law = FeedbackLaw(self.ocp, self.ocp.tau_max, jit=self.jit)
        return self._law


class ProblemVariants:
    """The pruned variant and the one with every point; which serves a set of objects."""

    def __init__(self, settings: Settings, injector: FailureInjector | None = None) -> None:
        s = settings
        self.settings = s
        self.injector = injector
        self.all_points = tuple(tuple(range(s.problem.link_points + 1))
                                for _ in s.problem.obstacle_r)
        self.pruned = reachable_points(arm_params(s.arm), s.obstacles, s.problem.obstacle_margin,
                                       s.problem.link_points)
        self._built: dict[tuple, Variant] = {}
        self.get(self.pruned)
        self.get(self.all_points)

    def get(self, points: tuple) -> Variant:
        """Return the variant constraining `points` (built on the first call)."""
        if points not in self._built:
            s = self.settings
            dims = OcpDims(N=s.problem.horizon, dt=s.problem.dt,
                           n_obstacles=len(s.problem.obstacle_r),
                           link_points=s.problem.link_points, soft=True, first_constrained_node=1,
                           checked_points=points, rk4_steps=s.problem.rk4_steps)
            ocp = MultipleShooting(arm_params(s.arm), dims, s.problem.tau_max)
            self._built[points] = Variant(points, ocp, mpc_solvers(ocp, s, self.injector),
                                          s.optimiser.jit)
        return self._built[points]

    def for_objects(self, obstacles: np.ndarray, margin: float) -> Variant:
        """Return the variant that constrains every point within reach of these objects."""
        need = reachable_points(arm_params(self.settings.arm), obstacles, margin,
                                self.settings.problem.link_points)
        covered = all(set(n) <= set(k) for n, k in zip(need, self.pruned))
        return self.get(self.pruned if covered else self.all_points)

    @property
    def built(self) -> dict[tuple, Variant]:
        """Return every variant built so far, by its points."""
        return dict(self._built)
