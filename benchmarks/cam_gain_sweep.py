"""Grid over balancer and CAM gains: largest recoverable forward impulse with CAM on and off.

A GPU-sized search (thousands of 3 s rollouts) over the balancer's and the CAM strategy's gains;
it measures and prints, and writes a CSV.
``python benchmarks/cam_gain_sweep.py --out sweep.csv [--quick]``.
"""

from __future__ import annotations

import argparse
import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from cam_push._cache import enable_compilation_cache
from cam_push.sim import rollout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--chunk", type=int, default=4096)
    ap.add_argument("--x64", action="store_true")
    args = ap.parse_args()
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()
    dt = jnp.float64 if args.x64 else jnp.float32
    if args.quick:
        grid = dict(kc=[2000.0], dc=[600.0], alpha=[0.9], beta=[0.4], qp=[1.0], ql=[1.0])
        impulses, durations = [20.0, 30.0], [0.1]
    else:
        grid = dict(
            kc=[1000.0, 2000.0, 3000.0],
            dc=[300.0, 600.0, 900.0],
            alpha=[0.7, 0.8, 0.9, 0.95],
            beta=[0.3, 0.5],
            qp=[0.3, 1.0, 3.0],
            ql=[1.0],
        )
        impulses, durations = list(np.arange(16.0, 44.0, 2.0)), [0.1, 0.435]
    combos = list(itertools.product(*grid.values()))
    rows = []
    for cam in (False, True):
        sim = rollout.make_simulator(
            rollout.RolloutConfig(support="double", horizon_s=3.0, cam_enabled=cam), dtype=dt
        )
        f = rollout.batched(sim)
        base = rollout.default_params(sim)
        cases = [
            (*c, i, d)
            for c in (combos if cam else {(c[0], c[1], 0.9, 0.4, 1.0, 1.0) for c in combos})
            for i in impulses
            for d in durations
        ]
        arr = np.array(cases, dtype=float)
        n = len(arr)
        chunk = min(args.chunk, 1 << (n - 1).bit_length())  # small runs: next power of two
        t0 = time.perf_counter()
        for s in range(0, n, chunk):
            a = arr[s : s + chunk]
            b = len(a)
            pad = chunk - b
            a_p = np.concatenate([a, np.repeat(a[-1:], pad, 0)]) if pad else a
            nb = len(a_p)
            p = jax.tree.map(lambda x, nb=nb: jnp.broadcast_to(x, (nb, *x.shape)), base)
            cols = [jnp.asarray(a_p[:, j], dt) for j in range(a_p.shape[1])]

            def col(j, cols=cols):
                return cols[j]

            ones3 = jnp.ones((nb, 3), dt)
            bal = p.balancer._replace(
                kc=ones3 * jnp.stack([col(0), col(0), jnp.full(len(a_p), 3000.0, dt)], 1),
                dc=ones3 * jnp.stack([col(1), col(1), jnp.full(len(a_p), 800.0, dt)], 1),
            )
            camp = p.cam._replace(alpha=ones3 * col(2)[:, None], beta=ones3 * col(3)[:, None])
            mot = p.motion._replace(
                qp=p.motion.qp * col(4)[:, None], ql=p.motion.ql * col(5)[:, None]
            )
            push = p.push._replace(
                impulse_Ns=col(6), duration_s=col(7), start_s=jnp.full(len(a_p), 0.5, dt)
            )
            res = rollout.to_numpy(f(p._replace(balancer=bal, cam=camp, motion=mot, push=push)))
            for k in range(b):
                rows.append(
                    (cam, *a[k], bool(res.metrics.recovered[k]), float(res.metrics.margin[k]))
                )
            print(
                f"cam={cam} {min(s + chunk, n)}/{n} rollouts, {time.perf_counter() - t0:.0f} s",
                flush=True,
            )
    df = pd.DataFrame(
        rows,
        columns=[
            "cam",
            "kc",
            "dc",
            "alpha",
            "beta",
            "qp_scale",
            "ql_scale",
            "impulse_Ns",
            "duration_s",
            "recovered",
            "margin",
        ],
    )
    df.to_csv(args.out, index=False)
    keys = ["cam", "kc", "dc", "alpha", "beta", "qp_scale", "ql_scale", "duration_s"]
    best = df[df.recovered].groupby(keys).impulse_Ns.max().reset_index()
    for d in durations:
        sub = best[best.duration_s == d].sort_values("impulse_Ns", ascending=False)
        print(f"duration {d} s: top settings\n{sub.head(12).to_string(index=False)}")
        off, on = sub[~sub.cam].impulse_Ns.max(), sub[sub.cam].impulse_Ns.max()
        print(f"  plain (CAM off) best: {off}  CAM on best: {on}")


if __name__ == "__main__":
    main()
