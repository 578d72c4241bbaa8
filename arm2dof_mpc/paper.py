# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""The source paper's arm (Table I): declared once, read by the model and by config.py."""

__all__ = ['TABLE_I']

# [kg, kg, m, m, m, m, m/s^2]; I1, I2 unset: a uniform rod about its pivot, m l^2 / 3
TABLE_I = {'m1': 1.0, 'm2': 1.0, 'l1': 1.0, 'l2': 1.0, 'lc1': 0.5, 'lc2': 0.5, 'g': 9.81}
