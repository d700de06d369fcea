# cam-push region configs/region_support.yaml --out runs/region_support
# Sagittal pushes (from behind, from the front), double vs single support, CAM off vs on:
# the paper reports that single support withstands larger sagittal pushes (Sec. IV-B).
# Variants of this study (--set): configs/README.md, "region".
name: region_support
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
  cam_enabled: [false, true]
  alpha: 0.9
  beta: 0.4
