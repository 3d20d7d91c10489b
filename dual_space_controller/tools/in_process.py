# mypy: allow-untyped-calls
"""``experiment --in-process``: plant, camera and controller on one loop in this process, and what records them.

The nodes are the executables' nodes, unchanged (the same names, parameters and topics), made in a context of
their own with a :class:`~dual_space_controller.ros.polling.LocalBus`: every message is handed over in the process
(a publish reaches the middleware only while someone elsewhere subscribes). The plant's ``run`` drives the loop
(:func:`~dual_space_controller.ros.polling.run_loop`), the other loop nodes ride along.

What records the run, in the process:

* a recorder (the ``recorder`` node of :mod:`~dual_space_controller.bag.recorder_node`, as ``controller_recorder``
  runs it: polled, taking and writing what arrived whenever a command is handed over) when the run has a
  composable recorder child (:func:`~dual_space_controller.tools.graph.recorder_spec`), lockstep only: its bag is
  the bag of a multi-process run, and ``experiment`` reports from it;
* and/or the collector node (``collect``), whose table the caller builds the report from (or uses as the bag's
  cross-check).

Other child processes are refused (nothing here starts processes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dual_space_controller.core.errors import DscError
from dual_space_controller.tools.collector import drain, make_collector
from dual_space_controller.tools.graph import COLLECT_LOCKSTEP, COLLECT_REALTIME, node_params, ros_args
from dual_space_controller.tools.harness import ChildSpec
from dual_space_controller.tools.scenario import Scenario


def in_process_recorder(mode: str, extra: Sequence[ChildSpec]) -> Mapping[str, Any] | None:
    """The parameters of the recorder that rides along in the process (None: no recorder); DscError otherwise.

    ``extra``: at most one child, a composable recorder (``recorder_spec(..., composable=True)``), in lockstep.
    """
    if not extra:
        return None
    names = ', '.join(s.name for s in extra)
    if len(extra) > 1 or extra[0].recorder is None:
        raise DscError(f'--in-process starts no processes: not {names} (a recorder rides along in the process; '
                       'not with --recorder-process)')
    if mode != 'lockstep':
        raise DscError('--in-process records in lockstep only (in realtime the recorder is a process of its own)')
    return extra[0].recorder


def run_in_process(scn: Scenario, mode: str, duration: float, run_dir: Path, extra: Sequence[ChildSpec] = (),
                   collect: bool = True) -> tuple[Any, dict[str, int], list[str]]:
    """Run the graph here: ``(collector or None, {name: exit status}, errors)``.

    ``extra``: a composable recorder child (:func:`in_process_recorder`), recorded in the process; ``collect``:
    a collector node too (the report's table; with a recorder, the bag's cross-check).
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.utilities import try_shutdown

    from dual_space_controller.ros.polling import enable_local_delivery, spin_once
    from dual_space_controller.ros.process import end_node, make_executor

    recorder_params = in_process_recorder(mode, extra)
    ctx = Context()
    rclpy.init(args=['experiment', *ros_args(list(scn.files), {})], context=ctx)
    bus = enable_local_delivery(ctx)
    executor = make_executor('events', context=ctx)
    topics = COLLECT_LOCKSTEP if mode == 'lockstep' else COLLECT_REALTIME
    collector = make_collector(ctx, topics) if collect else None
    nodes: list[Any] = []         # made
    added: list[Any] = []         # and on the executor
    errors: list[str] = []
    statuses: dict[str, int] = {}
    try:
        if collector is not None:
            executor.add_node(collector)
            added.append(collector)
        if recorder_params is not None:
            nodes.append(_recorder(ctx, recorder_params))
        nodes += in_process_nodes(ctx, mode, duration, int(recorder_params is not None), run_dir,
                                  collect=topics if collect else ())
        for n in nodes:
            bus.tap(n)
            executor.add_node(n)
            added.append(n)
        plant = nodes[-1]
        statuses['scara_plant'] = status = plant.run(executor)
        if status != 0:
            errors.append(f'scara_plant: {plant.failure or "failed"}')
        if collector is not None:
            drain(executor, collector.rec)
        else:                    # the controller's answer to the last state (everything is handed over here)
            for _ in range(100):
                if not spin_once(executor, 0.0):
                    break
    finally:
        for n in nodes:
            if (rc := end_node(n)) is not None:        # the recorder
                statuses['recorder'] = rc
                if rc:
                    errors.append('recorder: the bag could not be closed or messages could not be written')
        for n in added:
            executor.remove_node(n)
        for n in [*nodes, *([collector] if collector is not None else [])]:
            n.destroy_node()
        executor.shutdown()
        try_shutdown(context=ctx)
    return collector, statuses, errors


def _recorder(ctx: Any, params: Mapping[str, Any]) -> Any:
    """The recorder node, polled, writing on each command (as in ``controller_recorder``)."""
    from rclpy.parameter import Parameter

    from dual_space_controller.bag.recorder_node import Recorder
    from dual_space_controller.ros.topics import TOPIC_COMMANDS

    return Recorder(polled=True, trigger=TOPIC_COMMANDS, context=ctx,
                    parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])


def in_process_nodes(ctx: Any, mode: str, duration: float, subscribers: int, stats_dir: Path, *,
                     collect: Sequence[str] | None = None) -> list[Any]:
    """Controller, camera and plant in this process (plant last: its ``run`` drives the executor).

    ``subscribers``: more subscribers of every loop topic that the nodes wait for (a recorder); ``collect``:
    the collector's topics (None: the mode's, ``()``: no collector).
    """
    from rclpy.parameter import Parameter

    from dual_space_controller.ros.controller_node import ControllerNode
    from sim_plant.camera_node import CameraNode
    from sim_plant.plant_node import PlantNode

    p = node_params(mode, duration, subscribers, collect, stats_dir=stats_dir)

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


__all__ = ['in_process_nodes', 'in_process_recorder', 'run_in_process']
