"""The device an output was computed on, named for its meta.json."""

from __future__ import annotations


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
