# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
Monte-Carlo and parameter sweeps of the closed loop (`simulate`), resumable, on any executor.

A sweep is the product of the swept values (`cases`) times the seeds. Every run is one
`simulate` with `deterministic: true` (solves limited by iterations, not wall time), so a
row depends only on its case and seed: not on the number of workers, the machine or its
load. The runs go through a `concurrent.futures.Executor` (a local process pool, or a Dask
cluster's executor); each finished run is appended to `results.csv` at once, so an
interrupted sweep keeps its rows and a re-run does only the missing ones.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
import itertools
import json
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from arm2dof_mpc.config import Settings
from arm2dof_mpc.errors import ConfigError
from arm2dof_mpc.runs.overrides import parse_set
import numpy as np

__all__ = ['SweepPlan', 'parse_set', 'parse_seeds', 'plan_sweep', 'run_case', 'run_sweep',
           'read_results', 'case_table', 'wilson', 'TIMING_COLUMNS', 'RESULTS', 'REPORT', 'PLAN',
           'STARTS', 'RMS_LIMIT', 'REACH_LIMIT', 'case_cells', 'format_rate', 'format_value',
           'REPORT_COLUMNS', 'write_report', 'table_head', 'table_row']

RESULTS = 'results.csv'
REPORT = 'report.md'
PLAN = 'sweep.json'
STARTS = ('hanging', 'target')
RMS_LIMIT = 0.15     # [rad] a run holds "well" below this holding RMS
REACH_LIMIT = 3.0    # [s] a "fast" swing-up reaches the target within this
# wall-time figures: the only columns of a row that depend on the machine
TIMING_COLUMNS = ('solve_ms_median', 'solve_ms_p95', 'solve_ms_max', 'deadline_misses',
                  'feedback_ms_median', 'feedback_ms_p99', 'feedback_ms_max',
                  'preparation_ms_median', 'preparation_ms_p95', 'preparation_ms_max',
                  'preparation_overruns')
_CONTROLLERS: dict[str, Any] = {}  # per worker process: the controller of the last cases


# ---------------------------------------------------------------------------
# the plan: cases x seeds
# ---------------------------------------------------------------------------

def parse_seeds(text: str) -> list[int]:
    """Parse `A..B` (inclusive) or a single seed `A`."""
    lo, sep, hi = text.partition('..')
    try:
        a, b = int(lo), int(hi) if sep else int(lo)
    except ValueError:
        raise ConfigError(f'--seeds {text!r}: expected A..B (integers, A <= B)') from None
    if a < 0 or b < a:
        raise ConfigError(f'--seeds {text!r}: expected 0 <= A <= B')
    return list(range(a, b + 1))


@dataclass
class SweepPlan:
    """What a sweep runs: the base parameters, the swept axes, the seeds, the protocol."""

    base: dict[str, Any]                    # the parameter file's values (ROS names)
    axes: list[tuple[tuple[str, ...], list[tuple[Any, ...]]]]   # from parse_set
    seeds: list[int]
    start: str = 'hanging'                   # 'hanging' (swing-up) or 'target' (holding)
    duration: float = 10.0                   # [s] of each run
    config: str | None = None
    cases: list[dict[str, Any]] = field(default_factory=list)

    @property
    def swept(self) -> list[str]:
        """Return the swept parameter names, in the order given."""
        return [k for keys, _ in self.axes for k in keys]

    def settings(self, case: Mapping[str, Any]) -> Settings:
        """Return the settings of one case: the file, the protocol's start, the case's values."""
        values = dict(self.base)
        values['deterministic'] = True
        if self.start == 'target':
            values['initial_state'] = list(values.get('target', Settings().problem.target))
        values.update(case)
        return Settings.from_dict(values, source='sweep case')

    def runs(self) -> list[tuple[int, dict[str, Any], int]]:
        """Return every run (case index, case, seed), cases outer, seeds inner."""
        return [(i, case, seed) for i, case in enumerate(self.cases) for seed in self.seeds]

    def to_json(self) -> dict[str, Any]:
        return {'config': self.config, 'base': self.base, 'start': self.start,
                'duration': self.duration, 'seeds': [self.seeds[0], self.seeds[-1]],
                'axes': [[list(k), [list(v) for v in vals]] for k, vals in self.axes]}


def plan_sweep(base: Mapping[str, Any], sets: Sequence[str], seeds: str, start: str = 'hanging',
               duration: float = 10.0, config: str | None = None) -> SweepPlan:
    """Build and check the plan: every case's settings validate before anything runs."""
    if start not in STARTS:
        raise ConfigError(f'--start {start!r}: one of {", ".join(STARTS)}')
    if not (duration > 0 and math.isfinite(duration)):
        raise ConfigError(f'--duration = {duration}: must be a number > 0 [s]')
    axes = [parse_set(s) for s in sets]
    swept = [k for keys, _ in axes for k in keys]
    dup = sorted({k for k in swept if swept.count(k) > 1})
    if dup:
        raise ConfigError(f'--set {dup[0]}: swept twice')
    plan = SweepPlan(dict(base), axes, parse_seeds(seeds), start, float(duration), config)
    for combo in itertools.product(*[vals for _, vals in axes]):
        case = {}
        for (keys, _), vals in zip(axes, combo):
            case.update(zip(keys, vals))
        plan.cases.append(case)
        plan.settings(case)  # raises ConfigError naming the bad combination
    if not plan.cases:
        plan.cases.append({})
    return plan


# ---------------------------------------------------------------------------
# one run (in a worker)
# ---------------------------------------------------------------------------

def run_case(values: dict[str, Any], seed: int, duration: float) -> dict[str, Any]:
    """
    Simulate one run (any process): the summary keys of `simulate`, flattened for a CSV row.

    The controller of a case is built once per worker and reused for its seeds (it is reset
    between runs, which gives the same rows as a new controller: tested).
    """
    from arm2dof_mpc.control.mpc.controller import MpcController
    from arm2dof_mpc.runs.simulation import simulate

    settings = Settings.from_dict(values, source='sweep case')
    key = json.dumps(values, sort_keys=True)
    ctrl = _CONTROLLERS.get(key)
    if ctrl is None:
        _CONTROLLERS.clear()  # one case at a time per worker: memory stays flat
        ctrl = _CONTROLLERS[key] = MpcController(settings)
    res = simulate(settings, seed, duration, controller=ctrl)
    return {k: _cell(v) for k, v in res.summary.items()}


def _cell(v: Any) -> Any:
    """Return a value as one CSV cell (lists as JSON)."""
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    if isinstance(v, np.generic):
        return v.item()
    return v


# ---------------------------------------------------------------------------
# the sweep
# ---------------------------------------------------------------------------

def read_results(out: Path) -> list[dict[str, str]]:
    """Return the rows of results.csv (empty when there is none)."""
    path = Path(out) / RESULTS
    if not path.is_file():
        return []
    with open(path, newline='') as fh:
        return list(csv.DictReader(fh))


def _key(case_index: int, seed: int) -> tuple[int, int]:
    return case_index, seed


def run_sweep(plan: SweepPlan, out: Path, executor: Any,
              progress: Callable[[int, int, float], None] | None = None) -> dict[str, Any]:
    """
    Run every missing (case, seed) of the plan through `executor`; append rows as they end.

    `out` holds sweep.json (the plan: a different plan in the same folder is refused),
    results.csv and, at the end (also after an interruption), report.md and the figure.
    `progress(done, total, seconds per run)` is called after each finished run.
    """
    import time
    from concurrent.futures import as_completed

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = plan.to_json()
    plan_path = out / PLAN
    if plan_path.exists():
        old = json.loads(plan_path.read_text())
        if old != meta:
            raise ConfigError(f'{out} holds a different sweep ({PLAN} differs); choose a new '
                              '--out, or --force to start it over')
    else:
        plan_path.write_text(json.dumps(meta, indent=2) + '\n')
    done = {(int(r['case']), int(r['seed'])) for r in read_results(out)}
    todo = [(i, case, seed) for i, case, seed in plan.runs() if (i, seed) not in done]
    total = len(plan.runs())
    t0 = time.monotonic()
    writer = _RowWriter(out / RESULTS, plan)
    futures = {}
    interrupted = False
    try:
        for i, case, seed in todo:
            values = plan.settings(case).to_dict()
            futures[executor.submit(run_case, values, seed, plan.duration)] = (i, case, seed)
        finished = 0
        for fut in as_completed(futures):
            i, case, seed = futures[fut]
            writer.write(i, case, seed, fut.result())
            finished += 1
            if progress is not None:
                progress(len(done) + finished, total, (time.monotonic() - t0) / finished)
    except KeyboardInterrupt:
        interrupted = True
        for fut in futures:
            fut.cancel()
    finally:
        writer.close()
    rows = read_results(out)
    write_report(plan, rows, out)
    return {'runs': total, 'done': len(rows), 'interrupted': interrupted,
            'results': out / RESULTS, 'report': out / REPORT}


class _RowWriter:
    """Append rows to results.csv: the header once, each row flushed at once."""

    def __init__(self, path: Path, plan: SweepPlan) -> None:
        self.path = path
        self.plan = plan
        self.fh = None
        self.fields: list[str] | None = None
        if path.is_file() and path.stat().st_size:
            with open(path, newline='') as fh:
                self.fields = next(csv.reader(fh))

    def write(self, case_index: int, case: Mapping[str, Any], seed: int,
              row: Mapping[str, Any]) -> None:
        full = {'case': case_index, 'seed': seed, 'start': self.plan.start}
        full.update({k: _cell(v) for k, v in case.items()})
        full.update(row)
        if self.fields is None:
            self.fields = list(full)
        if self.fh is None:
            new = not self.path.is_file() or not self.path.stat().st_size
            self.fh = open(self.path, 'a', newline='')
            self.csv = csv.DictWriter(self.fh, self.fields, extrasaction='ignore')
            if new:
                self.csv.writeheader()
        self.csv.writerow({k: ('' if full.get(k) is None else full.get(k))
                           for k in self.fields})
        self.fh.flush()

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()
            self.fh = None


# ---------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------

def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Return the binomial 95 % interval of k successes in n (Wilson score)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    # the interval holds p itself (at k = 0 or n rounding can put a bound a hair beyond it)
    return min(p, max(0.0, mid - half)), max(p, min(1.0, mid + half))


def _num(v: Any) -> float:
    try:
        return float(v) if v not in (None, '') else math.nan
    except (TypeError, ValueError):
        return math.nan


def _true(v: Any) -> bool:
    return str(v).strip().lower() in ('true', '1')


def case_table(plan: SweepPlan, rows: Iterable[Mapping[str, str]]) -> list[dict[str, Any]]:
    """Return per case: counts, rates with intervals and the distributions of the report."""
    by_case: dict[int, list] = {}
    for r in rows:
        by_case.setdefault(int(r['case']), []).append(r)
    table = []
    for i, case in enumerate(plan.cases):
        rs = by_case.get(i, [])
        n = len(rs)
        reach = np.array([_num(r['reach_time_s']) for r in rs])
        rms = np.array([_num(r['rms_error_after_reach_rad']) for r in rs])
        falls = np.array([_num(r['falls']) for r in rs])

        def rate(flags) -> tuple[int, float, float, float]:
            k = int(np.sum(flags))
            lo, hi = wilson(k, n)
            return k, (k / n if n else math.nan), lo, hi

        clear = np.array([_num(r['min_clearance_m']) for r in rs])
        omega = np.array([_num(r['max_abs_omega']) for r in rs])
        tau = np.array([_num(r.get('max_abs_tau')) for r in rs])
        table.append({
            'case': i, 'values': case, 'n': n,
            'success': rate([_true(r['success']) for r in rs]),
            'reach_fast': rate(np.nan_to_num(reach, nan=np.inf) <= REACH_LIMIT),
            'falls': rate(np.nan_to_num(falls, nan=0) > 0),
            'rms_high': rate(np.nan_to_num(rms, nan=np.inf) > RMS_LIMIT),
            'held': rate([_true(r['held']) for r in rs]),
            'rms_median': _stat(rms, 50), 'rms_p95': _stat(rms, 95),
            'reach_median': _stat(reach, 50), 'reach_max': _stat(reach, 100),
            'clearance_min': _stat(clear, 0), 'clearance_negative': int(np.sum(clear < 0)),
            'omega_median': _stat(omega, 50), 'omega_p95': _stat(omega, 95),
            'omega_max': _stat(omega, 100),
            'omega_excess': _mean(rs, 'omega_excess_share'),
            'box_mean': _mean(rs, 'time_in_box'),
            'tau_max': _stat(tau, 100), 'saturation': _mean(rs, 'torque_saturation'),
            'solve_median': _stat(np.array([_num(r.get('solve_ms_median')) for r in rs]), 50),
            'solve_p95': _stat(np.array([_num(r.get('solve_ms_p95')) for r in rs]), 50),
            'solve_max': _stat(np.array([_num(r.get('solve_ms_max')) for r in rs]), 100),
            'fallbacks': int(np.nansum([_num(r.get('fallbacks')) for r in rs])),
        })
    return table


def _stat(a: np.ndarray, q: float) -> float:
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else math.nan


def _mean(rows: Sequence[Mapping[str, str]], key: str) -> float:
    a = np.array([_num(r.get(key)) for r in rows])
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


def format_rate(rate: tuple) -> str:
    """Format a rate (k, share, lo, hi) with its 95 % interval: 'p % [lo, hi]' ('-': none)."""
    k, p, lo, hi = rate
    if not math.isfinite(p):
        return '-'
    return f'{100 * p:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]'


def format_value(v: float, fmt: str = '.3f') -> str:
    """Format a number, or '-' when there is none."""
    return format(v, fmt) if math.isfinite(v) else '-'


def case_cells(row: Mapping[str, Any]) -> dict[str, str]:
    """Return the report's cells of one case_table() row by column name (REPORT_COLUMNS)."""
    f = format_value
    return {
        'runs': str(row['n']), 'success': format_rate(row['success']),
        'reach_fast': format_rate(row['reach_fast']), 'falls': format_rate(row['falls']),
        'rms_high': format_rate(row['rms_high']),
        'rms': f'{f(row["rms_median"])} / {f(row["rms_p95"])}',
        'clearance': f'{f(row["clearance_min"])} ({row["clearance_negative"]})',
        'omega': (f'{f(row["omega_median"], ".2f")} / {f(row["omega_p95"], ".2f")} / '
                  f'{f(row["omega_max"], ".2f")}'),
        'omega_excess': f'{f(100 * row["omega_excess"], ".1f")} %',
        'tau_max': f(row['tau_max'], '.2f'),
        'saturation': f'{f(100 * row["saturation"], ".1f")} %',
        'solve': (f'{f(row["solve_median"], ".2f")} / {f(row["solve_p95"], ".2f")} / '
                  f'{f(row["solve_max"], ".1f")}'),
        'fallbacks': str(row['fallbacks']),
    }


def table_row(cells: Iterable[str]) -> str:
    """Return one row of a Markdown table."""
    return '| ' + ' | '.join(cells) + ' |'


def table_head(columns: Sequence[str]) -> str:
    """Return the heading row of a Markdown table and its rule (two lines)."""
    return table_row(columns) + '\n|' + '---|' * len(columns)


# the report's columns after the case and the swept values: name in case_cells -> heading
REPORT_COLUMNS = {
    'runs': 'runs', 'success': 'success', 'reach_fast': f'reach <= {REACH_LIMIT:g} s',
    'falls': 'falls', 'rms_high': f'RMS > {RMS_LIMIT:g}', 'rms': 'RMS median / p95',
    'clearance': 'min clearance (runs < 0)', 'omega': '|omega| max median / p95 / max',
    'omega_excess': 'omega excess', 'tau_max': '|tau| max', 'saturation': 'at torque limit',
    'solve': 'solve ms median / p95 / max', 'fallbacks': 'fallbacks',
}


def write_report(plan: SweepPlan, rows: Sequence[Mapping[str, str]], out: Path) -> Path:
    """Write report.md (one row per case, rates with 95 % intervals) and rates.png."""
    table = case_table(plan, rows)
    swept = plan.swept
    head = ['case', *swept, *REPORT_COLUMNS.values()]
    lines = [f'# Sweep: {plan.start} runs of {plan.duration:g} s, seeds {plan.seeds[0]}..'
             f'{plan.seeds[-1]}', '',
             f'Config `{plan.config}`; every run `deterministic: true` (solves limited by '
             'iterations, not wall time). Rates are shares of runs with binomial 95 % '
             f'(Wilson) intervals; a fall: an angle error beyond 0.5 rad after the first reach.',
             '', table_head(head)]
    for row in table:
        vals = [str(row['values'].get(k, '')) for k in swept]
        cells = case_cells(row)
        lines.append(table_row([str(row['case']), *vals, *(cells[k] for k in REPORT_COLUMNS)]))
    path = Path(out) / REPORT
    path.write_text('\n'.join(lines) + '\n')
    if swept and any(row['n'] for row in table):
        plot_rates(plan, table, Path(out) / 'rates.png')
    return path


def plot_rates(plan: SweepPlan, table: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Plot the rates against each swept value with their 95 % intervals (a panel per key)."""
    from arm2dof_mpc.runs.plotting import pyplot

    plt = pyplot()
    keys = plan.swept
    fig, axes = plt.subplots(1, len(keys), figsize=(5.0 * len(keys), 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys):
        labels = sorted({json.dumps(r['values'].get(key)) for r in table},
                        key=lambda s: [r['values'].get(key) for r in table].index(json.loads(s)))
        x = np.arange(len(labels))
        for name, what in (('falls', 'falls'), ('rms_high', f'RMS > {RMS_LIMIT:g} rad'),
                           ('reach_fast', f'reach <= {REACH_LIMIT:g} s'),
                           ('success', 'reached')):
            k_tot, n_tot = np.zeros(len(x)), np.zeros(len(x))
            for r in table:  # pooled over the other swept keys
                j = labels.index(json.dumps(r['values'].get(key)))
                k_tot[j] += r[name][0]
                n_tot[j] += r['n']
            p = np.where(n_tot > 0, k_tot / np.maximum(n_tot, 1), np.nan)
            ci = np.array([wilson(int(k), int(n)) for k, n in zip(k_tot, n_tot)])
            yerr = [100 * np.clip(p - ci[:, 0], 0, None), 100 * np.clip(ci[:, 1] - p, 0, None)]
            ax.errorbar(x, 100 * p, yerr=yerr,
                        marker='o', capsize=3, label=what)
        ax.set_xticks(x, [json.loads(s) if not s.startswith('[') else s for s in labels],
                      rotation=20)
        ax.set_xlabel(key)
        ax.set_ylabel('runs [%]')
        ax.set_ylim(-2, 102)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f'{plan.start} runs, seeds {plan.seeds[0]}..{plan.seeds[-1]} (95 % intervals)',
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
