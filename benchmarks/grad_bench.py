"""Forward-mode gradient cost: ``jax.jvp`` of the recovery margin w.r.t. the design vs the primal.

``python benchmarks/grad_bench.py [--batch 4096] [--steps 3000] [--tangents 1,8]
[--wrench-linear-solver S] [--json OUT]``. The closed loop with the CAM hip strategy, double
support, one design (``rollout.default_design``) applied to a batch of pushes (0 .. 20 N s
from behind, as ``benchmarks/rollout_bench.py``) with ``rollout.apply_design``. Measured, each
compiled ahead of time (``jit(...).lower(...).compile()``, reported separately) and then run
once (or ``--reps`` times, the fastest kept):

* ``primal_s``: the batched margins ``(batch,)``;
* ``tangent_1_s``: ``jax.jvp`` with one tangent (all eight design scalars below at once);
* ``tangent_K_s`` for K > 1: ``jax.vmap`` of ``jax.jvp`` over the first K unit tangents of
  the 8-dim design subset ``alpha (3), beta (3), kp, ql`` (K = 8: the full forward Jacobian
  ``(batch, 8)``, as ``jax.jacfwd`` computes it); the primal is computed once, not K times.

``ratio_K = tangent_K_s / primal_s`` (the target of docs/performance.md: ``ratio_8 <= 5``).

``--contact-tangents implicit,unrolled`` times the tangent programs once per way of
differentiating MJX's constraint solve (``RolloutConfig.contact_tangents``; the primal is the
same program for both, timed once): ``runs`` holds one row per mode, the top-level keys are
the first mode's.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

# Run as a script (``python benchmarks/NAME.py``) or imported as ``benchmarks.NAME``: the
# repository root on the path, so that ``benchmarks`` and this checkout's ``cam_push`` import.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import controller_qp
from cam_push.sim.contact_solve import CONTACT_TANGENTS
from cam_push.studies import files as _files

# The design scalars the tangents span, in this order: alpha_x, alpha_y, alpha_z, beta_x,
# beta_y, beta_z, kp, ql (rollout.DESIGN_NAMES without qp, ka, mu).
SUBSET = (*(f"alpha_{a}" for a in "xyz"), *(f"beta_{a}" for a in "xyz"), "kp", "ql")
# The pushes of the batch: impulses spread evenly over this range (N s), from behind, starting
# at min(1 s, horizon / 3) so that short (test) horizons see the push.
IMPULSE_RANGE_NS = (0.0, 20.0)
PUSH_START_S = 1.0
SHORT_HORIZON_START_FRACTION = 1.0 / 3.0
# Physics time step of the TORO model (s); steps = horizon / DT.
DT_S = 1e-3


def _log(msg: str) -> None:
    print(f"grad_bench.py: {msg}", file=sys.stderr, flush=True)


def tangent_basis(k: int, dtype):
    """``rollout.Design`` with a leading axis ``k``: the first ``k`` unit vectors of ``SUBSET``
    (the other design scalars get zero tangent)."""
    from cam_push.sim import rollout

    eye = np.eye(len(SUBSET))[:k]
    return rollout.Design(
        alpha=jnp.asarray(eye[:, 0:3], dtype),
        beta=jnp.asarray(eye[:, 3:6], dtype),
        kp=jnp.asarray(eye[:, 6], dtype),
        ql=jnp.asarray(eye[:, 7], dtype),
        qp=jnp.zeros(k, dtype),
        ka=jnp.zeros(k, dtype),
        mu=jnp.zeros(k, dtype),
    )


def dense_tangent(dtype):
    """One unit-norm tangent along every ``SUBSET`` scalar at once (``Design``)."""
    basis = tangent_basis(len(SUBSET), dtype)
    return jax.tree.map(lambda x: jnp.sum(x, axis=0) / np.sqrt(len(SUBSET)), basis)


def _timed(fn, args: tuple, reps: int) -> tuple[object, float, float]:
    """AOT-compile ``jax.jit(fn)`` for ``args``; returns ``(output, compile_s, best run_s)``."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return out, compile_s, best


def bench(
    batch: int,
    steps: int,
    tangents: list[int],
    reps: int,
    log=_log,
    changes: controller_qp.ControllerQP = controller_qp.NO_CHANGE,
    contact_tangents: tuple[str, ...] = ("implicit",),
) -> dict:
    """Time the primal and the jvps; returns the result row (see the module doc).
    ``changes``: to the controller's QP settings (the default changes nothing);
    ``contact_tangents``: ``RolloutConfig.contact_tangents`` values, one tangent run each."""
    from cam_push.control import motion_opt, wbc
    from cam_push.sim import rollout

    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    horizon = steps * DT_S
    w = changes.wbc(wbc.WbcConfig())
    m = changes.motion(motion_opt.MotionOptConfig())
    sims = {
        mode: rollout.make_simulator(
            rollout.RolloutConfig(
                support="double",
                horizon_s=horizon,
                cam_enabled=True,
                wbc=w,
                motion=m,
                contact_tangents=mode,
            ),
            dtype=dtype,
        )
        for mode in contact_tangents
    }
    sim = sims[contact_tangents[0]]
    if sim.n_steps != steps:
        raise ValueError(f"steps {steps} at dt {DT_S} s gave {sim.n_steps} model steps")
    base = rollout.default_params(sim)
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), base)
    start = round(min(PUSH_START_S, SHORT_HORIZON_START_FRACTION * horizon), 6)  # 1 us
    params = params._replace(
        push=params.push._replace(
            impulse_Ns=jnp.linspace(*IMPULSE_RANGE_NS, batch, dtype=dtype),
            start_s=jnp.full(batch, start, dtype),
        )
    )
    design = rollout.default_design(dtype)

    def margin(d, p, s=sim):
        """(batch,) recovery margins of design ``d`` (unbatched) over the pushes ``p``."""
        one = lambda q: s.rollout(rollout.apply_design(s, q, d)).metrics.margin  # noqa: E731
        return jax.vmap(one)(p)

    def jvp1(s):
        return lambda d, t, p: jax.jvp(lambda x: margin(x, p, s), (d,), (t,))

    def jvpk(s):
        """vmap of jvp over the tangents ``ts`` (leading axis K): the primal does not depend on
        the tangent, so it stays unbatched (computed once); its (K, batch) output is a
        broadcast."""

        def f(d, ts, p):
            primal, tan = jax.vmap(lambda t: jvp1(s)(d, t, p))(ts)
            return primal[0], tan

        return f

    row: dict = {
        "batch": batch,
        "steps": steps,
        "horizon_s": horizon,
        "cam_enabled": True,
        **controller_qp.settings(w, m),
    }
    primal, c, t = _timed(margin, (design, params), reps)
    primal = np.asarray(primal)
    row |= {"primal_s": t, "compile_primal_s": c}
    log(f"primal: {t:.3f} s (compile {c:.1f} s)")
    runs, first_tan = [], {}
    for mode in contact_tangents:
        s, run = sims[mode], {"contact_tangents": mode}
        for k in tangents:
            if k == 1:
                args = (design, dense_tangent(dtype), params)
                (p_out, tan), c, t = _timed(jvp1(s), args, reps)
            else:
                args = (design, tangent_basis(k, dtype), params)
                (p_out, tan), c, t = _timed(jvpk(s), args, reps)
            tan = np.asarray(tan)
            first_tan.setdefault(k, tan)
            run |= {
                f"tangent_{k}_s": t,
                f"compile_tangent_{k}_s": c,
                f"ratio_{k}": t / row["primal_s"],
                f"tangent_{k}_finite_fraction": float(np.isfinite(tan).mean()),
                f"tangent_{k}_primal_max_abs_diff": float(
                    np.max(np.abs(np.asarray(p_out) - primal))
                ),
                # how far this mode's tangents are from the first mode's (the same tangents)
                f"tangent_{k}_max_abs_diff_vs_first": float(np.max(np.abs(tan - first_tan[k]))),
                f"tangent_{k}_max_abs": float(np.max(np.abs(first_tan[k]))),
            }
            log(
                f"{mode}, {k} tangent(s): {t:.3f} s = {t / row['primal_s']:.2f} x primal "
                f"(compile {c:.1f} s)"
            )
        runs.append(run)
    row |= runs[0] | {"runs": runs}
    row["contact_tangents"] = list(contact_tangents)
    row["margin_mean"] = float(primal.mean())
    return row


def main(argv: list[str] | None = None) -> int:
    from benchmarks.common import configure_jax

    configure_jax()
    from benchmarks.region_bench import CompileStats, device_info

    ap = argparse.ArgumentParser(prog="grad_bench.py", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096, help="rollouts (pushes) per call")
    ap.add_argument("--steps", type=int, default=3000, help="1 ms steps per rollout")
    ap.add_argument("--tangents", default="1,8", help=f"comma separated, each 1..{len(SUBSET)}")
    ap.add_argument("--reps", type=int, default=1, help="timed runs of each (fastest kept)")
    ap.add_argument("--json", default=None, help="write the result here")
    ap.add_argument(
        "--contact-tangents",
        default="implicit",
        help="comma separated, each one of "
        + ", ".join(CONTACT_TANGENTS)
        + " (how the constraint solve is differentiated; the first fills the top-level keys)",
    )
    controller_qp.add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        changes = controller_qp.from_args(args)
    except ValueError as e:
        _log(f"error: {e}")
        return 2
    try:
        tangents = [int(v) for v in args.tangents.split(",")]
    except ValueError:
        tangents = []
    if not tangents or not all(1 <= k <= len(SUBSET) for k in tangents):
        _log(f"error: --tangents: comma separated integers in 1..{len(SUBSET)}")
        return 2
    modes = tuple(args.contact_tangents.split(","))
    if not all(v in CONTACT_TANGENTS for v in modes) or len(set(modes)) != len(modes):
        _log(f"error: --contact-tangents: distinct values, each one of {CONTACT_TANGENTS}")
        return 2
    if min(args.batch, args.steps, args.reps) < 1:
        _log("error: --batch, --steps and --reps must be >= 1")
        return 2
    out = device_info() | {"tangent_subset": list(SUBSET)}
    with CompileStats() as stats:
        out |= bench(
            args.batch,
            args.steps,
            tangents,
            args.reps,
            changes=changes,
            contact_tangents=modes,
        )
    out["process_compiles"] = stats.as_dict()
    if args.json:
        Path(args.json).write_text(_files.dumps(out, indent=2))
    print(_files.dumps(out, indent=None), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
