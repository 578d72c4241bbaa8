# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The optimiser back-ends (IPOPT, FATROP, RTI), their results, compiled code, stage KKT."""
