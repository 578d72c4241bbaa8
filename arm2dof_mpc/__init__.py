# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Nonlinear MPC swing-up of a two-link arm past two round objects."""

__version__ = '0.1.0'
