# Simulated PSD camera (sim_plant.camera.PsdCamera): every parameter at its default, the TRUE calibration.
# Defined in sim_plant/params.py (CAMERA_PARAMS) and dual_space_controller/camera_model.py
# (camera_param_specs); the world of DESIGN.md section 3. Per-point arrays have one entry (or 2, 3 values)
# per feature point; m = len(model). All read-only except noise_std and latency.
psd_camera:
  ros__parameters:
    model: [affine]                          # per point: 'affine' or 'pinhole'
    # affine: x = beta R(phi) (r - r_o) + x_o
    beta: [1.0]                              # V/m
    phi: [0.3490658503988659]                # rad (20 deg)
    r_o: [0.42, 0.18]                        # m, (x, y) per point
    x_o: [-0.57, 0.69]                       # V, (h, v) per point
    # pinhole: x = f (.) (p_c[0], p_c[1]) / p_c[2] + c, p_c = R_cw (p - t_w); these defaults are the
    # affine camera above seen from 1 m straight above r_o (PinholeCamera.looking_down)
    focal: [1.0, -1.0]                       # V, (f_h, f_v) per point; f_v < 0 reverses the v axis
    principal_point: [-0.57, 0.69]           # V, (c_h, c_v) per point
    position: [0.42, 0.18, 1.0]              # m, camera position t_w (x, y, z) per point
    rpy: [3.141592653589793, 0.0, -0.3490658503988659]  # rad, R_wc = Rz(yaw) Ry(pitch) Rx(roll)
    marker_height: [0.0]                     # m, z of the marker plane
    fov:                                     # V, sensor window per point (outside: NaN)
      h_min: [-0.635]
      h_max: [-0.505]
      v_min: [0.625]
      v_max: [0.755]
    noise_std: 0.0                           # V, Gaussian noise per coordinate
    seed: 0                                  # noise generator seed
    frame_rate: 1000.0                       # Hz, frames at t = k / frame_rate
    latency: 0.0                             # s, capture to availability
