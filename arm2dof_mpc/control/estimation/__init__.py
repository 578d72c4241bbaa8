# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""State estimation (the EKF and its estimate) and the identification of the arm."""
