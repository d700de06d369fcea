"""The controller: what TORO's whole-body control computes at every tick.

* ``wbc``: the passivity-based balancer: CoM and hip impedance, the wrench-distribution QP,
  joint torques (paper Sec. II-B).
* ``cam_reference``: the three-phase online CAM reference per axis (Sec. III-C).
* ``motion_opt``: the CAM motion optimization over hip, waist and arm velocities, integrated to
  the balancer's command (Sec. III-A).
"""
