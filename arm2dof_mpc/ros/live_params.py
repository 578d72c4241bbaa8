# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Which parameters may change while a node runs, their validation and the controller update.

`ros2 param set /arm2dof_mpc obstacle_x "[1.6, 1.75]"` reaches the node's on-set-parameters
callback, which calls `apply_changes` (a validated copy of the Settings, or ConfigError with
the reason the service returns) and hands the new Settings to `MpcController.update`: the
solver is re-parameterised, never rebuilt, so the next solve already uses the new values.
A different number of objects would need a new NLP and is rejected.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

from arm2dof_mpc.config import param_specs, Settings
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.ros.messages import plain_value

__all__ = ['RUNTIME_PARAMETERS', 'apply_changes', 'parameters_callback']

OBJECTS = ('obstacle_x', 'obstacle_y', 'obstacle_r')

# role -> the parameters that node accepts at run time
RUNTIME_PARAMETERS: dict[str, tuple[str, ...]] = {
    'mpc': OBJECTS + ('target', 'q_diag', 'r_diag', 'r_rate', 'obstacle_margin',
                      'slack_weight', 'hold_q_diag', 'hold_r_diag'),
    'sim': OBJECTS,
}


def apply_changes(settings: Settings, changes: Mapping[str, Any], role: str) -> Settings:
    """
    Return a validated copy of `settings` with `changes`; ConfigError says why not.

    Names that are not package parameters (e.g. `use_sim_time`) must be filtered out first.
    """
    allowed = RUNTIME_PARAMETERS[role]
    fixed = sorted(n for n in changes if n not in allowed)
    if fixed:
        kind = 'not a parameter of this node' if fixed[0] not in param_specs() else (
            'fixed while the node runs (restart it with the new value); changeable: '
            + ', '.join(allowed))
        raise ConfigError(f'{fixed[0]}: {kind}')
    new = settings.replace(**{n: plain_value(v) for n, v in changes.items()})
    if len(new.problem.obstacle_r) != len(settings.problem.obstacle_r):
        raise ConfigError(f'the number of objects cannot change while the node runs '
                          f'({len(settings.problem.obstacle_r)} -> '
                          f'{len(new.problem.obstacle_r)}: the '
                          'problem would have to be rebuilt; restart the node)')
    return new


def parameters_callback(node: Any, role: str,
                        on_change: Callable[[Settings, Settings], None] | None = None
                        ) -> Callable[[list], Any]:
    """
    Build the on-set-parameters callback of a node that keeps its Settings in `node.settings`.

    Package parameters are validated by `apply_changes`; `on_change(old, new)` may refuse
    them too by raising ConfigError (nothing is changed then). The service answers
    `successful=False` with the reason. Parameters that are not the package's (e.g.
    `use_sim_time`) pass untouched.
    """
    specs = param_specs()

    def callback(params: list) -> Any:
        from rcl_interfaces.msg import SetParametersResult

        changes = {p.name: plain_value(p.value) for p in params if p.name in specs}
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = apply_changes(node.settings, changes, role)
            if on_change is not None:
                on_change(node.settings, new)
        except ConfigError as exc:
            node.get_logger().warning(f'rejected parameter change: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))
        node.settings = new
        node.get_logger().info('parameters changed: ' + ', '.join(
            f'{n} = {new.get(n)}' for n in changes))
        return SetParametersResult(successful=True)

    return callback
