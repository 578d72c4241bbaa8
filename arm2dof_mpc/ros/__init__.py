# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The ROS 2 side: sim_node, mpc_node, the recorder, the demo and what they share."""
