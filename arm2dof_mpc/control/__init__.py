# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The control core: model, optimal control problem, solvers, MPC, estimator, plant (no ROS)."""
