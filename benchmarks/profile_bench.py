"""Where a closed-loop tick's time goes: each stage of ``rollout._advance`` timed on its own.

``python benchmarks/profile_bench.py --batch 4096 --reps 200 --json OUT``. A batch of pushed
CAM rollouts is run to mid-push (pushes from behind, 0-20 N s, starting at 0.05 s;
``--prefix`` ticks, default 120) and the state of that tick is the input of every stage:

* ``position``: ``mjx.fwd_position`` (kinematics, CoM, inertia; shared with the physics);
* ``dynamics``: ``dynamics.centroidal_frame`` + ``inertia_matrix`` + ``paper_dynamics`` (CMM,
  Jacobians, the paper's coordinates);
* ``cam_reference``: ``cam_reference.torque_limits`` + ``step`` (eqs. 22-27);
* ``motion_opt``: ``motion_opt.step`` (eqs. 13-17', its QP included) and ``motion_qp``,
  the QP alone (``motion_opt.solve_problem``, warm-started as in the loop);
* ``balance``: ``wbc.balance`` (eqs. 5-9, the wrench QP included) and ``wrench_qp``, the
  wrench QP alone (``qp.solve_qp``, warm-started as in the loop);
* ``post``: push, recovery metrics, measured CoP and the running summary;
* ``physics``: the velocity, actuation, acceleration, constraint and integration stages of
  ``mjx`` (``_physics_after_control``);
* ``tick``: one whole tick, ``rollout._advance(..., 1)``, for comparison with the sum.

Each stage is jitted over the batch and run ``--reps`` times inside one ``lax.fori_loop``;
its inputs are nudged by a scalar that depends on the previous repetition's outputs, so XLA
cannot hoist the work out of the loop, and every output is summed into that scalar, so none
of it is dead code. ``null`` times that harness around an identity stage; it is subtracted
from every stage (``ms_per_tick``; ``raw_ms_per_tick`` keeps it). Stages fuse differently on
their own than inside a tick, so their sum is an estimate of the tick, not a decomposition
(``tick`` is measured, ``sum_of_stages_ms`` reported beside it). ``--wrench-linear-solver``
picks the wrench QP's ADMM linear solves (``qp.ADMMSettings.linear_solver``) for every stage;
``--wrench-check-interval``, ``--motion-check-interval`` and ``--motion-active-set-iter``
change the QPs' other static settings (``benchmarks/controller_qp.py``).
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
import numpy as np

from benchmarks import controller_qp
from cam_push.studies import files as _files

STAGES = (
    "null",
    "position",
    "dynamics",
    "cam_reference",
    "motion_opt",
    "motion_qp",
    "balance",
    "wrench_qp",
    "post",
    "physics",
    "tick",
)
# Stages whose time is part of another's (not added to the sum of the tick's stages).
_INSIDE = {"motion_qp": "motion_opt", "wrench_qp": "balance"}


def _floats(tree):
    return [x for x in jax.tree.leaves(tree) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)]


def _nudge(tree, eps):
    """Every float leaf plus ``eps`` (a traced scalar ~ 0): a data dependency on the carry."""
    return jax.tree.map(
        lambda x: x + eps.astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
    )


def _looped(fn, reps: int):
    """``fn`` applied ``reps`` times in one loop, each input depending on the last output."""

    def run(inputs):
        def body(_, acc):
            out = fn(_nudge(inputs, acc))
            s = sum(jnp.sum(x).astype(acc.dtype) for x in _floats(out))
            # finite and ~0: the next repetition's inputs change by a round-off amount at most
            return jnp.where(jnp.isfinite(s), s, 0.0) * 1e-30

        return jax.lax.fori_loop(0, reps, body, jnp.zeros((), jnp.float32))

    return jax.jit(run)


def _stage_functions(sim, first_tick: int):
    """The per-rollout stage functions (to be vmapped) and their input builder, for the state
    before tick ``first_tick``: the stages of ``rollout._advance``'s tick (``rollout._cam_stage``,
    ``_motion_stage``, ``_balance_stage``, ``_post_stage``), called as the tick calls them."""
    from mujoco import mjx

    from cam_push import dynamics, qp
    from cam_push.control import motion_opt, wbc
    from cam_push.sim import rollout

    cfg, mx, idx = sim.cfg, sim.mx, sim.idx
    dt = float(mx.opt.timestep)
    t = first_tick * dt  # the tick's time, as ``_advance`` computes it

    def position(dx):
        return mjx.fwd_position(mx, dx)

    def dyn(dx):
        frame = dynamics.centroidal_frame(mx, dx, idx)
        return frame, dynamics.paper_dynamics(frame, dynamics.inertia_matrix(mx, dx), idx)

    def cam(p, st: rollout.RolloutState):
        return rollout._cam_stage(sim, p, st)

    def motion(p, st, pd, l_ref):
        return rollout._motion_stage(sim, p, st, pd, l_ref)

    def balance(p, st, frame, pd, dx, cmd):
        return rollout._balance_stage(sim, p, st, frame, pd, dx, cmd)

    def post(p, st, dx, frame, out):
        return rollout._post_stage(sim, p, mx, st, dx, frame, out, t)

    def physics(dx):
        return rollout._physics_after_control(mx, dx)

    def tick(p, st):
        new, _ = rollout._advance(sim, p, st, first_tick, 1)
        return new

    def inputs(p, st):
        """Every stage's inputs at this state, as the tick computes them."""
        dx = position(st.dx)
        frame, pd = dyn(dx)
        _, cam_out, _, _ = cam(p, st)
        _, cmd, _ = motion(p, st, pd, cam_out.l_ref)
        _, wout = balance(p, st, frame, pd, dx, cmd)
        dx_post = post(p, st, dx, frame, wout).dx
        wprob = wbc.wrench_problem(p.balancer, frame, pd, jnp.asarray(wout.w_des), cfg.wbc.contact)
        return dict(
            dx=dx, frame=frame, pd=pd, l_ref=cam_out.l_ref, cmd=cmd, wout=wout,
            dx_post=dx_post, wprob=wprob,
        )  # fmt: skip

    def motion_qp(p, st, pd, l_ref):
        """The motion QP of this tick, solved as motion_opt.step solves it."""
        b = motion_opt.motion_problem(
            p.motion,
            cfg.motion,
            sim.layout,
            sim.limits,
            st.motion,
            pd,
            sim.cmd,
            l_ref,
            dt,
            st.dx.qpos,
        )
        return motion_opt.solve_problem(b, cfg.motion, st.motion.qp)

    def wrench_qp(st, prob):
        return qp.solve_qp(
            prob.P, prob.q, prob.A, prob.l, prob.u, init=st.wbc.qp, settings=cfg.wbc.qp_settings
        )

    # stage name -> f(params, state, inputs) of one rollout
    fns = {
        "null": lambda p, st, a: st.tau_ankle,
        "position": lambda p, st, a: position(st.dx),
        "dynamics": lambda p, st, a: dyn(a["dx"]),
        "cam_reference": lambda p, st, a: cam(p, st),
        "motion_opt": lambda p, st, a: motion(p, st, a["pd"], a["l_ref"]),
        "motion_qp": lambda p, st, a: motion_qp(p, st, a["pd"], a["l_ref"]),
        "balance": lambda p, st, a: balance(p, st, a["frame"], a["pd"], a["dx"], a["cmd"]),
        "wrench_qp": lambda p, st, a: wrench_qp(st, a["wprob"]),
        "post": lambda p, st, a: post(p, st, a["dx"], a["frame"], a["wout"]),
        "physics": lambda p, st, a: physics(a["dx_post"]),
        "tick": lambda p, st, a: tick(p, st),
    }
    return fns, inputs


def bench(
    batch: int,
    reps: int,
    prefix: int,
    dtype,
    stages=STAGES,
    changes: controller_qp.ControllerQP = controller_qp.NO_CHANGE,
) -> dict:
    """The stage table of a CAM-on tick (module docstring); ``changes``: to the controller's
    QP settings (the default changes nothing)."""
    from cam_push.control import motion_opt, wbc
    from cam_push.sim import rollout

    w = changes.wbc(wbc.WbcConfig())
    m = changes.motion(motion_opt.MotionOptConfig())
    sim = rollout.make_simulator(
        rollout.RolloutConfig(
            "double", horizon_s=max(prefix + 1, 2) * 1e-3, cam_enabled=True, wbc=w, motion=m
        ),
        dtype=dtype,
    )
    base = rollout.default_params(sim)
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), base)
    params = params._replace(
        push=params.push._replace(
            impulse_Ns=jnp.linspace(0.0, 20.0, batch, dtype=dtype),
            start_s=jnp.full(batch, 0.05, dtype),
        )
    )
    fns, inputs = _stage_functions(sim, prefix)
    t0 = time.perf_counter()
    with jax.default_matmul_precision("highest"):
        state = jax.jit(jax.vmap(lambda p: sim.prefix(p, prefix)))(params)
        args = jax.jit(jax.vmap(inputs))(params, state)
        jax.block_until_ready(args)
    prep_s = time.perf_counter() - t0
    rows = {}
    for name in stages:
        v = jax.vmap(fns[name])

        def staged(x, v=v):
            p, st, a = x
            return v(p, st, a)

        with jax.default_matmul_precision("highest"):
            run = _looped(staged, reps)
            t0 = time.perf_counter()
            jax.block_until_ready(run((params, state, args)))
            compile_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(run((params, state, args)))
            wall = time.perf_counter() - t0
        rows[name] = {"raw_ms_per_tick": 1e3 * wall / reps, "compile_s": compile_s - wall}
        print(f"{name:14s} {rows[name]['raw_ms_per_tick']:9.4f} ms/tick (raw)", file=sys.stderr)
    null = rows.get("null", {}).get("raw_ms_per_tick", 0.0)
    for name, r in rows.items():
        r["ms_per_tick"] = max(r["raw_ms_per_tick"] - null, 0.0) if name != "null" else 0.0
    parts = [n for n in rows if n not in ("null", "tick") and n not in _INSIDE]
    out = {
        "batch": batch,
        "reps": reps,
        "prefix_ticks": prefix,
        "dtype": str(jnp.dtype(dtype)),
        **controller_qp.settings(w, m),
        "prepare_s": prep_s,
        "stages": rows,
        "sum_of_stages_ms": float(np.sum([rows[n]["ms_per_tick"] for n in parts])),
    }
    if "tick" in rows:
        out["tick_ms"] = rows["tick"]["ms_per_tick"]
        out["tick_steps_per_s"] = batch / (1e-3 * rows["tick"]["raw_ms_per_tick"])
    return out


def main(argv: list[str] | None = None) -> int:
    from benchmarks.common import configure_jax

    configure_jax()
    ap = argparse.ArgumentParser(prog="profile_bench.py", description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--reps", type=int, default=200, help="repetitions of each stage (timed)")
    ap.add_argument("--prefix", type=int, default=120, help="ticks run before the timed state")
    ap.add_argument(
        "--stages", default=",".join(STAGES), help="comma separated, of: " + ", ".join(STAGES)
    )
    ap.add_argument("--dtype", default=None, choices=["float32", "float64"])
    controller_qp.add_arguments(ap)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    try:
        changes = controller_qp.from_args(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stages = tuple(args.stages.split(","))
    bad = [s for s in stages if s not in STAGES]
    for name, value, ok in (
        ("--batch", args.batch, args.batch >= 1),
        ("--reps", args.reps, args.reps >= 1),
        ("--prefix", args.prefix, args.prefix >= 1),
    ):
        if not ok:
            print(f"error: {name}: an integer >= 1, not {value}", file=sys.stderr)
            return 2
    if bad:
        print(f"error: --stages: of {', '.join(STAGES)}, not {bad[0]!r}", file=sys.stderr)
        return 2
    dtype = args.dtype or ("float64" if jax.config.jax_enable_x64 else "float32")
    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    from cam_push._device import device_label

    out = {
        "device": device_label(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    out.update(bench(args.batch, args.reps, args.prefix, jnp.dtype(dtype), stages, changes))
    text = _files.dumps(out, indent=2)
    if args.json:
        Path(args.json).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
