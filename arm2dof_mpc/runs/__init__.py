# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Run folders, bags and figures: what runs write and how they are read back (no rclpy)."""
