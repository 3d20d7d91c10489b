"""The ``sim_hardware`` executable: the simulated SCARA plant and PSD camera as one process (lockstep).

The camera is a sensor of the simulated hardware: its only input is the plant's marker position, which is ground
truth of the simulation. As a simulator runs its sensor plugins beside the physics (Gazebo's camera is in Gazebo's
process), this executable runs the ``scara_plant`` and ``psd_camera`` nodes (:mod:`sim_plant.plant_node`,
:mod:`sim_plant.camera_node`, unchanged: the same node names, parameters, topics, services and status) on one
loop in one process, and hands the marker position from the plant to the camera in the process
(:class:`~dual_space_controller.ros.polling.LocalBus`); the marker still goes through the middleware to every
subscriber elsewhere (a recorder, RViz), as does ``/clock``, both when the loop has nothing else to do (after the
camera's frame is out: they are not what the controller waits for). The commands come from the controller
through the middleware.

Why: in lockstep a step crosses a process boundary for each hop on its path; with the camera in a process of its
own there are three (plant -> camera -> controller -> plant), here two, as on a robot whose camera is read by the
same computer as the encoders. The graph's messages and what the controller sees are the same; lockstep stays
bit-identical to the offline loop (``test/test_ros_graph.py``). ``experiment --layout composed`` (the default in
lockstep) starts it; ``--layout separate`` runs the two nodes as processes of their own.

Lockstep only: in realtime the plant owns its CPU and priority (``realtime.*``,
:mod:`~dual_space_controller.tools.graph`) and the camera's frames run on the other CPUs; ``mode:=realtime`` is
refused here.

Parameters: the two nodes' own, from the same ``--params-file`` files (``scara_plant:`` and ``psd_camera:``
sections); a ``-p name:=value`` applies to both nodes, ``-p scara_plant:name:=value`` to one.

Run: ``sim_hardware --ros-args --params-file config/scara_plant.yaml --params-file config/psd_camera.yaml
-p mode:=lockstep``
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from rclpy.utilities import get_default_context

from dual_space_controller.ros.polling import LocalBus, enable_local_delivery, tap_lockstep_node
from dual_space_controller.ros.process import run_node
from dual_space_controller.ros.topics import TOPIC_CLOCK, TOPIC_MARKER
from sim_plant.camera_node import CameraNode
from sim_plant.plant_node import PlantNode

#: The topics handed over in the process (everything else goes through the middleware).
LOCAL_TOPICS = (TOPIC_MARKER,)
#: Topics sent to the middleware when the loop has nothing else to do (read by recorders and tools only).
DEFERRED_TOPICS = (TOPIC_CLOCK,)


def _bus() -> LocalBus:
    return enable_local_delivery(get_default_context(), LOCAL_TOPICS, DEFERRED_TOPICS)


def _camera() -> CameraNode:
    bus = _bus()            # before the first polled subscription of the process
    node = CameraNode()
    bus.tap(node)
    return node


def _plant() -> PlantNode:
    return tap_lockstep_node(PlantNode(), _bus(), 'sim_hardware',
                             'run scara_plant and psd_camera as processes of their own for realtime')


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``sim_hardware`` executable."""
    return run_node(_plant, args, prog='sim_hardware', companions=[_camera])


if __name__ == '__main__':
    sys.exit(main())


__all__ = ['DEFERRED_TOPICS', 'LOCAL_TOPICS', 'main']
