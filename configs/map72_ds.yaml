# cam-push region configs/map72_ds.yaml --out runs/map72_ds
# The 72-direction stability map, double support, CAM off and on, the paper's alpha and beta:
# 3 456 rollouts in 2 rounds of multisection; on one NVIDIA H200 (float64) 3 min.
# Variants of this study (--set): configs/README.md, "region".
name: map72_ds
support: double
horizon_s: 3.0
resolution_Ns: 0.5
batch_size: 4096
search: multisection
push:
  start_s: 1.0
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [0, 5, 10, 15, 20, 25, 30, 35, 40, 45, 50, 55, 60, 65, 70, 75, 80, 85, 90, 95, 100, 105, 110, 115, 120, 125, 130, 135, 140, 145, 150, 155, 160, 165, 170, 175, 180, 185, 190, 195, 200, 205, 210, 215, 220, 225, 230, 235, 240, 245, 250, 255, 260, 265, 270, 275, 280, 285, 290, 295, 300, 305, 310, 315, 320, 325, 330, 335, 340, 345, 350, 355]
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
  alpha: 0.9
  beta: 0.4
