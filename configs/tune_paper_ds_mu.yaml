# CAM_PUSH_PRECISION=float32 cam-push tune configs/tune_paper_ds_mu.yaml --out results/tuning/paper_ds_mu
# configs/tune_paper_ds.yaml plus the friction coefficient the wrench QP assumes (mu, paper
# design 0.5) among the tuned parameters: the GPU run of issue #7 (results/tuning/paper_ds_mu,
# docs/tuning.md). Why mu: tuning the CAM parameters alone (tune_paper_ds.yaml,
# results/tuning/paper_ds) leaves the worst direction where it is (18.0 -> 17.8 N s at 65 deg
# in the independent region check). The weakest directions (55-75 and 285-305 deg) fail by a sole sliding 3 cm about 0.3 s after
# the push, before the CAM reference ever triggers, identically with CAM on and off
# (results/sweeps/paper_ds), so no CAM parameter reaches them. mu does: on the CPU (float32,
# this config's push timing; docs/tuning.md) mu = 0.25 recovers 28-30 N s at 55-75 and 295 deg,
# where 0.5 falls at 18 N s or below, and leaves 0 deg (22 N s) and 180 deg (>= 30 N s) as
# they are; near 0.5 the margin at 65 deg, 20 N s falls with mu (-0.30, -0.53, -0.70 at 0.4,
# 0.5, 0.7).
# Cost per iteration: 48 rollouts x 12 tangents (11 parameters + the impulse) = 48 x (1 + 1.5 x
# 12) = 912 rollout equivalents; 12 iterations 10 944 (the random baseline's budget).
name: paper_ds_mu
support: double
horizon_s: 2.5             # s; push at 0.5 s, so 2 s after the push as in configs/region.yaml
method: adam               # adam | random (same budget: set budget_rollouts, see below)
objective: softmin_margin  # mean_margin | softmin_margin | softmin_istar
params: [alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka, mu]
softmin_temperature: 0.05  # margin units: weights the pushes within ~0.05 of the worst
iterations: 12              # with lr 0.1: each parameter moves up to ~1.2 in u over the run
budget_rollouts: 0         # 0: no limit (random search: set it to the Adam run's final cost)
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
  lr: 0.1                  # in u: alpha, beta = sigmoid(u), gains = exp(u); each parameter
                           # moves up to ~0.1 per iteration (Adam's normalized step)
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
