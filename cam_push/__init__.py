"""cam_push: differentiable batch simulation of humanoid push recovery (TORO, CAM hip strategy).

Modules follow the paper (Schuller et al., RA-L 2021): ``toro`` (model), ``dynamics`` (centroidal
quantities, Sec. II-A), ``qp`` (batched QP solver), and, as they land, ``wbc``, ``cam_reference``,
``motion_opt``, ``push``, ``rollout``, ``metrics``, ``sweep``, ``tune``, ``cli``.
"""

__version__ = "0.1.0"
