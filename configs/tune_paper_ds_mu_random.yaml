# CAM_PUSH_PRECISION=float32 cam-push tune configs/tune_paper_ds_mu_random.yaml --out results/tuning/paper_ds_mu_random
# The gradient-free baseline of configs/tune_paper_ds_mu.yaml (unchanged but for method,
# iterations and budget): a (1+32) random search with the Adam run's budget, 12 x 912 = 10 944
# rollout equivalents (about 6.9 iterations of 33 x 48). 32 candidates: see
# configs/tune_paper_ds_random.yaml.
name: paper_ds_mu_random
support: double
horizon_s: 2.5             # s; push at 0.5 s, so 2 s after the push as in configs/region.yaml
method: random
objective: softmin_margin  # mean_margin | softmin_margin | softmin_istar
params: [alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka, mu]
softmin_temperature: 0.05  # margin units: weights the pushes within ~0.05 of the worst
iterations: 1000           # the budget ends it
budget_rollouts: 10944      # the Adam run's cost (12 x 912)
tangent_cost: 1.5          # one tangent ~ 1.5 rollouts (jvp ~ 2.5x the primal)
cam_smoothing: 0.0         # N m; exact phase logic (docs/tuning.md: measured bias)
pushes:
  directions_deg: [0, 22.5, 45, 67.5, 90, 112.5, 135, 157.5, 180, 202.5, 225, 247.5, 270,
                   292.5, 315, 337.5]
  direction_jitter_deg: 11.25  # uniform, afresh each iteration (the region check uses others)
  impulse_Ns: [18.0, 20.0, 22.0]  # below the worst boundary: fallen rollouts would dominate
  impulse_jitter_Ns: 0.5
  start_s: 0.5
  duration_s: 0.1
  height_offset_m: 0.0
istar:                     # used by objective softmin_istar only
  min_Ns: 8.0
  max_Ns: 72.0
  points: 15
  first_rounds: 2
  rounds: 1
  warm_halfwidth_Ns: 2.0
adam:
  lr: 0.1                  # (unused by random search; as in tune_paper_ds.yaml)
  beta1: 0.9
  beta2: 0.999
random:
  population: 32
  sigma: 0.3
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
