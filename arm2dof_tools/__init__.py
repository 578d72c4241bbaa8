# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Development tooling of arm2dof_mpc: the fault harness, the README generator (not installed)."""
