# cam-push tune: paper_ds_mu_random, method random, objective softmin_margin
# final objective on its last batch 0.1695 (first 0.0587); cost 11088 rollouts
name: paper_ds_mu_random_tuned
support: double
horizon_s: 3.0
push:
  start_s: 1.0
  impulse_Ns: 24.0
  direction_deg: 0.0
  duration_s: 0.1
  height_offset_m: 0.0
controller:
  cam_enabled: true
  alpha:
    x: 0.8706474304199219
    y: 0.6313220858573914
    z: 0.9806700944900513
  beta:
    x: 0.2912304401397705
    y: 0.5007545351982117
    z: 0.6559441089630127
  kp: 2.1335644721984863
  ql: 2.0465457439422607
  qp: 0.3135641813278198
  ka: 1.4208424091339111
  mu: 0.3766309320926666
seed: 0
