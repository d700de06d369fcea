# from runs/gpu/tune_adam/tuned.yaml and configs/region_tune_check.yaml (sweeps/tuned_region.py)
name: tune_check_paper_tuned
support: double
horizon_s: 2.5
resolution_Ns: 0.25
batch_size: 4096
search: multisection
push:
  start_s: 0.5
  impulse_Ns:
    min: 0.0
    max: 64.0
  direction_deg:
  - 5
  - 15
  - 25
  - 35
  - 45
  - 55
  - 65
  - 75
  - 85
  - 95
  - 105
  - 115
  - 125
  - 135
  - 145
  - 155
  - 165
  - 175
  - 185
  - 195
  - 205
  - 215
  - 225
  - 235
  - 245
  - 255
  - 265
  - 275
  - 285
  - 295
  - 305
  - 315
  - 325
  - 335
  - 345
  - 355
  duration_s: 0.1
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
  mu: 0.5
  kp: 0.7208387851715088
  ql: 0.5323622822761536
  qp: 1.8682386875152588
  ka: 1.3353384733200073
seed: 0
