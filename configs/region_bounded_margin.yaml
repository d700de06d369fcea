# cam-push region configs/region_bounded_margin.yaml --out runs/region_bounded_margin
# configs/region_bounded.yaml (storage bound 8 N m s) with the joint-limit margins of
# configs/joint_margin_limits.yaml (docs/cam.md). CPU: ~3 min.
name: region_bounded_margin
support: double
horizon_s: 3.0
joint_rate_fraction: 0.85   # eq. (17) commands at most 85 % of the joint velocity limits
joint_range_fraction: 0.95  # ... and stays inside 95 % of each joint range (about its middle)
resolution_Ns: 0.5
batch_size: 16
search: bisection
push:
  start_s: 1.0
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  duration_s: 0.1
controller:
  cam_enabled: [true]       # CAM off does not run the motion optimization: see region_bounded
  alpha: 0.9
  beta: 0.4
  l_max: 8.0               # N m s, a number or {x: .., y: .., z: ..}; 0 = none (the paper)
