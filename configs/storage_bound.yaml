# cam-push region configs/storage_bound.yaml --out runs/storage_bound
# The CAM storage bound of the reference generator (not in the paper; docs/cam.md) as a grid
# axis: sagittal pushes (from behind, from the front), double support, alpha 0.9, beta 0.4,
# l_max from none (0, the paper's generator) to 10 N m s. CPU: ~6 min.
name: storage_bound
support: double
horizon_s: 3.0
resolution_Ns: 0.5
batch_size: 2
search: bisection
push:
  start_s: 1.0
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [0, 180]
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
  alpha: 0.9
  beta: 0.4
  l_max: [0, 4, 6, 7, 8, 9, 10]   # N m s on every axis; 0 = no bound
