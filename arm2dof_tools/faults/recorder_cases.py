# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
The recorder's cases: a stop signal at any moment of its life, output paths it must refuse.

They judge the bag and the recorder's exit, not the arm: no `Case` skeleton here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
import signal
import time
from typing import Callable, Mapping

from arm2dof_mpc.ros.processes import ChildProcess, script
from arm2dof_mpc.ros.recorder import parse_counts, READY_LINE
from arm2dof_tools.faults.cases import CaseResult
from arm2dof_tools.faults.system import bag_state, FaultSystem, STOP_TIMEOUT

__all__ = ['recorder_signal_case', 'SignalledStart', 'signal_recorder_start',
           'recorder_path_cases', 'recorder_path_case']


def recorder_signal_case(system: FaultSystem, delay: float, sig: int) -> CaseResult:
    """Start a recorder next to the running nodes, send sig after `delay` s; judge the bag."""
    name = f'bag-{signal.Signals(sig).name}-{delay:g}s'
    child = system.start_recorder(name, wait=False)
    time.sleep(delay)  # the moment of the signal is what the case varies
    t0 = time.monotonic()
    code = system.stop_recorder(sig)
    res = CaseResult(f'recorder {signal.Signals(sig).name} after {delay:g} s',
                     f'{signal.Signals(sig).name} to the recorder', 1, window=(t0, t0))
    readable, found, counts = bag_state(system.bag)
    printed = parse_counts(child.output())
    match = not counts or printed == counts
    res.did = f'exit {code}, bag {found}' + ('' if match else f'; printed {printed}')
    res.ok = readable and match and code == 0
    res.lost = 0 if match else sum(abs(printed.get(t, 0) - n) for t, n in counts.items())
    if not res.ok:
        res.notes.append(found)
    return res


@dataclass
class SignalledStart:
    """One start of `arm2dof record` stopped by a signal `delay` s after it was started."""

    delay: float                 # [s] start to signal
    sig: int
    sigint_ignored: bool         # started from a launcher that ignores SIGINT
    code: int | None             # exit status (None: still running at the hard timeout)
    ended_s: float | None        # [s] signal to exit (None: it did not end)
    reached: str                 # how far it got: 'no bag', 'bag' (created), 'ready'
    bag_ok: bool                 # no bag folder, or one that opens with metadata.yaml
    bag: str                     # what was found
    printed: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        """One line for a report."""
        end = 'DID NOT END' if self.ended_s is None else f'ended {self.ended_s * 1e3:6.0f} ms'
        ign = ' (SIGINT ignored by the launcher)' if self.sigint_ignored else ''
        return (f'{signal.Signals(self.sig).name:<7} after {self.delay * 1e3:5.0f} ms{ign}: '
                f'{end} after it, exit {self.code}, reached {self.reached}, bag {self.bag}')


def signal_recorder_start(out: Path, name: str, env: Mapping[str, str], delay: float,
                          sig: int, sigint_ignored: bool = False,
                          hard_timeout: float = STOP_TIMEOUT) -> SignalledStart:
    """
    Start `arm2dof record --out out/name`, send sig after `delay` s, wait for its end.

    Started as the package starts its own processes (processes.ChildProcess with
    hold_signals). `sigint_ignored`: the launcher ignores SIGINT while it starts the child,
    as a process that a non-interactive shell ran in the background (`cmd &`) does; the
    child inherits that. The time from the signal to the exit is measured here; the hard
    timeout only bounds the wait (then SIGKILL).
    """
    bag = out / name
    argv = [script('arm2dof'), 'record', '--out', str(bag)]
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if sigint_ignored else None
    try:
        child = ChildProcess('record', argv, env, out / f'{name}.log', hold_signals=True)
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    time.sleep(delay)  # the moment of the signal is what the case varies
    t_signal = time.monotonic()
    child.send(sig)
    code = child.wait(hard_timeout)
    ended = time.monotonic() - t_signal if code is not None else None
    if code is None:
        child.kill()
        child.popen.wait()
    child.close()
    log = child.output()
    reached = 'ready' if READY_LINE in log else ('bag' if bag.exists() else 'no bag')
    readable, found, counts = bag_state(bag)
    if bag.exists() and not (bag / 'metadata.yaml').is_file():
        readable, found = False, 'no metadata.yaml: ' + found
    printed = parse_counts(log)
    if counts and printed != counts:
        readable, found = False, f'{found}; the recorder printed {printed}'
    return SignalledStart(delay, sig, sigint_ignored, code, ended, reached, readable, found,
                          printed, counts)


def recorder_path_cases(existing_bag: Path, root: Path
                        ) -> list[tuple[str, Path, Callable[[Path], None] | None]]:
    """(label, --out path, prepare) of every output path the recorder must refuse."""
    return [
        ('an existing bag', existing_bag, None),
        ('an existing empty folder', root / 'empty', lambda p: p.mkdir()),
        ('a path below a file', root / 'file' / 'bag', lambda p: p.parent.write_text('x')),
        ('a 300-character name', root / ('b' * 300), None),
        ('a folder it cannot create', Path('/proc/arm2dof_bag'), None),
    ]


def recorder_path_case(system: FaultSystem, label: str, out: Path,
                       prepare: Callable[[Path], None] | None = None) -> CaseResult:
    """Start `arm2dof record --out out` where it must refuse; one line, nothing overwritten."""
    if prepare is not None:
        prepare(out)
    before = _tree(out)
    argv = [script('arm2dof'), 'record', '--out', str(out)]
    child = ChildProcess('record-path', argv, system.env, system.out / 'record-path.log')
    code = child.wait(60.0)
    if code is None:
        child.stop(signal.SIGINT, STOP_TIMEOUT)
    child.close()
    lines = [ln for ln in child.output().strip().splitlines() if ln.strip()]
    res = CaseResult(f'recorder --out {label}', 'bad output path', 1)
    untouched = _tree(out) == before
    res.did = f'exit {code}: ' + (lines[0][:90] if lines else '(no output)')
    res.ok = code == 2 and len(lines) == 1 and untouched
    if not untouched:
        res.notes.append('the existing folder changed')
    if len(lines) != 1:
        res.notes.append(f'{len(lines)} lines of output')
    res.lost = 0 if untouched else None
    return res


def _tree(path: Path) -> dict[str, bytes] | None:
    """Return relative path -> content of every file below path (None if absent)."""
    try:
        if path.is_file():
            return {'': path.read_bytes()}
        if not path.is_dir():
            return None
        return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob('*'))
                if p.is_file()}
    except OSError:
        return None
