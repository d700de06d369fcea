# CAM_PUSH_PRECISION=float32 cam-push tune configs/tune_paper_ds_random.yaml --out results/tuning/paper_ds_random
# The gradient-free baseline of configs/tune_paper_ds.yaml (below, unchanged but for method,
# iterations and budget): a (1+32) random search with the Adam run's budget, 12 iterations x
# 48 x (1 + 1.5 x 11) = 10 080 rollout equivalents (about 6.4 random-search iterations of
# 33 x 48). Why 32 candidates, not 8: on the GPU a batch below ~4096 rollouts runs latency-bound
# (docs/performance.md), so an iteration of 33 x 48 should cost about the wall time of 9 x 48;
# with 8, the same budget needs ~39 sequential iterations, longer than the Adam run itself.
# Tune the hip strategy's design parameters for double support (CAM on), starting from the
# paper's alpha = 0.9, beta = 0.4, unit gain scalings. Objective: the soft-min, over push
# directions every 22.5 deg (jittered) and three impulses (24-28 N s) below the paper design's
# worst boundary (30.0 N s at 5 deg in configs/region_tune_check.yaml), of the recovery margin; Adam
# on its forward-mode gradient.
# Why not `softmin_istar` (also available): near the 0-deg boundary the margin is erratic in
# the impulse (on the CPU it recovers at 23.008 N s between falls at 23.0 and 23.0096 N s;
# docs/tuning.md), where the implicit-function gradient of I* is not valid.
#
# Cost per iteration: one compiled call, a forward-mode batch of 16 x 3 = 48 rollouts x 11 tangents
# (10 parameters + the impulse), 48 x (1 + 1.5 x 11) = 840 primal-rollout equivalents of 2500
# steps (2.1e6 steps): 5.4 s at the batch-4096 rate (CAM on, float32, ~390k steps/s; a tangent
# ~1.5 primal, one jvp ~2.5x), up to ~15 s if this small batch runs latency-bound (~6 ms per
# step). A random-search iteration here is one call of 33 x 48 primal rollouts.
# history.parquet and tuned.yaml are rewritten after every iteration, so a run cut short still
# leaves valid results.
# Variants of this study (--set): configs/README.md, "tune".
name: paper_ds_random
support: double
horizon_s: 2.5             # s; push at 0.5 s, so 2 s after the push as in configs/region.yaml
method: random
objective: softmin_margin  # mean_margin | softmin_margin | softmin_istar
params: [alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka]
softmin_temperature: 0.05  # margin units: weights the pushes within ~0.05 of the worst
iterations: 1000           # the budget ends it
budget_rollouts: 10080      # the Adam run's cost (12 x 840)
tangent_cost: 1.5          # one tangent ~ 1.5 rollouts (jvp ~ 2.5x the primal)
cam_smoothing: 0.0         # N m; exact phase logic (docs/tuning.md: measured bias)
pushes:
  directions_deg: [0, 22.5, 45, 67.5, 90, 112.5, 135, 157.5, 180, 202.5, 225, 247.5, 270,
                   292.5, 315, 337.5]
  direction_jitter_deg: 11.25  # uniform, afresh each iteration (the region check uses others)
  impulse_Ns: [24.0, 26.0, 28.0]  # below the worst boundary: fallen rollouts would dominate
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
