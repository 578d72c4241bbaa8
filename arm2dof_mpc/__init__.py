# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Nonlinear MPC swing-up of a two-link arm past two round objects."""

import os

# The control core's dense linear algebra (the advanced-step KKT solve) runs on one BLAS
# thread: a run's numbers then do not depend on the machine's core count (a sweep's rows are
# the same on any worker), and systems this small gain nothing from more threads. Set
# before numpy loads (an explicit setting of the user's is kept).
for _name in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_name, '1')

__version__ = '0.1.0'
