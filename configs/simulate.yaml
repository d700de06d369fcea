# cam-push simulate configs/simulate.yaml --out runs/simulate
# The paper's experiment #1 push (double support, from behind at hip height, 18 N s, 65 N peak:
# duration = pi I / (2 F_peak) = 0.435 s), with the plain balancer (ankle strategy only).
# Variants of this study (--set): configs/README.md, "simulate".
name: exp1_plain_balancer
support: double            # double | single_right
horizon_s: 3.0             # s
push:
  start_s: 1.0             # s
  impulse_Ns: 18.0         # N s
  direction_deg: 0.0       # 0 = +x (from behind), 90 = +y (towards the robot's left)
  duration_s: 0.435        # s, half-sine
  height_offset_m: 0.0     # m, from hip height
controller:
  cam_enabled: false       # true: the CAM hip strategy (simulate_cam, configs/README.md)
  alpha: 0.9               # eq. (23); scalar or {x: .., y: .., z: ..}
  beta: 0.4                # eq. (27)
  mu: 0.5                  # friction coefficient of the wrench distribution QP
seed: 0
