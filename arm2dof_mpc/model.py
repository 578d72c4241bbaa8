# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The arm model under its public name (`arm2dof_mpc.model.ArmParams`, `forward_dynamics`)."""

from arm2dof_mpc.control.model import *  # noqa: F401,F403 (the public API, one definition)
from arm2dof_mpc.control.model import __all__  # noqa: F401
