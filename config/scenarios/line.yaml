# First experiment of the paper (Section IV, Fig. 7-9): line tracking from outside the camera view.
# Loaded after config/{scara_plant,psd_camera,controller}.yaml; `experiment` holds the run's own settings.
experiment:
  ros__parameters:
    duration: 20.0                       # s
controller:
  ros__parameters:
    trajectory:
      type: line
      origin: [-0.55, 0.71]              # x_d(t_r), V
      velocity: [-0.002, -0.002]         # V/s
      k: 1.0
      horizon: 20.0
