"""The controller's maths, no rclpy and no messages.

Regions, trajectory, camera model, kinematics, regressor, the controller step and its configuration.
"""
