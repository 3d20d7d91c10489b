# Simulated SCARA plant (sim_plant.plant.ScaraPlant): every parameter at its default.
# Defined in sim_plant/params.py (PLANT_PARAMS); the world of DESIGN.md section 3.
scara_plant:
  ros__parameters:
    urdf_file: scara.urdf                    # robot description; relative to config/ (read-only)
    joint_names: [joint1, joint2]            # moving joints in kinematic order (read-only)
    end_effector_frame: tool                 # URDF frame of the marker (read-only)
    initial_position: [0.0, 1.7453292519943295]  # rad, q at t = 0: (0, 100 deg), outside the camera view
    initial_velocity: [0.0, 0.0]             # rad/s
    control_period: 0.001                    # s, one plant step, torque held constant (read-only)
    integrator_substeps: 1                   # RK4 sub-steps per control period (>= 1)
    torque_limit: [20.0, 10.0]               # N m, |tau_i| <= limit_i (the URDF effort limits)
    viscous_friction: [0.0, 0.0]             # N m s/rad, tau_f = -b v
