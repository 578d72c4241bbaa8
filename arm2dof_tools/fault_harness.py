# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The public names of `arm2dof_tools.faults` in one module, as tests and benchmarks use them."""

from arm2dof_mpc.topics import DIAGNOSTICS, GROUND_TRUTH, PREDICTED_TRAJECTORY
from arm2dof_tools.faults.cases import (Case, CaseResult, command_case, flood_case, gap_case,
                                        JUDGE_AFTER, measurement_case, mpc_restart_case,
                                        quiet_case, RECOVERY_TIMEOUT, reset_case, run_case,
                                        sim_restart_case, solver_case)
from arm2dof_tools.faults.catalogue import (bad_command, COMMAND_FAULTS, is_upright,
                                            MEASUREMENT_FAULTS, MeasurementFault,
                                            UPRIGHT_TOL)
from arm2dof_tools.faults.recorder_cases import (recorder_path_case, recorder_path_cases,
                                                 recorder_signal_case, signal_recorder_start,
                                                 SignalledStart)
from arm2dof_tools.faults.system import (bag_losses, bag_state, FaultSystem, Instance, rss_kib,
                                         SETTLE_TIMEOUT, START_TIMEOUT, STOP_TIMEOUT)
from arm2dof_tools.faults.witness import RELAY_TOPIC, Witness

__all__ = ['FaultSystem', 'Witness', 'Instance', 'RELAY_TOPIC', 'MEASUREMENT_FAULTS',
           'MeasurementFault', 'COMMAND_FAULTS', 'UPRIGHT_TOL', 'is_upright', 'bad_command',
           'bag_losses', 'bag_state', 'rss_kib', 'START_TIMEOUT', 'STOP_TIMEOUT',
           'SETTLE_TIMEOUT', 'Case', 'CaseResult', 'run_case', 'JUDGE_AFTER',
           'RECOVERY_TIMEOUT', 'quiet_case', 'measurement_case', 'flood_case', 'gap_case',
           'command_case', 'reset_case', 'mpc_restart_case', 'sim_restart_case', 'solver_case',
           'recorder_signal_case', 'recorder_path_cases', 'recorder_path_case',
           'SignalledStart', 'signal_recorder_start',
           # topics the tests read through this module
           'DIAGNOSTICS', 'GROUND_TRUTH', 'PREDICTED_TRAJECTORY']
