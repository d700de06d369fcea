# CAM_PUSH_PRECISION=float32 cam-push tune configs/tune_paper_ds_mu_cpu.yaml --out runs/tune_mu_cpu   (then sweeps/curate_tuning.py, docs/tuning.md)
# A CPU-sized version of paper_ds_mu (configs/README.md; its GPU run), for when no GPU is
# at hand: same support, horizon, push timing, objective, optimizer and start, with fewer
# pushes and parameters, and a larger step, sized for 2 CPU cores (about 11 min in float32).
# - params: alpha_y and beta_y, the hip strategy's sagittal parameters, which move most in the
#   GPU runs of configs/tune_paper_ds.yaml, and mu (the friction coefficient the wrench QP
#   assumes), which acts on every direction, the side pushes' sliding soles included
#   (docs/cam.md). The others are left out to save tangents.
# - pushes: 8 nominal directions jittered by up to +-22.5 deg (so every direction can be drawn)
#   at 20 N s (+-1.5), 8 rollouts per iteration.
# - lr 0.2 (0.1 on the GPU): mu = exp(u) needs a step of ln 2 in u to reach 0.25 from 0.5.
# Cost per iteration: 8 rollouts x 4 tangents (3 parameters + the impulse) = 8 x (1 + 1.5 x
# 4) = 56 rollout equivalents; 8 iterations 448 (paper_ds_mu_cpu_random, configs/README.md:
# the random search at that budget). Its measured times: docs/tuning.md.
# Variants of this study (--set): configs/README.md, "tune".
name: paper_ds_mu_cpu
support: double
horizon_s: 2.5             # s; push at 0.5 s, so 2 s after the push as in configs/region.yaml
method: adam
objective: softmin_margin
params: [alpha_y, beta_y, mu]
softmin_temperature: 0.05  # margin units: weights the pushes within ~0.05 of the worst
iterations: 8
budget_rollouts: 0
tangent_cost: 1.5
cam_smoothing: 0.0         # N m; exact phase logic
pushes:
  directions_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  direction_jitter_deg: 22.5   # uniform, afresh each iteration (the region check uses others)
  impulse_Ns: [20.0]
  impulse_jitter_Ns: 1.5
  start_s: 0.5
  duration_s: 0.1
  height_offset_m: 0.0
adam:
  lr: 0.2
  beta1: 0.9
  beta2: 0.999
init:
  cam_enabled: true
  alpha: 0.9
  beta: 0.4
  mu: 0.5
  kp: 1.0
  ql: 1.0
  qp: 1.0
  ka: 1.0
seed: 0
