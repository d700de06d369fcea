# As paper_ds.yaml in single support on the right foot (the paper's experiment #2 stance).
# GPU scale: 5,040 rollouts of 3 s.
#   CAM_PUSH_PRECISION=float32 cam-push sweep configs/paper_ss.yaml --out runs/paper_ss
name: paper_ss
support: single_right
horizon_s: 3.0
batch_size: 2520             # one chunk per CAM setting (no padding)
push:
  start_s: 1.0
  impulse_Ns: {min: 5.0, max: 39.5, num: 70}      # 0.5 N s steps
  direction_deg: {min: 0.0, max: 350.0, num: 36}
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
  alpha: 0.9
  beta: 0.4
seed: 0
