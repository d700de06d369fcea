"""Largest recoverable impulse of the plain balancer on an impulse grid, and the capture-point
estimate (docs/balancer.md). Measures and prints; CPU takes a few minutes.

    python benchmarks/max_impulse.py [--support double|single_right] [--lo 18 --hi 34 --step 0.5]
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from cam_push._cache import enable_compilation_cache  # noqa: E402
from cam_push.robot import toro  # noqa: E402
from cam_push.sim import rollout  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--support", default="double", choices=["double", "single_right"])
    ap.add_argument("--lo", type=float, default=18.0)
    ap.add_argument("--hi", type=float, default=34.0)
    ap.add_argument("--step", type=float, default=0.5)
    ap.add_argument("--duration", type=float, default=0.1)
    ap.add_argument("--cam", action="store_true", help="with the CAM hip strategy")
    args = ap.parse_args()
    enable_compilation_cache()
    cfg = rollout.RolloutConfig(support=args.support, horizon_s=3.0, cam_enabled=args.cam)
    sim = rollout.make_simulator(cfg)
    imps = jnp.arange(args.lo, args.hi, args.step)
    base = rollout.default_params(sim)
    b = imps.shape[0]
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape)), base)
    push = params.push._replace(impulse_Ns=imps, duration_s=jnp.full(b, args.duration))
    params = params._replace(push=push)
    t0 = time.perf_counter()
    res = rollout.to_numpy(rollout.batched(sim)(params))
    elapsed = time.perf_counter() - t0
    ok = np.asarray(imps)[res.metrics.recovered]
    for i, m in zip(np.asarray(imps), res.metrics.margin, strict=True):
        print(f"impulse {i:6.2f} N s  margin {m:8.3f}")
    print(
        f"largest recoverable: {ok.max() if ok.size else None} N s ({elapsed:.0f} s incl. compile)"
    )

    m = toro.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key(cfg.keyframe).id)
    mujoco.mj_forward(m, d)
    h = d.subtree_com[1][2] - d.site("right_sole").xpos[2]
    w0 = np.sqrt(-m.opt.gravity[2] / h)
    x_toe = d.site("right_sole").xpos[0] + toro.SOLE_HALF_SIZE[0] - d.subtree_com[1][0]
    print(
        f"capture point: h {h:.4f} m, omega0 {w0:.4f} 1/s, x_toe {x_toe:.4f} m, "
        f"I* = m omega0 x_toe = {m.body_subtreemass[0] * w0 * x_toe:.2f} N s"
    )


if __name__ == "__main__":
    main()
