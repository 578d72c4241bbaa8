# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The `arm2dof` command line tool: a registry of subcommands, one module each (as ros2cli's verbs).

Each subcommand module in `arm2dof_mpc.commands` parses its arguments, calls library
functions and prints; the library never parses arguments or prints. To add a subcommand,
give its module a module-level

    COMMAND = Command('name', 'one-line help', add_arguments, run)

(`add_arguments(parser)` declares its arguments, `run(args) -> int` returns the exit status)
and add one line naming that module to `REGISTRY`. Errors a user can fix (a bad parameter
file or value, a missing file, an unwritable output folder) are raised as `Arm2dofError`
(e.g. `ConfigError`) or `OSError`; `main` prints them as ONE line
`arm2dof: error: <message>` on stderr and exits 2, never with a traceback.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import importlib
import os
import sys
from typing import Any, Callable, Sequence

from arm2dof_mpc.errors import Arm2dofError

__all__ = ['Command', 'REGISTRY', 'main', 'build_parser', 'load_config', 'add_set_argument',
           'EXIT_USAGE']

PROG = 'arm2dof'
EXIT_USAGE = 2                      # user error (bad input), as argparse does

# One line per module that provides a subcommand (its COMMAND), in --help order.
REGISTRY: tuple[str, ...] = (
    'arm2dof_mpc.commands.open_loop',   # open-loop
    'arm2dof_mpc.commands.simulate',    # simulate
    'arm2dof_mpc.commands.record',      # record
    'arm2dof_mpc.commands.demo',        # demo
    'arm2dof_mpc.commands.plot',        # plot
    'arm2dof_mpc.commands.sweep',       # sweep
    'arm2dof_mpc.commands.identify',    # identify
)


@dataclass(frozen=True)
class Command:
    """One subcommand: name, one-line help, argument declaration and the action."""

    name: str
    help: str  # noqa: A003 (argparse's name for it)
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


class UsageError(Exception):
    """A command line that argparse rejects (message without usage text)."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser that reports a bad command line as one line (see `main`)."""

    def error(self, message: str) -> None:  # noqa: D102 (argparse API)
        raise UsageError(f'{message} (see {self.prog} --help)')


def _load(registry: Sequence[str]) -> tuple[list[Command], dict[str, str]]:
    """Import the registry's modules; those that fail are reported, not fatal."""
    commands, unavailable = [], {}
    for name in registry:
        try:
            mod = importlib.import_module(name)
        except ImportError as exc:  # e.g. rclpy missing: the other subcommands still work
            unavailable[name] = str(exc)
            continue
        cmd = getattr(mod, 'COMMAND', None)
        if not isinstance(cmd, Command):
            raise TypeError(f'{name}.COMMAND must be an arm2dof_mpc.commands.cli.Command')
        commands.append(cmd)
    return commands, unavailable


def build_parser(commands: Sequence[Command], unavailable: dict[str, str] | None = None
                 ) -> argparse.ArgumentParser:
    """Build the top-level parser with one subparser per command."""
    epilog = None
    if unavailable:
        epilog = 'unavailable here: ' + '; '.join(f'{m} ({e})' for m, e in unavailable.items())
    parser = _Parser(prog=PROG, description='Two-link arm swing-up by nonlinear MPC past two '
                     'round objects (paper: "Stabilization of a 2DOF Robot Arm").',
                     epilog=epilog)
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', parser_class=_Parser)
    sub.required = True
    for cmd in commands:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _one_line(text: str) -> str:
    return ' '.join(str(text).split())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `arm2dof` console script; returns the exit status."""
    os.environ.setdefault('MPLBACKEND', 'Agg')
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ['record']:
        # before the heavy imports: a signal from here until the bag folder is made ends the
        # recorder at once with status 0 (nothing to close yet); after that it only sets
        # the flag that the recorder checks, so a signal at any moment ends with a closed bag
        from arm2dof_mpc.ros.stop_flag import install_stop_handlers
        install_stop_handlers(exit_at_once=True)
    try:
        commands, unavailable = _load(REGISTRY)
        parser = build_parser(commands, unavailable)
        args = parser.parse_args(argv)
        return int(args._run(args))
    except UsageError as exc:
        msg = str(exc)
        for mod, err in unavailable.items():
            msg += f'; {mod} is unavailable here ({err})'
        return _fail(msg)
    except (Arm2dofError, OSError) as exc:
        return _fail(_os_message(exc) if isinstance(exc, OSError)
                     and not isinstance(exc, Arm2dofError) else str(exc))
    except KeyboardInterrupt:
        return _fail('interrupted', 130)


def add_set_argument(parser: argparse.ArgumentParser) -> None:
    """Declare `--set KEY=VALUE` (repeatable): one parameter over the parameter file."""
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='a parameter over the file (repeatable), the value in YAML, e.g. '
                             '--set plant.m2=1.2 --set horizon=30 --set q_diag=[1e3,1e3,1,1]')


def load_config(path: str | os.PathLike, sets: Sequence[str] = ()) -> Any:
    """
    Load the settings of a parameter file and `--set KEY=VALUE` options over it.

    Says on stderr when neither sets any parameter; a bad key or value is a ConfigError
    naming the parameter and its allowed range.
    """
    from arm2dof_mpc.config import load_parameter_file, Settings
    from arm2dof_mpc.runs.overrides import overrides

    values = load_parameter_file(path)
    changes = overrides(sets)
    if not values and not changes:
        print(f'{PROG}: note: {path} sets no parameter: every parameter has its default',
              file=sys.stderr)
    values.update(changes)
    source = f'{path} with --set {" ".join(sets)}' if sets else str(path)
    return Settings.from_dict(values, source=source)


def _fail(message: str, status: int = EXIT_USAGE) -> int:
    print(f'{PROG}: error: {_one_line(message)}', file=sys.stderr)
    return status


def _os_message(exc: OSError) -> str:
    what = exc.strerror or type(exc).__name__
    return f'{exc.filename}: {what}' if exc.filename else f'{what}: {exc}'


if __name__ == '__main__':
    # `python -m arm2dof_mpc.commands.cli`: the imported module's main, not this __main__
    # copy, whose Command class differs from the one the subcommand modules import
    from arm2dof_mpc.commands.cli import main as _main
    sys.exit(_main())
