# cam-push tune: paper_ds, method adam, objective softmin_margin
# final objective on its last batch -0.0391 (first 0.0532); cost 10080 rollouts
name: paper_ds_tuned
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
    x: 0.9543275833129883
    y: 0.8614181280136108
    z: 0.8999999761581421
  beta:
    x: 0.5290520787239075
    y: 0.22284704446792603
    z: 0.4000000059604645
  kp: 0.7779266238212585
  ql: 1.3004705905914307
  qp: 0.7675209045410156
  ka: 1.0
  mu: 0.5
seed: 0
