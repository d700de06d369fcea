# cam-push tune: paper_ds_mu_cpu_random, method random, objective softmin_margin
# final objective on its last batch 0.2946 (first 0.2870); cost 448 rollouts
name: paper_ds_mu_cpu_random_tuned
support: double
horizon_s: 3.0
push:
  start_s: 1.0
  impulse_Ns: 20.0
  direction_deg: 0.0
  duration_s: 0.1
  height_offset_m: 0.0
controller:
  cam_enabled: true
  alpha:
    x: 0.8999999761581421
    y: 0.579338014125824
    z: 0.8999999761581421
  beta:
    x: 0.4000000059604645
    y: 0.5295236110687256
    z: 0.4000000059604645
  kp: 1.0
  ql: 1.0
  qp: 1.0
  ka: 1.0
  mu: 0.6465277075767517
seed: 0
