# mypy: allow-untyped-calls
"""``faults``: the fault-injection suite on the ROS 2 graph, and the table of what the graph survived.

    python -m dual_space_controller.tools.faults --out out/faults [--case NAME ...] [--domain-id N] [--list]

Every case is a function in :data:`CASES` (the same list ``test/test_faults_ros.py`` runs): it starts the
graph, injects one fault, and returns a :class:`CaseResult` with its checks (what must hold, each with the
measured value) and its figures (recovery time, peak error, peak torque, messages rejected). The command
runs the cases in order, each on a ROS domain of its own (``--domain-id`` + its index; default the
environment's ``ROS_DOMAIN_ID``), prints one line per case, and writes ``OUT/faults.md`` (the table for the
README), ``OUT/faults.json`` (every check and figure) and each case's node logs under ``OUT/<case>/``. Exit
status 0 when every check of every case held, 1 otherwise.

Cases (details in each function's docstring):

- lockstep (deterministic, the three nodes in one process; each equals the offline loop with the same fault
  exactly): camera dropout of 0.1 s and 0.5 s while tracking the ellipse, 20 ms camera latency without and with
  compensation, PSD noise;
- realtime (three node processes, wall clock): the camera SIGKILLed and restarted, the controller SIGKILLed
  (the plant's watchdog stops the arm) and restarted (it converges again), a rogue publisher flooding every
  input topic with malformed and out-of-range messages;
- parameters: a garbage parameter file for each node, every parameter of every node wrong in turn at
  start-up (exit status 1, the parameter named) and at run time (refused).

Common checks of every case that runs nodes: no node raised (no ``Traceback`` in a node log, no exception
in-process), and the torque applied by the plant never exceeded its ``torque_limit``. Realtime cases stop
every process they started (SIGINT, SIGTERM, SIGKILL), also on failure.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.core.params import ParamSpec, ParamTable, write_param_file
from dual_space_controller.core.state_vector import StateLayout
from dual_space_controller.ros import polling, realtime
from dual_space_controller.tools import graph, harness
from dual_space_controller.tools.scenario import Scenario, load_scenario

# ---------------------------------------------------------------------------------------------------------
# Bounds (what must hold) and their reasons

#: Ellipse dropout: the image error may grow while the camera is out (x_d frozen, the arm coasts on -K_v s)
#: but must stay far inside the 0.13 V wide view: 15 mV is 12 % of it (measured 8.2 mV / 9.4 mV).
DROPOUT_ERROR_BOUND = 0.015          # V
#: ... and come back below its peak over the 0.5 s before the fault within this time after the camera returns.
DROPOUT_RECOVERY_BOUND = 1.5         # s
#: "Converged" in the realtime cases: 1 % of the view (as ``compare``'s "reached").
CONVERGED_ERROR = 1.3e-3             # V
#: Realtime camera outage: the arm stops on -K_v s once the image is stale, but for up to image_timeout it acts
#: on the last (aging) frame and moves (measured 0.3-1.7 mV of error): 5 mV (4 % of the view) bounds that.
OUTAGE_ERROR_BOUND = 5e-3            # V
#: Realtime: after a restart, the controller must be tracking within this error within this time (s) of its
#: first command (reaching from where the arm stopped takes about 2.5 s, as from the start).
CONVERGE_TIME_BOUND = 8.0            # s
#: Realtime: the share of the last second's steps that must be in the tracking phase (see Graph.tracking_at_end).
TRACKING_SHARE = 0.9
#: Realtime slack on the watchdog time: a deadline handled late by up to a few periods on this 2-core host.
WATCHDOG_SLACK = 0.02                # s
#: Realtime slack on the image timeout (the last frame's age when the camera died, loop jitter).
IMAGE_TIMEOUT_SLACK = 0.05           # s
#: The brake (2 N m s/rad in the case: time constants about 0.2 s on joint 1 and 0.03 s on joint 2) must take
#: the joint speeds down to this fraction of their value at the kill within BRAKE_TIME of the trip.
VELOCITY_DECAY = 0.05
BRAKE_TIME = 1.0                     # s
#: Noise: with 1 mV of PSD noise the true image error (RMS, last 2 s) must stay below the noise itself.
NOISE_STD = 1e-3                     # V
#: Latency: 20 ms of camera latency on the ellipse (about 6 mV of lag at 0.3 V/s).
LATENCY = 0.02                       # s
#: Compensated latency: the error must be within this factor of the latency-free run's ...
LATENCY_COMPENSATED_FACTOR = 1.5
#: ... and uncompensated at least this factor above the compensated one.
LATENCY_HURTS_FACTOR = 10.0
#: A node process refuses a bad parameter file within this time (start-up is mostly imports).
NODE_EXIT_TIMEOUT = 60.0             # s
#: In-process start-up check of one wrong parameter: an accepted value would spin; stopped after this.
PARAM_CHECK_TIMEOUT = 5.0            # s

#: Realtime: the controller is killed this long after the plant's first step, when the arm moves fastest in the
#: reaching phase (0.24 rad/s at 0.25 s in the line scenario; offline loop).
KILL_AFTER_TRACKING = 0.5            # s of tracking before the controller is killed
#: Messages per second of the rogue publisher (over all topics) and how long it floods.
ROGUE_RATE = 1000.0
ROGUE_DURATION = 2.0                 # s
#: The rogue's 1e9 N m commands go out once every this many cycles (about 4 per second): each is a valid command
#: the plant cannot tell from the controller's, applied saturated for a period (20 N m for 1 ms).
SATURATED_EVERY = 10
ROGUE_FRAME = 'rogue'                #: header.frame_id of the rogue's messages (the analysis filters them out)


# ---------------------------------------------------------------------------------------------------------
# Results


@dataclass
class Check:
    """One condition of a case: what must hold, whether it did, and the measured value."""

    what: str
    ok: bool
    detail: str = ''


@dataclass
class CaseResult:
    """What one case measured."""

    case: str
    checks: list[Check] = field(default_factory=list)
    figures: dict[str, str] = field(default_factory=dict)
    wall_time: float = 0.0

    @property
    def passed(self) -> bool:
        """Every check held."""
        return bool(self.checks) and all(c.ok for c in self.checks)

    def check(self, what: str, ok: bool | np.bool_, detail: str = '') -> bool:
        """Record one check; return whether it held."""
        self.checks.append(Check(what, bool(ok), detail))
        return bool(ok)

    def failures(self) -> str:
        """The checks that failed, one per line (for assertion messages)."""
        bad = [c for c in self.checks if not c.ok] or ([] if self.checks else [Check('no checks ran', False)])
        return '\n'.join(f'{self.case}: FAILED {c.what} ({c.detail})' for c in bad)


@dataclass(frozen=True)
class FaultCase:
    """A fault case: its name, a short label, what is injected, what must hold, and the function."""

    name: str
    fault: str
    injected: str
    holds: str
    run: Callable[[Path], CaseResult]


def _fmt(x: float | None, unit: str = '', digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return 'n/a'
    return f'{x:.{digits}g}{(" " + unit) if unit else ""}'


def _torque_text(peak: Sequence[float]) -> str:
    return '[' + ', '.join(f'{p:.3g}' for p in peak) + '] N m'


# ---------------------------------------------------------------------------------------------------------
# Lockstep cases: the three nodes in this process (run_experiment), compared with the offline loop


def _fault_file(run_dir: Path, nodes: Mapping[str, Mapping[str, Any]]) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / 'fault.yaml'
    write_param_file(path, nodes)
    return path


@contextlib.contextmanager
def offline_dropout(start: float, duration: float) -> Iterator[None]:
    """The offline loop's camera drops out over [start, start + duration): frames with NaN values.

    What the camera node does in lockstep with ``fault.dropout_*`` (the frame keeps its capture time), so the
    offline loop is the reference of the ROS run. Patches :meth:`sim_plant.camera.PsdCamera.latest` for the
    duration of the ``with`` block.
    """
    from sim_plant.camera import PsdCamera

    original = PsdCamera.latest

    def latest(self: PsdCamera, t: float) -> Any:
        frame = original(self, t)
        if frame is not None and start <= t < start + duration:
            return type(frame)(frame.capture_time, np.full_like(frame.values, np.nan),
                               np.zeros_like(frame.visible))
        return frame

    PsdCamera.latest = latest     # type: ignore[method-assign]
    try:
        yield
    finally:
        PsdCamera.latest = original   # type: ignore[method-assign]


def _largest_difference(a: Mapping[str, np.ndarray], b: Mapping[str, np.ndarray]) -> tuple[float, str]:
    """Largest |a - b| over the common columns (NaN must match NaN: else inf); the column."""
    worst, where = 0.0, ''
    if a.keys() != b.keys():
        return math.inf, 'different columns'
    for c in a:
        x, y = a[c], b[c]
        if x.shape != y.shape:
            return math.inf, f'{c}: {x.shape[0]} vs {y.shape[0]} rows'
        nx, ny = np.isnan(x), np.isnan(y)
        if not np.array_equal(nx, ny):
            return math.inf, f'{c}: NaN at different steps'
        d = float(np.max(np.abs(x[~nx] - y[~ny]), initial=0.0))
        if d > worst:
            worst, where = d, c
    return worst, where


def _image_error(table: Mapping[str, np.ndarray]) -> np.ndarray:
    """||x_true - x_d|| per step (V), point 0 (the true image, also when the camera does not see it)."""
    return np.asarray(np.hypot(table['x_h'] - table['x_dh'], table['x_v'] - table['x_dv']))


def _lockstep(res: CaseResult, scenario: str, duration: float, run_dir: Path,
              nodes: Mapping[str, Mapping[str, Any]]) -> tuple[Any, Scenario] | None:
    """Run the scenario in lockstep (nodes in this process) with the fault parameters; the common checks."""
    from dual_space_controller.tools.experiment import run_experiment

    scn = load_scenario(scenario, [_fault_file(run_dir, nodes)])
    try:
        exp = run_experiment(scn, 'lockstep', duration, run_dir, in_process=True, log=lambda _t: None)
    except Exception as e:   # an exception from a node's callback surfaces here: the check fails, with its text
        res.check('no node raised', False, f'{type(e).__name__}: {e}')
        return None
    res.check('no node raised; the lockstep run completed', exp.status == 0 and exp.table is not None,
              '; '.join(exp.errors) or f"{exp.table['t'].shape[0] if exp.table else 0} steps")
    if exp.table is None:
        return None
    limit = np.asarray(scn.plant['torque_limit'])
    eff = np.column_stack([exp.table[f'effort{j + 1}'] for j in range(limit.shape[0])])
    peak = np.max(np.abs(eff), axis=0)
    res.check('applied torque within the plant torque_limit', np.all(peak <= limit + 1e-12),
              f'peak {_torque_text(peak.tolist())}, limit {limit.tolist()}')
    res.figures['peak torque'] = _torque_text(peak.tolist())
    rec = exp.recording
    layout = rec.layout if rec is not None else None
    if rec is not None and layout is not None and rec.states:
        last = rec.states[-1][1]
        rejected = int(layout.get(last, 'rejected_joint_states') + layout.get(last, 'rejected_images'))
        withheld = int(layout.get(last, 'withheld_commands'))
        res.check('no input rejected and no command withheld (the graph itself sends nothing bad)',
                  rejected == 0 and withheld == 0, f'{rejected} rejected, {withheld} withheld')
        res.figures['messages rejected'] = str(rejected)
    return exp, scn


def _equal_offline(res: CaseResult, exp: Any, reference: Any) -> None:
    diff, col = _largest_difference(reference.table, exp.table)
    res.check('the ROS graph equals the offline loop with the same fault (every column, every step)', diff == 0.0,
              f'largest difference {diff:g}' + (f' ({col})' if col else ''))


def _dropout(run_dir: Path, length: float) -> CaseResult:
    """Camera dropout of ``length`` s at t = 4 s while tracking the ellipse (t_r = 2.31 s), lockstep, 6 s."""
    from dual_space_controller.tools.offline import run_offline

    res = CaseResult(f'camera_dropout_{length:g}s')
    start, duration = 4.0, 6.0
    got = _lockstep(res, 'ellipse', duration, run_dir,
                    {'psd_camera': {'fault.dropout_start': start, 'fault.dropout_duration': length}})
    if got is None:
        return res
    exp, scn = got
    with offline_dropout(start, length):
        ref = run_offline(scn, duration)
    _equal_offline(res, exp, ref)
    tb = exp.table
    t = tb['t']
    err = _image_error(tb)
    during = (t >= start - 1e-9) & (t < start + length - 1e-9)
    res.check('tracking when the camera drops out', bool(tb['phase'][t < start][-1] == 2.0),
              f"phase {tb['phase'][t < start][-1]:g} at t = {start} s")
    res.check('while out: not visible, the trajectory clock frozen (region errors zero, x_d held)',
              bool(np.all(tb['visible'][during] == 0.0) and np.all(tb['running'][during] == 0.0)
                   and np.ptp(tb['x_dh'][during]) == 0.0),
              f'{int(during.sum())} steps without an image')
    pre = float(err[(t >= start - 0.5) & (t < start)].max())
    after = t >= start + length - 1e-9
    peak = float(err[during | after].max())
    res.check(f'peak image error below {DROPOUT_ERROR_BOUND:g} V (inside the view)', peak < DROPOUT_ERROR_BOUND,
              f'{peak:.3g} V')
    end = start + length
    recovery = _recovery(np.round(t * 1e9).astype(np.int64), err, round(end * 1e9), pre)
    res.check(f'the error is back below its pre-fault peak ({pre:.2g} V) within {DROPOUT_RECOVERY_BOUND:g} s '
              'of the camera returning, for good', recovery is not None and recovery <= DROPOUT_RECOVERY_BOUND,
              _fmt(recovery, 's'))
    res.figures |= {'recovery time': _fmt(recovery, 's'), 'peak error': _fmt(peak, 'V')}
    return res


def camera_dropout_short(run_dir: Path) -> CaseResult:
    """Camera dropout of 0.1 s while tracking the ellipse (lockstep).

    Injected: the camera node publishes no image (frames marked not visible) for 0.1 s at t = 4 s while the arm
    tracks the ellipse (lockstep, 6 s).
    Holds: the controller treats the feature as outside the image region (not visible, clock frozen), the image
    error stays below 15 mV, returns below its pre-fault peak within 1.5 s of the camera returning; the run
    equals the offline loop with the same dropout exactly.
    """
    return _dropout(run_dir, 0.1)


def camera_dropout_long(run_dir: Path) -> CaseResult:
    """Camera dropout of 0.5 s while tracking the ellipse (lockstep).

    Injected: as the 0.1 s dropout, for 0.5 s.
    Holds: the same bounds.
    """
    return _dropout(run_dir, 0.5)


def _latency(run_dir: Path, compensate: bool) -> CaseResult:
    from dual_space_controller.tools.offline import run_offline

    res = CaseResult('camera_latency_20ms' + ('_compensated' if compensate else ''))
    duration = 6.0
    got = _lockstep(res, 'ellipse', duration, run_dir,
                    {'psd_camera': {'latency': LATENCY}, 'controller': {'latency_compensation': compensate}})
    if got is None:
        return res
    exp, scn = got
    _equal_offline(res, exp, run_offline(scn, duration))
    m = exp.metrics
    rms = float(m['image_error_rms_last_2s'])
    res.check('enters the image region and reaches the Cartesian region',
              m['entered_image_region'] and m['reached_cartesian_region'], f"t_v = {m['t_v']} s, t_r = {m['t_r']} s")
    free = run_offline(load_scenario('ellipse'), duration).metrics['image_error_rms_last_2s']
    lag = None
    if compensate:
        res.check(f'compensated: error RMS (last 2 s) within {LATENCY_COMPENSATED_FACTOR:g}x the latency-free run',
                  rms <= LATENCY_COMPENSATED_FACTOR * free, f'{rms:.3g} V vs {free:.3g} V without latency')
        lag = run_offline(load_scenario('ellipse', overrides={'psd_camera': {'latency': LATENCY}}),
                          duration).metrics['image_error_rms_last_2s']
        res.check(f'compensation removes at least {LATENCY_HURTS_FACTOR:g}x of the lag error',
                  lag >= LATENCY_HURTS_FACTOR * rms, f'{lag:.3g} V uncompensated')
    else:
        res.check('uncompensated: bounded lag error, below 10 mV (the feature lags x_d by ~20 ms x 0.3 V/s)',
                  free < rms < 0.01, f'{rms:.3g} V (latency-free {free:.3g} V)')
    res.figures |= {'recovery time': 'n/a (no recovery: a standing fault)', 'peak error':
                    f"{m['image_error_max_last_2s']:.3g} V (last 2 s; RMS {rms:.3g} V)"}
    return res


def camera_latency(run_dir: Path) -> CaseResult:
    """20 ms camera latency, no compensation (lockstep).

    Injected: 20 ms camera latency (frames available 20 ms after capture) on the ellipse, no compensation
    (lockstep, 6 s).
    Holds: converges with a bounded lag error (RMS over the last 2 s between the latency-free figure and 10 mV);
    equals the offline loop with the same latency exactly.
    """
    return _latency(run_dir, False)


def camera_latency_compensated(run_dir: Path) -> CaseResult:
    """20 ms camera latency with latency compensation (lockstep).

    Injected: 20 ms camera latency with ``latency_compensation`` (x += J_I (h(q_now) - h(q_capture)) from the
    encoder history and the frames' capture stamps).
    Holds: error RMS (last 2 s) within 1.5x the latency-free run and at least 10x below the uncompensated one;
    equals the offline loop exactly.
    """
    return _latency(run_dir, True)


def camera_noise(run_dir: Path) -> CaseResult:
    """PSD noise (lockstep).

    Injected: Gaussian PSD noise of 1 mV per coordinate (seeded) on the line (lockstep, 5 s).
    Holds: reaches, sees and tracks; the true image error (RMS, last 2 s) stays below the noise level; no
    command exceeds the limit; equals the offline loop with the same seed exactly.
    """
    from dual_space_controller.tools.offline import run_offline

    res = CaseResult('camera_noise_1mV')
    duration = 5.0
    got = _lockstep(res, 'line', duration, run_dir, {'psd_camera': {'noise_std': NOISE_STD}})
    if got is None:
        return res
    exp, scn = got
    _equal_offline(res, exp, run_offline(scn, duration))
    m = exp.metrics
    rms = float(m['image_error_rms_last_2s'])
    res.check('reaches the Cartesian region and the image region', m['reached_cartesian_region']
              and m['entered_image_region'], f"t_v = {m['t_v']} s, t_r = {m['t_r']} s")
    res.check(f'true image error RMS (last 2 s) below the noise std {NOISE_STD:g} V', rms < NOISE_STD, f'{rms:.3g} V')
    res.figures |= {'recovery time': 'n/a (a standing fault)',
                    'peak error': f"{m['image_error_max_last_2s']:.3g} V (last 2 s; RMS {rms:.3g} V)"}
    return res


# ---------------------------------------------------------------------------------------------------------
# Realtime cases: three node processes, a collector here; processes killed, restarted, a rogue publisher


def _deserialize(data: bytes, typ: Any) -> Any:
    """The message of ``data``, or None for bytes that are not one (the rogue's malformed messages)."""
    from rclpy.serialization import deserialize_message

    try:
        return deserialize_message(data, typ)
    except Exception:       # rclpy raises RMWError (pybind11) for bytes Fast CDR cannot read
        return None


class Graph:
    """A realtime run: the three node processes, a collector and a status monitor in this process.

    Use as a context manager: every process it started is stopped on exit (SIGINT, then SIGTERM, then
    SIGKILL), also when the case fails. :meth:`spin` serves the collector and decodes what arrived (the
    rogue's messages left out); :meth:`kill` and :meth:`restart` act on one node; :meth:`series`,
    :meth:`true_error` and the lists ``js``, ``states``, ``markers`` are the recording.
    """

    def __init__(self, scenario: str, run_dir: Path, nodes: Mapping[str, Mapping[str, Any]] | None = None,
                 duration: float = 120.0) -> None:
        self.run_dir = run_dir
        files = [_fault_file(run_dir, nodes)] if nodes else []
        run_dir.mkdir(parents=True, exist_ok=True)
        self.scn = load_scenario(scenario, files)
        self.duration = duration
        self.children: dict[str, Any] = {}
        self.finished: list[tuple[str, int]] = []      # (log name, exit status) of processes stopped or killed
        self.status: dict[str, list[tuple[float, int, str, dict[str, str]]]] = {}
        self._restarts: dict[str, int] = {}

    # -- lifetime -------------------------------------------------------------------------------------------
    def __enter__(self) -> Graph:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.node import Node

        from dual_space_controller.ros import diagnostics as ros_diagnostics
        from dual_space_controller.ros import process as ros_process
        from dual_space_controller.ros import topics as ros_topics
        from dual_space_controller.tools import experiment as ex
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self._rec: Any = None
        self._decoded = {'js': 0, 'mk': 0, 'st': 0}
        self.js: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.markers: dict[int, np.ndarray] = {}
        self.states: list[tuple[int, np.ndarray]] = []
        self.state_names: list[str] = []
        self.layout: StateLayout | None = None     #: the codec of the controller states (from the first one)
        self.ctx = Context()
        rclpy.init(args=['faults'], context=self.ctx)
        try:
            self.executor = ros_process.make_executor('events', context=self.ctx)
            self.collector = ex.make_collector(self.ctx, graph.COLLECT_REALTIME)
            self._rec = self.collector.rec
            self.monitor = Node('fault_monitor', context=self.ctx)
            self._status_subs = []
            for node, topic in (('scara_plant', ros_topics.TOPIC_PLANT_STATUS),
                                ('psd_camera', ros_topics.TOPIC_CAMERA_STATUS),
                                ('controller', ros_topics.TOPIC_CONTROLLER_STATUS)):
                log = self.status.setdefault(node, [])

                def store(msg: Any, log: list[tuple[float, int, str, dict[str, str]]] = log) -> None:
                    log.append((time.time(), *ros_diagnostics.status_fields(msg)))

                self._status_subs.append(self.monitor.create_subscription(DiagnosticArray, topic, store,
                                                                          ros_topics.STATUS_QOS))
            for n in (self.collector, self.monitor):
                self.executor.add_node(n)
            # the loop's nodes on their CPU at SCHED_FIFO, this collector on the others at nice -10
            loop_cpus, other_cpus = graph.cpu_layout()
            self._pinned: Any = realtime.pinned(other_cpus, graph.RECORDER_NICE)   # undone in __exit__
            self._pinned.__enter__()
            self.env = harness.child_env()
            stats = self.run_dir / 'plant_stats.json'
            self.specs = {s.name: s for s in graph.node_specs(list(self.scn.files), 'realtime', self.duration,
                                                                priority=graph.REALTIME_PRIORITY,
                                                                loop_cpus=loop_cpus,
                                                                max_wall_time=self.duration + 60.0)}
            self.specs['scara_plant'].argv += ['-p', f'stats_file:={stats}']
            for name in ('controller', 'psd_camera', 'scara_plant'):   # the plant last: it starts the loop
                self.children[name] = harness.start_child(self.specs[name], self.run_dir, self.env)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        from rclpy.utilities import try_shutdown

        for name, child in list(self.children.items()):
            self.finished.append((child.name, child.stop()))
            del self.children[name]
        executor = getattr(self, 'executor', None)
        for n in (getattr(self, 'collector', None), getattr(self, 'monitor', None)):
            if n is not None:
                if executor is not None:
                    executor.remove_node(n)
                n.destroy_node()
        if executor is not None:
            executor.shutdown()
        try_shutdown(context=self.ctx)
        pinned = getattr(self, '_pinned', None)
        if pinned is not None:
            pinned.__exit__(None, None, None)
            self._pinned = None

    # -- serving and decoding -------------------------------------------------------------------------------
    def spin(self, seconds: float) -> None:
        """Serve the collector for ``seconds``, decoding the controller states that arrived every 50 ms.

        Only the controller states (what the conditions look at) are decoded while the loop runs, a few
        at a time: this process runs at the nodes' SCHED_FIFO priority, and decoding seconds of all three
        topics at once took ~0.3 s of a core and starved the camera past its image_timeout. Joint states and
        markers are decoded after :meth:`stop`.
        """
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            slice_end = time.monotonic() + min(0.05, left)
            while time.monotonic() < slice_end:
                polling.spin_once(self.executor, max(0.0, min(0.02, slice_end - time.monotonic())))
            self._decode(states_only=True)

    def spin_until(self, cond: Callable[[], bool], timeout: float) -> bool:
        """Serve until ``cond()`` (checked every 50 ms); False after ``timeout`` s or if a node died."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.spin(0.05)
            if cond():
                return True
            if self.dead():
                return False
        return False

    def dead(self) -> list[str]:
        """Nodes that exited although nobody stopped them."""
        return [n for n, c in self.children.items() if c.proc.poll() is not None]

    def _decode(self, *, states_only: bool = False) -> None:
        """Deserialize what arrived since the last call (``states_only``: the controller states only)."""
        from geometry_msgs.msg import PointStamped
        from sensor_msgs.msg import JointState

        from dual_space_controller.ros import messages as ros_messages
        from dual_space_controller.ros import topics as ros_topics
        raw = self._rec.raw
        st = raw.get(ros_topics.TOPIC_CONTROLLER_STATE, [])
        for b in st[self._decoded['st']:]:
            s = _deserialize(b, JointState)
            if s is None:
                continue
            if self.layout is None:
                self.state_names = list(s.name)
                self.layout = StateLayout(self.state_names)
            self.states.append((ros_messages.stamp_ns(s.header.stamp), np.array(s.position)))
        self._decoded['st'] = len(st)
        if states_only:
            return
        names = list(self.scn.plant['joint_names'])
        js = raw.get(ros_topics.TOPIC_JOINT_STATES, [])
        for b in js[self._decoded['js']:]:
            m = _deserialize(b, JointState)
            if m is None or m.header.frame_id == ROGUE_FRAME or list(m.name) != names:
                continue
            self.js.append((ros_messages.stamp_ns(m.header.stamp), np.array(m.position), np.array(m.velocity),
                            np.array(m.effort)))
        self._decoded['js'] = len(js)
        mk = raw.get(ros_topics.TOPIC_MARKER, [])
        for b in mk[self._decoded['mk']:]:
            p = _deserialize(b, PointStamped)
            if p is not None and p.header.frame_id != ROGUE_FRAME:
                self.markers[ros_messages.stamp_ns(p.header.stamp)] = ros_messages.point_values(p)
        self._decoded['mk'] = len(mk)

    def value(self, name: str, k: int = -1) -> float:
        """Field ``name`` of the k-th controller_state received (NaN if none yet)."""
        if not self.states or self.layout is None:
            return math.nan
        return float(self.layout.get(self.states[k][1], name))

    def plant_time(self) -> float:
        """Seconds since the controller's first step (by the controller_state stamps); -1 before it."""
        return -1.0 if not self.states else (self.states[-1][0] - self.states[0][0]) * 1e-9

    # -- actions --------------------------------------------------------------------------------------------
    def kill(self, name: str) -> int:
        """SIGKILL one node; return the system time (ns) just before the signal."""
        child = self.children.pop(name)
        t = time.time_ns()
        child.proc.send_signal(signal.SIGKILL)
        self.finished.append((child.name, child.stop()))
        return t

    def run_intruder(self, res: CaseResult, kind: str, counts_file: Path, settle: float) -> dict[str, Any] | None:
        """Run an intruder process (``faults rogue`` or ``faults stranger``) to its end, then stop the graph.

        Serves ``settle`` s more after it ends; returns what it sent (its counts file), or None when it failed
        (checked, and the common checks done).
        """
        argv = [sys.executable, '-m', 'dual_space_controller.tools.faults', kind, '--counts', str(counts_file)]
        child = harness.start_child(harness.ChildSpec(kind, argv), self.run_dir, self.env)
        try:
            self.spin_until(lambda: child.proc.poll() is not None, 60.0)
        finally:
            rc = child.stop()
        self.spin(settle)
        self.stop()
        res.check(f'the {kind} ran to its end', rc == 0 and counts_file.is_file(), f'exit status {rc}')
        if not counts_file.is_file():
            self.common_checks(res)
            return None
        log: dict[str, Any] = json.loads(counts_file.read_text())
        return log

    def restart(self, name: str) -> int:
        """Start a node again with the same arguments (log ``<name>-restart<k>.log``); the system time (ns)."""
        k = self._restarts[name] = self._restarts.get(name, 0) + 1
        spec = dataclasses.replace(self.specs[name], name=f'{name}-restart{k}')
        t = time.time_ns()
        self.children[name] = harness.start_child(spec, self.run_dir, self.env)
        return t

    def stop(self) -> dict[str, int]:
        """Stop every node still running (plant first); their exit statuses by log name."""
        out: dict[str, int] = {}
        self.t_stop = time.time_ns()
        for name in ('scara_plant', 'psd_camera', 'controller'):
            child = self.children.pop(name, None)
            if child is not None:
                rc = child.stop()
                self.finished.append((child.name, rc))
                out[child.name] = rc
        self.spin(0.2)
        self._decode()
        self.save(self.run_dir / 'trace.npz')
        return out

    def save(self, path: Path) -> None:
        """What was recorded, for a look after the case: joint states, controller_state, the true error."""
        arrays: dict[str, Any] = {'t_stop': getattr(self, 't_stop', 0), 'state_stamps': self.state_stamps(),
                                  'state_names': np.array(self.state_names),
                                  'states': np.array([v for _, v in self.states]), 'true_error': self.true_error()}
        if self.js:
            arrays |= {'js_stamps': np.array([s for s, *_ in self.js], dtype=np.int64),
                       'q': np.array([x[1] for x in self.js]), 'v': np.array([x[2] for x in self.js]),
                       'effort': np.array([x[3] for x in self.js])}
        np.savez_compressed(path, **arrays)

    # -- analysis -------------------------------------------------------------------------------------------
    def series(self, name: str) -> np.ndarray:
        """Field ``name`` of every controller_state received."""
        if self.layout is None:
            return np.zeros(0)
        return self.layout.series([v for _, v in self.states], name)

    def state_stamps(self) -> np.ndarray:
        """Stamps (ns, system time) of the controller_state messages."""
        return np.array([s for s, _ in self.states], dtype=np.int64)

    def true_error(self) -> np.ndarray:
        """||h_I(r_true) - x_d|| (V) per controller_state (NaN where the marker of that stamp is missing)."""
        from sim_plant.camera import PsdCamera

        cams = PsdCamera.from_params(self.scn.camera).cameras
        out = np.full(len(self.states), math.nan)
        if self.layout is None:
            return out
        i_h, i_v = self.layout.position('x_d[0]'), self.layout.position('x_d[1]')
        for j, (stamp, vec) in enumerate(self.states):
            r = self.markers.get(stamp)
            if r is not None:
                x = cams.project(r)
                out[j] = math.hypot(x[0] - vec[i_h], x[1] - vec[i_v])
        return out

    def common_checks(self, res: CaseResult, expected_killed: int = 0) -> None:
        """No Traceback in any log; every process that was stopped (not killed) exited 0; torque within limit."""
        tracebacks = [p.name for p in self.run_dir.glob('*.log') if 'Traceback' in p.read_text(errors='replace')]
        res.check('no node raised (no Traceback in any node log)', not tracebacks, ', '.join(tracebacks) or 'none')
        killed = [n for n, rc in self.finished if rc == -signal.SIGKILL]
        bad = {n: rc for n, rc in self.finished if rc not in (0, -signal.SIGKILL)}
        res.check('every node stopped at the end exited 0; only the killed ones died by SIGKILL',
                  not bad and len(killed) == expected_killed, f'statuses {dict(self.finished)}')
        limit = np.asarray(self.scn.plant['torque_limit'])
        eff = np.array([e for *_, e in self.js]) if self.js else np.zeros((1, limit.shape[0]))
        peak = np.max(np.abs(eff), axis=0)
        res.check('applied torque within the plant torque_limit', np.all(peak <= limit + 1e-12),
                  f'peak {_torque_text(peak.tolist())}, limit {limit.tolist()}')
        res.figures['peak torque'] = _torque_text(peak.tolist())

    def _end(self, seconds: float) -> np.ndarray:
        st = self.state_stamps()
        return st >= st[-1] - round(seconds * 1e9) if st.size else np.zeros(0, dtype=bool)

    def tracking_at_end(self, seconds: float = 1.0) -> bool:
        """At least :data:`TRACKING_SHARE` of the controller_states of the last ``seconds`` are tracking.

        Not all: on this loaded 2-core host a node process is sometimes descheduled for up to ~0.1 s, so a
        frame can be older than ``image_timeout`` and the controller (rightly) treats a few steps as not
        visible; the true image error is checked separately.
        """
        end = self._end(seconds)
        return bool(end.any() and np.mean(self.series('phase')[end] == 2.0) >= TRACKING_SHARE)

    def end_phases(self, seconds: float = 1.0) -> str:
        """How many of the last ``seconds`` of states were in each phase (for check details)."""
        end = self._end(seconds)
        if not end.any():
            return 'no controller_state'
        ph = self.series('phase')[end]
        return 'last 1 s: ' + ', '.join(f'{int((ph == k).sum())} {name}' for k, name in
                                        ((0, 'reaching'), (1, 'transition'), (2, 'tracking')))

    def last_status(self, node: str) -> dict[str, str]:
        """Key-values of the last status received from ``node`` ({} if none)."""
        log = self.status.get(node) or []
        return log[-1][3] if log else {}


def _tracking_for(g: Graph, seconds: float) -> Callable[[], bool]:
    """Condition: the controller has been tracking (phase 2, visible) for ``seconds`` of control time."""
    def cond() -> bool:
        if not g.states:
            return False
        ph, t = g.value('phase'), g.value('t')
        t_r = g.value('t_r')
        return ph == 2.0 and g.value('visible') == 1.0 and math.isfinite(t_r) and t - t_r >= seconds
    return cond


def _log_time(line: str) -> int:
    """System time (ns) of a ROS log line ``[LEVEL] [sec.nsec] [node]: ...`` (0 if it has none)."""
    try:
        sec, _, nsec = line.split('] [', 2)[1].partition('.')
        return int(sec) * 1_000_000_000 + int(nsec.ljust(9, '0')[:9])
    except (IndexError, ValueError):
        return 0


def _first_index(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _recovery(stamps: np.ndarray, err: np.ndarray, start_ns: int, bound: float) -> float | None:
    """Seconds from ``start_ns`` until the error is below ``bound`` for good (None: never)."""
    after = (stamps >= start_ns) & np.isfinite(err)
    bad = np.flatnonzero(after & (err >= bound))
    good = np.flatnonzero(after & (err < bound))
    if good.size == 0:
        return None
    last_bad = bad[-1] if bad.size else -1
    if last_bad >= good[-1]:
        return None
    first_good_after = good[good > last_bad][0]
    return float((stamps[first_good_after] - start_ns) * 1e-9)


def camera_kill_restart(run_dir: Path) -> CaseResult:
    """The camera process killed and restarted (realtime).

    Injected: the camera process SIGKILLed while the arm tracks the line (realtime, three processes), then
    started again at once.
    Holds: within image_timeout (+50 ms) of the kill the controller treats the feature as not visible (outside
    the image region, trajectory clock frozen); the arm holds (true error below 5 mV, 4 % of the view, during the
    outage); once frames come back the controller tracks again below 1.3 mV; no image message is rejected (the
    new camera's stamps are later than the old); no other process restarts.
    """
    res = CaseResult('camera_kill_restart')
    with Graph('line', run_dir) as g:
        if not res.check('tracking before the fault', g.spin_until(_tracking_for(g, 1.0), 60.0),
                         f'plant time {g.plant_time():.2f} s, dead: {g.dead()}'):
            g.stop()
            g.common_checks(res)
            return res
        n_kill = len(g.states)
        t_kill = g.kill('psd_camera')
        t_restart = g.restart('psd_camera')

        def frames_back() -> bool:
            # the loss noticed after the kill, then visible again (the last state decoded at the restart may
            # still be visible: image_timeout has not passed yet)
            vis = [g.value('visible', k) for k in range(n_kill, len(g.states))]
            return 0.0 in vis and 1.0 in vis[vis.index(0.0):]

        g.spin_until(frames_back, 30.0)
        g.spin(4.0)                      # tracking after the return
        g.stop()
        st, vis = g.state_stamps(), g.series('visible')
        tau_clock = g.series('clock_tau')
        err = g.true_error()
        image_timeout = float(g.scn.controller['image_timeout'])
        i_lost = _first_index((st > t_kill) & (vis == 0.0))
        lost_after = None if i_lost is None else (st[i_lost] - t_kill) * 1e-9
        i_back = None if i_lost is None else _first_index((st > st[i_lost]) & (vis == 1.0))
        back = None if i_back is None else int(st[i_back])
        res.check(f'not visible within image_timeout + {IMAGE_TIMEOUT_SLACK:g} s of the kill',
                  lost_after is not None and lost_after <= image_timeout + IMAGE_TIMEOUT_SLACK,
                  f'{_fmt(lost_after, "s")} (image_timeout {image_timeout:g} s)')
        out = (st > t_kill) & (vis == 0.0) & (st < (back if back is not None else st[-1] + 1))
        clock_range = float(np.ptp(tau_clock[out])) if out.any() else math.nan
        res.check('while not visible the trajectory clock is frozen', out.any() and clock_range == 0.0,
                  f'{int(out.sum())} steps without an image, clock range {clock_range:g} s')
        peak_out = float(np.nanmax(err[out])) if out.any() else math.nan
        res.check(f'the arm holds while the camera is out (true error below {OUTAGE_ERROR_BOUND:g} V)',
                  peak_out < OUTAGE_ERROR_BOUND, f'{peak_out:.3g} V')
        res.check('frames come back from the restarted camera', back is not None,
                  f'{_fmt(None if back is None else (back - t_restart) * 1e-9, "s")} after the restart')
        rec = None if back is None else _recovery(st, err, int(back), CONVERGED_ERROR)
        res.check(f'tracking again below {CONVERGED_ERROR:g} V after the camera returns', rec is not None
                  and g.tracking_at_end(), f'{_fmt(rec, "s")} after the first new frame; {g.end_phases()}')
        status = g.last_status('controller')
        res.check('no image message rejected', status.get('images_rejected') == '0',
                  f"images_rejected = {status.get('images_rejected')}")
        g.common_checks(res, expected_killed=1)
        res.figures |= {
            'recovery time': f'{_fmt(rec, "s")} after the first new frame; camera out for '
                             f'{_fmt(None if back is None else (back - t_kill) * 1e-9, "s")}',
            'peak error': f'{_fmt(peak_out, "V")} while out; {_fmt(float(np.nanmax(err[st > t_kill])), "V")} overall',
            'messages rejected': status.get('images_rejected', 'n/a')}
    return res


def controller_kill_restart(run_dir: Path) -> CaseResult:
    """The controller process killed (the plant watchdog stops the arm) and restarted (realtime).

    Injected: the controller process SIGKILLed while the arm moves (tracking the line for 0.5 s; realtime),
    then started again 1 s later. (Killed during reaching instead, the brake leaves the arm wherever it stops;
    from some of those points the reaching law takes it to a part of the Cartesian region's boundary that the
    camera does not see, and there it stays: see README, "Behaviour worth knowing".)
    Holds: the plant's watchdog applies zero torque within watchdog.timeout (+20 ms) and keeps it until the new
    controller commands; the trip is on /scara_plant/status (level ERROR) and logged once; the brake (2 N m
    s/rad) takes the joint speeds below 5 % of their value at the kill within 1 s; the restarted controller
    reaches, sees and tracks again below 1.3 mV within 8 s of its first command; the watchdog reports the
    recovery.
    """
    res = CaseResult('controller_kill_restart')
    timeout = 0.1
    brake = {'watchdog.timeout': timeout, 'watchdog.brake_damping': 2.0}
    with Graph('line', run_dir, {'scara_plant': brake}) as g:
        if not res.check('tracking before the fault', g.spin_until(_tracking_for(g, KILL_AFTER_TRACKING), 60.0),
                         f'plant time {g.plant_time():.2f} s, dead: {g.dead()}'):
            g.stop()
            g.common_checks(res)
            return res
        t_kill = g.kill('controller')
        g.spin(1.0)
        t_restart = g.restart('controller')
        g.spin_until(lambda: bool(g.states) and g.state_stamps()[-1] > t_restart and g.value('phase') == 2.0
                     and g.value('image_error') < CONVERGED_ERROR, CONVERGE_TIME_BOUND + 20.0)
        g.spin(1.0)
        g.stop()
        js_t = np.array([s for s, *_ in g.js], dtype=np.int64)
        v = np.array([x[2] for x in g.js])
        eff = np.array([x[3] for x in g.js])
        st = g.state_stamps()
        dt_ns = round(float(g.scn.plant['control_period']) * 1e9)
        first_new = _first_index(st > t_restart)
        t_first_cmd = int(st[first_new]) if first_new is not None else None
        zero = np.all(eff == 0.0, axis=1)
        i_zero = _first_index((js_t > t_kill) & zero)
        to_zero = None if i_zero is None else (js_t[i_zero] - dt_ns - t_kill) * 1e-9
        res.check(f'zero torque within watchdog.timeout + {WATCHDOG_SLACK:g} s of the kill',
                  to_zero is not None and to_zero <= timeout + WATCHDOG_SLACK, f'{_fmt(to_zero, "s")}')
        held = (js_t > (js_t[i_zero] if i_zero is not None else t_kill)) & (
            js_t <= (t_first_cmd if t_first_cmd is not None else js_t[-1]))
        res.check('zero torque until the restarted controller commands', bool(zero[held].all()) and held.any(),
                  f'{int(held.sum())} periods, {int((~zero[held]).sum())} with torque')
        speed = np.max(np.abs(v), axis=1)
        before = speed[(js_t > t_kill - 50_000_000) & (js_t <= t_kill)]
        v_kill = float(before.max()) if before.size else math.nan
        braked = held & (js_t <= (js_t[i_zero] if i_zero is not None else t_kill) + round(BRAKE_TIME * 1e9))
        v_end = float(speed[braked][-1]) if braked.any() else math.nan
        res.check(f'the brake stops the arm: joint speed below {VELOCITY_DECAY:g} x its value at the kill within '
                  f'{BRAKE_TIME:g} s', v_end < VELOCITY_DECAY * v_kill,
                  f'{v_kill:.3g} rad/s at the kill, {v_end:.3g} rad/s {BRAKE_TIME:g} s after the trip')
        plant_log = (run_dir / 'scara_plant.log').read_text(errors='replace').splitlines()
        end = t_first_cmd if t_first_cmd is not None else js_t[-1]
        trips = [_log_time(x) for x in plant_log if 'watchdog: no valid command' in x]
        in_episode = [t for t in trips if t_kill <= t <= end]
        resumed = [_log_time(x) for x in plant_log if 'watchdog: cleared after' in x]   # sim_plant/supervisor.py
        res.check('the trip logged once in the episode, the recovery logged',
                  len(in_episode) == 1 and any(t >= end - 50_000_000 for t in resumed),
                  f'{len(in_episode)} trip line(s) between the kill and the new controller, {len(resumed)} '
                  f'recovery line(s); {len(trips) - len(in_episode)} other trip(s) (the controller late by more '
                  'than the timeout on this host)')
        reports = [(lv, msg, kv) for ts, lv, msg, kv in g.status.get('scara_plant', []) if ts * 1e9 > t_kill]
        res.check('the plant status reports the trip (ERROR, supervisor: watchdog) and then ok',
                  any(lv == 2 and kv.get('supervisor') == 'watchdog' for lv, _, kv in reports)
                  and bool(reports) and reports[-1][2].get('supervisor') == 'ok',
                  f'{len(reports)} status messages after the kill; last: '
                  f"{reports[-1][1] if reports else 'none'}")
        err = g.true_error()
        rec = None if t_first_cmd is None else _recovery(st, err, t_first_cmd, CONVERGED_ERROR)
        res.check(f'the restarted controller converges: tracking below {CONVERGED_ERROR:g} V within '
                  f'{CONVERGE_TIME_BOUND:g} s of its first command', rec is not None and rec <= CONVERGE_TIME_BOUND
                  and g.tracking_at_end(),
                  f'{_fmt(rec, "s")}; final error {_fmt(float(err[-1]), "V")}; {g.end_phases()}')
        g.common_checks(res, expected_killed=1)
        startup = None if t_first_cmd is None else (t_first_cmd - t_restart) * 1e-9
        res.figures |= {
            'recovery time': f'zero torque {_fmt(to_zero, "s")} after the kill; converged {_fmt(rec, "s")} after '
                             f'the new controller\'s first command ({_fmt(startup, "s")} start-up)',
            'peak error': f'joint speed {v_kill:.3g} rad/s at the kill, {v_end:.3g} rad/s {BRAKE_TIME:g} s after '
                          'the trip',
            'messages rejected': '0'}
    return res


# -- the rogue publisher (its own process: ``python -m dual_space_controller.tools.faults rogue``) ----------------

def rogue_messages(joint_names: Sequence[str], m: int) -> list[tuple[str, str, Callable[[int], Any]]]:
    """The rogue's cycle: (topic key, the reason the receiver must give, builder(now_ns) -> message).

    Topic keys: ``joint_states`` and ``image_points`` (the controller's inputs), ``commands`` (the plant's),
    ``marker`` (the camera's). Every message is malformed or out of range; all carry frame_id ``rogue`` except
    the image messages with a stamp problem (which need a frame to be checked by stamp).
    """
    from geometry_msgs.msg import PointStamped
    from sensor_msgs.msg import JointState

    from dual_space_controller.ros import messages as ros_messages
    from dual_space_controller.ros import topics as ros_topics
    n = len(joint_names)
    names = list(joint_names)

    def js(nm: Sequence[str], q: Sequence[float], v: Sequence[float], lead: float = 0.0) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            msg = JointState()
            msg.header.stamp = ros_messages.time_msg(max(0, now + round(lead * 1e9)))
            msg.header.frame_id = ROGUE_FRAME
            msg.name, msg.position, msg.velocity, msg.effort = list(nm), list(q), list(v), [0.0] * len(nm)
            return msg
        return build

    def img(values: Sequence[float], lead: float = 0.0, frame: str = ROGUE_FRAME) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            return ros_messages.image_points_msg(max(0, now + round(lead * 1e9)), np.array(values, dtype=np.float64),
                                                 frame)
        return build

    def cmd(values: Sequence[float]) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            return ros_messages.command_msg(np.array(values, dtype=np.float64))
        return build

    def marker(x: float, y: float) -> Callable[[int], Any]:
        def build(now: int) -> Any:
            p = PointStamped()
            p.header.stamp = ros_messages.time_msg(now)
            p.header.frame_id = ROGUE_FRAME
            p.point.x, p.point.y = x, y
            return p
        return build

    def garbage(now: int) -> Any:
        """Serialized bytes that are no message of the topic's type (a valid CDR header, then too little)."""
        return b'\x00\x01\x00\x00\xff\xff\xff'

    zeros, ones = [0.0] * n, [1.0] * n
    x_ok = [-0.57, 0.69] * m
    nan, inf = math.nan, math.inf
    return [
        ('joint_states', 'malformed', garbage),
        ('image_points', 'malformed', garbage),
        ('commands', 'malformed', garbage),
        ('marker', 'malformed', garbage),
        ('joint_states', 'unknown_joint', js([*names, 'rogue_joint'], [*zeros, 0.0], [*zeros, 0.0])),
        ('joint_states', 'missing_joint', js(names[:-1], zeros[:-1], zeros[:-1])),
        ('joint_states', 'wrong_size', js(names, zeros[:-1], zeros)),
        ('joint_states', 'non_finite', js(names, [nan, *zeros[1:]], zeros)),
        ('joint_states', 'non_finite', js(names, zeros, [inf, *zeros[1:]])),
        ('joint_states', 'out_of_range', js(names, zeros, [1e6, *zeros[1:]])),
        ('joint_states', 'stamp_backwards', js(names, ones, zeros, lead=-10.0)),
        ('joint_states', 'stamp_future', js(names, ones, zeros, lead=10.0)),
        ('image_points', 'wrong_size', img([])),
        ('image_points', 'wrong_size', img(x_ok * 2)),
        ('image_points', 'non_finite', img([nan, *x_ok[1:]])),
        ('image_points', 'non_finite', img([inf, *x_ok[1:]])),
        ('image_points', 'out_of_range', img([1e6, *x_ok[1:]])),
        ('image_points', 'stamp_backwards', img(x_ok, lead=-10.0, frame=ros_topics.FRAME_IMAGE)),
        ('image_points', 'stamp_future', img(x_ok, lead=10.0, frame=ros_topics.FRAME_IMAGE)),
        ('commands', 'wrong_length', cmd([1.0])),
        ('commands', 'wrong_length', cmd([1.0] * (n + 1))),
        ('commands', 'wrong_length', cmd([])),
        ('commands', 'non_finite', cmd([nan, *zeros[1:]])),
        ('commands', 'non_finite', cmd([inf, *zeros[1:]])),
        ('commands', 'saturated', cmd([1e9, *([-1e9] * (n - 1))])),
        ('marker', 'non_finite', marker(nan, 0.2)),
        ('marker', 'non_finite', marker(0.4, inf)),
    ]


#: Every node of the graph trusting any publisher (``peers.*: ''``): the content checks see every message.
ANY_PEER: dict[str, dict[str, Any]] = {
    'scara_plant': {'peers': {'controller': '', 'camera': ''}},
    'psd_camera': {'peers': {'plant': '', 'controller': ''}},
    'controller': {'peers': {'plant': '', 'camera': ''}},
}
#: The rogue case: the controller and the camera trust any publisher (their inputs meet the content checks);
#: the plant keeps its controller lock (the rogue's commands are refused, whatever they hold).
ROGUE_PEERS: dict[str, dict[str, Any]] = {k: v for k, v in ANY_PEER.items() if k != 'scara_plant'}
#: The stranger's well-formed commands (N m): far from the controller's, so an applied one would show.
STRANGER_TORQUE = (3.0, -3.0)
STRANGER_RATE = 200.0      #: Hz, per topic
STRANGER_DURATION = 2.0    #: s


def stranger_main(argv: Sequence[str]) -> int:
    """The stranger process: well-formed commands and joint states from a second node; write the counts, exit 0."""
    ap = argparse.ArgumentParser(prog='faults stranger')
    ap.add_argument('--counts', required=True, help='JSON file of the messages sent per topic')
    ap.add_argument('--joints', default='joint1,joint2')
    args = ap.parse_args(list(argv))
    import rclpy
    from rclpy.node import Node
    from rclpy.utilities import try_shutdown
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from dual_space_controller.ros import messages as ros_messages
    from dual_space_controller.ros import topics as ros_topics
    rclpy.init(args=['stranger'])
    node = Node('stranger')
    qos = ros_topics.LOOP_QOS
    cmd_pub = node.create_publisher(Float64MultiArray, ros_topics.TOPIC_COMMANDS, qos)
    js_pub = node.create_publisher(JointState, ros_topics.TOPIC_JOINT_STATES, qos)
    names = args.joints.split(',')
    sent = {'commands': 0, 'joint_states': 0}
    try:
        end = time.monotonic() + 30.0
        while cmd_pub.get_subscription_count() < 1 or js_pub.get_subscription_count() < 1:
            if time.monotonic() > end:
                print('stranger: error: the nodes did not subscribe within 30 s', file=sys.stderr)
                return 1
            time.sleep(0.05)
        time.sleep(0.5)                  # the other side of the discovery
        t_start = time.time_ns()
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < STRANGER_DURATION:
            cmd_pub.publish(Float64MultiArray(data=list(STRANGER_TORQUE)))
            js = JointState(name=names, position=[0.0] * len(names), velocity=[0.0] * len(names),
                            effort=[0.0] * len(names))
            js.header.stamp = ros_messages.time_msg(time.time_ns())
            js.header.frame_id = ROGUE_FRAME       # well-formed; the frame only lets the case's decoder skip it
            js_pub.publish(js)
            sent['commands'] += 1
            sent['joint_states'] += 1
            k += 1
            delay = t0 + k / STRANGER_RATE - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t_end = time.time_ns()
        time.sleep(0.5)
        Path(args.counts).write_text(json.dumps({'sent': sent, 'start_ns': t_start, 'end_ns': t_end}, indent=1))
    finally:
        node.destroy_node()
        try_shutdown()
    return 0


def rogue_main(argv: Sequence[str]) -> int:
    """The rogue publisher process: wait for the nodes' subscriptions, flood, write the counts, exit 0."""
    ap = argparse.ArgumentParser(prog='faults rogue')
    ap.add_argument('--rate', type=float, default=ROGUE_RATE, help='messages per second, all topics')
    ap.add_argument('--duration', type=float, default=ROGUE_DURATION)
    ap.add_argument('--counts', required=True, help='JSON file of the messages sent per topic and reason')
    ap.add_argument('--joints', default='joint1,joint2')
    ap.add_argument('--points', type=int, default=1)
    args = ap.parse_args(list(argv))
    import rclpy
    from geometry_msgs.msg import PointStamped, PoseArray
    from rclpy.node import Node
    from rclpy.utilities import try_shutdown
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from dual_space_controller.ros import topics as ros_topics
    rclpy.init(args=['rogue'])
    node = Node('rogue_publisher')
    qos = ros_topics.LOOP_QOS
    pubs = {'joint_states': node.create_publisher(JointState, ros_topics.TOPIC_JOINT_STATES, qos),
            'image_points': node.create_publisher(PoseArray, ros_topics.TOPIC_IMAGE_POINTS, qos),
            'commands': node.create_publisher(Float64MultiArray, ros_topics.TOPIC_COMMANDS, qos),
            'marker': node.create_publisher(PointStamped, ros_topics.TOPIC_MARKER, qos)}
    need = {'joint_states': 2, 'image_points': 1, 'commands': 1, 'marker': 2}   # (+ the collector's)
    cycle = rogue_messages(args.joints.split(','), args.points)
    sent: dict[str, int] = {}
    try:
        end = time.monotonic() + 30.0
        while any(pubs[k].get_subscription_count() < n for k, n in need.items()):
            if time.monotonic() > end:
                print('rogue: error: the nodes did not subscribe within 30 s', file=sys.stderr)
                return 1
            time.sleep(0.05)
        time.sleep(0.5)                  # the other side of the discovery
        t_start = time.time_ns()
        period = 1.0 / args.rate
        t0 = time.monotonic()
        k = 0
        i = 0
        while time.monotonic() - t0 < args.duration:
            topic, reason, build = cycle[i % len(cycle)]
            i += 1
            if reason == 'saturated' and (i // len(cycle)) % SATURATED_EVERY:
                continue
            pubs[topic].publish(build(time.time_ns()))
            key = f'{topic}.{reason}'
            sent[key] = sent.get(key, 0) + 1
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t_end = time.time_ns()
        time.sleep(1.0)                  # reliable delivery: keep the writers alive for retransmissions
        Path(args.counts).write_text(json.dumps({'sent': sent, 'start_ns': t_start, 'end_ns': t_end,
                                                 'messages': k}, indent=1))
    finally:
        node.destroy_node()
        try_shutdown()
    return 0


def stranger_publisher(run_dir: Path) -> CaseResult:
    """A second, well-formed publisher of commands and joint states (realtime, default peers).

    Injected: while the arm tracks the line (realtime), a process with another node name publishes well-formed
    commands of [3, -3] N m and well-formed joint states (q = 0) at 200 Hz each for 2 s.
    Holds: the plant applies commands from its controller only -- the stranger's are refused and counted
    (``rejected.foreign_publisher``), no applied torque equals the stranger's; the controller refuses the
    stranger's joint states likewise; the arm holds (true error below 5 mV: the stranger's messages cost the
    loop CPU) and tracks below 1.3 mV after it.
    """
    res = CaseResult('stranger_publisher')
    counts_file = run_dir / 'stranger_counts.json'
    with Graph('line', run_dir) as g:
        if not res.check('tracking before the fault', g.spin_until(_tracking_for(g, 0.5), 60.0),
                         f'plant time {g.plant_time():.2f} s, dead: {g.dead()}'):
            g.stop()
            g.common_checks(res)
            return res
        log = g.run_intruder(res, 'stranger', counts_file, 2.0)
        if log is None:
            return res
        plant, ctl = g.last_status('scara_plant'), g.last_status('controller')
        refused_cmd = int(plant.get('rejected.foreign_publisher', '-1'))
        refused_js = int(ctl.get('joint_state.rejected.foreign_publisher', '-1'))
        res.check('the stranger\'s commands refused and counted by the plant', 0 < refused_cmd
                  <= log['sent']['commands'], f"{refused_cmd} of {log['sent']['commands']} refused")
        res.check('the stranger\'s joint states refused and counted by the controller', 0 < refused_js
                  <= log['sent']['joint_states'], f"{refused_js} of {log['sent']['joint_states']} refused")
        applied = [e for _, _, _, e in g.js if len(e) == 2 and (float(e[0]), float(e[1])) == STRANGER_TORQUE]
        res.check('no applied torque is the stranger\'s', not applied and bool(g.js),
                  f'{len(applied)} of {len(g.js)} joint states with effort {list(STRANGER_TORQUE)} N m')
        st = g.state_stamps()
        err = g.true_error()
        during = (st >= log['start_ns']) & (st <= log['end_ns'])
        peak = float(np.nanmax(err[during])) if during.any() else math.nan
        final = float(err[-1]) if err.size else math.nan
        res.check(f'the arm holds during it (true error below {OUTAGE_ERROR_BOUND:g} V) and tracks below '
                  f'{CONVERGED_ERROR:g} V after it', peak < OUTAGE_ERROR_BOUND and final < CONVERGED_ERROR
                  and g.tracking_at_end(), f'peak error during it {peak:.3g} V, final {final:.3g} V; {g.end_phases()}')
        g.common_checks(res)
        res.figures |= {'peak error': f'{_fmt(peak, "V")} during it',
                        'messages rejected': f'{refused_cmd} commands, {refused_js} joint states'}
    return res


def rogue_publisher(run_dir: Path) -> CaseResult:
    """A rogue publisher floods every input topic (realtime).

    Injected: a rogue process publishes 1000 malformed or out-of-range messages per second for 2 s on every
    input topic while the arm tracks the line (realtime): joint states with unknown or missing joints, wrong
    sizes, NaN, inf, |v| = 1e6 rad/s, stamps 10 s in the past or future; image points with the wrong number of
    points, inf or a single NaN, 1e6 V, stamps in the past or future; commands of the wrong length, NaN, inf and
    (4 per second) 1e9 N m; marker positions with NaN or inf. The controller and the camera run with
    ``peers.*: ''`` (any publisher), so that each message meets their content checks; the plant keeps its lock on
    the controller's publisher (the plant's content checks and saturation are the lockstep test's, in
    test_faults_ros.py).
    Holds: no node crashes or logs a traceback; every rejected message is counted by reason on the status topics
    (marker messages exactly as many as were sent; joint states and image points, keep-last 100 realtime inputs,
    at least one and at most as many); every rogue command is refused by the plant as not its controller's;
    after the flood the arm tracks again below 1.3 mV.
    """
    res = CaseResult('rogue_publisher')
    counts_file = run_dir / 'rogue_counts.json'
    with Graph('line', run_dir, nodes=ROGUE_PEERS) as g:
        if not res.check('tracking before the fault', g.spin_until(_tracking_for(g, 0.5), 60.0),
                         f'plant time {g.plant_time():.2f} s, dead: {g.dead()}'):
            g.stop()
            g.common_checks(res)
            return res
        rogue_log = g.run_intruder(res, 'rogue', counts_file, 3.0)
        if rogue_log is None:
            return res
        sent: dict[str, int] = rogue_log['sent']
        ctl, cam, plant = g.last_status('controller'), g.last_status('psd_camera'), g.last_status('scara_plant')

        def got(status: Mapping[str, str], key: str) -> int:
            return int(status.get(key, '-1'))

        exact, bounded = [], []
        commands_sent = 0
        for key, n in sorted(sent.items()):
            topic, reason = key.split('.', 1)
            if topic == 'image_points':
                bounded.append((key, n, got(ctl, f'image.rejected.{reason}')))
            elif topic == 'marker':
                exact.append((key, n, got(cam, f'rejected.{reason}')))
            elif topic == 'joint_states':
                bounded.append((key, n, got(ctl, f'joint_state.rejected.{reason}')))
            else:
                commands_sent += n
        queued, latest = _merge(exact), _merge(bounded)
        res.check('marker messages: every one rejected and counted by reason',
                  all(c == n for _, n, c in queued), '; '.join(f'{k}: {c}/{n}' for k, n, c in queued))
        res.check('joint states and image points (keep-last 100 realtime inputs: a flood may overflow them): each '
                  'reason counted, never more than sent',
                  all(0 < c <= n for _, n, c in latest), '; '.join(f'{k}: {c}/{n}' for k, n, c in latest))
        refused = got(plant, 'rejected.foreign_publisher')
        res.check('every command (malformed, non-finite, 1e9 N m) refused by the plant as not its controller\'s',
                  0 < refused <= commands_sent, f'{refused} refused of {commands_sent} sent')
        st = g.state_stamps()
        err = g.true_error()
        during = (st >= rogue_log['start_ns']) & (st <= rogue_log['end_ns'])
        peak = float(np.nanmax(err[during])) if during.any() else math.nan
        rec = _recovery(st, err, int(rogue_log['end_ns']), CONVERGED_ERROR)
        res.check(f'tracking below {CONVERGED_ERROR:g} V after the flood', rec is not None and g.tracking_at_end(),
                  f'{_fmt(rec, "s")} after it; peak error during it {peak:.3g} V; {g.end_phases()}')
        g.common_checks(res)
        total = sum(c for _, _, c in queued) + sum(c for _, _, c in latest)
        res.figures |= {'recovery time': f'{_fmt(rec, "s")} after the flood',
                        'peak error': f'{_fmt(peak, "V")} during the flood',
                        'messages rejected': f'{total} of {rogue_log["messages"]} sent (by the receivers\' counters)'}
    return res


def _merge(rows: Sequence[tuple[str, int, int]]) -> list[tuple[str, int, int]]:
    """(key, sent, counted): the sent counts of rows with the same key summed (builders share reasons)."""
    out: dict[str, list[int]] = {}
    for key, n, c in rows:
        cur = out.setdefault(key, [0, c])
        cur[0] += n
    return [(k, v[0], v[1]) for k, v in out.items()]


# ---------------------------------------------------------------------------------------------------------
# Parameters: garbage files, each parameter wrong in turn (start-up and run time)

#: The nodes: (executable module, parameter table).
def node_tables() -> dict[str, tuple[str, ParamTable]]:
    """Each node's module and its full parameter table (core + ROS-only)."""
    from dual_space_controller.ros import controller_node
    from sim_plant import camera_node, plant_node

    return {'scara_plant': ('sim_plant.plant_node', plant_node.NODE_TABLE),
            'psd_camera': ('sim_plant.camera_node', camera_node.NODE_TABLE),
            'controller': ('dual_space_controller.ros.controller_node', controller_node.NODE_TABLE)}


_NO_RULE_TEXT = {'bool': 3, 'integer': 'seven', 'double': 'not a number', 'string': 12345}


def wrong_value(spec: ParamSpec) -> tuple[Any, str]:
    """A value that breaks ``spec``'s rules, and which rule: a bound, a choice, a length, else the type.

    Rules are preferred to type errors (they need the table's checks, not rclpy's): below ``min`` (or at an
    exclusive min), above ``max``, a string not among ``choices``, an odd order (``_even``), a list of the
    wrong length; otherwise a value of another type.
    """
    base = spec.type.removesuffix('_array')
    array = spec.type.endswith('_array')

    def wrap(x: Any) -> Any:
        n = (spec.length or len(spec.default) or 1) if array else 1
        return [x] * n if array else x

    if spec.choices:
        return wrap('no_such_choice'), f'one of {", ".join(spec.choices)}'
    if base in ('integer', 'double') and spec.min is not None:
        x = spec.min if spec.min_exclusive else spec.min - 1
        return wrap(int(x) if base == 'integer' else float(x)), f"{'>' if spec.min_exclusive else '>='} {spec.min:g}"
    if base in ('integer', 'double') and spec.max is not None:
        x = spec.max + 1
        return wrap(int(x) if base == 'integer' else float(x)), f'<= {spec.max:g}'
    if spec.check is not None and base == 'integer':
        return 21, 'the extra rule (odd)'
    if array and spec.length:
        return [spec.default[0] if spec.default else 1.0] * (spec.length + 1), f'{spec.length} elements'
    if array:
        return 'not a list', 'a list'
    return _NO_RULE_TEXT[base], f'a {base}'


def wrong_values(table: ParamTable) -> list[tuple[str, Any, str]]:
    """(name, wrong value, rule) for every parameter of ``table``."""
    return [(s.name, *wrong_value(s)) for s in table]


def check_startup(node: str, name: str, value: Any, run_dir: Path) -> tuple[int, str]:
    """Start ``node``'s ``main()`` here with a parameter file setting ``name`` to ``value``; (status, stderr).

    The executable's own code path (``rclpy.init`` with ``--params-file``, construction, ``run_node``'s
    error handling): the exit status it would return and what it printed. The file is the only one: rcl
    (Jazzy) silently keeps a parameter's first type when a later ``--params-file`` gives it a value of
    another type, so a wrongly typed value layered over ``config/<node>.yaml`` never reaches the node (the
    offline tools and ``experiment`` validate the files themselves and do see it). A value the node accepts
    would make it spin: SIGALRM stops it after :data:`PARAM_CHECK_TIMEOUT` (status 0 then: the check fails).
    """
    import importlib
    import tempfile

    module, _table = node_tables()[node]
    path = run_dir / f'{node}--{name}.yaml'
    write_param_file(path, {node: {name: value}})
    main = importlib.import_module(module).main

    def stop(_sig: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, stop)
    signal.setitimer(signal.ITIMER_REAL, PARAM_CHECK_TIMEOUT)
    # a real file, not a StringIO: the EventsExecutor enables faulthandler on sys.stderr's descriptor
    with tempfile.TemporaryFile('w+') as err:
        try:
            with contextlib.redirect_stderr(err):
                status = int(main([node, '--ros-args', '--params-file', str(path)]))
        except KeyboardInterrupt:
            status = 0
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, old)
        err.seek(0)
        text = err.read()
    return status, text


def check_runtime(table_nodes: Mapping[str, Any], wrong: Mapping[str, Sequence[tuple[str, Any, str]]]
                  ) -> list[tuple[str, str, bool, str]]:
    """Set every wrong value on the running nodes; (node, name, refused and unchanged, reason)."""
    from rclpy.exceptions import ParameterUninitializedException
    from rclpy.parameter import Parameter

    def value_of(node: Any, name: str) -> Any:
        try:
            return node.get_parameter(name).value
        except ParameterUninitializedException:    # an empty array parameter (declared by type)
            return []

    out = []
    for node_name, node in table_nodes.items():
        for name, value, _rule in wrong[node_name]:
            before = value_of(node, name)
            try:
                r = node.set_parameters([Parameter(name, value=value)])[0]
                ok, reason = not r.successful, r.reason
            except Exception as e:    # rclpy raises for some type mismatches: refused as well
                ok, reason = True, f'{type(e).__name__}: {e}'
            out.append((node_name, name, ok and _same(before, value_of(node, name)), reason))
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list | tuple) or isinstance(b, list | tuple) or hasattr(a, 'tolist'):
        return list(a) == list(b)
    return bool(a == b)


GARBAGE = b'\x00\xff\xfe garbage: [unclosed, {\n\t- ::: not yaml\n'


def parameter_files(run_dir: Path) -> CaseResult:
    """Garbage parameter files and every parameter wrong in turn, at start-up and at run time.

    Injected: for each node, a parameter file of garbage (a node process each); every parameter of every node
    (core and ROS-only) set to a value that breaks its rule, one file per parameter, at start-up (the
    executable's main(), in this process); the same values set at run time through the parameter service (the
    three nodes running in this process).
    Holds: garbage -> exit status 1 with the parse error on stderr, no traceback; each wrong parameter -> exit
    status 1 and the parameter named on stderr; at run time every one refused (by its rule, or read-only) and
    the value unchanged.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from dual_space_controller.tools.scenario import scenario_files

    res = CaseResult('parameter_files')
    run_dir.mkdir(parents=True, exist_ok=True)
    tables = node_tables()
    env = harness.child_env()
    base = scenario_files('line')
    procs = []
    try:
        for node, (module, _t) in tables.items():
            bad = run_dir / f'{node}-garbage.yaml'
            bad.write_bytes(GARBAGE)
            argv = [sys.executable, '-m', module, '--ros-args', '--params-file', str(bad)]
            procs.append((node, subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                                 stdin=subprocess.DEVNULL, text=True)))
        garbage = []
        for node, p in procs:
            try:
                _o, err = p.communicate(timeout=NODE_EXIT_TIMEOUT)
            except subprocess.TimeoutExpired:
                p.kill()
                _o, err = p.communicate()
            garbage.append((node, p.returncode, err))
    finally:
        for _n, p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for node, rc, err in garbage:
        res.check(f'{node}: a garbage file -> exit 1, the error on stderr, no traceback',
                  rc == 1 and 'error' in err.lower() and 'Traceback' not in err,
                  f'exit {rc}: {err.strip().splitlines()[-1][:160] if err.strip() else "(no stderr)"}')
    wrong = {node: wrong_values(t) for node, (_m, t) in tables.items()}
    startup_fail: list[str] = []
    n_startup = 0
    for node, rows in wrong.items():
        for name, value, rule in rows:
            status, err = check_startup(node, name, value, run_dir)
            n_startup += 1
            if status != 1 or f"parameter '{name}'" not in err:
                startup_fail.append(f'{node} {name}={value!r} (rule {rule}): exit {status}, {err.strip()[-200:]!r}')
    res.check('start-up: every parameter of every node wrong in turn -> exit 1 naming it',
              not startup_fail, f'{n_startup - len(startup_fail)}/{n_startup} refused' +
              ('; ' + ' | '.join(startup_fail[:5]) if startup_fail else ''))
    ctx = Context()
    rclpy.init(args=['faults', '--ros-args', *[a for f in base for a in ('--params-file', str(f))]], context=ctx)
    nodes: dict[str, Any] = {}
    try:
        from dual_space_controller.ros.controller_node import ControllerNode
        from sim_plant.camera_node import CameraNode
        from sim_plant.plant_node import PlantNode

        lockstep = [Parameter('mode', value='lockstep')]
        nodes = {'scara_plant': PlantNode(context=ctx, parameter_overrides=lockstep),
                 'psd_camera': CameraNode(context=ctx, parameter_overrides=lockstep),
                 'controller': ControllerNode(context=ctx, parameter_overrides=lockstep)}
        runtime = check_runtime(nodes, wrong)
    finally:
        for n in nodes.values():
            n.destroy_node()
        from rclpy.utilities import try_shutdown

        try_shutdown(context=ctx)
    bad_rt = [f'{n} {p}: {why[:120]}' for n, p, ok, why in runtime if not ok]
    res.check('run time: every wrong value refused, the parameter unchanged', not bad_rt,
              f'{len(runtime) - len(bad_rt)}/{len(runtime)} refused'
              + ('; ' + ' | '.join(bad_rt[:5]) if bad_rt else ''))
    res.figures |= {'recovery time': 'n/a', 'peak error': 'n/a', 'peak torque': 'n/a',
                    'messages rejected': f'{len(garbage)} garbage files, {n_startup} wrong files at start-up, '
                                         f'{len(runtime)} run-time sets: all refused'
                    if res.passed else 'see the checks'}
    return res


# ---------------------------------------------------------------------------------------------------------
# The suite


def _case(fault: str, fn: Callable[[Path], CaseResult]) -> FaultCase:
    """A FaultCase from a case function whose docstring has an 'Injected: ...' and a 'Holds: ...' paragraph."""
    doc = ' '.join((fn.__doc__ or '').split())
    _, _, rest = doc.partition('Injected:')
    injected, _, holds = rest.partition('Holds:')
    if not injected.strip() or not holds.strip():
        raise ValueError(f'{fn.__name__}: the docstring must state what is injected and what must hold')
    return FaultCase(fn.__name__, fault, injected.strip(), holds.strip(), fn)


#: Every fault case, in the order of the table (the tests run the same functions).
CASES: list[FaultCase] = [
    _case('camera dropout 0.1 s', camera_dropout_short),
    _case('camera dropout 0.5 s', camera_dropout_long),
    _case('camera latency 20 ms', camera_latency),
    _case('camera latency 20 ms, compensated', camera_latency_compensated),
    _case('PSD noise 1 mV', camera_noise),
    _case('camera killed and restarted', camera_kill_restart),
    _case('controller killed and restarted', controller_kill_restart),
    _case('rogue publisher', rogue_publisher),
    _case('a second publisher of commands', stranger_publisher),
    _case('bad parameter files', parameter_files),
]
CASE_BY_NAME = {c.name: c for c in CASES}


def run_case(case: FaultCase, run_dir: Path) -> CaseResult:
    """Run one case (errors of the runner itself become a failed check, never an exception)."""
    t0 = time.monotonic()
    try:
        res = case.run(run_dir)
    except Exception as e:    # a failed case, reported with its cause, must not stop the suite
        import traceback

        res = CaseResult(case.name)
        res.check('the case ran', False, f'{type(e).__name__}: {e}\n{traceback.format_exc()}')
    res.wall_time = time.monotonic() - t0
    return res


def table_markdown(results: Sequence[tuple[FaultCase, CaseResult]]) -> str:
    """The Markdown table of the README: fault, what was injected, what held, the measured figures."""
    lines = ['| fault | injected | what held | recovery time | peak error | peak torque | messages rejected |',
             '|---|---|---|---|---|---|---|']
    for case, r in results:
        verdict = 'all held' if r.passed else 'FAILED: ' + '; '.join(c.what for c in r.checks if not c.ok)
        figures = (r.figures.get(k, 'n/a') for k in ('recovery time', 'peak error', 'peak torque', 'messages rejected'))
        cells = [case.fault, case.injected, f'{verdict}: {case.holds}', *figures]
        lines.append('| ' + ' | '.join(c.replace('|', '\\|') for c in cells) + ' |')
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``faults`` (and ``faults rogue ...``, the rogue publisher process)."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list[:1] == ['rogue']:
        return rogue_main(args_list[1:])
    if args_list[:1] == ['stranger']:
        return stranger_main(args_list[1:])
    ap = argparse.ArgumentParser(prog='faults', description='Run the fault-injection cases on the ROS 2 graph and '
                                 'write the table of what held (OUT/faults.md, OUT/faults.json).')
    ap.add_argument('--out', default='out/faults', help='output directory')
    ap.add_argument('--case', action='append', default=[], choices=sorted(CASE_BY_NAME), help='run only these')
    ap.add_argument('--domain-id', type=int, default=None,
                    help='ROS_DOMAIN_ID of the first case (+1 per case); default: the environment\'s, else 0')
    ap.add_argument('--list', action='store_true', help='list the cases and exit')
    args = ap.parse_args(args_list)
    if args.list:
        for c in CASES:
            print(f'{c.name}: {c.injected}')
        return 0
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    base = args.domain_id if args.domain_id is not None else int(os.environ.get('ROS_DOMAIN_ID', '0'))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    selected = [CASE_BY_NAME[n] for n in args.case] if args.case else CASES
    results: list[tuple[FaultCase, CaseResult]] = []
    for i, case in enumerate(selected):
        domain = base + i
        os.environ['ROS_DOMAIN_ID'] = str(domain if domain <= 230 else 1 + (domain - 1) % 230)
        r = run_case(case, (out / case.name).resolve())
        results.append((case, r))
        print(f"faults: {case.name}: {'ok' if r.passed else 'FAILED'} in {r.wall_time:.1f} s; "
              + '; '.join(f'{k}: {v}' for k, v in r.figures.items()), flush=True)
        if not r.passed:
            print(r.failures(), file=sys.stderr, flush=True)
    (out / 'faults.md').write_text(table_markdown(results))
    (out / 'faults.json').write_text(json.dumps(
        [{'case': c.name, 'fault': c.fault, 'injected': c.injected, 'holds': c.holds, 'passed': r.passed,
          'wall_time_s': r.wall_time, 'figures': r.figures,
          'checks': [{'what': k.what, 'ok': k.ok, 'detail': k.detail} for k in r.checks]} for c, r in results],
        indent=1))
    ok = all(r.passed for _, r in results)
    print(f"faults: {sum(r.passed for _, r in results)}/{len(results)} cases held; wrote {out / 'faults.md'}")
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
