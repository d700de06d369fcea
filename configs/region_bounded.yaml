# cam-push region configs/region_bounded.yaml --out runs/region_bounded
# configs/region.yaml with the CAM storage bound of the reference generator (not in the paper;
# docs/cam.md): phase 1 ends when |l_ref| reaches l_max = 8 N m s on every axis.
name: region_bounded
support: double
horizon_s: 3.0
resolution_Ns: 0.5
batch_size: 16
search: bisection
push:
  start_s: 1.0
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
  alpha: 0.9
  beta: 0.4
  l_max: 8.0               # N m s, a number or {x: .., y: .., z: ..}; 0 = none (the paper)
