# Robustness to model uncertainty: the simulated robot's mass, sole friction and push height
# differ from the controller's nominal model (which stays the same). 200 random draws x
# 8 directions x 3 impulses x CAM off/on = 9,600 rollouts of 3 s (GPU scale).
#   CAM_PUSH_PRECISION=float32 cam-push sweep configs/robustness.yaml --out runs/robustness
name: robustness
support: double
horizon_s: 3.0
batch_size: 4800
samples: 200
seed: 0
push:
  start_s: 1.0
  impulse_Ns: [15.0, 20.0, 25.0]
  direction_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
model:
  mass_scale: {normal: [1.0, 0.05]}            # +-5 % (1 sd) on every body
  friction: {uniform: [0.5, 1.0]}              # sole-floor; the wrench QP assumes mu = 0.5
  push_height_offset_m: {normal: [0.0, 0.05]}  # m, error of the push point's height
