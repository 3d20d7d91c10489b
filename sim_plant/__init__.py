"""The simulated world: SCARA dynamics (pinocchio) and the PSD camera, without rclpy.

``sim_plant.plant`` (:class:`~sim_plant.plant.ScaraPlant`), ``sim_plant.camera``
(:class:`~sim_plant.camera.PsdCamera`) and ``sim_plant.params`` (their parameter tables) are the cores; the
ROS nodes are thin adapters around them. The controller never imports this package.
"""
