# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Fault injection on the real ROS 2 system, for test/test_faults.py and the fault benchmark.

catalogue: the faults (bad measurements and commands). witness: the in-process node that
relays, injects and records what arrives. system: the processes under test (FaultSystem) and
the bag against the witness. cases: one skeleton (`Case`, `run_case`) and the cases built on
it. recorder_cases: the recorder's stop signals and refused paths.
"""
