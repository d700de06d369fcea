# python sweeps/grad_check.py configs/grad_check.yaml --impulses 16 --out results/tuning/grad_check \
#     --directions 0,5,10,15,20,25,30,40,140,150,155,160,165,170,175,180,185,190,195,200,205,210,220,320,330,335,340,345,350,355
# The AD-vs-FD acceptance of docs/tuning.md (float64): forward-mode d margin / d theta vs central
# differences at h and 2 h on pushes around the sagittal axis (where the y-axis CAM phase 1
# starts at 16 N s). 1 s rollouts with the push at 0.3 s keep it to ~25 min on a 2-core CPU.
name: grad_check
support: double
horizon_s: 1.0
push:
  start_s: 0.3
  impulse_Ns: 16.0         # replaced by --impulses
  direction_deg: 0.0       # replaced by --directions
  duration_s: 0.1
  height_offset_m: 0.0
controller:
  cam_enabled: true
  alpha: 0.9
  beta: 0.4
  mu: 0.5
  kp: 1.0
  ql: 1.0
  qp: 1.0
  ka: 1.0
grad:
  params: [alpha_x, alpha_y, alpha_z, beta_x, beta_y, beta_z, kp, ql, qp, ka, mu]
  cam_smoothing: 0.0
  fd_rel_step: 1.0e-4
seed: 0
