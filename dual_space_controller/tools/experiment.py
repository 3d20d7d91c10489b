# mypy: allow-untyped-calls
"""``experiment``: run a scenario on the ROS 2 graph (plant, camera, controller) and report like ``simulate``.

    experiment --scenario line|ellipse|FILE.yaml --mode lockstep|realtime [--duration S]
               [--params-file FILE ...] [--out DIR] [--in-process] [--priority N] [--no-plots]

The parameter files are the scenario's (:func:`~dual_space_controller.tools.scenario.scenario_files`), validated
first with :func:`~dual_space_controller.tools.scenario.load_scenario` (a bad file: the reason on stderr, exit 1).
The three nodes then run as separate processes (``python -m sim_plant.plant_node --ros-args --params-file F1
... -p mode:=... -p duration:=...``, likewise ``sim_plant.camera_node`` and
``dual_space_controller.ros.controller_node``), each with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and the
runner's ``ROS_DOMAIN_ID``; their output goes to ``DIR/<node>.log``. ``--in-process`` runs the three nodes on
one executor in this process instead. In realtime mode the node processes (and this process while it
collects) run under SCHED_FIFO ``--priority`` (default 20; 0: normal scheduling; refused without the
privilege: a warning): on this 2-core machine that cut the missed control periods about fourfold.

An in-process collector node records what the nodes publish (joint states, marker, image points, controller
state, commands). The plant ends the run itself after ``duration`` (it is given ``-p duration:=``); then the
camera and the controller are stopped with SIGINT, SIGTERM after 5 s, SIGKILL after 5 s more. The exit status
is 1 if any node failed (non-zero exit, a crash, or no end within the time limit), else 0.

Outputs (as ``simulate``): ``DIR/metrics.json``, ``DIR/timeseries.csv`` (one row per control step, the
columns of :func:`~dual_space_controller.tools.offline.timeseries_columns`), ``DIR/meta.json``, the plots and
``DIR/summary.md``, computed from the published messages; the true Lyapunov function uses the plant model of
the scenario's plant parameters and θ_true, as the offline loop does. ``metrics.json`` also has the plant's
loop statistics (key ``plant_loop``: steps/s in lockstep; lateness, misses and latency in realtime).
Default DIR: ``out/<scenario>-<mode>``.

Extending: :func:`run_experiment` takes ``extra`` child processes (:class:`ChildSpec`, e.g. a recorder); they
are started first and, when ``subscribes`` is set, counted in the nodes' ``wait_for_subscribers``.
Exit status 0 on success, 1 on any error, 2 on bad usage.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from dual_space_controller.core.errors import DscError
from dual_space_controller.tools.scenario import Scenario, load_scenario

#: Seconds to wait after SIGINT, then after SIGTERM, before the next signal.
STOP_TIMEOUT = 5.0

#: Realtime mode: SCHED_FIFO priority of the node processes (the machine's 2 cores are shared; see the report).
REALTIME_PRIORITY = 20

PLANT_MODULE = 'sim_plant.plant_node'
CAMERA_MODULE = 'sim_plant.camera_node'
CONTROLLER_MODULE = 'dual_space_controller.ros.controller_node'


# ---------------------------------------------------------------------------------------------------------
# Child processes


@dataclass
class ChildSpec:
    """A process of the run: a name (log file ``<name>.log``) and its argv."""

    name: str
    argv: list[str]
    subscribes: bool = False    #: subscribes to the loop topics (counted in wait_for_subscribers)


@dataclass
class Child:
    """A running child process."""

    spec: ChildSpec
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    signals: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        """The child's name."""
        return self.spec.name

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        """SIGINT, then SIGTERM, then SIGKILL (each after ``timeout`` s); the exit status."""
        for sig, name in ((signal.SIGINT, 'SIGINT'), (signal.SIGTERM, 'SIGTERM'), (signal.SIGKILL, 'SIGKILL')):
            if self.proc.poll() is not None:
                break
            self.signals.append(name)
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                continue
        rc = self.proc.wait()
        self.log.close()
        return rc


def child_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a node process: loopback-only DDS (always), this package importable."""
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    root = str(Path(__file__).resolve().parents[2])
    paths = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    if root not in paths:
        env['PYTHONPATH'] = os.pathsep.join([root, *paths])
    prefixes = [p for p in env.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    if sys.prefix not in prefixes:     # the pip-installed ROS 2 message packages (ament index) live here
        env['AMENT_PREFIX_PATH'] = os.pathsep.join([*prefixes, sys.prefix])
    return env


def ros_args(files: Sequence[Path], params: Mapping[str, Any]) -> list[str]:
    """``--ros-args --params-file F ... -p name:=value ...``."""
    out = ['--ros-args']
    for f in files:
        out += ['--params-file', str(f)]
    for k, v in params.items():
        text = ('true' if v else 'false') if isinstance(v, bool) else repr(v) if isinstance(v, float) else str(v)
        out += ['-p', f'{k}:={text}']
    return out


def node_params(mode: str, duration: float, extra: int = 0, collect: Sequence[str] | None = None,
                priority: int = 0, executor: str = 'events') -> dict[str, dict[str, Any]]:
    """The per-node ``-p`` overrides of a run (``priority``: realtime SCHED_FIFO priority, 0: none).

    ``wait_for_subscribers`` counts the node's peer, the collector where it takes the topic (``collect``:
    default, the mode's), and ``extra`` subscribers of every loop topic (e.g. a recorder process).
    """
    c = set(collect if collect is not None else (COLLECT_LOCKSTEP if mode == 'lockstep' else COLLECT_REALTIME))
    plant_subs = 1 + extra + int('joint_states' in c and 'marker' in c)
    out = {
        'scara_plant': {'mode': mode, 'duration': float(duration), 'wait_for_subscribers': plant_subs},
        'psd_camera': {'mode': mode, 'wait_for_subscribers': 1 + extra + int('image_points' in c)},
        'controller': {'mode': mode, 'wait_for_subscribers': 1 + extra + int('commands' in c),
                       # + the plant's latency probe in realtime
                       'wait_for_state_subscribers': extra + int('controller_state' in c) + int(mode == 'realtime')},
    }
    if priority:
        for p in out.values():
            p['realtime.priority'] = priority
    if mode == 'realtime':
        out['scara_plant']['realtime.measure_latency'] = True
    if executor != 'events':
        for p in out.values():
            p['executor'] = executor
    return out


def node_specs(files: Sequence[Path], mode: str, duration: float, extra: int = 0,
               collect: Sequence[str] | None = None, priority: int = 0, executor: str = 'events') -> list[ChildSpec]:
    """The three node processes of a run (plant last in the list: it starts the loop)."""
    p = node_params(mode, duration, extra, collect, priority, executor)
    py = [sys.executable, '-m']
    return [ChildSpec('controller', [*py, CONTROLLER_MODULE, *ros_args(files, p['controller'])]),
            ChildSpec('psd_camera', [*py, CAMERA_MODULE, *ros_args(files, p['psd_camera'])]),
            ChildSpec('scara_plant', [*py, PLANT_MODULE, *ros_args(files, p['scara_plant'])])]


def start_child(spec: ChildSpec, run_dir: Path, env: Mapping[str, str]) -> Child:
    """Start one child with stdout and stderr into ``run_dir/<name>.log``."""
    log = open(run_dir / f'{spec.name}.log', 'wb')
    proc = subprocess.Popen(spec.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            env=dict(env))
    return Child(spec, proc, log)


# ---------------------------------------------------------------------------------------------------------
# Collector and the time series


class Recording:
    """What the collector received, per topic, in arrival order (stamps in ns); decoded by :meth:`decode`."""

    def __init__(self) -> None:
        self.raw: dict[str, list[bytes]] = {}
        self.joint_states: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []   # q, v, effort
        self.markers: dict[int, np.ndarray] = {}
        self.images: list[tuple[int, np.ndarray]] = []
        self.states: list[tuple[int, np.ndarray]] = []
        self.state_names: list[str] | None = None
        self.commands: list[np.ndarray] = []

    def count(self) -> int:
        """Messages received so far (all topics)."""
        return sum(len(v) for v in self.raw.values())

    def decode(self, joint_names: Sequence[str] = ()) -> None:
        """Deserialize the stored messages into the per-topic lists (joint states in ``joint_names`` order)."""
        from geometry_msgs.msg import PointStamped, PoseArray
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from dual_space_controller.ros import messages as ros_messages
        from dual_space_controller.ros import topics as ros_topics
        order = ros_messages.JointOrder(joint_names) if joint_names else None
        raw = self.raw
        self.joint_states = []
        for b in raw.get(ros_topics.TOPIC_JOINT_STATES, []):
            msg = deserialize_message(b, JointState)
            n = len(msg.name)
            idx = order.index(msg.name) if order is not None else list(range(n))
            if idx is None:
                continue
            eff = np.array(msg.effort)[idx] if len(msg.effort) == n else np.full(len(idx), math.nan)
            self.joint_states.append((ros_messages.stamp_ns(msg.header.stamp), np.array(msg.position)[idx],
                                      np.array(msg.velocity)[idx], eff))
        self.markers = {}
        for b in raw.get(ros_topics.TOPIC_MARKER, []):
            pm = deserialize_message(b, PointStamped)
            self.markers[ros_messages.stamp_ns(pm.header.stamp)] = ros_messages.point_values(pm)
        self.images = [(ros_messages.stamp_ns(m.header.stamp), ros_messages.image_values(m)) for m in
                       (deserialize_message(b, PoseArray) for b in raw.get(ros_topics.TOPIC_IMAGE_POINTS, []))]
        self.states = []
        for b in raw.get(ros_topics.TOPIC_CONTROLLER_STATE, []):
            sm = deserialize_message(b, JointState)
            if self.state_names is None:
                self.state_names = list(sm.name)
            self.states.append((ros_messages.stamp_ns(sm.header.stamp), np.array(sm.position)))
        self.commands = [np.array(deserialize_message(b, Float64MultiArray).data)
                         for b in raw.get(ros_topics.TOPIC_COMMANDS, [])]


#: What the collector subscribes to: every loop topic (lockstep), the three the time series needs (realtime:
#: fewer deliveries per period on a 2-core machine; x and tau come from controller_state).
COLLECT_LOCKSTEP = ('joint_states', 'marker', 'image_points', 'controller_state', 'commands')
COLLECT_REALTIME = ('joint_states', 'marker', 'controller_state')


#: The collector's subscriptions: reliable and deep (10 s at 1 kHz), so a briefly starved collector catches up.
COLLECTOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10_000, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE)


def make_collector(context: Any = None, topics: Sequence[str] = COLLECT_LOCKSTEP) -> Any:
    """The collector node (``experiment_collector``): raw subscriptions that only store the bytes."""
    from geometry_msgs.msg import PointStamped, PoseArray
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from dual_space_controller.ros import topics as ros_topics
    known = {'joint_states': (JointState, ros_topics.TOPIC_JOINT_STATES),
             'marker': (PointStamped, ros_topics.TOPIC_MARKER),
             'image_points': (PoseArray, ros_topics.TOPIC_IMAGE_POINTS),
             'controller_state': (JointState, ros_topics.TOPIC_CONTROLLER_STATE),
             'commands': (Float64MultiArray, ros_topics.TOPIC_COMMANDS)}

    class Collector(Node):
        """Stores the serialized messages the nodes publish (decoded after the run)."""

        def __init__(self) -> None:
            super().__init__('experiment_collector', context=context)
            self.rec = Recording()
            self.subs = []
            for key in topics:
                typ, topic = known[key]
                store = self.rec.raw.setdefault(topic, [])
                self.subs.append(self.create_subscription(typ, topic, store.append, COLLECTOR_QOS, raw=True))

    return Collector()


def _field_slices(names: Sequence[str]) -> dict[str, slice | int]:
    """``name`` -> index for scalars, ``name`` -> slice for ``name[i]`` vectors."""
    out: dict[str, slice | int] = {}
    starts: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        if n.endswith(']') and '[' in n:
            starts.setdefault(n[:n.index('[')], []).append(i)
        else:
            out[n] = i
    for base, idx in starts.items():
        out[base] = slice(idx[0], idx[-1] + 1)
    return out


def _step_output(f: Mapping[str, slice | int], vec: np.ndarray) -> Any:
    """A ``StepOutput`` (:mod:`~dual_space_controller.core.controller`) from one controller_state vector (``f``).

    Every field of StepOutput that the vector carries is taken from it (booleans from 0/1, the phase from its
    number); a field it does not carry keeps its default, or is empty if it has none (Y_d, which is not
    published).
    """
    from dual_space_controller.core.controller import Phase, StepOutput

    kw: dict[str, Any] = {}
    for fld in dataclasses.fields(StepOutput):
        idx = f.get(fld.name)
        if idx is None:
            if fld.default is dataclasses.MISSING and fld.default_factory is dataclasses.MISSING:
                kw[fld.name] = np.zeros((0, 0)) if fld.name == 'Y_d' else np.zeros(0)
            continue
        if isinstance(idx, slice):
            kw[fld.name] = np.asarray(vec[idx], dtype=np.float64)
        elif fld.name == 'phase':
            kw[fld.name] = Phase(int(vec[idx]))
        elif str(fld.type).startswith('bool'):
            kw[fld.name] = bool(vec[idx] > 0.5)
        else:
            kw[fld.name] = float(vec[idx])
    return StepOutput(**kw)


def build_table(rec: Recording, scn: Scenario, mode: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The time series (``timeseries_columns``) and meta from a recording; rows where every input is known.

    Row k: controller_state k (its stamp = joint state k's), joint state k (q, q_dot), marker k (r, and the
    true image point from the scenario's camera), the effort of joint state k + 1 (the torque applied over
    [t_k, t_k+1)), and V of (28) from the plant model, as :func:`~dual_space_controller.tools.offline.run_offline`.
    """
    import pinocchio as pin

    from dual_space_controller.core.config import build_config
    from dual_space_controller.core.controller import DualSpaceController, lyapunov
    from dual_space_controller.ros.messages import period_ns
    from dual_space_controller.tools.metrics import run_meta
    from dual_space_controller.tools.offline import row_from_step, timeseries_columns
    from sim_plant.camera import PsdCamera
    from sim_plant.plant import ScaraPlant

    if rec.state_names is None or not rec.states:
        raise DscError('the controller published no controller_state: nothing to report')
    plant = ScaraPlant.from_params(scn.plant)
    true_cams = PsdCamera.from_params(scn.camera).cameras
    ctrl = DualSpaceController(build_config(scn.controller))
    cfg = ctrl.cfg
    try:
        theta_true = ctrl.reg.base_from_inertial(plant.true_inertial_parameters())
    except ValueError:
        theta_true = np.full(ctrl.n_theta, np.nan)
    data = plant.model.createData()
    dt, dt_ns = cfg.control_period, period_ns(cfg.control_period)
    f = _field_slices(rec.state_names)
    js = {s: (q, v, e) for s, q, v, e in rec.joint_states}
    js_stamps = sorted(js)
    next_stamp = dict(itertools.pairwise(js_stamps))
    t0 = js_stamps[0] if js_stamps else 0
    cols = timeseries_columns(cfg.n, cfg.m, ctrl.n_theta)
    rows: list[list[float]] = []
    for stamp, vec in rec.states:
        nxt = next_stamp.get(stamp)
        if stamp not in js or nxt is None or stamp not in rec.markers:
            continue
        q, v, _ = js[stamp]
        effort = js[nxt][2]
        r_true = rec.markers[stamp]

        def g(name: str, vec: np.ndarray = vec) -> np.ndarray:
            return np.asarray(vec[f[name]], dtype=np.float64)

        out = _step_output(f, vec)
        theta_hat = g('theta_hat')
        kinetic = pin.computeKineticEnergy(plant.model, data, q, out.s)
        V = lyapunov(kinetic, out.P_c, out.P_r, theta_hat - theta_true, cfg.adaptation.L_d)
        t = round(stamp / dt_ns) * dt if mode == 'lockstep' else (stamp - t0) * 1e-9
        rows.append(row_from_step(t, q, v, true_cams.project(r_true), g('x'), r_true, effort, theta_hat, out, V))
    if not rows:
        raise DscError('no complete control step was recorded')
    arr = np.array(rows, dtype=np.float64)
    table = {c: arr[:, j] for j, c in enumerate(cols)}
    return table, run_meta(scn, theta_true)


# ---------------------------------------------------------------------------------------------------------
# The run


@dataclass
class ExperimentResult:
    """A finished run on the graph."""

    status: int
    table: dict[str, np.ndarray] | None
    metrics: dict[str, Any] | None
    meta: dict[str, Any] | None
    recording: Recording
    children: dict[str, int]
    errors: list[str]
    wall_time: float


def _time_limit(mode: str, duration: float) -> float:
    """Longest wall time the plant may take (lockstep: at >= 0.05x real time; plus start-up)."""
    return 60.0 + (duration * 1.5 if mode == 'realtime' else duration * 20.0)


def run_experiment(scn: Scenario, mode: str, duration: float, run_dir: Path, *, in_process: bool = False,
                   extra: Sequence[ChildSpec] = (), env: Mapping[str, str] | None = None,
                   priority: int = REALTIME_PRIORITY, log: Any = None) -> ExperimentResult:
    """Run the three nodes (processes, or in-process) with the collector; return what was recorded.

    ``priority``: SCHED_FIFO priority of the node processes in realtime mode (not in-process, where it would
    apply to this process; 0: normal scheduling).
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.utilities import try_shutdown

    from dual_space_controller.ros.process import ProcessPriority, make_executor

    say = log or (lambda text: print(f'experiment: {text}', file=sys.stderr, flush=True))
    run_dir.mkdir(parents=True, exist_ok=True)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # this process runs ROS 2 code too
    files = list(scn.files)
    ctx = Context()
    init_args = ros_args(files, {}) if in_process else []
    rclpy.init(args=['experiment', *init_args], context=ctx)
    executor = make_executor('events', context=ctx)
    collector = make_collector(ctx, COLLECT_LOCKSTEP if mode == 'lockstep' else COLLECT_REALTIME)
    executor.add_node(collector)
    children: list[Child] = []
    statuses: dict[str, int] = {}
    errors: list[str] = []
    nodes: list[Any] = []
    stats_file = run_dir / 'plant_stats.json'
    if stats_file.exists():
        stats_file.unlink()
    t_start = time.monotonic()
    stack = contextlib.ExitStack()
    try:
        subscribers = sum(1 for s in extra if s.subscribes)
        if in_process:
            nodes = _in_process_nodes(ctx, mode, duration, subscribers, stats_file)
            for n in nodes:
                executor.add_node(n)
            plant = nodes[-1]
            status = plant.run(executor)
            statuses = {'scara_plant': status}
            if status != 0:
                errors.append(f'scara_plant: {plant.failure or "failed"}')
        else:
            environment = child_env(env)
            specs = [*extra, *node_specs(files, mode, duration, subscribers,
                                         priority=priority if mode == 'realtime' else 0)]
            specs[-1].argv += ['-p', f'stats_file:={stats_file}']
            for spec in specs:
                children.append(start_child(spec, run_dir, environment))
            plant_child = children[-1]
            # realtime with SCHED_FIFO nodes: the collector's threads too (same priority), else they starve
            stack.enter_context(ProcessPriority(priority if mode == 'realtime' else 0))
            limit = time.monotonic() + _time_limit(mode, duration)
            while True:
                next_check = time.monotonic() + 0.05    # serve messages in bursts, look at the children at 20 Hz
                while time.monotonic() < next_check:
                    executor.spin_once(timeout_sec=0.05)
                if plant_child.proc.poll() is not None:
                    break
                dead = [c for c in children[:-1] if c.proc.poll() is not None]
                if dead:
                    errors.append(f'{dead[0].name} exited early with status {dead[0].proc.returncode} '
                                  f'(see {run_dir / (dead[0].name + ".log")})')
                    break
                if time.monotonic() > limit:
                    errors.append(f'scara_plant did not finish within {_time_limit(mode, duration):.0f} s')
                    break
        _drain(executor, collector.rec)
    finally:
        stack.close()
        for c in reversed(children):
            statuses[c.name] = c.stop()
            if c.signals[1:]:
                errors.append(f'{c.name} needed {", ".join(c.signals)} to stop')
        for n in nodes:
            executor.remove_node(n)
            n.destroy_node()
        executor.remove_node(collector)
        collector.destroy_node()
        executor.shutdown()
        try_shutdown(context=ctx)
    wall = time.monotonic() - t_start
    for name, rc in statuses.items():
        if rc != 0:
            errors.append(f'{name} exited with status {rc}' + ('' if in_process else
                                                              f' (see {run_dir / (name + ".log")})'))
    rec = collector.rec
    rec.decode(list(scn.controller['joint_names']))
    table = metrics = meta = None
    if not errors:
        from dual_space_controller.tools.metrics import compute_metrics

        try:
            table, meta = build_table(rec, scn, mode)
            metrics = compute_metrics(table, meta)
        except DscError as e:
            errors.append(str(e))
    if metrics is not None:
        metrics['mode'] = mode
        metrics['in_process'] = in_process
        metrics['wall_time_s'] = wall
        metrics['steps_per_second'] = metrics['steps'] / wall
        metrics['messages'] = {'joint_states': len(rec.joint_states), 'image_points': len(rec.images),
                               'controller_state': len(rec.states), 'commands': len(rec.commands)}
        if stats_file.exists():
            metrics['plant_loop'] = json.loads(stats_file.read_text())
    for text in errors:
        say(f'error: {text}')
    return ExperimentResult(1 if errors else 0, table, metrics, meta, rec, statuses, errors, wall)


def _drain(executor: Any, rec: Recording, quiet: float = 0.3, limit: float = 5.0) -> None:
    """Spin until no message arrived for ``quiet`` s (the last states and commands in flight)."""
    count = rec.count
    end = time.monotonic() + limit
    last, last_t = count(), time.monotonic()
    while time.monotonic() < end and time.monotonic() - last_t < quiet:
        executor.spin_once(timeout_sec=0.02)
        if count() != last:
            last, last_t = count(), time.monotonic()


def _in_process_nodes(ctx: Any, mode: str, duration: float, subscribers: int, stats_file: Path) -> list[Any]:
    """Controller, camera and plant in this process (plant last: its ``run`` drives the executor)."""
    from rclpy.parameter import Parameter

    from dual_space_controller.ros.controller_node import ControllerNode
    from sim_plant.camera_node import CameraNode
    from sim_plant.plant_node import PlantNode

    p = node_params(mode, duration, subscribers)
    p['scara_plant']['stats_file'] = str(stats_file)

    def overrides(name: str) -> list[Parameter]:
        return [Parameter(k, value=v) for k, v in p[name].items()]

    out: list[Any] = []
    try:
        out.append(ControllerNode(context=ctx, parameter_overrides=overrides('controller')))
        out.append(CameraNode(context=ctx, parameter_overrides=overrides('psd_camera')))
        out.append(PlantNode(context=ctx, parameter_overrides=overrides('scara_plant')))
    except BaseException:
        for n in out:
            n.destroy_node()
        raise
    return out


# ---------------------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``experiment``."""
    ap = argparse.ArgumentParser(prog='experiment', description='Run a scenario on the ROS 2 graph (plant, '
                                 'PSD camera and controller nodes) and write the same report as simulate.')
    ap.add_argument('--scenario', default='line', help="'line', 'ellipse' or a scenario YAML file")
    ap.add_argument('--mode', choices=('lockstep', 'realtime'), default='lockstep', help='time mode')
    ap.add_argument('--duration', type=float, default=None, help='seconds to run (default: the scenario)')
    ap.add_argument('--params-file', action='append', default=[], metavar='FILE',
                    help='ROS 2 parameter file applied after the scenario (repeatable; later wins)')
    ap.add_argument('--out', default=None, help='output directory (default: out/<scenario>-<mode>)')
    ap.add_argument('--in-process', action='store_true', help='run the three nodes on one executor here')
    ap.add_argument('--priority', type=int, default=REALTIME_PRIORITY,
                    help=f'realtime: SCHED_FIFO priority of the nodes, 0: normal (default {REALTIME_PRIORITY})')
    ap.add_argument('--no-plots', action='store_true', help='skip the PNG plots')
    ap.add_argument('--bag', default=None, metavar='DIR',
                    help='record every topic of the run into this bag directory (default: '
                         'bags/<scenario>-<mode>-<timestamp>); the report is computed from the bag')
    ap.add_argument('--no-record', action='store_true',
                    help='do not record (the report then comes from the in-process collector)')
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``experiment`` executable."""
    args = build_parser().parse_args(argv)
    from dual_space_controller.tools.report import write_report

    try:
        for f in args.params_file:
            if not Path(f).is_file():
                raise DscError(f'--params-file {f}: no such file')
        overrides = {} if args.duration is None else {'experiment': {'duration': args.duration}}
        scn = load_scenario(args.scenario, [str(Path(f).resolve()) for f in args.params_file], overrides)
    except (DscError, ValueError, OSError) as e:
        print(f'experiment: error: {e}', file=sys.stderr)
        return 1
    duration = float(scn.experiment['duration'])
    out = Path(args.out) if args.out else Path('out') / f'{scn.name}-{args.mode}'
    record = not args.no_record and not args.in_process
    if not args.no_record and args.in_process:
        print('experiment: note: --in-process runs are not recorded (the recorder is a process of the '
              'multi-process graph)', file=sys.stderr)
    bag = (Path(args.bag) if args.bag else
           Path('bags') / f'{scn.name}-{args.mode}-{time.strftime("%Y%m%d-%H%M%S")}').resolve()
    extra: list[ChildSpec] = []
    if record:
        from dual_space_controller.tools.bag_tools import recorder_spec

        if bag.exists() and any(bag.iterdir()):
            print(f'experiment: error: bag directory {bag} exists and is not empty', file=sys.stderr)
            return 1
        bag.parent.mkdir(parents=True, exist_ok=True)
        extra.append(recorder_spec(bag))
    try:
        res = run_experiment(scn, args.mode, duration, out.resolve(), in_process=args.in_process,
                             priority=args.priority, extra=extra)
    except (DscError, ValueError, OSError) as e:
        print(f'experiment: error: {e}', file=sys.stderr)
        return 1
    if res.status != 0 or res.table is None or res.metrics is None or res.meta is None:
        return 1
    table, metrics, meta = res.table, res.metrics, res.meta
    if record:
        try:
            table, metrics, meta = report_from_bag(bag, scn, args.mode, res)
        except (DscError, ValueError, OSError) as e:
            print(f'experiment: error: the recording {bag} cannot be reported: {e}', file=sys.stderr)
            return 1
    paths = write_report(out, table, metrics, meta, plots=not args.no_plots)
    m = metrics
    rt = m.get('plant_loop')
    rt_info = ''
    if rt and args.mode == 'realtime':
        rt_info = (f", state-to-command latency median {rt['latency_median_ms']} ms, p99 {rt['latency_p99_ms']} ms, "
                   f"missed periods {rt['missed_share']}")
    print(f"experiment: {scn.name} ({args.mode}{', in-process' if args.in_process else ''}): t_v = {m['t_v']} s, "
          f"t_r = {m['t_r']} s, image error RMS (last 2 s) = {m['image_error_rms_last_2s']:.3e} V, "
          f"{m['steps']} steps in {m['wall_time_s']:.1f} s ({m['steps_per_second']:.0f} steps/s){rt_info} "
          f"-> {paths['metrics'].parent}" + (f", bag {bag}" if record else ''))
    return 0


def report_from_bag(bag: Path, scn: Scenario, mode: str, res: ExperimentResult
                    ) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, Any]]:
    """Store the run's meta in the bag, then compute the time series and metrics from the bag itself.

    The collector's table is kept as a cross-check: ``bag_vs_collector_max_abs_diff`` (0.0 when the recorder
    got every message the collector got) over the columns both have.
    """
    from dual_space_controller.tools.bag_tools import bag_to_run, write_run_meta
    from dual_space_controller.tools.metrics import compute_metrics

    assert res.meta is not None and res.metrics is not None and res.table is not None  # checked by the caller
    write_run_meta(bag, res.meta, scn.controller, mode=mode, plant_params=scn.plant, camera_params=scn.camera)
    table, meta = bag_to_run(bag)
    metrics = compute_metrics(table, meta)
    for key in ('mode', 'in_process', 'wall_time_s', 'steps_per_second', 'plant_loop'):
        if key in res.metrics:
            metrics[key] = res.metrics[key]
    metrics['bag'] = str(bag)
    metrics['messages_collected'] = res.metrics.get('messages')
    n = min(table['t'].shape[0], res.table['t'].shape[0])
    diffs = [float(np.nanmax(np.abs(table[c][:n] - res.table[c][:n])))
             for c in table if c in res.table and np.isfinite(table[c][:n]).any()]
    metrics['bag_vs_collector_rows'] = [int(table['t'].shape[0]), int(res.table['t'].shape[0])]
    metrics['bag_vs_collector_max_abs_diff'] = max(diffs) if diffs else None
    return table, metrics, meta


if __name__ == '__main__':
    sys.exit(main())
