"""Reach-then-see dual task-space adaptive controller (the paper's equations (8)-(28)).

The math cores (no rclpy): :mod:`regions`, :mod:`trajectory`, :mod:`camera_model`, :mod:`kinematics`,
:mod:`regressor`, :mod:`core`. ROS 2 adapters are the ``*_node`` modules.
"""

__version__ = '0.1.0'
