"""Rollout throughput: bare MJX vs the closed loop, in one process on one device.

``python benchmarks/rollout_bench.py --batch 4096 --steps 1000 --json OUT``. For every batch
size it measures, after a warm-up call (compile excluded and reported separately):

* ``bare_steps_per_s``: ``mjx.step`` of the TORO model with zero torque, same solver settings;
* ``closed_loop_steps_per_s``: the full controller (balancer, and with ``--cam`` the CAM
  reference generator and motion optimization) at every step, on a batch of pushes from
  behind spread over 0-20 N s that start at min(1 s, a third of the horizon), so that the
  controller works through a push, as in a stability map, and not only stands;
* compile times and, on GPU, peak device memory.

``--wrench-linear-solver cholesky`` (or ``inverse_refined``; a comma-separated list times
each against the same bare run) and ``--motion-active-set-iter K`` time the closed loop with
the wrench QP's ADMM on Cholesky solves or the refined inverse instead of the explicit
inverse (in float32 the inverse stalls the ADMM at its 200-iteration budget, the others
converge in ~25; docs/balancer.md) and the motion QP's box solver with K active-set steps
first (``qp.BoxSettings.active_set_iter``). ``--wrench-check-interval N`` and
``--motion-check-interval N`` set the ADMM iterations between two termination checks of each
QP (``qp.ADMMSettings.check_interval``; ``benchmarks/controller_qp.py``).

steps/s counts environment steps (batch x steps / wall time).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

# Run as a script (``python benchmarks/NAME.py``) or imported as ``benchmarks.NAME``: the
# repository root on the path, so that ``benchmarks`` and this checkout's ``cam_push`` import.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import jax.numpy as jnp

from benchmarks import controller_qp
from cam_push.studies import files as _files


def _peak_memory() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:
        return None
    return None if not stats else int(stats.get("peak_bytes_in_use", 0))


def _time(fn, *args) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return compile_s, time.perf_counter() - t0


def _simulator(steps: int, cam: bool, dtype, changes: controller_qp.ControllerQP):
    from cam_push.control import motion_opt, wbc
    from cam_push.sim import rollout

    cfg = rollout.RolloutConfig(
        support="double",
        horizon_s=steps * 1e-3,
        cam_enabled=cam,
        wbc=changes.wbc(wbc.WbcConfig()),
        motion=changes.motion(motion_opt.MotionOptConfig()),
    )
    return rollout.make_simulator(cfg, dtype=dtype)


def push_start_s(steps: int) -> float:
    """Push start of the closed-loop batch: 1 s, or a third of a shorter horizon (1 ms ticks)."""
    return min(1.0, steps * 1e-3 / 3.0)


def bench(
    batch: int,
    steps: int,
    cam: bool,
    dtype,
    changes: tuple[controller_qp.ControllerQP, ...] = (controller_qp.NO_CHANGE,),
) -> list[dict]:
    """One bare-MJX timing and one closed-loop timing per item of ``changes`` (to the
    controller's QP settings; the default changes nothing)."""
    from mujoco import mjx

    from cam_push.sim import rollout

    sims = [_simulator(steps, cam, dtype, c) for c in changes]
    mx = sims[0].mx
    dx0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), sims[0].dx0)

    @jax.jit
    def bare(dx):
        def body(d, _):
            return jax.vmap(mjx.step, in_axes=(None, 0))(mx, d), None

        d, _ = jax.lax.scan(body, dx, None, length=steps)
        return d.qpos

    c_bare, t_bare = _time(bare, dx0)
    rows = []
    for sim in sims:
        base = rollout.default_params(sim)
        params = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), base)
        # A spread of pushes inside the horizon, so that the batch is not degenerate and the
        # controller's QPs work as they do in a map (the push would start after a horizon
        # shorter than the default 1 s start).
        push = params.push._replace(
            impulse_Ns=jnp.linspace(0.0, 20.0, batch, dtype=dtype),
            start_s=jnp.full(batch, push_start_s(steps), dtype),
        )
        closed = jax.jit(jax.vmap(sim.rollout))
        c_closed, t_closed = _time(closed, params._replace(push=push))
        rows.append(
            {
                "batch": batch,
                "steps": steps,
                "cam_enabled": cam,
                "dtype": str(jnp.dtype(dtype)),
                **controller_qp.settings(sim.cfg.wbc, sim.cfg.motion),
                "push_start_s": push_start_s(steps),
                "bare_steps_per_s": batch * steps / t_bare,
                "closed_loop_steps_per_s": batch * steps / t_closed,
                "closed_over_bare": t_bare / t_closed,
                "bare_compile_s": c_bare - t_bare,
                "closed_loop_compile_s": c_closed - t_closed,
                "peak_device_memory_bytes": _peak_memory(),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    from benchmarks.common import configure_jax

    configure_jax()
    ap = argparse.ArgumentParser(prog="rollout_bench.py", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", default="1024", help="batch sizes, comma separated")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--cam", action="store_true", help="closed loop with the CAM hip strategy")
    ap.add_argument("--dtype", default=None, choices=["float32", "float64"])
    ap.add_argument("--json", default=None, help="write the results here (incrementally)")
    controller_qp.add_arguments(ap, solver_list=True)
    args = ap.parse_args(argv)
    # one line and exit 2, as the other benchmarks (argparse's own errors print the usage too)
    ls = args.wrench_linear_solver
    try:
        changes = tuple(
            controller_qp.from_args(args, v) for v in ((None,) if ls is None else ls.split(","))
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    dtype = args.dtype or ("float64" if jax.config.jax_enable_x64 else "float32")
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dev = jax.devices()[0]
    out = {
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "jax": jax.__version__,
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "runs": [],
    }
    try:
        import mujoco

        out["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    for b in [int(v) for v in args.batch.split(",")]:
        rows = bench(b, args.steps, args.cam, jnp.dtype(dtype), changes)
        for r in rows:
            out["runs"].append(r)
            print(_files.dumps(r, indent=None), flush=True)
        if args.json:
            Path(args.json).write_text(_files.dumps(out, indent=2))
    # top-level keys of the last run, for a single-batch call
    out.update({k: out["runs"][-1][k] for k in ("bare_steps_per_s", "closed_loop_steps_per_s")})
    if args.json:
        Path(args.json).write_text(_files.dumps(out, indent=2))
    print(_files.dumps({k: v for k, v in out.items() if k != "runs"}, indent=None), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
