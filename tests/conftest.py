"""Test configuration: float64, persistent compilation cache, shared compiled functions.

Every expensive compiled function lives in a session-scoped fixture with fixed shapes, so the
suite compiles each once (and, with the persistent cache, not at all on a warm machine).
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax

jax.config.update("jax_enable_x64", True)
# The precision a `cam-push` command traces at (cli.main): a program a test builds itself and
# the same program a command builds in this process are then one program, compiled once, and
# every program's compilation-cache key is the same whatever the worker ran before.
jax.config.update("jax_default_matmul_precision", "highest")

from cam_push._cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

import mujoco  # noqa: E402
import pytest  # noqa: E402
from mujoco import mjx  # noqa: E402

from cam_push import dynamics  # noqa: E402
from cam_push.robot import toro  # noqa: E402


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


# A pushed CAM-on rollout per support, recorded (float64): 24 N s from the front over 0.1 s at
# 0.3 s, 1.5 s in all. The hip strategy runs phases 1-3 on the y axis; shared by the tests that
# check the controller at states of a real push (eq. 21, the motion QP against quadprog).
CAM_PUSH = {"impulse_Ns": 24.0, "direction_deg": 180.0, "duration_s": 0.1, "start_s": 0.3}
CAM_PUSH_HORIZON_S = 1.5


@pytest.fixture(scope="session")
def cam_push_record():
    """``cam_push_record(support) -> (Simulator, Record)`` (numpy), computed once per support."""
    from cam_push.sim import rollout

    cache = {}

    def get(support: str):
        if support not in cache:
            sim = rollout.make_simulator(
                rollout.RolloutConfig(
                    support, horizon_s=CAM_PUSH_HORIZON_S, cam_enabled=True, record=True
                )
            )
            p = rollout.default_params(sim)
            push = p.push._replace(**{k: jax.numpy.asarray(v) for k, v in CAM_PUSH.items()})
            res = rollout.to_numpy(jax.jit(sim.rollout)(p._replace(push=push)))
            cache[support] = (sim, res.record)
        return cache[support]

    return get
