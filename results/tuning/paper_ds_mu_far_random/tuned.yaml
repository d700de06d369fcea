# cam-push tune: paper_ds_mu_random, method random, objective softmin_margin
# final objective on its last batch 0.3368 (first 0.2492); cost 11088 rollouts
name: paper_ds_mu_random_tuned
support: double
horizon_s: 3.0
push:
  start_s: 1.0
  impulse_Ns: 18.0
  direction_deg: 0.0
  duration_s: 0.1
  height_offset_m: 0.0
controller:
  cam_enabled: true
  alpha:
    x: 0.9467023015022278
    y: 0.5276333093643188
    z: 0.9419146180152893
  beta:
    x: 0.3149535357952118
    y: 0.1590815633535385
    z: 0.49586597084999084
  kp: 4.876485824584961
  ql: 2.354618787765503
  qp: 0.1116626113653183
  ka: 4.2136406898498535
  mu: 0.21474476158618927
seed: 0
