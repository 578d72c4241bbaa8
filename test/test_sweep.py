# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""`arm2dof sweep`: cases x seeds, the same rows on any executor, resumable, clear refusals."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
import multiprocessing
from pathlib import Path

from arm2dof_mpc.config import load_parameter_file
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.sweep import (parse_set, plan_sweep, read_results, run_case, run_sweep,
                                    TIMING_COLUMNS, wilson)
from conftest import CONFIG
import pytest

SMALL = {'sets': ['r_diag=[0.01,0.01],[1,1]'], 'seeds': '3..4', 'start': 'target',
         'duration': 1.5}


def _plan(**kw):
    args = dict(SMALL, **kw)
    return plan_sweep(load_parameter_file(CONFIG / 'default.yaml'), args['sets'],
                      args['seeds'], args['start'], args['duration'], config='default.yaml')


def _rows(out: Path) -> list[dict]:
    """Return the rows without the wall-time columns, in (case, seed) order."""
    rows = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in read_results(out)]
    return sorted(rows, key=lambda r: (int(r['case']), int(r['seed'])))


def _pool(n: int) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context('spawn'))


@pytest.fixture(scope='module')
def one_worker(tmp_path_factory):
    """Run the small sweep with one local worker process."""
    out = tmp_path_factory.mktemp('one')
    with _pool(1) as pool:
        run_sweep(_plan(), out, pool)
    return out


@pytest.mark.slow
def test_rows_do_not_depend_on_the_workers(one_worker, tmp_path):
    """One worker or two: identical rows (the controller is reused across seeds or not)."""
    with _pool(2) as pool:
        res = run_sweep(_plan(), tmp_path, pool)
    assert res['done'] == 4 and not res['interrupted']
    assert _rows(tmp_path) == _rows(one_worker)
    assert len({r['rms_error_after_reach_rad'] for r in _rows(tmp_path)}) == 4


@pytest.mark.slow
def test_dask_cluster_gives_the_same_rows(one_worker, tmp_path):
    """--scheduler: the runs through a Dask LocalCluster's executor, the same rows."""
    # optional: dask has no rosdep key, so a workspace built from package.xml lacks it
    distributed = pytest.importorskip(
        'dask.distributed', reason='dask.distributed not installed (optional: arm2dof sweep '
        '--scheduler; pip install "dask[distributed]")')
    from arm2dof_mpc.commands.sweep import executor_for

    # dashboard off; the scheduler's bare HTTP server (health checks) on a free loopback port
    # (dashboard_address None would still bind the default 8787, clashing with another run)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  host='127.0.0.1', dashboard_address='127.0.0.1:0',
                                  scheduler_kwargs={'dashboard': False}) as cluster:
        with executor_for(None, cluster.scheduler_address) as executor:
            run_sweep(_plan(), tmp_path, executor)
    assert _rows(tmp_path) == _rows(one_worker)


@pytest.mark.slow
def test_interrupted_sweep_resumes_with_only_the_missing_runs(one_worker, tmp_path):
    """Ctrl-C after two runs keeps a valid partial result; the re-run does the other two."""
    def stop_after_two(done, total, per_run):
        if done == 2:
            raise KeyboardInterrupt

    with ThreadPoolExecutor(max_workers=1) as pool:
        res = run_sweep(_plan(), tmp_path, pool, progress=stop_after_two)
    assert res['interrupted'] and res['done'] == 2
    assert len(read_results(tmp_path)) == 2 and (tmp_path / 'report.md').is_file()
    submitted = []

    class Counting(ThreadPoolExecutor):

        def submit(self, fn, *args, **kwargs):
            submitted.append(args[1])
            return super().submit(fn, *args, **kwargs)

    with Counting(max_workers=1) as pool:
        res = run_sweep(_plan(), tmp_path, pool)
    assert len(submitted) == 2 and res['done'] == 4 and not res['interrupted']
    assert _rows(tmp_path) == _rows(one_worker)
    with pytest.raises(ConfigError, match='different sweep'):
        run_sweep(_plan(seeds='3..5'), tmp_path, pool)


@pytest.mark.slow
def test_reused_controller_gives_the_rows_of_a_new_one():
    """A worker's controller, reused for the next seed, behaves as a freshly built one."""
    values = _plan().settings({'r_diag': [1.0, 1.0]}).to_dict()
    first = run_case(values, 3, 1.0)
    again = run_case(values, 4, 1.0)           # the same controller, reset
    from arm2dof_mpc.runs import sweep
    sweep._CONTROLLERS.clear()
    fresh = run_case(values, 4, 1.0)
    strip = (lambda r: {k: v for k, v in r.items() if k not in TIMING_COLUMNS})
    assert strip(again) == strip(fresh) and strip(first) != strip(fresh)


@pytest.mark.parametrize('option, needle', [
    ('r_dig=[1,1]', '--set r_dig: unknown parameter'),
    ('r_diag=[1,1],[2]', 'r_diag = [2.0]: has 1 elements, needs 2'),
    ('horizon=20,x', "horizon = 'x': not an integer"),
    ('rate_hz+dt=[20,0.05],[50]', 'each value must be a list of 2'),
])
def test_bad_set_gives_one_line_and_exit_2(cli, tmp_path, option, needle):
    """A bad --set key or value: one line naming it, exit status 2, nothing written."""
    out = cli('sweep', '--config', CONFIG / 'default.yaml', '--seeds', '0..1', '--set', option,
              '--out', tmp_path / 's')
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr
    assert not (tmp_path / 's').exists()


def test_parse_set_linked_keys_and_wilson():
    """K1+K2 sweeps values together; the Wilson interval brackets the rate."""
    keys, values = parse_set('rate_hz+dt+horizon=[20,0.05,40],[50,0.02,100]')
    assert keys == ('rate_hz', 'dt', 'horizon') and values[1] == (50.0, 0.02, 100)
    lo, hi = wilson(7, 100)
    assert lo < 0.07 < hi and 0.02 < lo and hi < 0.15
    assert wilson(0, 200)[0] == 0.0 and wilson(0, 200)[1] < 0.02
    # 0 % and 100 % rates: the interval holds the rate exactly (rates.png draws p - lo >= 0)
    for n in range(1, 300):
        for k in (0, n):
            lo, hi = wilson(k, n)
            assert lo <= k / n <= hi, (k, n, lo, hi)
