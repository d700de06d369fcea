"""``cam-push sweep --backend ray``: sweep chunks as Ray tasks (one GPU each where GPUs exist).

Ray is an optional extra (``pip install cam-push[ray]``). Without ``--ray-address`` a local Ray
instance is started for the run and shut down after it; with one, the tasks go to that running
cluster. Each worker process builds and compiles the chunk function once per static group (the
persistent compile cache, ``CAM_PUSH_CACHE_DIR``, is shared through the environment) and keeps it
for later tasks. The driver writes each chunk file as its task finishes, so a killed run resumes
exactly as with the default backend.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pandas as pd

from cam_push.studies import config as cfgmod

__all__ = ["run_chunks"]


def _task(
    rows: pd.DataFrame,
    chunk,
    horizon_s: float,
    pv: bool,
    x64: bool,
    joint_share=None,
):
    """Run one chunk in a Ray worker; returns its outcome table and the worker's device
    (``provenance``'s ``device`` entry)."""
    import jax

    # The driver's precision (workers are fresh processes with JAX's default float32).
    jax.config.update("jax_enable_x64", x64)
    from cam_push._cache import enable_compilation_cache
    from cam_push.studies import chunks

    enable_compilation_cache()
    # One device per task: Ray assigns the GPU (CUDA_VISIBLE_DEVICES) or a CPU. The worker
    # process keeps the runner for its later tasks.
    runner = chunks.runner_for(horizon_s, pv, jax.local_devices()[:1], joint_share)
    from cam_push.studies import provenance

    return runner.run(rows, chunk), provenance.device()


def run_chunks(df: pd.DataFrame, todo, cfg, plant_variation: bool, address: str | None) -> Iterator:
    """Yield ``(chunk, outcome table, device)`` for every chunk of ``todo``, in completion
    order (``device``: the worker's, as ``provenance.record()["device"]``)."""
    try:
        import ray
    except ImportError:
        from cam_push.studies.chunks import SweepError

        raise SweepError(
            "--backend ray: Ray is not installed (pip install 'cam-push[ray]')"
        ) from None
    import jax

    env = {
        k: os.environ[k]
        for k in (
            "CAM_PUSH_CACHE_DIR",
            "CAM_PUSH_PRECISION",
            "JAX_PLATFORMS",
            "XLA_PYTHON_CLIENT_PREALLOCATE",
        )
        if k in os.environ
    }
    started = False
    if not ray.is_initialized():
        kwargs = {"runtime_env": {"env_vars": env}, "logging_level": "ERROR"}
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(include_dashboard=False, **kwargs)
        started = True
    try:
        gpus = ray.cluster_resources().get("GPU", 0)
        task = ray.remote(num_gpus=1 if gpus else 0, num_cpus=1, max_retries=2)(_task)
        x64 = bool(jax.config.jax_enable_x64)
        by_case = df.set_index("case", drop=False)
        pending = {}
        for c in todo:
            rows = by_case.loc[c.cases].reset_index(drop=True)
            ref = task.remote(
                rows,
                c,
                cfg.horizon_s,
                plant_variation,
                x64,
                cfgmod.joint_share(cfg),  # motion_opt.JointLimitShare (a NamedTuple)
            )
            pending[ref] = c
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                yield pending.pop(ref), *ray.get(ref)
    finally:
        if started:
            ray.shutdown()
