# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The objects per sample from the markers.

The demo's bag holding the markers and `arm2dof plot --animate` of it: test_demo.py, on its
module's demo run (once a short demo of their own).
"""

from __future__ import annotations

from arm2dof_mpc.config import Settings
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.ros.markers import sim_markers
from arm2dof_mpc.ros.messages import ns_to_stamp
from arm2dof_mpc.runs.bag import objects_per_sample
import numpy as np


def test_objects_per_sample_follow_the_markers():
    """Objects moved at run time take effect from the sample whose markers show them."""
    s = Settings()
    moved = np.array([[0.45, 2.0, 0.4], [1.75, -1.75, 0.5]])
    stamps = np.arange(5, dtype=np.int64) * 100_000_000 + 10**18
    entries = [(0, sim_markers(np.zeros(4), arm_params(s.arm), s.obstacles if k < 3 else moved,
                               ns_to_stamp(int(st)))) for k, st in enumerate(stamps[1:], 1)]
    got = objects_per_sample(entries, stamps, s.obstacles)
    assert np.allclose(got[0], s.obstacles) and np.allclose(got[2], s.obstacles)
    assert np.allclose(got[3], moved) and np.allclose(got[4], moved)
