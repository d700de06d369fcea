# cam-push tune: paper_ds_mu, method adam, objective softmin_margin
# final objective on its last batch 0.5257 (first -0.6022); cost 10944 rollouts
name: paper_ds_mu_tuned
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
    x: 0.949410617351532
    y: 0.9121273756027222
    z: 0.8999999761581421
  beta:
    x: 0.4892616868019104
    y: 0.2757629156112671
    z: 0.4000000059604645
  kp: 1.033875584602356
  ql: 0.5105884075164795
  qp: 1.9632728099822998
  ka: 1.446632742881775
  mu: 0.19861289858818054
seed: 0
