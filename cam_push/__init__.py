"""cam_push: differentiable batch simulation of humanoid push recovery (TORO, CAM hip strategy).

Modules follow the paper (Schuller et al., RA-L 2021):

* ``toro``: the TORO MJCF and its names (Sec. IV).
* ``dynamics``: CoM, centroidal momentum matrix, the paper's coordinates (Sec. II-A).
* ``qp``: batched, differentiable dense QP solver (OSQP-style ADMM).
* ``wbc``: passivity-based balancer with wrench distribution (Sec. II-B).
* ``cam_reference``: three-phase CAM reference (Sec. III-C).
* ``motion_opt``: CAM motion optimization (Sec. III-A).
* ``push``, ``rollout``, ``metrics``: the push, the closed loop in MJX, recovery and margin;
  ``rollout_summary``: a rollout's online peaks and per-step record.
* ``sweep_config``, ``sweep``: parameter sweeps: the schema and its expansion; the chunked,
  resumable run (local devices or Ray).
* ``gradients``: forward-mode margin gradients, finite differences, the boundary gradient.
* ``tune``: Adam and random search over the design parameters.
* ``config``, ``simulate``, ``region``, ``cli``: validated configs and the ``cam-push`` command.

The names a researcher uses are importable from the package itself (``__all__``), e.g.::

    from cam_push import PushParams, RolloutConfig, default_params, make_simulator

They are resolved on first use (PEP 562), so ``import cam_push`` and ``cam-push --help`` do
not import JAX or MuJoCo; each name is the object of the module ``_SOURCES`` names.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from cam_push import _quiet

__version__ = "0.1.0"

_quiet.install()  # MJX's "Failed to import warp" notice on every start (Warp is not used)

# Public name -> the module that defines it.
_SOURCES = {
    # The closed loop (cam_push.rollout): static settings, traced parameters, results.
    **dict.fromkeys(
        (
            "DESIGN_NAMES",
            "Design",
            "PlantParams",
            "RolloutConfig",
            "RolloutParams",
            "RolloutResult",
            "Simulator",
            "apply_design",
            "batched",
            "default_design",
            "default_params",
            "make_simulator",
            "with_storage_bound",
        ),
        "cam_push.rollout",
    ),
    "RolloutSummary": "cam_push.rollout_summary",
    # The push (cam_push.push).
    **dict.fromkeys(("PushParams", "peak_force", "push_force"), "cam_push.push"),
    # Recovery criteria and the margin (cam_push.metrics).
    **dict.fromkeys(
        (
            "RecoveryCriteria",
            "RolloutMetrics",
            "STATUS_DIVERGED",
            "STATUS_FELL",
            "STATUS_NOT_SETTLED",
            "STATUS_RECOVERED",
        ),
        "cam_push.metrics",
    ),
    # The QP solvers (attributes of the module cam_push.qp).
    **dict.fromkeys(
        ("QPSettings", "QPSolution", "solve_box_qp", "solve_qp", "solve_qp_batch"), "cam_push.qp"
    ),
    # Margin gradients (cam_push.gradients) and tuning (cam_push.tune).
    **dict.fromkeys(
        (
            "BoundaryGrad",
            "MarginGrad",
            "boundary_gradient",
            "design_from_vector",
            "design_to_vector",
            "fd_gradient",
            "load_grad_config",
            "make_margin_batch",
            "make_margin_fn",
            "make_margin_grad",
        ),
        "cam_push.gradients",
    ),
    "load_tune_config": "cam_push.tune",
    # Stability regions (cam_push.region) and sweeps (cam_push.sweep_config, cam_push.sweep).
    **dict.fromkeys(
        ("RegionConfig", "load_region_config", "run_region", "write_region"), "cam_push.region"
    ),
    **dict.fromkeys(("SweepConfig", "load_sweep_config"), "cam_push.sweep_config"),
    "run_sweep": "cam_push.sweep",
    # Configs (cam_push.config).
    **dict.fromkeys(
        (
            "ConfigError",
            "ConfigWarning",
            "SimConfig",
            "apply_overrides",
            "load_config",
            "read_mapping",
            "to_dict",
        ),
        "cam_push.config",
    ),
}

__all__ = [
    "DESIGN_NAMES",
    "STATUS_DIVERGED",
    "STATUS_FELL",
    "STATUS_NOT_SETTLED",
    "STATUS_RECOVERED",
    "BoundaryGrad",
    "ConfigError",
    "ConfigWarning",
    "Design",
    "MarginGrad",
    "PlantParams",
    "PushParams",
    "QPSettings",
    "QPSolution",
    "RecoveryCriteria",
    "RegionConfig",
    "RolloutConfig",
    "RolloutMetrics",
    "RolloutParams",
    "RolloutResult",
    "RolloutSummary",
    "SimConfig",
    "Simulator",
    "SweepConfig",
    "__version__",
    "apply_design",
    "apply_overrides",
    "batched",
    "boundary_gradient",
    "default_design",
    "default_params",
    "design_from_vector",
    "design_to_vector",
    "fd_gradient",
    "load_config",
    "load_grad_config",
    "load_region_config",
    "load_sweep_config",
    "load_tune_config",
    "make_margin_batch",
    "make_margin_fn",
    "make_margin_grad",
    "make_simulator",
    "peak_force",
    "push_force",
    "read_mapping",
    "run_region",
    "run_sweep",
    "solve_box_qp",
    "solve_qp",
    "solve_qp_batch",
    "to_dict",
    "with_storage_bound",
    "write_region",
]


def __getattr__(name: str) -> Any:
    """A public name (``_SOURCES``), imported from its module on first use and cached here."""
    source = _SOURCES.get(name)
    if source is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(source), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # what the lazy names are, for type checkers and editors
    from cam_push.config import (
        ConfigError,
        ConfigWarning,
        SimConfig,
        apply_overrides,
        load_config,
        read_mapping,
        to_dict,
    )
    from cam_push.gradients import (
        BoundaryGrad,
        MarginGrad,
        boundary_gradient,
        design_from_vector,
        design_to_vector,
        fd_gradient,
        load_grad_config,
        make_margin_batch,
        make_margin_fn,
        make_margin_grad,
    )
    from cam_push.metrics import (
        STATUS_DIVERGED,
        STATUS_FELL,
        STATUS_NOT_SETTLED,
        STATUS_RECOVERED,
        RecoveryCriteria,
        RolloutMetrics,
    )
    from cam_push.push import PushParams, peak_force, push_force
    from cam_push.qp import QPSettings, QPSolution, solve_box_qp, solve_qp, solve_qp_batch
    from cam_push.region import RegionConfig, load_region_config, run_region, write_region
    from cam_push.rollout import (
        DESIGN_NAMES,
        Design,
        PlantParams,
        RolloutConfig,
        RolloutParams,
        RolloutResult,
        Simulator,
        apply_design,
        batched,
        default_design,
        default_params,
        make_simulator,
        with_storage_bound,
    )
    from cam_push.rollout_summary import RolloutSummary
    from cam_push.sweep import run_sweep
    from cam_push.sweep_config import SweepConfig, load_sweep_config
    from cam_push.tune import load_tune_config
