"""cam_push: differentiable batch simulation of humanoid push recovery (TORO, CAM hip strategy).

Subpackages follow the paper (Schuller et al., RA-L 2021); each imports only those above it:

* ``robot``: the TORO MJCF and its names (Sec. IV).
* ``dynamics``: CoM, centroidal momentum matrix, the paper's coordinates (Sec. II-A).
* ``qp``: batched, differentiable dense QP solver (OSQP-style ADMM, interior point).
* ``control``: the passivity-based balancer with wrench distribution (``wbc``, Sec. II-B), the
  three-phase CAM reference (``cam_reference``, Sec. III-C) and the CAM motion optimization
  (``motion_opt``, Sec. III-A).
* ``sim``: the push, the closed loop in MJX, a rollout's summary and metrics (recovery and
  margin), the contact solve's implicit tangents, videos.
* ``studies``: validated configs and runs from them: single runs, parameter sweeps (local
  devices or Ray), stability regions, margin gradients, tuning, the paper's reproductions, and
  the output folders, provenance and result files they write.
* ``cli``: the ``cam-push`` command.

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
    # The closed loop (cam_push.sim.rollout): static settings, traced parameters, results.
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
        "cam_push.sim.rollout",
    ),
    "RolloutSummary": "cam_push.sim.summary",
    # The push (cam_push.sim.push).
    **dict.fromkeys(("PushParams", "peak_force", "push_force"), "cam_push.sim.push"),
    # Recovery criteria and the margin (cam_push.sim.metrics).
    **dict.fromkeys(
        (
            "RecoveryCriteria",
            "RolloutMetrics",
            "STATUS_DIVERGED",
            "STATUS_FELL",
            "STATUS_NOT_SETTLED",
            "STATUS_RECOVERED",
        ),
        "cam_push.sim.metrics",
    ),
    # The QP solvers (attributes of the module cam_push.qp).
    **dict.fromkeys(
        ("QPSettings", "QPSolution", "solve_box_qp", "solve_qp", "solve_qp_batch"), "cam_push.qp"
    ),
    # Margin gradients (cam_push.studies.gradients) and tuning (cam_push.studies.tune).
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
        "cam_push.studies.gradients",
    ),
    "load_tune_config": "cam_push.studies.tune",
    # Stability regions (cam_push.studies.region) and sweeps (cam_push.studies.sweep_config,
    # cam_push.studies.sweep).
    **dict.fromkeys(
        ("RegionConfig", "load_region_config", "run_region", "write_region"),
        "cam_push.studies.region",
    ),
    **dict.fromkeys(("SweepConfig", "load_sweep_config"), "cam_push.studies.sweep_config"),
    "run_sweep": "cam_push.studies.sweep",
    # Configs (cam_push.studies.config).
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
        "cam_push.studies.config",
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
    from cam_push.qp import QPSettings, QPSolution, solve_box_qp, solve_qp, solve_qp_batch
    from cam_push.sim.metrics import (
        STATUS_DIVERGED,
        STATUS_FELL,
        STATUS_NOT_SETTLED,
        STATUS_RECOVERED,
        RecoveryCriteria,
        RolloutMetrics,
    )
    from cam_push.sim.push import PushParams, peak_force, push_force
    from cam_push.sim.rollout import (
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
    from cam_push.sim.summary import RolloutSummary
    from cam_push.studies.config import (
        ConfigError,
        ConfigWarning,
        SimConfig,
        apply_overrides,
        load_config,
        read_mapping,
        to_dict,
    )
    from cam_push.studies.gradients import (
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
    from cam_push.studies.region import RegionConfig, load_region_config, run_region, write_region
    from cam_push.studies.sweep import run_sweep
    from cam_push.studies.sweep_config import SweepConfig, load_sweep_config
    from cam_push.studies.tune import load_tune_config
