"""Test configuration: float64, persistent compilation cache, shared compiled functions.

Every expensive compiled function lives in a session-scoped fixture with fixed shapes, so the
suite compiles each once (and, with the persistent cache, not at all on a warm machine).
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax

jax.config.update("jax_enable_x64", True)

from cam_push._cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
