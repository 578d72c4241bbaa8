# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The MPC: one solve from an estimate, its problem variants, weights, warm start, fallback."""
