# cam-push region configs/region_tune_check_cpu.yaml --out runs/tune_check_paper_cpu   (CPU)
# configs/region_tune_check.yaml (the independent check of a tuned design: the max recoverable
# impulse every 10 deg, offset by 5 deg from the tuning configs' nominal directions) sized for
# a CPU: 36 rollouts per round, so the search is a bisection of [0, 64] N s to 0.25 N s in 10
# rounds (360 rollouts, 17-28 min on this 2-core CPU) instead of two rounds of 4096. Here for
# the paper's design; the tuned design's config comes from this one:
#   python sweeps/tuned_region.py results/tuning/paper_ds_mu_cpu/tuned.yaml \
#       configs/region_tune_check_cpu.yaml --out runs/tune_check_tuned_cpu.yaml
name: tune_check_paper_cpu
support: double
horizon_s: 2.5             # s; push at 0.5 s, as in the tuning run
resolution_Ns: 0.25
batch_size: 36
search: multisection
push:
  start_s: 0.5
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [5, 15, 25, 35, 45, 55, 65, 75, 85, 95, 105, 115, 125, 135, 145, 155, 165, 175, 185, 195, 205, 215, 225, 235, 245, 255, 265, 275, 285, 295, 305, 315, 325, 335, 345, 355]
  duration_s: 0.1
controller:
  cam_enabled: true
  alpha: 0.9
  beta: 0.4
  mu: 0.5
  kp: 1.0
  ql: 1.0
  qp: 1.0
  ka: 1.0
seed: 0
