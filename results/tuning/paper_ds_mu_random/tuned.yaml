# cam-push tune: paper_ds_mu_random, method random, objective softmin_margin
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
    x: 0.9237227439880371
    y: 0.937859058380127
    z: 0.9648642539978027
  beta:
    x: 0.28736570477485657
    y: 0.42735567688941956
    z: 0.58786940574646
  kp: 1.3131849765777588
  ql: 1.5356504917144775
  qp: 1.697700023651123
  ka: 1.3536375761032104
  mu: 0.16454488039016724
seed: 0
