# Dual task-space adaptive controller (dual_space_controller.core.controller): every parameter at its default.
# Defined in dual_space_controller/controller_params.py (CONTROLLER_PARAMS). Gains (gains.*, image_region.a_*,
# adaptation.L_d, adaptation.enabled, torque_limit) can change at run time; the rest is read-only.
# The camera.* block is the CONTROLLER'S OWN calibration estimate (here equal to the true camera).
controller:
  ros__parameters:
    urdf_file: scara.urdf                # the controller's kinematic model (relative to config/)
    joint_names: [joint1, joint2]
    end_effector_frame: tool
    control_period: 0.001                # s
    controller_type: dual_space          # dual_space | baselines: image_only (no Cartesian region), cartesian_only
    kinematic_scale: 1.0                 # factor on the URDF link lengths (calibration-error studies)
    cartesian_tracking:                  # the cartesian_only baseline: q_dot_r = J_m^+ (r_d_dot - lambda e)
      lambda: 10.0                       # 1/s
      stiffness: 500.0                   # N/m, tau = -stiffness J_m^T e - K_v s + Y_d theta_hat
    singularity:                         # damped J_m^+ near singular configurations (q2 near 0 or pi)
      sigma_threshold: 0.02              # m, smallest singular value of J_m where damping starts (0: off)
      damping_max: 0.02                  # m, |J_m^+| <= 1 / (2 damping_max)
    image_timeout: 0.1                   # s, an older image measurement counts as not visible (0: no check)
    latency_compensation: false          # x += J_I (h(q_now) - h(q_capture)) from the encoder history
    encoder_history: 0.25                # s
    image_region:                        # V, fixed boundaries per feature point (9)-(10): the field of view
      x_hL: [-0.635]
      x_hR: [-0.505]
      x_vB: [0.625]
      x_vT: [0.755]
      N_h: 20                            # even, high-order superellipse (8)
      N_l: 2                             # even, low-order ellipse
      a_h: 0.002
      a_l: 0.1
    cartesian_region:                    # m, (18): slightly overlapped with the image region
      center: [0.42, 0.18]
      half_width: [0.045, 0.045]
    gains:
      k_p: 50.0
      alpha_x: 0.2
      alpha_r: 0.0001
      K_v: [8.0, 3.0]                    # N m s/rad
    torque_limit: []                     # N m per joint; empty: no limit in the controller
    adaptation:
      parameterization: planar_2link     # theta = (I1 + I2 + m2 l1^2, I2, m2 l1 lc2); or: base, full
      theta_hat0: [0.25, 0.09, 0.06]     # kg m^2; true (0.4275, 0.06, 0.105): -42 %, +50 %, -43 %; []: from URDF
      initial_scale: 1.0                 # factor on the URDF-derived estimate when theta_hat0 is []
      L_d: [0.5, 0.5, 0.5]               # one value applies to every parameter
      enabled: true
      theta_min: []                      # box projection of theta_hat; empty: none
      theta_max: []
      keep_inertia_positive: true        # planar_2link: hold an update that makes M(theta_hat) indefinite
    trajectory:
      type: line                         # line | ellipse | constant
      k: 1.0                             # 1/s, ramp (1 - exp(-k (t - t_r)))
      origin: [-0.55, 0.71]              # V, line start / constant set-point
      velocity: [-0.002, -0.002]         # V/s, line
      center: [-0.57, 0.69]              # V, ellipse
      amplitude: [0.026, 0.028]          # V, ellipse
      omega: 12.0                        # rad/s, ellipse
      phase: 3.141592653589793           # rad, ellipse
      horizon: 20.0                      # s, x_d checked against the regions over this clock time
    camera:
      model: [affine]
      beta: [1.0]                        # V/m
      phi: [0.3490658503988659]          # rad (20 deg)
      r_o: [0.42, 0.18]                  # m
      x_o: [-0.57, 0.69]                 # V
      focal: [1.0, -1.0]
      principal_point: [-0.57, 0.69]
      position: [0.42, 0.18, 1.0]
      rpy: [3.141592653589793, 0.0, -0.3490658503988659]
      marker_height: [0.0]
