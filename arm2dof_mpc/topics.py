# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Names shared by the nodes, the recorder and the bag reader: topics, joints, diagnostics keys."""

from __future__ import annotations

__all__ = ['JOINT_NAMES', 'SIM_NODE', 'MPC_NODE', 'JOINT_STATES', 'GROUND_TRUTH', 'COMMANDS',
           'DIAGNOSTICS', 'ESTIMATED_STATE', 'PREDICTED_TRAJECTORY', 'SIM_MARKERS',
           'MPC_MARKERS', 'RECORDED_TOPICS', 'DIAG_NAME', 'DIAG_KEYS']

JOINT_NAMES = ('joint1', 'joint2')

SIM_NODE = 'arm2dof_sim'
MPC_NODE = 'arm2dof_mpc'

JOINT_STATES = '/joint_states'                        # sensor_msgs/JointState, noisy
GROUND_TRUTH = '/ground_truth/joint_states'           # sensor_msgs/JointState, true
COMMANDS = '/effort_controller/commands'              # std_msgs/Float64MultiArray [tau1, tau2]
DIAGNOSTICS = '/diagnostics'                          # diagnostic_msgs/DiagnosticArray
ESTIMATED_STATE = f'/{MPC_NODE}/estimated_state'      # sensor_msgs/JointState (~/estimated_state)
PREDICTED_TRAJECTORY = f'/{MPC_NODE}/predicted_trajectory'  # trajectory_msgs/JointTrajectory
SIM_MARKERS = f'/{SIM_NODE}/markers'   # visualization_msgs/MarkerArray: links (true), objects
MPC_MARKERS = f'/{MPC_NODE}/markers'   # visualization_msgs/MarkerArray: predicted tip path

# topic -> message type, what `arm2dof record` records by default
RECORDED_TOPICS = {
    JOINT_STATES: 'sensor_msgs/msg/JointState',
    GROUND_TRUTH: 'sensor_msgs/msg/JointState',
    COMMANDS: 'std_msgs/msg/Float64MultiArray',
    DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
    ESTIMATED_STATE: 'sensor_msgs/msg/JointState',
    PREDICTED_TRAJECTORY: 'trajectory_msgs/msg/JointTrajectory',
    SIM_MARKERS: 'visualization_msgs/msg/MarkerArray',
    MPC_MARKERS: 'visualization_msgs/msg/MarkerArray',
}

# the controller's DiagnosticStatus: name and the KeyValue keys it carries after every solve
DIAG_NAME = 'arm2dof_mpc: controller'
DIAG_KEYS = (
    'solve_time_ms',        # this solve, measurement arrival to command publication [ms]
    'optimizer_ms',         # wall time inside the optimiser only [ms]
    'deadline_ms',
    'deadline_misses',      # running count
    'iterations',
    'solver_status',
    'solve_time_mean_ms',   # rolling window
    'solve_time_p95_ms',
    'solve_time_max_ms',
    'fallbacks',            # running count of solves that used the shifted previous plan
    'solver_failures',      # running count of solves without a usable solution
    'measurement_age_ms',   # measurement stamp to its arrival here [ms]
    'measurement_stamp',    # header stamp of the measurement this solve used [ns, integer]
    'slack',                # largest slack of the state constraints in this plan
    'solves',               # running count
)
