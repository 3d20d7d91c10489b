# Second experiment of the paper (Section IV, Fig. 10-12): ellipse tracking from outside the camera view.
experiment:
  ros__parameters:
    duration: 20.0                       # s
controller:
  ros__parameters:
    trajectory:
      type: ellipse
      center: [-0.57, 0.69]              # V
      amplitude: [0.026, 0.028]          # V
      omega: 12.0                        # rad/s
      phase: 3.141592653589793           # rad
      k: 1.0
      horizon: 20.0
