# cam-push tune: paper_ds, method adam, objective softmin_margin
# final objective on its last batch -0.5808 (first -0.5504); cost 10080 rollouts
name: paper_ds_tuned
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
    x: 0.9448869228363037
    y: 0.8371356725692749
    z: 0.8999999761581421
  beta:
    x: 0.40192633867263794
    y: 0.24350525438785553
    z: 0.4000000059604645
  kp: 0.7208387851715088
  ql: 0.5323622822761536
  qp: 1.8682386875152588
  ka: 1.3353384733200073
  mu: 0.5
seed: 0
