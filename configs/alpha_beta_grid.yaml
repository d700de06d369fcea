# How the CAM hip strategy's two design parameters shape the stability region: alpha (eq. 23,
# activation threshold) x beta (eq. 27, reduction speed), every 45 deg, impulses in 2 N s steps.
# GPU scale: 6 x 6 x 8 x 15 = 4,320 rollouts of 3 s.
#   CAM_PUSH_PRECISION=float32 cam-push sweep configs/alpha_beta_grid.yaml --out runs/alpha_beta
name: alpha_beta_grid
support: double
horizon_s: 3.0
batch_size: 4320
push:
  start_s: 1.0
  impulse_Ns: {min: 16.0, max: 44.0, num: 15}
  direction_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  duration_s: 0.1
controller:
  cam_enabled: true
  alpha: {min: 0.5, max: 1.0, num: 6}     # all three axes together
  beta: [0.1, 0.2, 0.4, 0.6, 0.8, 1.0]
seed: 0
