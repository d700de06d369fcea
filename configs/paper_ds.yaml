# The paper's double-support setting (Sec. IV, experiment #1 gains: alpha = 0.9, beta = 0.4) on
# a direction x impulse grid, plain balancer vs CAM hip strategy. GPU scale: 5,040 rollouts of
# 3 s, about 2 minutes on one H100 with CAM_PUSH_PRECISION=float32 (see docs/sweeps.md).
#   CAM_PUSH_PRECISION=float32 cam-push sweep configs/paper_ds.yaml --out runs/paper_ds
# Variants of this study (--set): configs/README.md, "sweep".
name: paper_ds
support: double
horizon_s: 3.0
batch_size: 2520             # one chunk per CAM setting (no padding)
push:
  start_s: 1.0
  impulse_Ns: {min: 10.0, max: 44.5, num: 70}     # 0.5 N s steps
  direction_deg: {min: 0.0, max: 350.0, num: 36}  # every 10 deg; 0 = from behind (+x)
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
  alpha: 0.9
  beta: 0.4
seed: 0
