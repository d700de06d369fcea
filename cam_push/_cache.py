"""JAX persistent compilation cache, shared by the CLI, the tests and the notebooks.

Compiling the closed loop takes tens of seconds; with the cache a second start with the same
shapes loads the executable instead. The directory is ``$CAM_PUSH_CACHE_DIR`` or
``~/.cache/cam_push/jax``.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax


def cache_dir() -> Path:
    return Path(os.environ.get("CAM_PUSH_CACHE_DIR", Path.home() / ".cache" / "cam_push" / "jax"))


def enable_compilation_cache() -> Path:
    """Turn on JAX's persistent cache for every compiled function (returns the directory)."""
    path = cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Cache every program, however small: with a 0.5 s threshold a second CLI start still
    # compiled ~140 small programs (6 s, measured by benchmarks/region_bench.py); with 0 it
    # compiles none.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
