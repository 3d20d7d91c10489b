# mypy: allow-untyped-calls
"""The realtime cases' graph: three node processes, a collector and a status monitor here; helpers of the cases."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dual_space_controller.core.state_vector import StateLayout
from dual_space_controller.ros import polling, realtime
from dual_space_controller.tools import graph, harness
from dual_space_controller.tools import hosts as hosts_mod
from dual_space_controller.tools.faults.base import ROGUE_FRAME, TRACKING_SHARE, CaseResult, _fault_file, _torque_text
from dual_space_controller.tools.scenario import load_scenario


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
                 duration: float = 120.0, *, netem: str | None = None) -> None:
        self.run_dir = run_dir
        files = [_fault_file(run_dir, nodes)] if nodes else []
        run_dir.mkdir(parents=True, exist_ok=True)
        self.scn = load_scenario(scenario, files)
        self.duration = duration
        self.children: dict[str, Any] = {}
        self.finished: list[tuple[str, int]] = []      # (log name, exit status) of processes stopped or killed
        self.status: dict[str, list[tuple[float, int, str, dict[str, str]]]] = {}
        self._restarts: dict[str, int] = {}
        #: ``netem``: the graph across hosts (tools/hosts.py), the controller's link through the relay with this
        #: spec; this process's collector and monitor in the base namespace
        self.netem = netem
        self.hosts: hosts_mod.NetnsHosts | None = None
        self.relay: harness.Child | None = None
        self._joined: Any = None
        self.shm: dict[str, list[str]] = {}     #: Fast DDS shared-memory segments each node mapped (at stop)

    # -- lifetime -------------------------------------------------------------------------------------------
    def __enter__(self) -> Graph:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.node import Node

        from dual_space_controller.ros import diagnostics as ros_diagnostics
        from dual_space_controller.ros import process as ros_process
        from dual_space_controller.ros import topics as ros_topics
        from dual_space_controller.tools.collector import make_collector
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self._rec: Any = None
        # one realtime graph per machine (harness.REALTIME_LOCK); released by _release, the last step of exit
        self._machine: Any = harness.one_realtime_graph(lambda text: print(f'faults: {text}', file=sys.stderr))
        self._machine.__enter__()
        if self.netem is not None:
            self.hosts = hosts_mod.NetnsHosts(relay=True)
            self.hosts.__enter__()
            try:
                self._joined = self.hosts.joined('base')
                self._joined.__enter__()
                relay_argv = self.hosts.relay_argv(self.netem, self.run_dir / 'netem_relay.events',
                                                   priority=graph.RELAY_PRIORITY)
                self.relay = harness.start_child(harness.ChildSpec('netem_relay', relay_argv,
                                                                   cpus=graph.cpu_layout()[0]),
                                                 self.run_dir, harness.child_env())
                hosts_mod.wait_relay(self.relay.proc, self.run_dir / 'netem_relay.log')
            except BaseException:
                self._release()
                raise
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
            self.collector = make_collector(self.ctx, graph.COLLECT_REALTIME)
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
                self.children[name] = harness.start_child(self.specs[name], self.run_dir, self.env, self.hosts)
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
        self._release()

    def _release(self) -> None:
        """What the graph holds, released: this process's namespace, relay and namespaces (across hosts), the lock.

        Back to this process's namespace, the relay stopped, the namespaces deleted, then the machine's realtime
        lock released (called by ``__exit__`` and when setting up the hosts fails).
        """
        if self._joined is not None:
            self._joined.__exit__(None, None, None)
            self._joined = None
        if self.relay is not None:
            self.finished.append((self.relay.name, self.relay.stop()))
            self.relay = None
        if self.hosts is not None:
            self.hosts.__exit__(None, None, None)
            self.hosts = None
        machine, self._machine = getattr(self, '_machine', None), None
        if machine is not None:
            machine.__exit__(None, None, None)

    def relay_events(self) -> list[dict[str, Any]]:
        """The relay's events so far (start, partitions, its final counts; see tools/netem_relay.py)."""
        path = self.run_dir / 'netem_relay.events'
        if not path.is_file():
            return []
        return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]

    def partition(self) -> None:
        """Start a partition of the controller's link now (SIGUSR1 to the relay: ``partition D`` of its spec)."""
        if self.relay is None:
            raise RuntimeError('partition(): this graph has no relay (Graph(..., netem=...))')
        self.relay.proc.send_signal(signal.SIGUSR1)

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

    def tracking_first(self, res: CaseResult, seconds: float) -> bool:
        """Serve until the arm has tracked for ``seconds`` (at most 60 s), checked as 'tracking before the fault'.

        When it did not, the graph is stopped and the common checks are done (the case returns its result).
        """
        if res.check('tracking before the fault', self.spin_until(_tracking_for(self, seconds), 60.0),
                     f'plant time {self.plant_time():.2f} s, dead: {self.dead()}'):
            return True
        self.stop()
        self.common_checks(res)
        return False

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
        self.children[name] = harness.start_child(spec, self.run_dir, self.env, self.hosts)
        return t

    def stop(self) -> dict[str, int]:
        """Stop every node still running (plant first); their exit statuses by log name."""
        out: dict[str, int] = {}
        self.t_stop = time.time_ns()
        self.shm = {c.name: hosts_mod.shared_memory_maps(c.proc.pid) for c in self.children.values()
                    if c.proc.poll() is None}
        for name in ('scara_plant', 'psd_camera', 'controller'):
            child = self.children.pop(name, None)
            if child is not None:
                rc = child.stop()
                self.finished.append((child.name, rc))
                out[child.name] = rc
        if self.relay is not None:         # after the nodes (their last messages cross it); its counts are written
            rc = self.relay.stop()
            self.finished.append((self.relay.name, rc))
            out[self.relay.name] = rc
            self.relay = None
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








