# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
`--set KEY=VALUE` over a parameter file: the one parser of `simulate`, `demo` and `sweep`.

`KEY=V1,V2,...` (a sweep's values) or linked keys `K1+K2=[a1,b1],[a2,b2]`, values in YAML
(`plant.m2=1.2`, `q_diag=[1e3,1e3,0.1,0.1]`, `solver=rti`), each checked against its
parameter: a bad key or value is a ConfigError naming the parameter and its allowed range.
`simulate` and `demo` take one value per key (`overrides`).
"""

from __future__ import annotations

import difflib
import functools
import re
from typing import Any, Sequence

from arm2dof_mpc.config import check_retired, check_value, param_specs
from arm2dof_mpc.errors import ConfigError

__all__ = ['parse_set', 'overrides']


@functools.lru_cache(maxsize=None)
def _yaml_loader() -> Any:
    """Return a safe YAML loader that reads `1e3` as a number (YAML 1.2, as ROS 2 does)."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    # YAML 1.1 (PyYAML) wants a dot in a float: `1e3` would be the text '1e3'
    Loader.add_implicit_resolver(
        'tag:yaml.org,2002:float', re.compile(r'^[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+$'),
        list('-+0123456789'))
    return Loader


def parse_set(text: str) -> tuple[tuple[str, ...], list[tuple[Any, ...]]]:
    """
    One `--set` option: `KEY=V1,V2,...` or linked keys `K1+K2=[a1,b1],[a2,b2]` (YAML values).

    Returns the keys and, per value given, one value per key, each checked against its
    parameter (ConfigError naming the key or value otherwise).
    """
    import yaml

    keys_text, sep, values_text = text.partition('=')
    keys = tuple(k.strip() for k in keys_text.split('+'))
    if not sep or not all(keys) or not values_text.strip():
        raise ConfigError(f'--set {text!r}: expected KEY=VALUE (a sweep: KEY=V1,V2,...; linked '
                          'keys: K1+K2=[a1,b1],[a2,b2])')
    specs = param_specs()
    for key in keys:
        check_retired([key], f'--set {key}')
        if key not in specs:
            close = difflib.get_close_matches(key, specs, n=1)
            hint = f'did you mean {close[0]}? ' if close else ''
            raise ConfigError(f'--set {key}: unknown parameter ({hint}known: '
                              f'{", ".join(sorted(specs))})')
    try:
        values = yaml.load(f'[{values_text}]', Loader=_yaml_loader())
    except yaml.YAMLError:
        raise ConfigError(f'--set {text!r}: the values are not YAML') from None
    if not isinstance(values, list) or not values:
        raise ConfigError(f'--set {text!r}: no values')
    out = []
    for v in values:
        parts = v if len(keys) > 1 else [v]
        if len(keys) > 1 and (not isinstance(v, list) or len(v) != len(keys)):
            raise ConfigError(f'--set {keys_text}: each value must be a list of {len(keys)} '
                              f'(one per key), got {v!r}')
        out.append(tuple(check_value(k, p, f'--set {k}') for k, p in zip(keys, parts)))
    return keys, out


def overrides(sets: Sequence[str]) -> dict[str, Any]:
    """Return the parameters of `--set KEY=VALUE` options (one value each), checked."""
    out: dict[str, Any] = {}
    for text in sets:
        keys, values = parse_set(text)
        if len(values) != 1:
            raise ConfigError(
                f'--set {text!r}: {len(values)} values, one expected (a list value in '
                'brackets, e.g. q_diag=[1e3,1e3,0.1,0.1]; several runs: arm2dof sweep)')
        for key, value in zip(keys, values[0]):
            if key in out:
                raise ConfigError(f'--set {key}: given twice')
            out[key] = value
    return out
