"""Set-up shared by the closed-loop benchmarks (rollout, region, grad, profile)."""

from __future__ import annotations

import os


def configure_jax() -> None:
    """What ``cam-push`` sets before a command: float64 unless ``CAM_PUSH_PRECISION=float32``
    (the GPU speed setting), XLA's deterministic GPU ops unless ``CAM_PUSH_GPU_DETERMINISTIC=0``
    (``cam_push._device``), full float32 precision in every matmul (the GPU default,
    TensorFloat-32, is too coarse for the dynamics and the QPs), and the persistent compilation
    cache (``cam_push._cache``). Raises ``ValueError`` on another ``CAM_PUSH_PRECISION``."""
    import jax

    from cam_push._cache import enable_compilation_cache
    from cam_push._device import configure_gpu_determinism

    precision = os.environ.get("CAM_PUSH_PRECISION", "float64")
    if precision not in ("float32", "float64"):
        raise ValueError(f"CAM_PUSH_PRECISION: must be float32 or float64, got {precision!r}")
    configure_gpu_determinism()
    jax.config.update("jax_enable_x64", precision == "float64")
    jax.config.update("jax_default_matmul_precision", "highest")
    enable_compilation_cache()
