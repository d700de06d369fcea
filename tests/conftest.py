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

import mujoco  # noqa: E402
import pytest  # noqa: E402
from mujoco import mjx  # noqa: E402

from cam_push import dynamics, toro  # noqa: E402


@pytest.fixture(scope="session")
def toro_model() -> mujoco.MjModel:
    """The packaged TORO ``MjModel`` (do not mutate: copy with ``toro.load_model()``)."""
    return toro.load_model()


@pytest.fixture(scope="session")
def mjx_model(toro_model) -> mjx.Model:
    return mjx.put_model(toro_model, impl="jax")


@pytest.fixture(scope="session")
def model_idx(toro_model) -> dynamics.ModelIndex:
    return dynamics.model_index(toro_model)


@pytest.fixture(scope="session")
def mjx_forward():
    """``jax.jit(mjx.forward)``, compiled once for the whole session."""
    return jax.jit(mjx.forward)
