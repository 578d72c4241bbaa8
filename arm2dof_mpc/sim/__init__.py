# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The simulated arm: the plant interface and its engines (RK4, MuJoCo); no ROS."""
