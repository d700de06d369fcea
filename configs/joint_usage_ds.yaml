# cam-push sweep configs/joint_usage_ds.yaml --out runs/joint_usage_ds
# Every joint's peak position and velocity usage (legs included) over the recovered pushes of
# a direction x impulse grid, double support, CAM on: 744 rollouts; one GPU (float64) 2 min.
name: joint_usage_ds
support: double
horizon_s: 3.0
batch_size: 1024
push:
  start_s: 1.0
  impulse_Ns: {min: 10.0, max: 40.0, num: 31}
  direction_deg: {min: 0.0, max: 345.0, num: 24}
  duration_s: 0.1
controller:
  cam_enabled: [true]
  alpha: 0.9
  beta: 0.4
seed: 0
