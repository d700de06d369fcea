# What `make quickstart` runs: `cam-push sweep configs/quickstart.yaml --out runs/quickstart`.
# CPU, about 2 minutes (two compiles, 24 rollouts): pushes from 4 directions at 3 impulses,
# plain balancer vs CAM hip strategy; writes results.parquet and the stability figure
# stability.png (recovered vs fell in the direction-impulse plane).
name: quickstart
support: double
horizon_s: 2.0             # s per rollout
batch_size: 12             # rollouts per compiled chunk: one chunk per CAM setting
push:
  start_s: 0.5             # s
  impulse_Ns: [10.0, 20.0, 30.0]
  direction_deg: [0, 90, 180, 270]
  duration_s: 0.1          # s, half-sine
controller:
  cam_enabled: [false, true]
seed: 0
