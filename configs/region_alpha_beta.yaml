# cam-push region configs/region_alpha_beta.yaml --out runs/alpha_beta
# I* over the alpha-beta plane of the CAM reference (eq. 23 threshold x eq. 27 reduction
# speed, the same value on every axis), from behind and from the front, double support, CAM on:
# the grid of notebooks/02_stability_regions.ipynb in full mode, which reads the curated
# boundary from results/alpha_beta/ (copy boundary.csv, region.png, meta.json there).
# 40 cases; on one GPU (float64, batch 4096, multisection) about 2 min, on this CPU set
# batch_size: 64 and search: bisection (about 15 min).
name: alpha_beta
support: double
horizon_s: 3.0
resolution_Ns: 0.5
batch_size: 4096
search: multisection
push:
  start_s: 1.0
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [0, 180]
  duration_s: 0.1
controller:
  cam_enabled: [true]
  alpha: [0.6, 0.7, 0.8, 0.9, 1.0]
  beta: [0.2, 0.4, 0.6, 0.8]
