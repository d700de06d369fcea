# cam-push sweep configs/storage_bound_limits.yaml --out runs/storage_bound_limits
# The optimized joints' measured position and velocity peaks (opt_joint_usage_max,
# opt_speed_usage_max: 1 = at a limit) over CAM pushes every 45 deg up to the boundary, with
# the paper's generator (l_max 0) and the storage bound (8 N m s). CPU: ~2 min.
# Variants of this study (--set): configs/README.md, "sweep".
name: storage_bound_limits
support: double
horizon_s: 3.0
batch_size: 48
push:
  start_s: 1.0
  impulse_Ns: [20.0, 24.0, 28.0]
  direction_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  duration_s: 0.1
controller:
  cam_enabled: true
  alpha: 0.9
  beta: 0.4
  l_max: [0.0, 8.0]
seed: 0
