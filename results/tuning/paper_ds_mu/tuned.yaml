# cam-push tune: paper_ds_mu, method adam, objective softmin_margin
name: paper_ds_mu_tuned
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
    x: 0.9456545114517212
    y: 0.8872284889221191
    z: 0.8999999761581421
  beta:
    x: 0.2799058258533478
    y: 0.3957090675830841
    z: 0.4000000059604645
  kp: 0.9127176403999329
  ql: 1.1157915592193604
  qp: 0.8953056931495667
  ka: 1.303849458694458
  mu: 0.3408428132534027
seed: 0
