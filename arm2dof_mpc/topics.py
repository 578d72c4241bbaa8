# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Names shared by the nodes, the recorder, the demo and the bag reader (one home each).

Topics, joints, the names and keys of the DiagnosticStatus entries, and the log lines that
say a node is ready. Plain strings: importing this module needs no ROS package.
"""

from __future__ import annotations

__all__ = ['JOINT_NAMES', 'SIM_NODE', 'MPC_NODE', 'JOINT_STATES', 'GROUND_TRUTH', 'COMMANDS',
           'DIAGNOSTICS', 'ESTIMATED_STATE', 'PREDICTED_TRAJECTORY', 'SIM_MARKERS',
           'MPC_MARKERS', 'RECORDED_TOPICS', 'DIAG_NAME', 'DIAG_KEYS', 'MEASUREMENT_DIAG_NAME',
           'SIM_DIAG_NAME', 'SIM_COUNTERS', 'SIM_DIAG_KEYS', 'MPC_READY', 'SIM_READY',
           'FRAME_ID', 'LINK_NS', 'OBJECT_NS', 'PLAN_NS', 'PUBLISHER_KEYS']

JOINT_NAMES = ('joint1', 'joint2')

SIM_NODE = 'arm2dof_sim'
MPC_NODE = 'arm2dof_mpc'

# the first words of the line each node logs once it runs (the demo and the tests wait for them)
MPC_READY = 'MPC ready'
SIM_READY = 'simulating at'

JOINT_STATES = '/joint_states'                        # sensor_msgs/JointState, noisy
GROUND_TRUTH = '/ground_truth/joint_states'           # sensor_msgs/JointState, true
COMMANDS = '/effort_controller/commands'              # std_msgs/Float64MultiArray [tau1, tau2]
DIAGNOSTICS = '/diagnostics'                          # diagnostic_msgs/DiagnosticArray
ESTIMATED_STATE = f'/{MPC_NODE}/estimated_state'      # sensor_msgs/JointState (~/estimated_state)
PREDICTED_TRAJECTORY = f'/{MPC_NODE}/predicted_trajectory'  # trajectory_msgs/JointTrajectory
SIM_MARKERS = f'/{SIM_NODE}/markers'   # visualization_msgs/MarkerArray: links (true), objects
MPC_MARKERS = f'/{MPC_NODE}/markers'   # visualization_msgs/MarkerArray: predicted tip path

# the markers' frame (RViz's fixed frame, the URDF's root link) and namespaces (markers.py)
FRAME_ID = 'world'
LINK_NS = 'links'        # sim: the two links
OBJECT_NS = 'objects'    # sim: one cylinder per object, id = its index
PLAN_NS = 'plan'         # mpc: the predicted tip path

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
    'feedback_ms',          # measurement arrival to command publication [ms] (= solve_time_ms)
    'preparation_ms',       # advanced-step: the preparation this command used [ms] (nan: none)
    'prediction_error',     # advanced-step: |x_hat - x_predicted| of this feedback
    'preparation_overruns',  # running count of preparations beyond their budget
    'path',                 # solve (on arrival), linear, qp, clip (feedback), fallback, brake
    'safe_stops',           # running count of safe stops (the arm braked, not driven)
    'tau_error1',           # the estimated torque error of joint 1 [N m] (the arm gets u + d)
    'tau_error2',           # ... of joint 2 [N m]
    'nis',                  # normalised innovation squared of the measurement (EKF)
)

# the supervisor's own DiagnosticStatus on /diagnostics (next to the controller's)
MEASUREMENT_DIAG_NAME = 'arm2dof_mpc: measurements'

# both nodes' input topic (mpc: /joint_states, sim: the commands) as the graph shows it, in
# the measurement status of mpc_node and the plant status of sim_node (ros/publisher_watch.py)
PUBLISHER_KEYS = (
    'expected_publisher',        # the node whose messages are expected (/namespace/name)
    'foreign_publishers',        # other nodes publishing there now (WARN while > 0)
    'foreign_publisher_events',  # running count of other nodes that appeared there
)

# the sim's DiagnosticStatus (once per DIAG_PERIOD): its counters and the command latency
SIM_DIAG_NAME = 'arm2dof_sim: plant'
SIM_COUNTERS = ('samples', 'commands', 'rejected_length', 'rejected_nonfinite', 'saturated',
                'timeouts', 'resets')   # what sim_node counts
SIM_DIAG_KEYS = (*SIM_COUNTERS, 'command_age_ms', 'latency_count', 'latency_last_ms',
                 'latency_median_ms', 'latency_p99_ms', 'latency_max_ms', *PUBLISHER_KEYS)
