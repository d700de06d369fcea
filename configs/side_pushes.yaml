# cam-push sweep configs/side_pushes.yaml --out runs/side_pushes
# Side pushes in double support on a fine impulse grid, CAM off and on: which recovery criterion
# ends each run (the slack columns), where the 72-direction map finds the hip strategy's
# first failure below the plain balancer's (docs/cam.md, "Side pushes in double support").
# 1 780 rollouts.
name: side_pushes
support: double
horizon_s: 3.0
batch_size: 1024
push:
  start_s: 1.0
  impulse_Ns: {min: 20.0, max: 42.0, num: 89}
  direction_deg: [60, 65, 70, 75, 80, 280, 285, 290, 295, 300]
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
  alpha: 0.9
  beta: 0.4
seed: 0
