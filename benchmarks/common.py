"""Set-up shared by the closed-loop benchmarks (rollout, region, grad, profile)."""

from __future__ import annotations


def configure_jax() -> None:
    """What ``cam-push`` sets before a command: float64 unless ``CAM_PUSH_PRECISION=float32``
    (the GPU speed setting), XLA's deterministic GPU ops unless ``CAM_PUSH_GPU_DETERMINISTIC=0``
    (``cam_push._device``), full float32 precision in every matmul (the GPU default,
    TensorFloat-32, is too coarse for the dynamics and the QPs), and the persistent compilation
    cache (``cam_push._cache``). Raises ``ValueError`` on another ``CAM_PUSH_PRECISION`` or
    ``CAM_PUSH_GPU_DETERMINISTIC``."""
    import jax

    from cam_push._cache import enable_compilation_cache
    from cam_push._device import configure_precision_and_determinism

    configure_precision_and_determinism()
    jax.config.update("jax_default_matmul_precision", "highest")
    enable_compilation_cache()
