# cam-push tune configs/tune_quick.yaml --out runs/tune_quick
# A tiny CPU run (tests/test_tune.py): 2 directions at 14 N s, 1 s rollouts with the push at
# 0.3 s, two Adam iterations on the soft-min margin over three parameters.
name: tune_quick
support: double
horizon_s: 1.0
method: adam
objective: softmin_margin
params: [alpha_y, beta_y, kp]
softmin_temperature: 0.05
iterations: 2
pushes:
  directions_deg: [0, 180]
  direction_jitter_deg: 5.0
  impulse_Ns: [14.0]
  start_s: 0.3
  duration_s: 0.1
adam:
  lr: 0.05
init:
  cam_enabled: true
  alpha: 0.9
  beta: 0.4
seed: 0
