# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The feedback law: the sensitivity of the first torque to the state at a solution."""
