# A redundant 3-joint planar arm (config/planar3.urdf) on the line experiment: J_m is 2x3, J_m^+ its right
# pseudo-inverse; the null-space part of q_dot is in s = q_dot - q_dot_r, so -K_v s damps it.
# Dynamic parameters: the numerical base set (7 for this arm), starting 40 % below the URDF's.
experiment:
  ros__parameters:
    duration: 20.0
scara_plant:
  ros__parameters:
    urdf_file: planar3.urdf
    joint_names: [joint1, joint2, joint3]
    initial_position: [0.0, 1.2, 0.9]       # rad, outside the camera view
    initial_velocity: [0.0, 0.0, 0.0]
    torque_limit: [20.0, 10.0, 5.0]
    viscous_friction: [0.0, 0.0, 0.0]
controller:
  ros__parameters:
    urdf_file: planar3.urdf
    joint_names: [joint1, joint2, joint3]
    gains:
      K_v: [8.0, 3.0, 1.0]
    adaptation:
      parameterization: base
      theta_hat0: []                       # from the URDF's inertial parameters ...
      initial_scale: 0.6                   # ... 40 % off
      L_d: [0.5]
    trajectory:
      type: line
