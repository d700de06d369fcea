# cam-push grad configs/grad.yaml --out runs/grad [--fd]
# Forward-mode gradient of the recovery margin of one rollout w.r.t. the design parameters
# (docs/tuning.md). The schema is simulate's (configs/simulate.yaml) plus the `grad:` section.
# Variants of this study (--set): configs/README.md, "grad".
name: grad_ds_cam
support: double
horizon_s: 3.0
push:
  start_s: 1.0
  impulse_Ns: 15.0         # recovered (margin > 0) in every direction with the paper's design
  direction_deg: 0.0       # from behind
  duration_s: 0.1
  height_offset_m: 0.0
controller:
  cam_enabled: true        # the design parameters act through the CAM hip strategy
  alpha: 0.9
  beta: 0.4
  mu: 0.5
  kp: 1.0
  ql: 1.0
  qp: 1.0
  ka: 1.0
grad:
  params: [alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka, mu]
  cam_smoothing: 0.0       # N m; 0 = the exact phase logic of eqs. (23)-(24)
  smoothing_pairs: 0       # randomized smoothing: antithetic pairs of jittered designs; 0 = exact
  smoothing_rel_sigma: 0.02  # their sigma / max(|theta|, 0.1)
  fd_rel_step: 0.01        # --fd: central differences with h = fd_rel_step * max(|theta|, 0.1)
seed: 0
