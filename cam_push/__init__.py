"""cam_push: differentiable batch simulation of humanoid push recovery (TORO, CAM hip strategy).

Modules follow the paper (Schuller et al., RA-L 2021):

* ``toro``: the TORO MJCF and its names (Sec. IV).
* ``dynamics``: CoM, centroidal momentum matrix, the paper's coordinates (Sec. II-A).
* ``qp``: batched, differentiable dense QP solver (OSQP-style ADMM).
* ``wbc``: passivity-based balancer with wrench distribution (Sec. II-B).
* ``cam_reference``: three-phase CAM reference (Sec. III-C).
* ``motion_opt``: CAM motion optimization (Sec. III-A).
* ``push``, ``rollout``, ``metrics``: the push, the closed loop in MJX, recovery and margin.
* ``sweep``: chunked, resumable parameter sweeps (local devices or Ray).
* ``tune``: forward-mode margin gradients, the boundary gradient, Adam and random search.
* ``config``, ``simulate``, ``region``, ``cli``: validated configs and the ``cam-push`` command.
"""

__version__ = "0.1.0"

from cam_push import _quiet

_quiet.install()  # MJX's "Failed to import warp" notice on every start (Warp is not used)
