# cam-push region configs/region.yaml --out runs/region
# Max recoverable impulse (0.1 s half-sine at hip height) every 45 deg, double support,
# plain balancer vs CAM hip strategy. CPU: ~10 min; a GPU runs 72 directions in about a minute.
# Variants of this study (--set): configs/README.md, "region".
name: region_ds
support: double            # or a list: [double, single_right]
horizon_s: 3.0
resolution_Ns: 0.5         # the search stops when the bracket is this narrow
batch_size: 16             # rollouts per compiled batch (GPU: 4096)
search: bisection          # fewest rollouts (CPU); multisection: fewest rounds (GPU, batch 4096)
share_prefix: true         # the 1 s before the push runs once per design, not per direction and impulse
freeze_qps_after_fall: true  # a fallen rollout's QPs stop iterating (recovered unchanged, shorter QP loops)
push:
  start_s: 1.0
  impulse_Ns: {min: 0.0, max: 64.0}
  direction_deg: [0, 45, 90, 135, 180, 225, 270, 315]
  duration_s: 0.1
controller:
  cam_enabled: [false, true]
  alpha: 0.9               # number, {x: .., y: .., z: ..}, or a list of them (grid axis)
  beta: 0.4
