# cam-push sweep configs/joint_margin_limits.yaml --out runs/joint_margin_limits
# configs/storage_bound_limits.yaml with margins on the joint limits: the motion optimization
# commands at most 85 % of the joint velocity limits and 95 % of the joint ranges, leaving room
# for the balancer's tracking overshoot (docs/cam.md). CPU: ~3 min.
name: joint_margin_limits
support: double
horizon_s: 3.0
joint_rate_fraction: 0.85   # eq. (17) commands at most 85 % of the joint velocity limits
joint_range_fraction: 0.95  # ... and stays inside 95 % of each joint range (about its middle)
batch_size: 80
push:
  start_s: 1.0
  impulse_Ns: [20.0, 24.0, 28.0, 32.0, 36.0]  # 36: below the diagonals' boundary (38 N s)
  direction_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  duration_s: 0.1
controller:
  cam_enabled: true
  alpha: 0.9
  beta: 0.4
  l_max: [0.0, 8.0]
seed: 0
