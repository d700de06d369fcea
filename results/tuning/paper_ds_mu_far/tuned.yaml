# cam-push tune: paper_ds_mu, method adam, objective softmin_margin
# final objective on its last batch 0.3280 (first 0.2735); cost 10944 rollouts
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
    x: 0.9432058334350586
    y: 0.8281976580619812
    z: 0.8999999761581421
  beta:
    x: 0.27136528491973877
    y: 0.2829930782318115
    z: 0.4000000059604645
  kp: 0.36421021819114685
  ql: 2.786944627761841
  qp: 0.35879603028297424
  ka: 1.0000276565551758
  mu: 0.30242154002189636
seed: 0
