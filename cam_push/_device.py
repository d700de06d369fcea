"""The device an output is computed on: its name for a result's meta, the process's precision,
and run-to-run determinism on GPUs."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, MutableMapping

# The XLA flag that makes a GPU program's results the same in every process: without it XLA's
# GPU backend may pick kernels by timing (autotuning) and sum with atomics, so two processes
# running the same program on the same card differ by round-off, and a closed-loop rollout
# near its recovery boundary can then fall in one and recover in the other
# (docs/performance.md, "Precision").
DETERMINISTIC_FLAG = "--xla_gpu_deterministic_ops=true"
# Environment variable that turns it off ("0") for speed; "1" (the default) keeps it on.
DETERMINISM_ENV = "CAM_PUSH_GPU_DETERMINISTIC"


def device_label() -> str:
    """The first JAX device with its kind, e.g. ``cuda:0 (NVIDIA H200)``; ``cpu:0`` on the CPU,
    whose id already names its kind.

    ``str(device)`` alone is ``cuda:0`` on every NVIDIA card, so a result's meta would not say
    which GPU measured it (docs/performance.md names the card beside every figure).
    """
    import jax  # lazily: sweep and cli validate configs before importing jax

    d = jax.devices()[0]
    kind = getattr(d, "device_kind", "") or ""
    return f"{d} ({kind})" if kind and kind not in str(d) else str(d)


def gpu_plugin_installed(names: Iterable[str] | None = None) -> bool:
    """Whether a JAX GPU plugin (CUDA or ROCm: ``jax-cuda12-plugin``, ``jax_rocm7_pjrt``, ...)
    is among the installed distributions (``names``: their names; default: this Python's), read
    without starting a JAX backend."""
    if names is None:
        from importlib import metadata

        names = (d.metadata["Name"] or "" for d in metadata.distributions())
    for name in names:
        name = name.lower().replace("_", "-")
        if name.startswith("jax-") and ("cuda" in name or "rocm" in name):
            return True
    return False


def configure_gpu_determinism(
    environ: MutableMapping[str, str] | None = None,
    gpu_present: Callable[[], bool] = gpu_plugin_installed,
) -> bool:
    """Add ``DETERMINISTIC_FLAG`` to ``XLA_FLAGS`` where a GPU plugin is installed, unless
    ``CAM_PUSH_GPU_DETERMINISTIC=0`` or ``XLA_FLAGS`` already sets the flag (the user's value
    stands). Returns whether the process's GPU programs are deterministic (``deterministic``).

    Call it before JAX starts a backend (XLA reads its flags once, when the first client is
    created), as ``cam-push`` and the benchmarks do. Without a GPU plugin nothing is added, so
    CPU programs and their compilation-cache keys stay as they are. Raises ``ValueError`` on a
    value of ``CAM_PUSH_GPU_DETERMINISTIC`` other than 0 or 1.
    """
    env = os.environ if environ is None else environ
    value = env.get(DETERMINISM_ENV, "1").strip()
    if value not in ("0", "1"):
        raise ValueError(f"{DETERMINISM_ENV}: must be 0 or 1, got {value!r}")
    flags = env.get("XLA_FLAGS", "")
    if value == "1" and "xla_gpu_deterministic_ops" not in flags and gpu_present():
        env["XLA_FLAGS"] = f"{flags} {DETERMINISTIC_FLAG}".strip()
    return deterministic(env)


def deterministic(environ: MutableMapping[str, str] | None = None) -> bool:
    """Whether ``XLA_FLAGS`` turns on XLA's deterministic GPU ops (the last setting counts)."""
    env = os.environ if environ is None else environ
    on = False
    for flag in env.get("XLA_FLAGS", "").split():
        if flag.startswith("--xla_gpu_deterministic_ops"):
            on = flag.partition("=")[2].lower() in ("", "true", "1")
    return on


def configure_precision_and_determinism(environ: MutableMapping[str, str] | None = None) -> str:
    """What ``cam-push`` and the benchmarks set from the environment before JAX starts a
    backend: XLA's deterministic GPU ops (``configure_gpu_determinism``) and float64 unless
    ``CAM_PUSH_PRECISION=float32`` (the GPU speed setting). Returns the precision; raises
    ``ValueError`` (naming the variable and its allowed values) on another value of either."""
    import jax

    env = os.environ if environ is None else environ
    precision = env.get("CAM_PUSH_PRECISION", "float64")
    if precision not in ("float32", "float64"):
        raise ValueError(f"CAM_PUSH_PRECISION: must be float32 or float64, got {precision!r}")
    configure_gpu_determinism(env)
    jax.config.update("jax_enable_x64", precision == "float64")
    return precision
