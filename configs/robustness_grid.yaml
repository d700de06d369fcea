# cam-push sweep configs/robustness_grid.yaml --out runs/robustness_grid
# Robustness of the max recoverable impulse to model errors, as a grid: the simulated robot's
# masses scaled by 0.8 / 1 / 1.2 and its sole friction 0.3 / 1 while the controller keeps the
# nominal model, pushes from behind in 2 N s steps, CAM off / on: the grid of
# notebooks/02_stability_regions.ipynb in full mode, which reads results/robustness/results.parquet
# (copy it there; 192 rows). CPU, float64: ~8 min. configs/robustness.yaml is the GPU-scale
# random-draw version.
name: robustness_grid
support: double
horizon_s: 3.0
batch_size: 96
push:
  start_s: 1.0
  impulse_Ns: {min: 10.0, max: 40.0, num: 16}
  direction_deg: [0]
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
model:
  mass_scale: [0.8, 1.0, 1.2]
  friction: [0.3, 1.0]
seed: 0
