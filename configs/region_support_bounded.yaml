# cam-push region configs/region_support_bounded.yaml --out runs/region_support_bounded
# configs/region_support.yaml (sagittal pushes, double vs single support) with the CAM
# storage bound l_max = 8 N m s of configs/region_bounded.yaml (not in the paper).
name: region_support_bounded
support: [double, single_right]
horizon_s: 3.0
resolution_Ns: 0.5
batch_size: 2
push:
  start_s: 1.0
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [0, 180]
  duration_s: 0.1
controller:
  cam_enabled: [true]
  alpha: 0.9
  beta: 0.4
  l_max: 8.0
