"""Bring-up of the package's graph as processes: which nodes, with which parameters, on which CPUs.

One place for what ``experiment``, the fault suite and the benchmarks start: the three node processes
(``python -m sim_plant.plant_node --ros-args --params-file F1 ... -p mode:=... -p duration:=...``, likewise the
camera and the controller), their per-run parameter overrides (:func:`node_params`), and the CPU layout of a
realtime run (:func:`cpu_layout`). The processes themselves are started and stopped by
:mod:`dual_space_controller.tools.harness`.

CPU layout and priorities (realtime, measured with ``experiment --mode realtime``, issue 9)
    On a machine with two or more CPUs, the plant -- the hardware of the loop: its deadlines are the loop's --
    runs alone on the last CPU at SCHED_FIFO ``priority + 2``, capped by its CPU guard at :data:`LOOP_CPU_BUDGET`
    of that core; the controller (``priority + 1``), the camera (``priority``), the recorder (nice -10), the
    runner and every other process run on the other CPUs, the controller's guard at :data:`SHARED_CPU_BUDGET`.
    So a runaway realtime thread takes at most one CPU, and the controller computes while the plant publishes
    and receives instead of waiting for it to block. Measured side by side on this 2-core machine (four runs
    each, interleaved, 5 s of the line scenario, recorded): plant and controller sharing the last CPU missed
    0.6-8.5 % of the periods and lacked a command at 1.6-11 % of the deadlines, the controller's step (arrival to
    command) p99 0.33-1.46 ms; the plant alone 0.8-2.9 % and 1.2-4.0 %, step p99 0.24-0.41 ms; plant and camera
    together lost recorded messages in two of four runs. On one CPU there is no pinning.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dual_space_controller.tools.bag_tools import PACKAGE_TOPICS
from dual_space_controller.tools.harness import ChildSpec

#: Realtime mode: SCHED_FIFO priority of the node processes (0: normal scheduling).
REALTIME_PRIORITY = 20
#: SCHED_FIFO priority of the link relay (tools/netem_relay.py) in realtime runs across hosts: on the loop's CPU,
#: one below the plant (it uses the plant's slack; the plant preempts it at its deadlines). On the other CPUs, at
#: any priority, it took the controller's CPU (measured: 11-13 watchdog trips in a lossy-link case, 0 here).
RELAY_PRIORITY = REALTIME_PRIORITY + 1
#: Nice value of the recorder in realtime runs (it must keep up with ~6 kHz of messages beside busy processes).
RECORDER_NICE = -10

PLANT_MODULE = 'sim_plant.plant_node'
CAMERA_MODULE = 'sim_plant.camera_node'
CONTROLLER_MODULE = 'dual_space_controller.ros.controller_node'
SIM_HARDWARE_MODULE = 'sim_plant.sim_hardware'
CONTROLLER_RECORDER_MODULE = 'dual_space_controller.ros.controller_recorder'
RECORDER_MODULE = 'dual_space_controller.bag.recorder_node'
#: How the nodes of a multi-process run are spread over processes (:func:`node_specs`).
LAYOUTS = ('separate', 'composed')

#: What a collector (the runner's in-process subscriber) takes: every loop topic (lockstep), the three the time
#: series needs (realtime: x and tau come from controller_state).
COLLECT_LOCKSTEP = ('joint_states', 'marker', 'image_points', 'controller_state', 'commands')
COLLECT_REALTIME = ('joint_states', 'marker', 'controller_state')


def time_limit(mode: str, duration: float) -> float:
    """Longest wall time the plant may take (lockstep: at >= 0.05x real time; plus start-up)."""
    return 60.0 + (duration * 1.5 if mode == 'realtime' else duration * 20.0)


#: SCHED_FIFO priority of each node relative to the run's ``priority`` (the plant preempts the controller).
PRIORITY_OFFSET = {'scara_plant': 2, 'controller': 1, 'psd_camera': 0}
#: The nodes on the loop's CPU (the others run on the other CPUs).
LOOP_NODES = ('scara_plant',)
#: CPU budget (share of a core, see ros/realtime.py) of a loop node on its own CPU: the CPU is its own, the budget
#: only stops it from taking all of it.
LOOP_CPU_BUDGET = 0.9
#: The controller's budget on the shared CPUs (it uses 40-60 % of a core at 1 kHz; the parameter's default, 0.6,
#: was exceeded in a run on a loaded machine); the camera keeps the default.
SHARED_CPU_BUDGET = {'controller': 0.8}


def cpu_layout(n_cpus: int | None = None) -> tuple[list[int], list[int]]:
    """(CPUs of the loop's critical path, CPUs of everything else) of a realtime run; ([], []) on one CPU."""
    n = n_cpus if n_cpus is not None else len(os.sched_getaffinity(0))
    cpus = sorted(os.sched_getaffinity(0)) if n_cpus is None else list(range(n))
    if n < 2:
        return [], []
    return cpus[-1:], cpus[:-1]


def ros_args(files: Sequence[Path], params: Mapping[str, Any]) -> list[str]:
    """``--ros-args --params-file F ... -p name:=value ...``."""
    out = ['--ros-args']
    for f in files:
        out += ['--params-file', str(f)]
    return out + param_args(params)


def param_args(params: Mapping[str, Any], *, node: str = '') -> list[str]:
    """``-p name:=value ...`` (``node``: ``-p node:name:=value``, for one node of a process that has several)."""
    out: list[str] = []
    prefix = f'{node}:' if node else ''
    for k, v in params.items():
        if isinstance(v, bool):
            text = 'true' if v else 'false'
        elif isinstance(v, float):
            text = repr(v)
        elif isinstance(v, str) and v == '':
            text = "''"            # rcl reads an empty override as YAML: '' is the empty string
        elif isinstance(v, list | tuple):
            text = '[' + ', '.join(repr(x) if isinstance(x, float) else str(x) for x in v) + ']'
        else:
            text = str(v)
        out += ['-p', f'{prefix}{k}:={text}']
    return out


def node_params(mode: str, duration: float, extra: int = 0, collect: Sequence[str] | None = None,
                priority: int = 0, executor: str = 'events', *, wait_for_nodes: Sequence[str] = (),
                loop_cpus: Sequence[int] = (), other_cpus: Sequence[int] = (), stats_dir: Path | None = None,
                max_wall_time: float = 0.0) -> dict[str, dict[str, Any]]:
    """The per-node ``-p`` overrides of a run.

    ``wait_for_subscribers`` counts the node's peer, the collector where it takes the topic (``collect``:
    default, the mode's; ``()``: no collector), and ``extra`` subscribers of every loop topic (e.g. a recorder
    process); ``wait_for_nodes`` names such subscribers (``/recorder``), so a stranger's subscription does not
    count. ``priority``: realtime SCHED_FIFO priority (0: none), plus :data:`PRIORITY_OFFSET` per node;
    ``loop_cpus``: the affinity of :data:`LOOP_NODES`, ``other_cpus`` that of the camera;
    ``stats_dir``: each node writes ``<node>_stats.json`` there; ``max_wall_time``: each node's own limit.
    """
    c = set(collect if collect is not None else (COLLECT_LOCKSTEP if mode == 'lockstep' else COLLECT_REALTIME))
    plant_subs = 1 + extra + int('joint_states' in c and 'marker' in c)
    out: dict[str, dict[str, Any]] = {
        'scara_plant': {'mode': mode, 'duration': float(duration), 'wait_for_subscribers': plant_subs},
        'psd_camera': {'mode': mode, 'wait_for_subscribers': 1 + extra + int('image_points' in c)},
        'controller': {'mode': mode, 'wait_for_subscribers': 1 + extra + int('commands' in c),
                       # + the plant's latency probe in realtime
                       'wait_for_state_subscribers': extra + int('controller_state' in c) + int(mode == 'realtime')},
    }
    for name, p in out.items():
        if wait_for_nodes:
            p['wait_for_nodes'] = list(wait_for_nodes)
        if priority:
            p['realtime.priority'] = priority + PRIORITY_OFFSET[name]
        cpus = loop_cpus if name in LOOP_NODES else other_cpus
        if cpus:
            p['realtime.cpus'] = list(cpus)
        if loop_cpus and name in LOOP_NODES:
            p['realtime.cpu_budget'] = LOOP_CPU_BUDGET
        elif loop_cpus and name in SHARED_CPU_BUDGET:
            p['realtime.cpu_budget'] = SHARED_CPU_BUDGET[name]
        if executor != 'events':
            p['executor'] = executor
        if stats_dir is not None:
            p['stats_file'] = str(stats_dir / f'{name}_stats.json')
        if max_wall_time > 0:
            p['max_wall_time'] = float(max_wall_time)
    if mode == 'realtime':
        out['scara_plant']['realtime.measure_latency'] = True
    return out


def node_specs(files: Sequence[Path], mode: str, duration: float, extra: int = 0,
               collect: Sequence[str] | None = None, priority: int = 0, executor: str = 'events',
               layout: str = 'separate', recorder: Mapping[str, Any] | None = None,
               **kwargs: Any) -> list[ChildSpec]:
    """The node processes of a run (the plant's last in the list: it starts the loop); see :func:`node_params`.

    ``layout``: ``separate``, the three nodes as three processes; ``composed`` (lockstep only), the plant and the
    camera as one process (:mod:`sim_plant.sim_hardware`, each node's overrides as ``-p node:name:=value``)
    and the controller, with ``recorder`` (a recorder's parameters, :attr:`ChildSpec.recorder`) in its process
    (:mod:`~dual_space_controller.ros.controller_recorder`; the process is still named ``controller``).
    """
    if layout not in LAYOUTS:
        raise ValueError(f'layout must be one of {", ".join(LAYOUTS)}, not {layout!r}')
    if layout == 'composed' and mode != 'lockstep':
        raise ValueError("layout 'composed' runs lockstep only (the realtime plant owns its CPU)")
    p = node_params(mode, duration, extra, collect, priority, executor, **kwargs)
    py = [sys.executable, '-m']
    if layout == 'composed' and recorder is not None:
        controller = ChildSpec('controller', [*py, CONTROLLER_RECORDER_MODULE, *ros_args(files, {}),
                                              *param_args(p['controller'], node='controller'),
                                              *param_args(recorder, node='recorder')])
    else:
        controller = ChildSpec('controller', [*py, CONTROLLER_MODULE, *ros_args(files, p['controller'])])
    if layout == 'composed':
        return [controller, ChildSpec('sim_hardware', [
            *py, SIM_HARDWARE_MODULE, *ros_args(files, {}), *param_args(p['psd_camera'], node='psd_camera'),
            *param_args(p['scara_plant'], node='scara_plant')])]
    return [controller,
            ChildSpec('psd_camera', [*py, CAMERA_MODULE, *ros_args(files, p['psd_camera'])]),
            ChildSpec('scara_plant', [*py, PLANT_MODULE, *ros_args(files, p['scara_plant'])])]


def recorder_spec(bag_dir: str | os.PathLike[str], *, topics: Sequence[str] = PACKAGE_TOPICS,
                  discovery_period: float = 0.05, max_chunk_duration: float = 0.5,
                  name: str = 'recorder', composable: bool = True) -> ChildSpec:
    """The ``recorder`` process of a run (a bag of ``topics``): a child for ``run_experiment(extra=...)``.

    ``subscribes=True``: the nodes count it in ``wait_for_subscribers``, so it receives the first messages.
    ``discovery_period`` (s) is short so the recorder subscribes to every topic as soon as it has a publisher.
    ``composable``: the composed layout runs it in the controller's process (``controller_recorder``), not as a
    process of its own.
    """
    params = {'output': str(Path(bag_dir)), 'topics': list(topics), 'discovery_period': float(discovery_period),
              'max_chunk_duration': float(max_chunk_duration)}
    argv = [sys.executable, '-m', RECORDER_MODULE, '--ros-args', *param_args(params)]
    return ChildSpec(name, argv, subscribes=True, node=f'/{name}',
                     recorder=params if composable and name == 'recorder' else None)


#: The hops of one lockstep step, in the order a step passes them: the names in the nodes' stats files (``hops_ms``,
#: each ``[median, p99, mean]`` ms); ``bench/bench_ros.py`` prints them.
LOCKSTEP_HOPS = ('command_transport', 'command_wait', 'command_to_marker_published', 'marker_to_state_published',
                 'state_transport', 'state_wait', 'marker_transport', 'marker_wait', 'marker_to_image_published',
                 'image_transport', 'image_wait', 'step', 'after_command')


def lockstep_path(hops: dict[str, Any]) -> float | None:
    """Mean ms of a lockstep step along its critical path.

    The command into the plant and the plant's turn up to the marker's publish, then the later of the joint state's
    way into the controller (its publish after the marker's included) and the marker's way through the camera into
    it, then the controller's step. Each boundary is where a publish starts (the message's source stamp: the
    sending is the next hop's transport). What a node does between hops (its loop's bookkeeping) is on no hop, so
    the path comes out a little below the measured time per step. None when a hop is missing.
    """
    if not all(n in hops for n in LOCKSTEP_HOPS):
        return None

    def mean(*names: str) -> float:
        return sum(float(hops[n][2] or 0.0) for n in names)

    return (mean('command_transport', 'command_wait', 'command_to_marker_published')
            + max(mean('marker_to_state_published', 'state_transport', 'state_wait'),
                  mean('marker_transport', 'marker_wait', 'marker_to_image_published', 'image_transport',
                       'image_wait'))
            + mean('step'))
