# CAM_PUSH_PRECISION=float32 cam-push tune configs/tune_paper_ds.yaml --out results/tuning/paper_ds
# Tune the hip strategy's design parameters for double support (CAM on), starting from the
# paper's alpha = 0.9, beta = 0.4, unit gain scalings. Objective: the soft-min over push
# directions of the max recoverable impulse I* of a 0.1 s push (the worst direction, ~0-45 deg
# at ~22.5 N s with the paper's design, dominates), by Adam on its boundary gradient
# dI*/dtheta = -(dm/dtheta)/(dm/dI) (docs/tuning.md).
#
# Cost per iteration (16 directions), two device calls: one search batch of 16 x (15 + 2) = 272
# rollouts (I* to 4/16 = 0.25 N s inside a +-2 N s warm bracket, both ends checked) and one
# forward-mode batch of 16 rollouts x 11 tangents (the 10 parameters and the impulse, for the
# boundary gradient). In primal-rollout equivalents (a tangent ~1.5 primal:
# one jvp ~2.5x the primal) that is 272 + 16 x (1 + 1.5 x 11) = 552 rollouts x 2500 steps =
# 1.4e6 steps: 3.5 s at the batch-4096 rate (CAM on, float32, ~390k steps/s), more at these
# small batches (latency-bound, bounded by ~2 calls x 2500 steps x 6 ms = 30 s). 12 iterations +
# the first full-range search + two compiles (~0.5-1.5 min): 1.5 to 7.5 min on one H100, an
# estimate from the rates above (not measured). history.parquet and tuned.yaml are rewritten after every iteration, so a run cut
# short still leaves valid results.
name: paper_ds
support: double
horizon_s: 2.5             # s; push at 0.5 s, so 2 s after the push as in configs/region.yaml
method: adam               # adam | random (same budget: set budget_rollouts, see below)
objective: softmin_istar   # mean_margin | softmin_margin | softmin_istar
params: [alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka]
softmin_temperature: 1.0   # N s: the soft-min weights directions within ~1 N s of the worst
iterations: 12
budget_rollouts: 0         # 0: no limit (random search: set it to the Adam run's final cost)
tangent_cost: 1.5          # one tangent ~ 1.5 rollouts (jvp ~ 2.5x the primal)
cam_smoothing: 0.0         # N m; exact phase logic (docs/tuning.md: measured bias)
pushes:
  directions_deg: [0, 22.5, 45, 67.5, 90, 112.5, 135, 157.5, 180, 202.5, 225, 247.5, 270,
                   292.5, 315, 337.5]
  direction_jitter_deg: 11.25  # uniform, afresh each iteration (the region check uses others)
  start_s: 0.5
  duration_s: 0.1
  height_offset_m: 0.0
istar:
  min_Ns: 8.0
  max_Ns: 72.0
  points: 15               # impulses per bracket and round (15: the bracket shrinks 16x)
  first_rounds: 2          # first search: [8, 72] -> 0.25 N s
  rounds: 1                # warm: last I* +- 2 N s -> 0.25 N s
  warm_halfwidth_Ns: 2.0
adam:
  lr: 0.05                 # in u: alpha, beta = sigmoid(u), gains = exp(u)
  beta1: 0.9
  beta2: 0.999
random:
  population: 8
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
