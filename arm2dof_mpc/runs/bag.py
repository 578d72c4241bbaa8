# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
rosbag2 bags with the rosbags library: writing (BagSink) and a run from a bag alone.

Decoded with the rosbags typestore for ROS 2 Jazzy; needs neither rclpy nor a ROS graph.
`read_run` gives the trajectory columns and the summary (README, Outputs): one row per
ground-truth sample (`/ground_truth/joint_states`), t = 0 at the controller's first solve.
`measured_run` gives what a real arm's bag has: the measurements and the efforts.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any, Iterable, Sequence

from arm2dof_mpc.config import load_settings, Settings
from arm2dof_mpc.control import model
from arm2dof_mpc.control.model import arm_params
from arm2dof_mpc.errors import BagError
from arm2dof_mpc.runs.results import STATE_COLUMNS, summarize, time_figures
from arm2dof_mpc.runs.run_folder import find_run_parameters
from arm2dof_mpc.topics import (COMMANDS, DIAG_NAME, DIAGNOSTICS, ESTIMATED_STATE, GROUND_TRUTH,
                                JOINT_NAMES, JOINT_STATES, OBJECT_NS, PREDICTED_TRAJECTORY,
                                SIM_DIAG_NAME, SIM_MARKERS)
import numpy as np

__all__ = ['BagSink', 'BAG_VERSION', 'replace_bag', 'rosbag_qos', 'read_run', 'measured_run',
           'topic_counts',
           'read_messages', 'jazzy_typestore',
           'objects_per_sample', 'read_overlays', 'markers_to_objects']

BAG_VERSION = 9  # rosbag2 metadata version written by ROS 2 Jazzy


def jazzy_typestore() -> Any:
    """Return the ROS 2 Jazzy typestore of rosbags (built on the first call, then kept)."""
    from rosbags.typesys import get_typestore, Stores

    return get_typestore(Stores.ROS2_JAZZY)


class BagSink:
    """A new rosbag2 bag in mcap storage: one connection per topic, raw CDR in, counts kept."""

    def __init__(self, path: str | Path, typestore: Any | None = None) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

        self.path = Path(path)
        if self.path.exists() or self.path.is_symlink():
            raise BagError(f'{self.path} exists already; not overwriting it (choose a new --out)')
        parent = self.path.parent
        if parent.exists() and not parent.is_dir():
            raise BagError(f'cannot create bag {self.path}: {parent} is not a folder')
        self.typestore = typestore if typestore is not None else jazzy_typestore()
        try:
            self.writer = Writer(self.path, version=BAG_VERSION,
                                 storage_plugin=StoragePlugin.MCAP)
            self.writer.open()
        except WriterError as exc:
            raise BagError(f'cannot create bag {self.path}: {exc}') from None
        except OSError as exc:
            raise BagError(f'cannot create bag {self.path}: {exc.strerror or exc}') from None
        self.types: dict[str, str] = {}         # topic -> message type
        self.connections: dict[str, Any] = {}   # topic -> rosbags connection (1st message)
        self.counts: dict[str, int] = {}
        self.closed = False

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a topic and its type (e.g. 'sensor_msgs/msg/JointState')."""
        if topic in self.types:
            return
        if msgtype not in self.typestore.types:
            raise BagError(f'{topic}: message type {msgtype} is not in the ROS 2 Jazzy '
                           'typestore of rosbags')
        self.types[topic] = msgtype
        self.counts[topic] = 0

    def write(self, topic: str, t_ns: int, data: bytes,
              offered_qos: Sequence[Any] | None = None) -> None:
        """
        Store one serialised message received at t_ns [ns since the epoch].

        The topic's connection is made with its first message, carrying `offered_qos` (the
        publishers' QoS as rosbags Qos, see `rosbag_qos`), as `ros2 bag record` records
        them: `ros2 bag play` then offers each topic as its publishers did.
        """
        if topic not in self.connections:
            self._connect(topic, offered_qos or ())
        self.writer.write(self.connections[topic], t_ns, data)
        self.counts[topic] += 1

    def _connect(self, topic: str, offered_qos: Sequence[Any]) -> None:
        self.connections[topic] = self.writer.add_connection(
            topic, self.types[topic], typestore=self.typestore,
            offered_qos_profiles=list(offered_qos))

    def close(self) -> dict[str, int]:
        """Finish the bag (mcap summary and metadata.yaml); topic -> message count."""
        if not self.closed:
            self.closed = True
            for topic in self.types:  # topics without a message are listed all the same
                if topic not in self.connections:
                    self._connect(topic, ())
            self.writer.close()
        return dict(self.counts)


def rosbag_qos(profile: Any) -> Any:
    """Return an rclpy QoSProfile (e.g. of a publisher) as the rosbags Qos of bag metadata."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    def time(duration: Any) -> QosTime:
        sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
        return QosTime(sec, nsec)

    return Qos(QosHistory(int(profile.history)), int(profile.depth),
               QosReliability(int(profile.reliability)), QosDurability(int(profile.durability)),
               time(profile.deadline), time(profile.lifespan),
               QosLiveliness(int(profile.liveliness)), time(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def replace_bag(path: Path) -> None:
    """Remove a bag (a folder holding metadata.yaml) or an empty folder; refuse anything else."""
    import shutil

    if not path.exists():
        return
    if path.is_dir() and ((path / 'metadata.yaml').is_file() or not any(path.iterdir())):
        shutil.rmtree(path)
        return
    raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml); --force replaces only a bag')


def _open(bag_path: str | Path) -> Any:
    from rosbags.rosbag2 import Reader

    path = Path(bag_path)
    if not (path / 'metadata.yaml').is_file():
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml)')
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises its own ReaderError and friends
        raise BagError(f'{path}: cannot open the bag ({exc})') from None
    return reader


def topic_counts(bag_path: str | Path) -> dict[str, int]:
    """Topic -> number of messages, as the bag's metadata states them."""
    reader = _open(bag_path)
    try:
        counts: dict[str, int] = {}
        for conn in reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
        return counts
    finally:
        reader.close()


def read_messages(bag_path: str | Path, topics: Iterable[str] | None = None
                  ) -> dict[str, list[tuple[int, Any]]]:
    """Topic -> [(receive time [ns], decoded message)] in bag order (all topics by default)."""
    ts = jazzy_typestore()
    reader = _open(bag_path)
    wanted = None if topics is None else set(topics)
    out: dict[str, list[tuple[int, Any]]] = {}
    try:
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        for conn in conns:
            out.setdefault(conn.topic, [])
        for conn, t_ns, raw in reader.messages(connections=conns):
            try:
                msg = ts.deserialize_cdr(raw, conn.msgtype)
            except Exception as exc:
                raise BagError(f'{bag_path}: cannot decode a {conn.msgtype} message on '
                               f'{conn.topic} ({exc})') from None
            out[conn.topic].append((t_ns, msg))
    finally:
        reader.close()
    return out


# ---------------------------------------------------------------------------
# decoding helpers (rosbags message objects, no rclpy)
# ---------------------------------------------------------------------------

def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _joint_state(msg: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(x, effort) ordered as JOINT_NAMES, or None when the message does not have them."""
    names = list(msg.name)
    try:
        idx = [names.index(n) for n in JOINT_NAMES]
        pos = np.asarray(msg.position, float)[idx]
        vel = np.asarray(msg.velocity, float)[idx]
        eff = (np.asarray(msg.effort, float)[idx] if len(msg.effort) == len(names)
               else np.full(len(JOINT_NAMES), math.nan))
    except (ValueError, IndexError):
        return None
    return np.concatenate([pos, vel]), eff


def _by_stamp(entries: Sequence[tuple[int, Any]]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for _, msg in entries:
        js = _joint_state(msg)
        if js is not None:
            out[_stamp_ns(msg)] = js
    return out


def _kv(status: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def _float(text: str | None) -> float:
    try:
        return float(text) if text not in (None, '') else math.nan
    except ValueError:
        return math.nan


def _running_total(values: Sequence[float]) -> int | None:
    """Add up a running counter across restarts (when it drops); its final total."""
    vals = [v for v in values if math.isfinite(v)]
    if not vals:
        return None
    total, prev = 0.0, 0.0
    for v in vals:
        if v < prev:  # the publisher restarted and counts from 0 again
            total += prev
        prev = v
    return int(total + prev)


def _controller_solves(diag: Sequence[tuple[int, Any]]) -> list[tuple[int, dict[str, str]]]:
    """[(stamp of the measurement the solve used [ns], key -> value)] of the controller."""
    out = []
    for _, arr in diag:
        for st in arr.status:
            if st.name != DIAG_NAME:
                continue
            kv = _kv(st)
            raw = kv.get('measurement_stamp', '')
            if raw.isdigit():  # integer nanoseconds
                stamp = int(raw)
            else:  # older bags: the header stamp is the arrival; minus the age gives the stamp
                age = _float(kv.get('measurement_age_ms'))
                arrival = _stamp_ns(arr)
                stamp = arrival - int(round(age * 1e6)) if math.isfinite(age) else arrival
            out.append((stamp, kv))
    return out


def _sim_status(diag: Sequence[tuple[int, Any]]) -> dict[str, str]:
    """Return the last status the sim reported (its counters and command latency)."""
    last: dict[str, str] = {}
    for _, arr in diag:
        for st in arr.status:
            if st.name == SIM_DIAG_NAME:
                last = _kv(st)
    return last


# ---------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------

def read_run(bag_path: str | Path, settings: Settings | None = None,
             t_max: float | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """
    (trajectory columns, summary) of a bag recorded from sim_node and mpc_node.

    t = 0 is the sample of the controller's first solve (as in `simulate`; samples before it,
    while mpc_node was still being discovered, are dropped and counted in the summary as
    `samples_before_control` / `control_start_s`), or the first sample without a controller.
    Row k is ground-truth sample k: the true state and, in tau1/tau2, the torque applied
    over [t_k, t_k+1): the effort the sim reports at sample k+1, i.e. the command that
    answered measurement k once it arrived (the effort at sample k itself is the previous
    command, held until then); empty in the last row, as in `simulate`. meas_* is the
    /joint_states sample with the same stamp, est_* the estimate of that measurement,
    solve_ms / solver_status / slack the controller's solve on it (from /diagnostics).
    The summary has the README's keys, solve times and deadline misses from /diagnostics.
    Settings default to the run folder's parameters.yaml next to the bag, else the defaults.
    t_max [s] keeps the samples up to then (and the solves on them), e.g. the run's duration.
    """
    bag_path = Path(bag_path)
    if settings is None:
        settings = _run_settings(bag_path)
    msgs = read_messages(bag_path, [GROUND_TRUTH, JOINT_STATES, ESTIMATED_STATE, DIAGNOSTICS,
                                    COMMANDS, SIM_MARKERS])
    run = _Run.from_messages(bag_path, msgs, settings, t_max)
    columns: dict[str, Any] = {'t': run.t}
    for j, name in enumerate(STATE_COLUMNS):
        columns[name] = run.X[:, j]
    columns['tau1'], columns['tau2'] = run.tau[:, 0], run.tau[:, 1]
    columns.update(_sample_columns(run, msgs))
    return columns, _summary(run, msgs, settings)


def measured_run(bag_path: str | Path) -> dict[str, Any]:
    """
    Columns t, meas_*, tau1 / tau2 (and est_*) of a bag's /joint_states: a real arm's bag.

    Row k is measurement k (by its stamp); tau over [t_k, t_k+1) is the effort reported with
    measurement k+1 (the torque that acted until then, as in `read_run`); NaN where the next
    measurement is missing (a gap of more than 1.5 periods) or has no effort. est_* is
    mpc_node's estimate of the same stamp, where recorded.
    """
    msgs = read_messages(bag_path, [JOINT_STATES, ESTIMATED_STATE])
    meas = _by_stamp(msgs.get(JOINT_STATES, []))
    if len(meas) < 2:
        raise BagError(f'{bag_path}: {len(meas)} {JOINT_STATES} messages with joint1 and '
                       'joint2; needs the measured positions, velocities and efforts')
    stamps = np.array(sorted(meas), dtype=np.int64)
    period = float(np.median(np.diff(stamps)))
    effort = np.array([meas[int(s)][1] for s in stamps])
    tau = np.vstack([effort[1:], np.full((1, 2), math.nan)])
    tau[:-1][np.diff(stamps) > 1.5 * period] = math.nan
    columns: dict[str, Any] = {'t': (stamps - stamps[0]) * 1e-9,
                               'tau1': tau[:, 0], 'tau2': tau[:, 1]}
    columns.update(_state_columns(stamps, {
        'meas_': meas, 'est_': _by_stamp(msgs.get(ESTIMATED_STATE, []))}))
    return columns


def _state_columns(stamps: np.ndarray, found: dict[str, dict]) -> dict[str, np.ndarray]:
    """Columns prefix + state of the states found by stamp (prefix -> stamp -> state), NaN else."""
    columns: dict[str, np.ndarray] = {}
    for prefix, states in found.items():
        if not states:
            continue
        rows = np.full((len(stamps), 4), math.nan)
        for i, s in enumerate(stamps):
            if int(s) in states:
                rows[i] = states[int(s)][0]
        for j, name in enumerate(STATE_COLUMNS):
            columns[prefix + name] = rows[:, j]
    return columns


@dataclass
class _Run:
    """The ground-truth samples of a bag kept for the run, and the solves on them."""

    stamps: np.ndarray     # [ns] the kept samples
    first: int             # samples dropped before the controller's first solve
    start_ns: int          # stamp of the bag's first sample
    X: np.ndarray          # (n, 4) true states
    tau: np.ndarray        # (n, 2) torque applied from each sample on (last row nan)
    solves: list           # [(measurement stamp [ns], key -> value)] of the controller
    diag: list             # the /diagnostics messages
    half: float            # [ns] half a sample period

    @property
    def t(self) -> np.ndarray:
        """[s] since the first kept sample."""
        return (self.stamps - self.stamps[0]) * 1e-9

    @classmethod
    def from_messages(cls, bag_path: Path, msgs: dict, settings: Settings,
                      t_max: float | None) -> _Run:
        """Pick the samples: from the controller's first solve, up to t_max."""
        truth = _by_stamp(msgs.get(GROUND_TRUTH, []))
        if not truth:
            raise BagError(f'{bag_path}: no {GROUND_TRUTH} samples, nothing to evaluate')
        all_stamps = np.array(sorted(truth), dtype=np.int64)
        half = period_half(settings)
        diag = msgs.get(DIAGNOSTICS, [])
        solves = sorted(_controller_solves(diag), key=lambda e: e[0])
        # ---- time origin: the sample of the first solve ----
        first = 0
        if solves:
            k = _nearest(all_stamps, solves[0][0], half)
            first = k if k is not None else int(np.searchsorted(all_stamps, solves[0][0]))
        stamps = all_stamps[first:]
        if not stamps.size:
            raise BagError(f'{bag_path}: no {GROUND_TRUTH} sample after the first solve')
        if t_max is not None:
            stamps = stamps[(stamps - stamps[0]) <= t_max * 1e9 + half]
        solves = [(st, kv) for st, kv in solves if stamps[0] - half <= st <= stamps[-1] + half]
        X = np.array([truth[int(s)][0] for s in stamps])
        effort = np.array([truth[int(s)][1] for s in stamps])
        tau = np.vstack([effort[1:], np.full((1, effort.shape[1]), math.nan)])
        return cls(stamps, first, int(all_stamps[0]), X, tau, solves, diag, half)


def _sample_columns(run: _Run, msgs: dict) -> dict[str, Any]:
    """meas_*, est_* of each sample, and solve_ms / solver_status / slack of its solve."""
    n, stamps = len(run.stamps), run.stamps
    # ---- measurement and estimate of the same sample ----
    columns: dict[str, Any] = _state_columns(stamps, {
        prefix: _by_stamp(msgs.get(topic, []))
        for prefix, topic in (('meas_', JOINT_STATES), ('est_', ESTIMATED_STATE))})
    # ---- the solve on each sample ----
    if run.solves:
        numbers = {c: np.full(n, math.nan) for c in ('solve_ms', 'slack', 'feedback_ms',
                                                     'preparation_ms', 'prediction_error',
                                                     'est_tau_error1', 'est_tau_error2',
                                                     'nis')}
        texts: dict[str, list[str]] = {'solver_status': [''] * n, 'path': [''] * n}
        keys = {'solve_ms': 'solve_time_ms', 'est_tau_error1': 'tau_error1',
                'est_tau_error2': 'tau_error2'}
        for stamp, kv in run.solves:
            k = _nearest(stamps, stamp, run.half)
            if k is None:
                continue
            for c, col in numbers.items():
                col[k] = _float(kv.get(keys.get(c, c)))
            for c, col in texts.items():
                col[k] = kv.get(c, '')
        columns.update(numbers)
        columns.update(texts)
    return columns


def _summary(run: _Run, msgs: dict, settings: Settings) -> dict[str, Any]:
    """Return the summary keys, the solve figures and the sim's command latency."""
    stamps, t, half, solves = run.stamps, run.t, run.half, run.solves
    sim = _sim_status(run.diag)
    extra: dict[str, Any] = {
        'source': 'bag', 'samples': len(stamps), 'duration_s': float(t[-1]),
        'samples_before_control': run.first,
        'control_start_s': float((stamps[0] - run.start_ns) * 1e-9),
        't0_stamp_ns': int(stamps[0]),
        'commands': sum(1 for t_ns, _ in msgs.get(COMMANDS, [])
                        if stamps[0] - half <= t_ns <= stamps[-1] + 2 * half)}
    for key in ('latency_median_ms', 'latency_p99_ms', 'latency_max_ms'):
        value = _float(sim.get(key))
        if math.isfinite(value):
            extra['command_' + key] = value
    solve_ms_all = np.array([_float(kv.get('solve_time_ms')) for _, kv in solves])
    extra.update(time_figures(np.array([_float(kv.get('feedback_ms')) for _, kv in solves]),
                              np.array([_float(kv.get('preparation_ms')) for _, kv in solves]),
                              settings))
    for key in ('preparation_overruns', 'safe_stops'):
        total = _running_total([_float(kv.get(key)) for _, kv in solves])
        if total is not None:
            extra[key] = total
    summary = summarize(
        t, run.X, run.tau, settings,
        solve_ms=solve_ms_all if solves else None,
        solver_failures=_running_total([_float(kv.get('solver_failures')) for _, kv in solves]),
        deadline_misses=_running_total([_float(kv.get('deadline_misses')) for _, kv in solves]),
        extra=extra)
    # objects moved at run time (`ros2 param set /arm2dof_sim obstacle_x ...`): the clearance
    # of each sample is to the objects the sim drew at that sample
    objects = objects_per_sample(msgs.get(SIM_MARKERS, []), stamps, settings.obstacles)
    moved = [float(t[i]) for i in range(1, len(stamps)) if not _same(objects[i], objects[i - 1])]
    if moved or not _same(objects[0], settings.obstacles):
        arm = arm_params(settings.arm)
        summary['min_clearance_m'] = min(
            model.min_clearance(run.X[i:i + 1], arm, objects[i], settings.problem.link_points)
            for i in range(len(stamps)))
        summary['objects_moved_at_s'] = moved
    return summary


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b))


def markers_to_objects(arr: Any) -> np.ndarray | None:
    """Return the objects (n, 3) rows [x, y, r] of a sim MarkerArray (rclpy or rosbags)."""
    add = 0  # visualization_msgs/Marker.ADD
    rows = sorted((int(m.id), float(m.pose.position.x), float(m.pose.position.y),
                   0.5 * float(m.scale.x))
                  for m in arr.markers if m.ns == OBJECT_NS and int(m.action) == add)
    return np.array([r[1:] for r in rows], float).reshape(-1, 3) if rows else None


def objects_per_sample(entries: Sequence[tuple[int, Any]], stamps: np.ndarray,
                       default: np.ndarray) -> list[np.ndarray]:
    """
    Return the objects in force at each sample stamp [ns], from the sim's markers.

    A sample takes the objects of the newest marker array stamped at or before it; samples
    before the first one (the recorder matched the markers late) take `default`.
    """
    found = sorted((_stamp_ns(arr.markers[0]), objs) for _, arr in entries
                   if arr.markers and (objs := markers_to_objects(arr)) is not None)
    keys = np.array([k for k, _ in found], dtype=np.int64)
    default = np.asarray(default, float).reshape(-1, 3)
    out = []
    for s in np.asarray(stamps, dtype=np.int64):
        i = int(np.searchsorted(keys, s, side='right')) - 1
        out.append(found[i][1] if i >= 0 else default)
    return out


def read_overlays(bag_path: str | Path, summary: dict[str, Any], t: np.ndarray,
                  settings: Settings) -> dict[str, list]:
    """
    Return the plan and the objects of each row of read_run's columns (for the animation).

    `plans[k]`: the predicted states (N+1, 4) of the solve on sample k (None without one);
    `objects[k]`: the objects in force, as `objects_per_sample`.
    """
    msgs = read_messages(bag_path, [PREDICTED_TRAJECTORY, SIM_MARKERS])
    t0 = int(summary.get('t0_stamp_ns', 0))
    stamps = t0 + np.round(np.asarray(t, float) * 1e9).astype(np.int64)
    half = period_half(settings)
    plans: list[np.ndarray | None] = [None] * len(stamps)
    for _, msg in msgs.get(PREDICTED_TRAJECTORY, []):
        k = _nearest(stamps, _stamp_ns(msg), half)
        if k is not None and msg.points:
            plans[k] = np.array([[*pt.positions[:2], *pt.velocities[:2]] for pt in msg.points],
                                float)
    objects = objects_per_sample(msgs.get(SIM_MARKERS, []), stamps, settings.obstacles)
    return {'plans': plans, 'objects': objects}


def _nearest(stamps: np.ndarray, stamp: int, tol: float) -> int | None:
    """Index of the sample nearest to stamp if within tol [ns], else None."""
    i = int(np.searchsorted(stamps, stamp))
    cands = [k for k in (i - 1, i) if 0 <= k < len(stamps)]
    if not cands:
        return None
    k = min(cands, key=lambda c: abs(int(stamps[c]) - stamp))
    return k if abs(int(stamps[k]) - stamp) <= tol else None


def period_half(settings: Settings) -> float:
    """Half a sensor period [ns]: how far a solve's measurement stamp may be from a sample."""
    return 0.5e9 / settings.sensor_rate


def _run_settings(bag_path: Path) -> Settings:
    """parameters.yaml of the run folder holding the bag (or inside it), else the defaults."""
    params = find_run_parameters(bag_path)
    return load_settings(params) if params is not None else Settings()
