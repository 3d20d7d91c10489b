"""The ``controller_recorder`` executable: the controller and a recorder as one process (lockstep).

As rosbag2's recorder is a component that a container can load beside the nodes it records (so that their
messages reach it in the process), this executable runs the ``controller`` node
(:mod:`~dual_space_controller.ros.controller_node`) and a ``recorder`` node
(:class:`~dual_space_controller.bag.recorder_node.Recorder`, unchanged: the same node names, parameters, topics,
services and bag) on the controller's loop in one process:

* the recorder's subscriptions are inputs of that loop that never wake it: the loop takes them when it wakes
  for the controller's inputs, after the controller has answered the joint state with its command (while the
  plant integrates the step), and the recorder writes them in receive-time order;
* what only recorders and tools read of the controller (``controller_state``, the desired image points) is
  handed to the recorder in the process (:class:`~dual_space_controller.ros.polling.LocalBus`); the middleware
  gets a copy only while someone elsewhere subscribes, and then when the loop has nothing else to do;
* the controller's command still goes through the middleware at once (the plant waits for it); the recorder, in
  the same DDS participant as the controller, gets it from the middleware within the process;
* the plant's and the camera's messages reach the process once (the controller subscribes to most of them
  anyway: one delivery to the participant serves both readers).

Why: with the recorder a process of its own, every message it records costs its publisher one more delivery to
another process (the dearest thing a node does in a lockstep step here), seven a step; see the README's
benchmarks (``bench/bench_ros.py``: composed with the recorder in the controller's process, and as a process).
The bag is the recorder's, as from the ``recorder`` executable; lockstep stays bit-identical to the offline loop
(``test/test_ros_graph.py``). ``experiment`` starts it in the composed layout (the default in lockstep) when it
records.

Lockstep only: in realtime the controller runs at SCHED_FIFO on its CPU, and a recorder's writes do not belong on
that thread; ``mode:=realtime`` is refused (naming ``mode``).

Parameters: the controller's from its ``--params-file`` files, a recorder's as ``-p recorder:name:=value`` (a
``-p name:=value`` applies to both nodes). Exit status: 1 for a bad parameter of either node, or, as the
``recorder`` executable's, when the bag could not be closed or messages could not be written (one line on
stderr, ``recorder: error: ...``).

Run: ``controller_recorder --ros-args --params-file config/controller.yaml -p mode:=lockstep
-p recorder:output:=bags/run1``
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from rclpy.utilities import get_default_context

from dual_space_controller.bag.recorder_node import Recorder
from dual_space_controller.ros.controller_node import ControllerNode
from dual_space_controller.ros.polling import LocalBus, enable_local_delivery, tap_lockstep_node
from dual_space_controller.ros.process import run_node
from dual_space_controller.ros.topics import TOPIC_COMMANDS, TOPIC_CONTROLLER_STATE, TOPIC_DESIRED_POINTS

#: The controller's topics handed to the recorder in the process (read by recorders and tools only).
LOCAL_TOPICS = (TOPIC_CONTROLLER_STATE, TOPIC_DESIRED_POINTS)


def _bus() -> LocalBus:
    return enable_local_delivery(get_default_context(), LOCAL_TOPICS)


def _recorder() -> Recorder:
    _bus()                  # before the first polled subscription of the process
    return Recorder(polled=True, trigger=TOPIC_COMMANDS)


def _controller() -> ControllerNode:
    return tap_lockstep_node(ControllerNode(), _bus(), 'controller_recorder',
                             'run the controller and the recorder as processes of their own for realtime')


def main(args: Sequence[str] | None = None) -> int:
    """Entry point of the ``controller_recorder`` executable."""
    return run_node(_controller, args, prog='controller_recorder', companions=[_recorder])


if __name__ == '__main__':
    sys.exit(main())


__all__ = ['LOCAL_TOPICS', 'main']
