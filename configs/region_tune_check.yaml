# cam-push region configs/region_tune_check.yaml --out runs/tune_check_paper   (GPU)
# The independent check of a tuned design (docs/tuning.md): the max recoverable impulse every
# 10 deg, offset by 5 deg from the tuning config's nominal directions, with the tuning run's
# support, horizon and push timing (configs/tune_paper_ds.yaml), here for the paper's design
# (alpha 0.9, beta 0.4, unit gain scalings). The tuned design's config comes from this one:
#   python sweeps/tuned_region.py results/tuning/paper_ds/tuned.yaml configs/region_tune_check.yaml \
#       --out runs/tune_check_tuned.yaml
# Variants of this study (--set): configs/README.md, "region".
name: tune_check_paper
support: double
horizon_s: 2.5             # s; push at 0.5 s, as in the tuning run
resolution_Ns: 0.25
batch_size: 4096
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
