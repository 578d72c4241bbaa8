# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The optimal control problem: what a solve takes, its transcription, its stage layout."""
