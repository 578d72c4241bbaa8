# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""One controller sample as simulate and mpc_node run it: loop, scheme, supervisor, safety."""
