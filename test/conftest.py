# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""Shared test fixtures."""

import os
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'
# arm2dof_tools (the fault harness, the README generator) is development tooling next to the
# package, not installed with it; appended, so that an installed arm2dof_mpc still comes first
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))


@pytest.fixture
def default_config():
    """Path of the far-object parameter file."""
    return CONFIG / 'default.yaml'


@pytest.fixture
def near_config():
    """Path of the near-object parameter file."""
    return CONFIG / 'near_obstacles.yaml'


def venv_bin(name: str) -> str:
    """Path of an installed executable of the package, found as `ros2 run` finds it."""
    from arm2dof_mpc.ros.processes import script

    return script(name)


os.environ.setdefault('MPLBACKEND', 'Agg')


@pytest.fixture
def cli(capfd, monkeypatch):
    """`arm2dof ARGS` as `cli.main(ARGS)` in this process: a CompletedProcess of its output."""
    from arm2dof_mpc.commands import cli as cli_module

    monkeypatch.chdir(ROOT)  # relative paths from the repository, as test_cli.arm2dof runs

    def run(*args) -> subprocess.CompletedProcess:
        argv = [str(a) for a in args]
        capfd.readouterr()  # what came before is not this command's
        try:
            code = cli_module.main(argv)
        except SystemExit as exc:  # argparse's --help
            code = exc.code
        out, err = capfd.readouterr()
        return subprocess.CompletedProcess(['arm2dof', *argv], code, out, err)

    return run


# markers: `pytest -m "not ros and not slow"` runs the library tests alone (README)
MARKERS = {
    'ros': 'starts ROS 2 processes (sim_node, mpc_node, arm2dof record / demo) on a private '
           'DDS domain',
    # a few seconds: with the ~10 s of the first plan the rest took 3:17 on this 2-core
    # machine; marked from 3-5 s on it takes about 1.5 min
    'slow': 'takes more than a few seconds (an MPC built and run, a solve through the '
            'command line, the linters)',
}
# pytest-xdist, when installed (requirements.txt; package.xml's python3-pytest-xdist): this
# many worker processes unless the command line says (`-n 0`: the suite in one process).
# Three on a 2-core machine: one runs the real-time unit (its ROS processes mostly wait for
# the clock), two the rest, at a lower CPU priority (NICE) than the real-time tests' processes
WORKERS = os.environ.get('ARM2DOF_TEST_WORKERS', '3')
NICE = 5  # added to a worker's niceness at its first test outside the real-time unit
# the tests that swing the arm up in real time on ROS processes, per file (None: all of it;
# else the names of its tests that do NOT): one work unit, so that at most one of them runs
# at a time; every other file is a work unit of its own (its module fixtures built once)
REALTIME = {
    'test_demo.py': None,
    # not: the recorder's cases (sim_node alone, no control); the solvers that fail every
    # time (they assert the fallbacks, not a swing-up)
    'test_faults.py': ('test_recorder_', 'test_solver_failures_'),
}
CONVERGED = ('Solve_Succeeded', 'Solved_To_Acceptable_Level')  # IPOPT statuses of a solution
_RUNNING: list = [None]  # the test item being set up, run or torn down
_NICED: list = []         # [True] once this worker runs at the lower priority


def work_unit(nodeid: str) -> str:
    """Name the work unit of a test: 'realtime', or its file."""
    path, _, name = nodeid.partition('::')
    file = path.rsplit('/', 1)[-1]
    if file in REALTIME and not name.startswith(REALTIME[file] or ('\0',)):
        return 'realtime'
    return path


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config):
    """Run the suite on WORKERS xdist workers in work units (work_unit), unless told otherwise."""
    if os.environ.get('PYTEST_XDIST_WORKER') or not config.pluginmanager.hasplugin('xdist'):
        return  # a worker itself, or no xdist (a bare `colcon test`): one process
    opt = config.option
    # (pytest-cov chose its mode before this hook: with --cov, `-n N` on the command line)
    if (opt.numprocesses is None and not opt.tx and not opt.usepdb and not opt.collectonly
            and opt.dist == 'no' and not getattr(opt, 'cov_source', None)):
        opt.numprocesses = 'auto' if WORKERS == 'auto' else int(WORKERS)
    if opt.numprocesses and opt.dist == 'no':
        opt.dist = 'loadgroup'  # `-n N` alone would be --dist load: no work units


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    """Under --dist loadgroup: scope scheduling by work_unit, the real-time unit first."""
    if config.getvalue('dist') != 'loadgroup':
        return None
    from collections import OrderedDict

    from xdist.scheduler import LoadScopeScheduling

    class RealtimeFirst(OrderedDict):
        """The scheduler's queue of work units: the real-time one (the longest) at its head."""

        def __setitem__(self, key, value):
            super().__setitem__(key, value)
            if key == 'realtime':
                self.move_to_end(key, last=False)

    class WorkUnits(LoadScopeScheduling):
        """Whole work units to a worker (xdist's documented way: its _split_scope)."""

        def __init__(self, config, log=None):
            super().__init__(config, log)
            self.workqueue = RealtimeFirst()

        def _split_scope(self, nodeid: str) -> str:
            return work_unit(nodeid)

    return WorkUnits(config, log)


def pytest_configure(config):
    """Register the markers; silence a third-party warning (lark, imported by the ROS wheels)."""
    for name, doc in MARKERS.items():
        config.addinivalue_line('markers', f'{name}: {doc}')
    config.addinivalue_line(
        'filterwarnings', 'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')
    _refuse_processes_outside_ros_tests()


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Note the test whose fixtures and body run now; lower a worker's priority (NICE)."""
    _RUNNING[0] = item
    if (os.environ.get('PYTEST_XDIST_WORKER') and not _NICED
            and work_unit(item.nodeid) != 'realtime'):
        # for good: the real-time unit is one work unit, done by then if this worker had it;
        # the ROS processes the other tests start inherit it (nothing real-time among them)
        os.nice(NICE)
        _NICED.append(True)


def _refuse_processes_outside_ros_tests() -> None:
    """Make a ROS child process started by a test without the `ros` marker an error."""
    from arm2dof_mpc.ros import processes

    init = processes.ChildProcess.__init__

    def checked(self, name, argv, *args, **kwargs):
        item = _RUNNING[0]
        if item is not None and item.get_closest_marker('ros') is None:
            raise RuntimeError(f'{item.nodeid} starts {name} ({argv[0]}) but is not marked '
                               '@pytest.mark.ros')
        init(self, name, argv, *args, **kwargs)

    processes.ChildProcess.__init__ = checked
