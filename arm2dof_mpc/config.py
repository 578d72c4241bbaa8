# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Every parameter of the package: defaults, units, allowed ranges, validation, file loading.

One table (the fields of `Settings`) serves the command-line tool, both ROS 2 nodes (which
declare exactly these parameters) and the README's parameter reference.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import functools
import math
from pathlib import Path
from typing import Any

from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.paper import TABLE_I
import numpy as np

__all__ = ['Settings', 'ParamSpec', 'load_settings', 'load_parameter_file', 'param_specs',
           'nested', 'check_value', 'check_retired', 'RETIRED', 'ARM_NAMES', 'SOLVERS',
           'SCHEMES', 'ESTIMATORS', 'HESSIANS',
           'PLANT_ENGINES',
           'GAUSS_NEWTON_MAX_HORIZON']

SOLVERS = ('ipopt', 'fatrop', 'rti', 'sqp')
SCHEMES = ('advanced-step', 'on-arrival')
# preparation_budget 0 (auto): this share of the sample period
PREPARATION_SHARE = 0.6
HESSIANS = ('gauss-newton', 'exact')
# hessian: auto = gauss-newton up to this horizon, exact beyond (doc/design.md, Solvers)
GAUSS_NEWTON_MAX_HORIZON = 40
ESTIMATORS = ('ekf', 'none')
PLANT_ENGINES = ('rk4', 'mujoco')

# parameters that were tried and retired (doc/performance.md, "Tried, not kept"): name -> why
# and what replaced it. A file or --set that still names one is an error, not a silent ignore.
RETIRED: dict[str, str] = {
    'ekf_model_select': 'a plain EKF beside the torque-error one helped only for a file that is '
                        'the arm exactly and lost on an arm a few percent off; the torque-error '
                        'EKF is the estimator',
    'ekf_select_window': 'belonged to ekf_model_select (retired)',
    'ekf_select_backoff': 'belonged to ekf_model_select (retired)',
    'ekf_torque_quiet_std': 'the innovation-chosen quiet torque-error noise did not help; '
                            'ekf_torque_std and ekf_torque_hold_std set that noise',
    'ekf_nis_window': 'belonged to ekf_torque_quiet_std (retired)',
    'ekf_torque_rel': 'never measured to help; ekf_torque_std and ekf_gain_std (the input gain '
                      'error) cover a torque-proportional error',
    'ekf_model_error': 'the acceleration-proportional process noise did not help once the EKF '
                       'estimates the torque error (ekf_torque_error) and gain (ekf_gain_std)',
    'safe_stop_nis': 'the safe stop on the mean normalised innovation never picked out a '
                     'mismatched arm (the torque-error EKF keeps the innovations consistent): '
                     'at 4 or 8 it added falls and runs inside an object, at 16 it never '
                     'tripped; safe_stop_speed and the one-step speed check stop a runaway arm',
    'safe_stop_window': 'belonged to safe_stop_nis (retired)',
    # test hooks, not values a user sets (remove the line from the file)
    'inject_solver_failures': 'a test hook, no parameter: the environment variable '
                              'ARM2DOF_MPC_TEST_HOOKS=failures=N,after=M of the process',
    'inject_failures_after': 'a test hook, no parameter: the environment variable '
                             'ARM2DOF_MPC_TEST_HOOKS=failures=N,after=M of the process',
    'inject_solve_delay': 'a test hook, no parameter: the environment variable '
                          'ARM2DOF_MPC_TEST_HOOKS=delay=S of the process',
}


@dataclass(frozen=True)
class ParamSpec:
    """How one parameter is typed, bounded and documented."""

    kind: str                    # 'float', 'int', 'str', 'bool', 'floats'
    unit: str
    doc: str
    low: float | None = None     # smallest allowed value (each element for 'floats')
    high: float | None = None
    low_open: bool = False       # True: the value must be strictly greater than `low`
    length: int | None = None    # required length of a 'floats' list (None: any, >= 1)
    choices: tuple[str, ...] = ()
    used_by: str = 'both'        # 'sim', 'mpc' or 'both' (which node declares it)
    optional: bool = False       # None allowed: unset (plant.*: the controller's value)
    unset: str = "the controller's value"   # what an unset optional value means

    def allowed(self) -> str:
        """Human-readable allowed range, used in messages and in the README."""
        if self.optional:
            return self._allowed() + f'; unset: {self.unset}'
        return self._allowed()

    def _allowed(self) -> str:
        if self.choices:
            return 'one of ' + ', '.join(self.choices)
        if self.kind == 'bool':
            return 'true or false'
        if self.kind == 'str':
            return 'text'
        parts = []
        if self.low is not None:
            parts.append(('> ' if self.low_open else '>= ') + _fmt(self.low))
        if self.high is not None:
            parts.append('<= ' + _fmt(self.high))
        rng = ' and '.join(parts) if parts else 'any finite number'
        if self.kind == 'int':
            rng = 'integer ' + rng
        if self.kind == 'floats':
            size = f'{self.length} numbers' if self.length else 'a list of numbers'
            return f'{size}, each {rng}'
        return rng


def _fmt(v: float) -> str:
    return f'{v:g}'


def _p(default: Any, kind: str, unit: str, doc: str, param: str | None = None,
       **kw: Any) -> Any:
    """Declare a Settings field with its ParamSpec (`param`: its name if not the field's)."""
    spec = ParamSpec(kind=kind, unit=unit, doc=doc, **kw)
    meta = {'spec': spec, 'param': param}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


def _plant(name: str, unit: str, doc: str, **kw: Any) -> Any:
    """Declare a plant-only value (model mismatch): `plant.<name>`, unset by default."""
    return _p(None, 'float', unit, f'plant only: {doc} (the controller keeps its own)',
              param=f'plant.{name}', optional=True, used_by='sim', **kw)


@dataclass
class ArmSettings:
    """The controller's model of the arm (paper Table I)."""

    m1: float = _p(TABLE_I['m1'], 'float', 'kg', 'mass of link 1', low=0.0, low_open=True)
    m2: float = _p(TABLE_I['m2'], 'float', 'kg', 'mass of link 2', low=0.0, low_open=True)
    l1: float = _p(TABLE_I['l1'], 'float', 'm', 'length of link 1', low=0.0, low_open=True)
    l2: float = _p(TABLE_I['l2'], 'float', 'm', 'length of link 2', low=0.0, low_open=True)
    lc1: float = _p(TABLE_I['lc1'], 'float', 'm', 'pivot to centre of mass of link 1 (<= l1)',
                    low=0.0, low_open=True)
    lc2: float = _p(TABLE_I['lc2'], 'float', 'm', 'elbow to centre of mass of link 2 (<= l2)',
                    low=0.0, low_open=True)
    g: float = _p(TABLE_I['g'], 'float', 'm/s^2', 'gravity', low=0.0)
    I1: float | None = _p(None, 'float', 'kg m^2', 'moment of inertia of link 1 about its '
                          'pivot (joint 1)', low=0.0, low_open=True, optional=True,
                          unset='a uniform rod, m1 l1^2 / 3')
    I2: float | None = _p(None, 'float', 'kg m^2', 'moment of inertia of link 2 about the '
                          'elbow (joint 2)', low=0.0, low_open=True, optional=True,
                          unset='a uniform rod, m2 l2^2 / 3')
    payload: float = _p(0.0, 'float', 'kg',
                        'a known load at the tip of link 2 (a tool, a gripper), a point mass: '
                        'the controller plans with it and the simulated arm carries it',
                        low=0.0, high=100.0)
    viscous_friction: list = _p([0.0, 0.0], 'floats', 'N m s/rad',
                                'known viscous joint friction, a torque -b omega per joint: '
                                'the controller plans with it and the simulated arm has it',
                                length=2, low=0.0)
    coulomb_friction: list = _p([0.0, 0.0], 'floats', 'N m',
                                'known Coulomb joint friction, -c sign(omega) per joint (the '
                                'model smooths the sign over 0.2 rad/s): planned with, '
                                'simulated', length=2, low=0.0)


@dataclass
class ProblemSettings:
    """The optimal control problem: limits, objects, target, horizon, weights, margins."""

    tau_max: float = _p(10.0, 'float', 'N m', 'torque limit of each joint',
                        low=0.0, low_open=True)
    omega_max: float = _p(2.5, 'float', 'rad/s', 'speed limit of each joint',
                          low=0.0, low_open=True)
    obstacle_x: list = _p([1.75, 1.75], 'floats', 'm', 'x of each circle centre')
    obstacle_y: list = _p([1.75, -1.75], 'floats', 'm', 'y of each circle centre')
    obstacle_r: list = _p([0.5, 0.5], 'floats', 'm', 'radius of each circle',
                          low=0.0, low_open=True)
    link_points: int = _p(5, 'int', '-', 'P: link 2 is checked at P+1 evenly spaced points',
                          low=1, high=100)
    target: list = _p([math.pi, 0.0, 0.0, 0.0], 'floats', 'rad, rad, rad/s, rad/s',
                      'target state xf', length=4)
    initial_state: list = _p([0.0, 0.0, 0.0, 0.0], 'floats', 'rad, rad, rad/s, rad/s',
                             'initial state x0 (sim start; the EKF prior)', length=4)
    horizon: int = _p(20, 'int', 'steps', 'MPC horizon N', low=1, high=1000, used_by='mpc')
    rk4_steps: int = _p(1, 'int', '-',
                        "RK4 steps per sample interval in the MPC's model (1: the paper's "
                        'one step of dt)', low=1, high=20, used_by='mpc')
    dt: float = _p(0.1, 'float', 's', 'control sample time and RK4 step',
                   low=0.0, low_open=True, high=10.0)
    q_diag: list = _p([1e3, 1e2, 1e-1, 1e-1], 'floats', '-',
                      'diagonal of the state weight Q (the swing-up weight with a schedule)',
                      length=4, low=0.0, used_by='mpc')
    r_diag: list = _p([1e-1, 1e-1], 'floats', '-',
                      'diagonal of the torque weight R (the swing-up weight with a schedule)',
                      length=2, low=0.0, low_open=True, used_by='mpc')
    r_rate: list = _p([0.0, 0.0], 'floats', '-',
                      "weight on torque changes (u_k - u_k-1); 0 = the paper's cost", length=2,
                      low=0.0, used_by='mpc')
    obstacle_margin: float = _p(0.1, 'float', 'm',
                                'MPC keeps link 2 this far outside the circles (estimation error)',
                                low=0.0, used_by='mpc')
    omega_margin: float = _p(0.0, 'float', 'rad/s',
                             'MPC keeps the planned speeds this far below omega_max',
                             low=0.0, used_by='mpc')
    plan_with_torque_error: bool = _p(True, 'bool', '-',
                                      "the MPC's model takes the estimated torque error and "
                                      'gain (false: the estimator keeps them, the plan does '
                                      'not)', used_by='mpc')
    omega_backoff: float = _p(1.0, 'float', '-',
                              'the planned speeds are kept this many standard deviations of the '
                              "estimate's speed below omega_max - omega_margin (the TRUE arm "
                              'within the limit); 0: off', low=0.0, high=10.0, used_by='mpc')
    obstacle_backoff: float = _p(0.0, 'float', '-',
                                 'link 2 is kept this many standard deviations of the '
                                 "estimate's clearance (from its angles' covariance) further "
                                 'outside the objects than obstacle_margin (the TRUE arm '
                                 'clear); 0: off', low=0.0, high=10.0, used_by='mpc')
    slack_weight: float = _p(1e4, 'float', '-',
                             'L1 penalty on softened state constraints (speed, objects)',
                             low=0.0, low_open=True, used_by='mpc')


@dataclass
class ScheduleSettings:
    """The weight schedule: swing-up weights (q_diag, r_diag) far from the target, holding near."""

    hold_q_diag: list = _p([1e3, 1e3, 10.0, 10.0], 'floats', '-',
                           'state weight Q while holding (weight schedule; the speed weights '
                           'damp the sample-to-sample speed chatter the noise drives)',
                           length=4, low=0.0, used_by='mpc')
    hold_r_diag: list = _p([0.2, 0.2], 'floats', '-',
                           'torque weight R while holding (weight schedule)', length=2,
                           low=0.0, low_open=True, used_by='mpc')
    hold_enter: float = _p(0.3, 'float', 'rad',
                           'holding weights from when both angle errors are below this; 0 = no '
                           'schedule, q_diag and r_diag always', low=0.0, used_by='mpc')
    hold_exit: float = _p(0.6, 'float', 'rad',
                          'weight schedule: back to the swing-up weights when an angle error '
                          'exceeds this (>= hold_enter)', low=0.0, used_by='mpc')
    hold_ramp: float = _p(1.0, 'float', 's',
                          'weight schedule: the weights move geometrically from swing-up to '
                          'holding over this time after entering (0: at once)', low=0.0,
                          used_by='mpc')


@dataclass
class OptimiserSettings:
    """The optimiser: back-end, Hessian, limits of one solve, fallback."""

    solver: str = _p('ipopt', 'str', '-', 'optimiser back-end', choices=SOLVERS, used_by='mpc')
    hessian: str = _p('auto', 'str', '-',
                      'IPOPT Hessian of the warm-started MPC solves: gauss-newton (the cost '
                      'Hessian, constant per solve: cheaper iterations, same converged '
                      'solution; after 15 iterations the exact one takes over), exact, or auto '
                      '(gauss-newton for horizon <= 40, exact beyond); cold starts use exact',
                      choices=('auto',) + HESSIANS, used_by='mpc')
    max_iter: int = _p(100, 'int', '-', 'iteration limit of one MPC solve', low=1,
                       used_by='mpc')
    solve_budget: float = _p(0.06, 'float', 's',
                             'wall-time limit of one solve (<= deadline); then fall back',
                             low=0.0, low_open=True, used_by='mpc')
    fallback_cold_start: int = _p(3, 'int', '-',
                                  'cold-start the solver after this many failures in a row',
                                  low=1, used_by='mpc')
    jit: bool = _p(False, 'bool', '-', 'compile the CasADi functions with the C compiler',
                   used_by='mpc')


@dataclass
class TimingSettings:
    """When things happen: sample rate, scheme, budgets, deadline, delays."""

    rate_hz: float = _p(10.0, 'float', 'Hz',
                        'sample rate: the controller period and the EKF step, and the '
                        "sensor's (sim_node, simulate) unless sensor_rate_hz is set",
                        low=0.0, low_open=True, high=10000.0)
    sensor_rate_hz: float = _p(0.0, 'float', 'Hz',
                               "the sensor's own rate, an integer multiple of rate_hz: sim_node "
                               'and simulate measure this often, the EKF fuses every '
                               'measurement and the controller still solves at rate_hz (a '
                               'faster encoder than the controller; 0: rate_hz)', low=0.0,
                               high=10000.0)
    scheme: str = _p('advanced-step', 'str', '-',
                     'advanced-step: the plan is solved for the predicted next state between '
                     'samples, a measurement gets the sensitivity (or QP) correction at once; '
                     'on-arrival: the solve runs when the measurement arrives',
                     choices=SCHEMES, used_by='mpc')
    preparation_budget: float = _p(0.0, 'float', 's',
                                   'advanced-step: wall-time budget of the preparation (its '
                                   'solve gets 65 % of it, the feedback sensitivity the rest) '
                                   '(0: 0.6 / rate_hz); beyond it the shifted previous plan',
                                   low=0.0, used_by='mpc')
    deadline: float = _p(0.1, 'float', 's', 'control deadline, measurement arrival to command',
                         low=0.0, low_open=True, used_by='mpc')
    delay_compensation: bool = _p(True, 'bool', '-',
                                  'solve from the estimate predicted by the measured '
                                  'computation delay', used_by='mpc')
    transport_delay: float = _p(0.0, 'float', 's',
                                'simulate only: each torque reaches the plant this long after '
                                'the controller computed it (emulates a ROS system; the '
                                'controller knows it, as its own delay)', low=0.0, high=1.0,
                                used_by='none')
    deterministic: bool = _p(False, 'bool', '-',
                             'solves limited by iterations (max_iter) only, not by wall time, '
                             'and simulate takes the feedback time as 0: results independent '
                             'of the machine and its load (arm2dof sweep sets it)',
                             used_by='mpc')


@dataclass
class EstimationSettings:
    """The state estimator (its measurement model: ekf_measurement_std, unset noise_std)."""

    estimator: str = _p('ekf', 'str', '-', 'state estimator: ekf, or none (raw measurement)',
                        choices=ESTIMATORS, used_by='mpc')
    ekf_measurement_std: list | None = _p(None, 'floats', 'rad, rad, rad/s, rad/s',
                                          'the measurement noise std per state the estimator '
                                          "assumes (a real sensor's, or a deliberately wrong "
                                          'one)', length=4, low=0.0, optional=True,
                                          unset='noise_std', used_by='mpc')
    ekf_process_std: list = _p([5e-4, 5e-4, 5e-3, 5e-3], 'floats', 'rad, rad, rad/s, rad/s',
                               'EKF process noise std per sample', length=4, low=0.0,
                               low_open=True, used_by='mpc')
    ekf_prior_std: list = _p([0.02, 0.02, 0.02, 0.02], 'floats', 'rad, rad, rad/s, rad/s',
                             'EKF: std of the prior initial_state, fused with a consistent '
                             'first measurement', length=4, low=0.0, low_open=True,
                             used_by='mpc')
    ekf_torque_error: bool = _p(True, 'bool', '-',
                                'EKF: estimate the torque error of each joint (the arm gets u + '
                                'd: a mass, length, friction or payload the model does not '
                                'have) and plan with it', used_by='mpc')
    ekf_torque_std: list = _p([0.15, 0.15], 'floats', 'N m',
                              'EKF: std per sample of the torque error change while the arm '
                              'swings', length=2, low=0.0, low_open=True, used_by='mpc')
    ekf_torque_hold_std: list = _p([0.05, 0.05], 'floats', 'N m',
                                   'EKF: std per sample of the torque error change near the '
                                   'target (both angles within ekf_torque_near; blended up '
                                   'to twice that)', length=2, low=0.0, low_open=True,
                                   used_by='mpc')
    ekf_torque_near: float = _p(0.3, 'float', 'rad', 'EKF: see ekf_torque_hold_std',
                                low=0.0, used_by='mpc')
    ekf_torque_prior_std: float = _p(1.0, 'float', 'N m',
                                     'EKF: std of the torque error at the first measurement',
                                     low=0.0, low_open=True, used_by='mpc')
    ekf_torque_revert: float = _p(10.0, 'float', 's',
                                  'EKF: the torque error relaxes to 0 with this time constant '
                                  'where nothing observes it (0: never)', low=0.0,
                                  used_by='mpc')
    ekf_torque_limit: float = _p(5.0, 'float', 'N m',
                                 'EKF: the torque error estimate is kept within this',
                                 low=0.0, low_open=True, used_by='mpc')
    ekf_gain_std: float = _p(0.005, 'float', '-',
                             'EKF (with ekf_torque_error): std per sample of the input gain '
                             'error g, the arm getting (1 + g) u + d (a heavier arm, a weaker '
                             'motor); 0: no gain states', low=0.0, high=1.0, used_by='mpc')
    ekf_gain_prior_std: float = _p(0.05, 'float', '-',
                                   'EKF: std of the input gain error at the first measurement',
                                   low=0.0, low_open=True, high=1.0, used_by='mpc')
    ekf_gain_limit: float = _p(0.5, 'float', '-',
                               'EKF: the input gain error estimate is kept within this',
                               low=0.0, low_open=True, high=0.9, used_by='mpc')


@dataclass
class SupervisorSettings:
    """What the controller does with missing measurements and with an arm it cannot control."""

    safe_stop_speed: float = _p(5.0, 'float', 'rad/s',
                                'safe stop: brake instead of the MPC when a measured joint speed '
                                'is beyond this on two samples in a row (or 1.5 x once), or when '
                                'the torque would take a joint beyond 1.5 x this within a sample '
                                "(the model's prediction; a feedback correction that would go "
                                'beyond this is solved again first); 0: off',
                                low=0.0, used_by='mpc')
    safe_stop_brake_time: float = _p(0.3, 'float', 's',
                                     'safe stop: the brake tau = -M(q) omega / this',
                                     low=0.0, low_open=True, used_by='mpc')
    safe_resume_speed: float = _p(1.0, 'float', 'rad/s',
                                  'safe stop: the MPC resumes once the measured speeds stayed '
                                  'below this for safe_resume_samples samples', low=0.0,
                                  low_open=True, used_by='mpc')
    safe_resume_samples: int = _p(3, 'int', 'samples', 'safe stop: see safe_resume_speed',
                                  low=1, high=1000, used_by='mpc')
    max_measurement_gap: float = _p(0.5, 'float', 's',
                                    'predict without measurements at most this long, then stop',
                                    low=0.0, low_open=True, used_by='mpc')


@dataclass
class PlantSettings:
    """The simulated arm and its sensor; plant.* values are the plant's only (YAML: `plant:`)."""

    noise_std: list = _p([0.25, 0.25, 0.25, 0.25], 'floats', 'rad, rad, rad/s, rad/s',
                         "the simulated sensor's noise std per state (mpc_node: the EKF's "
                         'while ekf_measurement_std is unset)',
                         length=4, low=0.0)
    seed: int = _p(0, 'int', '-', 'seed of the measurement noise generator', low=0,
                   used_by='sim')
    command_timeout: float = _p(0.5, 'float', 's',
                                'sim: zero torque after this long without a valid command',
                                low=0.0, low_open=True, used_by='sim')
    plant_dt: float = _p(0.001, 'float', 's', 'integration step of the simulated plant',
                         low=0.0, low_open=True, high=1.0, used_by='sim')
    plant_engine: str = _p('rk4', 'str', '-',
                           "physics of the simulated arm: rk4 (the package's model, fine RK4 "
                           'steps) or mujoco (optional extra: MuJoCo simulating plant_urdf)',
                           choices=PLANT_ENGINES, used_by='sim')
    plant_urdf: str = _p('', 'str', '-',
                         "plant_engine mujoco: the arm's URDF (empty: the package's "
                         'urdf/arm2dof.urdf); its joints need the names joint1, joint2',
                         used_by='sim')

    plant_m1: float | None = _plant('m1', 'kg', 'mass of link 1', low=0.0, low_open=True)
    plant_m2: float | None = _plant('m2', 'kg', 'mass of link 2', low=0.0, low_open=True)
    plant_l1: float | None = _plant('l1', 'm', 'length of link 1', low=0.0, low_open=True)
    plant_l2: float | None = _plant('l2', 'm', 'length of link 2', low=0.0, low_open=True)
    plant_lc1: float | None = _plant('lc1', 'm', 'pivot to centre of mass of link 1',
                                     low=0.0, low_open=True)
    plant_lc2: float | None = _plant('lc2', 'm', 'elbow to centre of mass of link 2',
                                     low=0.0, low_open=True)
    plant_g: float | None = _plant('g', 'm/s^2', 'gravity', low=0.0)
    plant_I1: float | None = _plant('I1', 'kg m^2', 'moment of inertia of link 1 about its '
                                    'pivot', low=0.0, low_open=True)
    plant_I2: float | None = _plant('I2', 'kg m^2', 'moment of inertia of link 2 about the '
                                    'elbow', low=0.0, low_open=True)
    plant_tau_max: float | None = _plant('tau_max', 'N m', 'torque limit of each joint',
                                         low=0.0, low_open=True)
    plant_torque_disturbance: list = _p([0.0, 0.0], 'floats', 'N m',
                                        'plant only: constant torque added to each joint',
                                        param='plant.torque_disturbance', length=2,
                                        used_by='sim')
    plant_input_delay: float = _p(0.0, 'float', 's',
                                  'plant only: a command acts this long after it arrives',
                                  param='plant.input_delay', low=0.0, high=1.0, used_by='sim')
    plant_viscous_friction: list = _p([0.0, 0.0], 'floats', 'N m s/rad',
                                      'plant only: viscous joint friction, a torque -b omega '
                                      'per joint (on top of viscous_friction)',
                                      param='plant.viscous_friction', length=2,
                                      low=0.0, used_by='sim')
    plant_coulomb_friction: list = _p([0.0, 0.0], 'floats', 'N m',
                                      'plant only: Coulomb joint friction, a torque '
                                      '-c sign(omega) per joint (on top of coulomb_friction)',
                                      param='plant.coulomb_friction', length=2, low=0.0,
                                      used_by='sim')
    plant_payload: float = _p(0.0, 'float', 'kg',
                              'plant only: a point mass at the tip of link 2 (on top of '
                              'payload)',
                              param='plant.payload', low=0.0, high=100.0, used_by='sim')


@dataclass
class OpenLoopSettings:
    """The open-loop problem (paper III-A)."""

    open_loop_steps: int = _p(100, 'int', 'steps', 'open-loop horizon N', low=2, high=10000,
                              used_by='none')
    terminal_nodes: int = _p(10, 'int', 'steps',
                             'open loop: x_k = target for k = N - terminal_nodes .. N',
                             low=0, used_by='none')


# group attribute of Settings -> its class, in the order of the parameter table
GROUPS: dict[str, type] = {
    'arm': ArmSettings,
    'problem': ProblemSettings,
    'schedule': ScheduleSettings,
    'optimiser': OptimiserSettings,
    'timing': TimingSettings,
    'estimation': EstimationSettings,
    'supervisor': SupervisorSettings,
    'plant': PlantSettings,
    'open_loop': OpenLoopSettings,
}


class Settings:
    """
    All parameters, grouped by the component that uses them (`s.problem.horizon`).

    The flat names of the ROS 2 parameter file (doc/design.md) build, change and read them:
    `Settings(horizon=30)`, `s.replace(**{'plant.m2': 1.2})`, `s.get('plant.m2')`, and, for
    reading, through the group (`s.problem.horizon`) or by ROS name (`s.get('plant.m2')`).
    """

    def __init__(self, **values: Any) -> None:
        owner = _owners()
        unknown = sorted(set(values) - set(owner))
        if unknown:
            raise TypeError(f'Settings: unknown field {unknown[0]!r}')
        for attr, cls in GROUPS.items():
            mine = {k: v for k, v in values.items() if owner[k] == attr}
            object.__setattr__(self, attr, cls(**mine))
        self.validate()

    def __getattr__(self, name: str) -> Any:
        """Refuse a flat read (`s.horizon`): each field is read through its group."""
        owner = _owners().get(name)
        if owner is None:
            raise AttributeError(f'Settings has no parameter {name!r}')
        raise AttributeError(f'Settings: read {name!r} through its group: settings.{owner}.{name} '
                             f'(or settings.get({_ros_name(name)!r}))')

    def _field(self, name: str) -> Any:
        """Return a field of any group by its field name (`plant_m1`)."""
        return getattr(self.__dict__[_owners()[name]], name)

    def __setattr__(self, name: str, value: Any) -> None:
        """Refuse a change in place: Settings change through replace() (validated)."""
        raise AttributeError(f'Settings are read-only: use replace({name}=...)')

    def __eq__(self, other: object) -> bool:
        """Two Settings are equal when every parameter is."""
        return isinstance(other, Settings) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        """Show the parameters that differ from the defaults."""
        base = _defaults()
        diff = {k: v for k, v in self.to_dict().items() if base[k] != v}
        return f'Settings({diff})'

    def __getstate__(self) -> dict:
        """Pickle the groups (sweep workers)."""
        return dict(self.__dict__)

    def __setstate__(self, state: dict) -> None:
        """Unpickle the groups."""
        self.__dict__.update(state)

    # ------------------------------------------------------------------
    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = 'parameters') -> Settings:
        """Build from a flat name -> value mapping (ROS names, `plant.m1`); unknown: error."""
        specs = param_specs()
        check_retired(values, source)
        unknown = sorted(set(values) - set(specs))
        if unknown:
            raise ConfigError(f'{source}: unknown parameter {unknown[0]!r} '
                              f'(known: {", ".join(sorted(specs))})')
        fields = _field_names()
        kwargs = {fields[name]: _coerce(name, specs[name], val, source)
                  for name, val in values.items()}
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise ConfigError(f'{source}: {exc}') from None

    def replace(self, **changes: Any) -> Settings:
        """Return a validated copy with some parameters (by their ROS names) changed."""
        specs = param_specs()
        check_retired(changes)
        for name in changes:
            if name not in specs:
                raise ConfigError(f'unknown parameter {name!r}')
        fields = _field_names()
        values = {f: self._field(f) for f in _owners()}
        values.update({fields[n]: _coerce(n, specs[n], v, 'parameters')
                       for n, v in changes.items()})
        return Settings(**values)

    def to_dict(self) -> dict[str, Any]:
        """Flat ROS name -> value mapping (lists copied; None: an unset plant value)."""
        return {name: (list(v) if isinstance(v := self._field(f), list) else v)
                for name, f in _field_names().items()}

    def get(self, name: str) -> Any:
        """Return a parameter by its ROS name (`plant.m1` as well as `m1`)."""
        return self._field(_field_names()[name])

    def validate(self) -> None:
        """Check every value against its spec and the cross-parameter rules."""
        for name, spec in param_specs().items():
            _check(name, spec, self.get(name))
        if self.arm.lc1 > self.arm.l1:
            raise ConfigError(f'lc1 = {self.arm.lc1:g} must be <= l1 = {self.arm.l1:g} (m)')
        if self.arm.lc2 > self.arm.l2:
            raise ConfigError(f'lc2 = {self.arm.lc2:g} must be <= l2 = {self.arm.l2:g} (m)')
        n = len(self.problem.obstacle_r)
        if len(self.problem.obstacle_x) != n or len(self.problem.obstacle_y) != n:
            raise ConfigError(
                'obstacle_x, obstacle_y and obstacle_r must have the same length '
                f'(got {len(self.problem.obstacle_x)}, {len(self.problem.obstacle_y)}, {n})')
        if self.timing.preparation_budget >= 1.0 / self.timing.rate_hz:
            raise ConfigError(f'preparation_budget = {self.timing.preparation_budget:g} must be '
                              f'< the sample period 1/rate_hz = {1.0 / self.timing.rate_hz:g} '
                              '(s; 0: auto)')
        if self.optimiser.solve_budget > self.timing.deadline:
            raise ConfigError(f'solve_budget = {self.optimiser.solve_budget:g} must be <= '
                              'deadline = '
                              f'{self.timing.deadline:g} (s)')
        if self.schedule.hold_enter > 0 and self.schedule.hold_exit < self.schedule.hold_enter:
            raise ConfigError(f'hold_exit = {self.schedule.hold_exit:g} must be >= hold_enter = '
                              f'{self.schedule.hold_enter:g} (rad)')
        if self.open_loop.terminal_nodes > self.open_loop.open_loop_steps:
            raise ConfigError(f'terminal_nodes = {self.open_loop.terminal_nodes} must be <= '
                              f'open_loop_steps = {self.open_loop.open_loop_steps}')
        k = self.timing.sensor_rate_hz / self.timing.rate_hz
        if self.timing.sensor_rate_hz and not (k >= 1 - 1e-9 and abs(k - round(k)) < 1e-6):
            raise ConfigError(f'sensor_rate_hz = {self.timing.sensor_rate_hz:g} must be an '
                              'integer '
                              f'multiple of rate_hz = {self.timing.rate_hz:g} (Hz; 0: rate_hz)')
        if self.plant.plant_dt > 1.0 / self.sensor_rate:
            raise ConfigError(f'plant_dt = {self.plant.plant_dt:g} must be <= the sensor period '
                              f'{1.0 / self.sensor_rate:g} (s; 1 / sensor_rate_hz or rate_hz)')
        arm = self.plant_arm()
        for link in ('1', '2'):
            if arm[f'lc{link}'] > arm[f'l{link}']:
                raise ConfigError(f'plant.lc{link} = {arm[f"lc{link}"]:g} must be <= plant.l{link}'
                                  f' = {arm[f"l{link}"]:g} (m; unset plant values are the '
                                  "controller's)")
        for prefix, values in (('', {n: self._field(n) for n in ARM_NAMES}), ('plant.', arm)):
            for link in ('1', '2'):
                inertia, m, lc = (values[f'{n}{link}'] for n in ('I', 'm', 'lc'))
                if inertia is not None and inertia < m * lc ** 2 * (1 - 1e-9):
                    raise ConfigError(
                        f'{prefix}I{link} = {inertia:g} must be >= {prefix}m{link} '
                        f'{prefix}lc{link}^2 = {m * lc ** 2:g} (kg m^2: the moment of inertia '
                        'about the pivot includes the centre of mass term'
                        + ("; unset plant values are the controller's)" if prefix else ')'))

    # ---- convenient views ----
    @property
    def obstacles(self) -> np.ndarray:
        """Objects as an (n, 3) array of rows [x, y, r]."""
        p = self.problem
        return np.array([p.obstacle_x, p.obstacle_y, p.obstacle_r], float).T.reshape(-1, 3)

    @property
    def x0(self) -> np.ndarray:
        """Return the initial state as an array."""
        return np.array(self.problem.initial_state, float)

    @property
    def xf(self) -> np.ndarray:
        """Return the target state as an array."""
        return np.array(self.problem.target, float)

    @property
    def measurement_std(self) -> list:
        """Return the noise std the estimator assumes: ekf_measurement_std, else noise_std."""
        e = self.estimation
        return list(e.ekf_measurement_std if e.ekf_measurement_std is not None
                    else self.plant.noise_std)

    @property
    def sensor_rate(self) -> float:
        """[Hz] how often the sensor measures: sensor_rate_hz, 0 resolved to rate_hz."""
        return self.timing.sensor_rate_hz or self.timing.rate_hz

    @property
    def measurements_per_sample(self) -> int:
        """Return how many measurements the sensor takes per controller period (>= 1)."""
        return max(1, int(round(self.sensor_rate / self.timing.rate_hz)))

    @property
    def preparation_time(self) -> float:
        """[s] the advanced-step preparation budget, `0` (auto) resolved from rate_hz."""
        return self.timing.preparation_budget or PREPARATION_SHARE / self.timing.rate_hz

    @property
    def warm_hessian(self) -> str:
        """IPOPT Hessian of the warm solves, `auto` resolved by the horizon."""
        if self.optimiser.hessian != 'auto':
            return self.optimiser.hessian
        return 'gauss-newton' if self.problem.horizon <= GAUSS_NEWTON_MAX_HORIZON else 'exact'

    def plant_arm(self) -> dict[str, float]:
        """Return the simulated arm's values: `plant.<name>` where set, else the controller's."""
        return {n: (v if (v := self._field(f'plant_{n}')) is not None else self._field(n))
                for n in ARM_NAMES}

    @property
    def plant_torque_limit(self) -> float:
        """[N m] the simulated arm's torque limit (`plant.tau_max`, else `tau_max`)."""
        limit = self.plant.plant_tau_max
        return self.problem.tau_max if limit is None else limit

    @property
    def mismatched(self) -> list[str]:
        """Return the plant-only parameters that make the plant differ from the model."""
        return [f'plant.{n}' for n in (*ARM_NAMES, 'tau_max')
                if self._field(f'plant_{n}') is not None] + [
            n for n in ('plant.torque_disturbance', 'plant.input_delay', 'plant.viscous_friction',
                        'plant.coulomb_friction', 'plant.payload')
            if any(np.atleast_1d(self.get(n)) != 0)]


ARM_NAMES = ('m1', 'm2', 'l1', 'l2', 'lc1', 'lc2', 'g', 'I1', 'I2')


def _fields() -> list:
    """Every field of every group, in the order of the parameter table."""
    return [f for cls in GROUPS.values() for f in dataclasses.fields(cls)]


@functools.lru_cache(maxsize=1)
def param_specs() -> dict[str, ParamSpec]:
    """ROS name -> ParamSpec of every parameter, in declaration order."""
    return {f.metadata['param'] or f.name: f.metadata['spec'] for f in _fields()}


@functools.lru_cache(maxsize=1)
def _field_names() -> dict[str, str]:
    """ROS name -> field name (`plant.m1` -> `plant_m1`)."""
    return {f.metadata['param'] or f.name: f.name for f in _fields()}


def _ros_name(field: str) -> str:
    """Field name -> ROS name (`plant_m1` -> `plant.m1`)."""
    return {f: n for n, f in _field_names().items()}[field]


@functools.lru_cache(maxsize=1)
def _owners() -> dict[str, str]:
    """Field name -> the Settings group attribute that holds it."""
    return {f.name: attr for attr, cls in GROUPS.items() for f in dataclasses.fields(cls)}


@functools.lru_cache(maxsize=1)
def _defaults() -> dict[str, Any]:
    return Settings().to_dict()


def check_value(name: str, value: Any, source: str = 'parameters') -> Any:
    """Return one parameter's value in its type, checked against its range; ConfigError."""
    specs = param_specs()
    check_retired([name], source)
    if name not in specs:
        raise ConfigError(f'{source}: unknown parameter {name!r}')
    value = _coerce(name, specs[name], value, source)
    try:
        _check(name, specs[name], value)
    except ConfigError as exc:
        raise ConfigError(f'{source}: {exc}') from None
    return value


def check_retired(names: Any, source: str = 'parameters') -> None:
    """Raise ConfigError naming the first retired parameter among `names` and why it went."""
    for name in sorted(set(names) & set(RETIRED)):
        raise ConfigError(f'{source}: parameter {name!r} was retired: {RETIRED[name]} (see '
                          'doc/performance.md, "Tried, not kept")')


def _coerce(name: str, spec: ParamSpec, value: Any, source: str) -> Any:
    """Turn a YAML/ROS value into the parameter's type, or raise naming the parameter."""
    def bad(why: str) -> ConfigError:
        return ConfigError(f'{source}: {name} = {value!r}: {why}; allowed: {spec.allowed()}'
                           f' [{spec.unit}]')

    if spec.optional and (value is None or (spec.kind == 'floats' and isinstance(
            value, (list, tuple)) and len(value) == 0)):
        return None   # unset (an empty list too)
    if spec.kind == 'bool':
        if isinstance(value, bool):
            return value
        raise bad('not true/false')
    if spec.kind == 'str':
        if isinstance(value, str):
            return value
        raise bad('not text')
    if spec.kind == 'int':
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise bad('not an integer')
        return int(value)
    if spec.kind == 'float':
        if isinstance(value, bool) or not isinstance(value, (int, float, np.number)):
            raise bad('not a number')
        return float(value)
    if spec.kind == 'floats':
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, (list, tuple, np.ndarray)):
            raise bad('not a list of numbers')
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
                raise bad('not a list of numbers')
            out.append(float(v))
        return out
    raise AssertionError(spec.kind)


def _check(name: str, spec: ParamSpec, value: Any) -> None:
    def bad(why: str) -> ConfigError:
        return ConfigError(f'{name} = {value!r}: {why}; allowed: {spec.allowed()} [{spec.unit}]')

    if spec.optional and value is None:
        return
    if spec.choices:
        if value not in spec.choices:
            raise bad('unknown name')
        return
    if spec.kind in ('str', 'bool'):
        return
    values = value if spec.kind == 'floats' else [value]
    if spec.kind == 'floats':
        if not isinstance(value, list) or len(value) == 0:
            raise bad('must be a non-empty list')
        if spec.length is not None and len(value) != spec.length:
            raise bad(f'has {len(value)} elements, needs {spec.length}')
    for v in values:
        if not math.isfinite(v):
            raise bad('not finite')
        if spec.low is not None and (v <= spec.low if spec.low_open else v < spec.low):
            raise bad('out of range')
        if spec.high is not None and v > spec.high:
            raise bad('out of range')


def load_parameter_file(path: str | Path) -> dict[str, Any]:
    """Read a ROS 2 parameter file and merge the `ros__parameters` of every node section."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f'{path}: parameter file not found') from None
    except OSError as exc:
        raise ConfigError(f'{path}: cannot read parameter file ({exc.strerror})') from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark is not None else ''
        raise ConfigError(f'{path}: not valid YAML{where}') from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f'{path}: expected a mapping "/**: {{ros__parameters: ...}}"')
    merged: dict[str, Any] = {}
    for node, section in doc.items():
        if not isinstance(section, dict) or set(section) != {'ros__parameters'}:
            raise ConfigError(f'{path}: section {node!r} must hold exactly one key '
                              f'"ros__parameters" (ROS 2 parameter file layout)')
        params = section['ros__parameters']
        if params is None:
            continue
        if not isinstance(params, dict):
            raise ConfigError(f'{path}: {node}.ros__parameters must be a mapping')
        merged.update(_flatten(params))
    return merged


def _flatten(params: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """Nested mappings become dotted names, as ROS 2 reads them (`plant: {m1: 1}`)."""
    out: dict[str, Any] = {}
    for key, value in params.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f'{prefix}{key}.'))
        else:
            out[f'{prefix}{key}'] = value
    return out


def nested(values: dict[str, Any]) -> dict[str, Any]:
    """Dotted names as nested mappings (for a ROS 2 parameter file); None values left out."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        if value is None:
            continue
        *parents, leaf = name.split('.')
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def load_settings(path: str | Path | None = None, **overrides: Any) -> Settings:
    """Load Settings from a ROS 2 parameter file (None: the defaults), then `overrides`."""
    values = load_parameter_file(path) if path is not None else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return Settings.from_dict(values, source=str(path) if path is not None else 'parameters')
