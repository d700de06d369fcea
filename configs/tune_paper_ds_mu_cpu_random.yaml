# CAM_PUSH_PRECISION=float32 cam-push tune configs/tune_paper_ds_mu_cpu_random.yaml --out runs/tune_mu_cpu_random
# The gradient-free baseline of configs/tune_paper_ds_mu_cpu.yaml (unchanged but for method,
# iterations and budget): a (1+6) random search with the Adam run's budget, 8 x 56 = 448
# rollout equivalents, i.e. 8 iterations of 7 candidates x 8 pushes (on a CPU the cost is
# linear in the rollouts, so the candidates per iteration can match the Adam step's cost).
name: paper_ds_mu_cpu_random
support: double
horizon_s: 2.5             # s; push at 0.5 s, so 2 s after the push as in configs/region.yaml
method: random
objective: softmin_margin
params: [alpha_y, beta_y, mu]
softmin_temperature: 0.05  # margin units: weights the pushes within ~0.05 of the worst
iterations: 1000          # the budget ends it
budget_rollouts: 448       # the Adam run's cost (8 x 56)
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
  lr: 0.2                  # (unused by random search)
  beta1: 0.9
  beta2: 0.999
random:
  population: 6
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
