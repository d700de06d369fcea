"""The wrench QP's linear solves (``qp.ADMMSettings.linear_solver``) compared in the closed loop:
the same CAM pushes with each solver, against the first one (or a saved reference run).
Measures and prints (docs/balancer.md, "Wrench distribution"); CPU, a few minutes per solver.

    python benchmarks/wrench_solver_compare.py [--dtype float64] [--solvers inverse,inverse_refined]
        [--impulses 8,13.3,18.7,24] [--directions 0,90,180,270] [--start 0.3] [--horizon 1.2]
        [--save RUN.npz] [--reference RUN.npz]

One precision per process (``--dtype``; JAX's x64 mode is global): to compare float32 with
float64, ``--save`` the float64 run and pass it as ``--reference`` to the float32 one. Per
solver: rollouts recovered, pushes judged otherwise than the reference, the wrench QP's
iterations per tick (mean), and on the pushes both recover the largest margin, CoM (m) and
wrench (N) differences.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np

FIELDS = ("recovered", "margin", "com", "wrench", "qp_iterations")


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def run(solver: str, impulses, directions, start_s: float, horizon_s: float) -> dict:
    """Recorded CAM rollouts of every (impulse, direction) pair, double support, in the
    current precision: ``{field: array}`` of ``FIELDS``."""
    import jax
    import jax.numpy as jnp

    from benchmarks.controller_qp import ControllerQP
    from cam_push.control import wbc
    from cam_push.sim import rollout

    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    cfg = rollout.RolloutConfig(
        "double",
        horizon_s=horizon_s,
        cam_enabled=True,
        wbc=ControllerQP(wrench_linear_solver=solver).wbc(wbc.WbcConfig()),
        record=True,
    )
    sim = rollout.make_simulator(cfg, dtype=dtype)
    imp, dirs = (np.asarray(v, float).ravel() for v in np.meshgrid(impulses, directions))
    b = imp.size
    base = rollout.default_params(sim)
    p = jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape)), base)
    p = p._replace(
        push=p.push._replace(
            impulse_Ns=jnp.asarray(imp, dtype),
            direction_deg=jnp.asarray(dirs, dtype),
            start_s=jnp.full(b, start_s, dtype),
        )
    )
    r = jax.block_until_ready(rollout.batched(sim)(p))
    return {
        "recovered": np.asarray(r.metrics.recovered),
        "margin": np.asarray(r.metrics.margin, float),
        "com": np.asarray(r.record.com, float),
        "wrench": np.asarray(r.record.wrench, float),
        "qp_iterations": np.asarray(r.record.qp_iterations),
    }


def compare(name: str, r: dict, ref: dict) -> str:
    """One line: ``r`` against the reference run ``ref`` (same pushes)."""
    rec, rec0 = r["recovered"], ref["recovered"]
    both = rec & rec0
    line = f"{name}: recovered {int(rec.sum())}, judged otherwise {int((rec != rec0).sum())}"
    line += f", wrench-QP iterations per tick {float(np.mean(r['qp_iterations'])):.1f}"
    if both.any():
        d = {k: np.abs(r[k] - ref[k])[both].max() for k in ("margin", "com", "wrench")}
        line += f"; both recovered: margin diff max {d['margin']:.2e}, CoM {d['com']:.2e} m"
        line += f", wrench {d['wrench']:.2e} N"
    return line


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    ap.add_argument("--solvers", default="inverse,inverse_refined", help="comma separated")
    ap.add_argument("--impulses", default="8,13.3,18.7,24", help="N s, comma separated")
    ap.add_argument("--directions", default="0,90,180,270", help="deg, comma separated")
    ap.add_argument("--start", type=float, default=0.3, help="push start (s)")
    ap.add_argument("--horizon", type=float, default=1.2, help="rollout length (s)")
    ap.add_argument("--save", default=None, help="write the first solver's run here (.npz)")
    ap.add_argument("--reference", default=None, help="compare against this saved run")
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    from cam_push._cache import enable_compilation_cache
    from cam_push.qp import LINEAR_SOLVERS

    solvers = args.solvers.split(",")
    bad = [v for v in solvers if v not in LINEAR_SOLVERS]
    if bad:
        print(f"error: --solvers: of {', '.join(LINEAR_SOLVERS)}, not {bad[0]!r}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    imps, dirs = _floats(args.impulses), _floats(args.directions)
    runs = {}
    for solver in solvers:
        t0 = time.perf_counter()
        runs[solver] = run(solver, imps, dirs, args.start, args.horizon)
        print(f"{args.dtype}:{solver}: {time.perf_counter() - t0:.1f} s", flush=True)
    if args.save:
        np.savez(args.save, **runs[solvers[0]])
    if args.reference:
        with np.load(args.reference) as z:
            ref, ref_name = {k: z[k] for k in FIELDS}, args.reference
    else:
        ref, ref_name = runs[solvers[0]], f"{args.dtype}:{solvers[0]}"
    if ref["recovered"].shape != runs[solvers[0]]["recovered"].shape:
        print("error: --reference: another set of pushes", file=sys.stderr)
        return 2
    print(f"{len(ref['recovered'])} pushes; reference {ref_name}")
    for solver in solvers:
        print(compare(f"{args.dtype}:{solver}", runs[solver], ref))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
