# cam-push sweep configs/joint_usage_ss.yaml --out runs/joint_usage_ss
# Every joint's peak position and velocity usage (legs included) over the recovered pushes of
# a direction x impulse grid, single support (right), CAM on: 104 rollouts; CPU about 10 min.
name: joint_usage_ss
support: single_right
horizon_s: 3.0
batch_size: 16
push:
  start_s: 1.0
  impulse_Ns: {min: 10.0, max: 34.0, num: 13}
  direction_deg: {min: 0.0, max: 315.0, num: 8}
  duration_s: 0.1
controller:
  cam_enabled: [true]
  alpha: 0.9
  beta: 0.4
seed: 0
