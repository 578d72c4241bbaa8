# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The `arm2dof` command line: one module per subcommand over the library."""
