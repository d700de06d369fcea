"""Time to a stability map: the batched multisection search of ``cam_push.studies.region``.

``python benchmarks/region_bench.py [--directions 72] [--resolution 0.5] [--horizon 3.0]
[--batch 4096] [--rounds R] [--cam] [--json OUT]``. One (support, CAM) map: the largest
recoverable impulse (0.1 s half-sine at hip height) for ``--directions`` evenly spaced push
directions, searched over ``0 .. --max-impulse`` N s to ``--resolution`` N s with
``--horizon`` s rollouts, as ``cam-push region`` does it.

Schedule. By default the multisection takes the fewest rounds that ``--batch`` rollouts per
call allow (``region.plan_search``). ``--rounds R`` (``rounds: R`` of the region config) takes
instead the fewest impulses per direction that resolve the range in at most ``R`` rounds; a
round larger than ``--batch`` runs as several calls. ``--batch auto`` (or ``0``) compiles the
batch of a whole round, so every round is one call; without ``--rounds`` or ``--points`` that
is one round. ``--rounds 1`` is a grid search: ``ceil(max / resolution) + 1`` evenly spaced
impulses per direction from 0 to ``--max-impulse`` (72 x 129 = 9288 rollouts for 0 .. 64 N s at
0.5 N s), and the bracket is the one every round of ``cam_push.studies.region`` keeps: the last
recovered impulse before the first failure along the grid, and that failure
(``_search.first_failure_bracket``). Where recovery is monotone in the impulse it brackets the
same boundary as the multi-round search, within the resolution (and identically where the two
grids nest, as in tests/test_bench.py).

The batched rollout is compiled ahead of time (``jit(...).lower(...).compile()``, reported as
``compile_seconds``, persistent cache included); ``map_seconds`` is the wall time of the search
alone. ``rollouts`` counts the rollouts the search asked for; ``simulated_rollouts`` includes
the padding of the last call of each round (every call has the compiled batch shape).

Shared prefix (default; ``--no-share-prefix`` turns it off). The ticks before the push (1 s of
the 3 s) do not depend on the push's size or direction, so they run once for the map's one
design (``Simulator.prefix``; ``prefix_calls`` calls of ``prefix_batch`` = 1 row, compiled
ahead as its own program) and every direction and impulse continues from there
(``Simulator.rollout_from``): each round then simulates ``horizon - push start``.
``prefix_steps`` reports the shared ticks (0: none).

Fallen rollouts' QPs stop (default; ``--no-freeze-qps-after-fall`` keeps them solving): from
the tick after a rollout's fall on, its wrench and motion QPs reuse the last solutions, so the
batch's QP loops run only as long as the rollouts still standing need
(``region``'s ``freeze_qps_after_fall``; the boundary is the same).
"""

from __future__ import annotations

import argparse
import dataclasses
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

# Issue 9's target: 72 directions at 0.5 N s with 3 s rollouts in <= 30 s on one GPU.
TARGET_MAP_SECONDS = 30.0
# Push start when --push-start is not given: 1 s as configs/region.yaml, earlier for short
# horizons so that the push (and some time after it) fits.
DEFAULT_PUSH_START_S = 1.0
SHORT_HORIZON_START_FRACTION = 1.0 / 3.0


def _log(msg: str) -> None:
    print(f"region_bench.py: {msg}", file=sys.stderr, flush=True)


# JAX monitoring events (jax/_src/compiler.py, compilation_cache.py, dispatch.py) -> our names.
_CACHE_EVENTS = {
    "/jax/compilation_cache/compile_requests_use_cache": "cache_requests",
    "/jax/compilation_cache/cache_hits": "cache_hits",
    "/jax/compilation_cache/cache_misses": "cache_writes",  # recorded when it writes an entry
}
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


class CompileStats:
    """This process's compiles, from JAX's monitoring events, while the ``with`` block runs.

    ``as_dict()``: ``cache_requests`` (compiles that consulted the persistent cache),
    ``cache_hits`` (loaded from it), ``compiled`` (= requests - hits, compiled by XLA),
    ``cache_writes`` (entries written) and ``backend_compile_seconds`` (s, XLA compile or cache
    load, summed). A second process start with a warm cache has ``compiled == 0`` when every
    program is cached (``--cache-all``; by default programs that compile in under 0.5 s are not
    written, see ``cam_push._cache``).
    """

    def __enter__(self) -> CompileStats:
        from jax import monitoring

        self.counts = dict.fromkeys(_CACHE_EVENTS.values(), 0)
        self.seconds = 0.0
        monitoring.register_event_listener(self._event)
        monitoring.register_event_duration_secs_listener(self._duration)
        return self

    def __exit__(self, *exc) -> None:
        from jax import monitoring

        monitoring.unregister_event_listener(self._event)
        monitoring.unregister_event_duration_listener(self._duration)

    def _event(self, event: str, **kw) -> None:
        if event in _CACHE_EVENTS:
            self.counts[_CACHE_EVENTS[event]] += 1

    def _duration(self, event: str, duration_secs: float, **kw) -> None:
        if event == _COMPILE_EVENT:
            self.seconds += duration_secs

    def as_dict(self) -> dict:
        c = self.counts
        return c | {
            "compiled": c["cache_requests"] - c["cache_hits"],
            "backend_compile_seconds": self.seconds,
        }


def device_info() -> dict:
    """``device`` (platform:kind), versions and date, as the other benchmarks report them."""
    import mujoco

    dev = jax.devices()[0]
    return {
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "dtype": "float64" if jax.config.jax_enable_x64 else "float32",
        "jax_version": jax.__version__,
        "mujoco_version": mujoco.__version__,
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
        # XLA's options change the program that runs (e.g. command buffers), so they are part
        # of the figure.
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def batch_arg(text: str) -> int | None:
    """``--batch``: a count >= 1, or ``auto`` / ``0`` (None: the batch of a whole round);
    raises ``ValueError`` otherwise."""
    if text.strip().lower() in ("auto", "0"):
        return None
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise ValueError(f"--batch must be an integer >= 1, 0 or auto, got {text!r}")
    return value


def bench(args: argparse.Namespace) -> dict:
    """Compile, then time one stability map; returns the result row (see the module doc)."""
    from cam_push.control import motion_opt, wbc
    from cam_push.studies import region

    start = args.push_start
    if start is None:
        # rounded to 1 us: 0.3 / 3 is 0.09999999999999999 in floats
        start = round(min(DEFAULT_PUSH_START_S, SHORT_HORIZON_START_FRACTION * args.horizon), 6)
    directions = [float(d) for d in np.linspace(0.0, 360.0, args.directions, endpoint=False)]
    cfg = region.load_region_config(
        {
            "name": "bench_region",
            "support": args.support,
            "horizon_s": args.horizon,
            "resolution_Ns": args.resolution,
            "batch_size": args.batch or 1,  # auto: replaced by the plan's batch below
            "search": args.search,
            "rounds": args.rounds or 0,
            "share_prefix": args.share_prefix,
            "freeze_qps_after_fall": args.freeze_qps_after_fall,
            "push": {
                "start_s": start,
                "impulse_Ns": {"min": 0.0, "max": args.max_impulse},
                "direction_deg": directions,
            },
            "controller": {"cam_enabled": args.cam},
        }
    )
    c = cfg.controller
    cases = [(c.alpha[0], c.beta[0], d) for d in directions]
    plan = region.plan_search(
        len(cases),
        cfg.push.impulse_Ns,
        cfg.resolution_Ns,
        args.batch,
        cfg.search,
        args.points,
        args.rounds,
    )
    if args.batch is None:  # auto: the whole round in one call
        cfg = dataclasses.replace(cfg, batch_size=plan.batch)
    t0 = time.perf_counter()
    changes = args.controller_qp
    runner = region.make_runner(
        args.support,
        cfg.horizon_s,
        args.cam,
        wbc_qp=changes.wbc(wbc.WbcConfig(support=args.support)).qp_settings,
        motion_qp=changes.motion(motion_opt.MotionOptConfig(support=args.support)).qp_settings,
        push_start_s=start if args.share_prefix else None,
        freeze_qps_after_fall=cfg.freeze_qps_after_fall,
        min_prefix_steps=(
            region.MIN_PREFIX_STEPS if args.min_prefix_steps is None else args.min_prefix_steps
        ),
    )
    build_s = time.perf_counter() - t0
    sim = runner.sim
    warm = region._params_batch(
        sim, cfg, [cases[i % len(cases)] for i in range(plan.batch)], np.zeros(plan.batch)
    )
    t0 = time.perf_counter()
    if runner.prefix_steps:  # the programs the search calls: the prefix and its continuation
        first, _ = region.prefix_designs(cases)  # one prefix row per design (1 here)
        pb = min(len(first), plan.batch)
        prefix = runner.prefix.lower(region._take_rows(warm, jnp.arange(pb))).compile()
        # the continuation takes the prefix's RolloutState, gathered to the compiled batch
        states = jax.tree.map(
            lambda s: jax.ShapeDtypeStruct((plan.batch, *s.shape[1:]), s.dtype), prefix.out_info
        )
        runner = runner._replace(
            prefix=prefix, run_from=runner.run_from.lower(warm, states).compile()
        )
        # and the gather itself (a small jitted program the search calls once per call)
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), prefix.out_info)
        jax.block_until_ready(region._take_rows(zeros, jnp.asarray(np.zeros(plan.batch, np.int64))))
    else:
        runner = runner._replace(run=runner.run.lower(warm).compile())
    compile_s = time.perf_counter() - t0
    _log(f"built in {build_s:.1f} s, compiled batch {plan.batch} in {compile_s:.1f} s")
    res = region.search_cases(
        cfg,
        args.support,
        args.cam,
        cases,
        _log,
        runner,
        points=args.points,
    )
    if res.plan != plan:  # the compiled shape must be the one the search calls
        raise RuntimeError(f"search plan {res.plan} differs from the compiled plan {plan}")
    rows = region.case_rows(args.support, args.cam, cases, res, cfg.resolution_Ns)
    status = [r["status"] for r in rows]
    ok = np.array([r["max_impulse_Ns"] for r in rows if r["status"] == "ok"])
    simulated = res.calls * plan.batch
    return {
        "map_seconds": res.seconds,
        "compile_seconds": compile_s,
        "build_seconds": build_s,
        "rollouts": res.rollouts,
        "rollouts_per_s": res.rollouts / res.seconds,
        "simulated_rollouts": simulated,
        # ticks simulated (padding included): the continuations after a shared prefix are
        # shorter by it
        "steps_per_s": (
            simulated * (sim.n_steps - res.prefix_steps)
            + res.prefix_calls * res.prefix_batch * res.prefix_steps
        )
        / res.seconds,
        "seconds_per_call": res.seconds / (res.calls + res.prefix_calls),
        "calls": res.calls,
        "prefix_steps": res.prefix_steps,
        "prefix_calls": res.prefix_calls,
        "prefix_batch": res.prefix_batch,
        "round_seconds": list(res.round_seconds),  # round 1 includes the prefix calls
        "prefix_seconds": res.prefix_seconds,
        "directions": len(cases),
        "resolution_Ns": cfg.resolution_Ns,
        "impulse_range_Ns": list(cfg.push.impulse_Ns),
        "horizon_s": cfg.horizon_s,
        "steps_per_rollout": sim.n_steps,
        "push_start_s": cfg.push.start_s,
        "support": args.support,
        "cam_enabled": args.cam,
        **controller_qp.settings(runner.sim.cfg.wbc, runner.sim.cfg.motion),
        "freeze_qps_after_fall": runner.sim.cfg.freeze_qps_after_fall,
        "batch_size": cfg.batch_size,
        "batch_requested": "auto" if args.batch is None else args.batch,
        "rounds_requested": args.rounds,
        "search": plan.method,
        "points_per_round": plan.points,
        "rounds": plan.rounds,
        "compiled_batch": plan.batch,
        "target_map_seconds": TARGET_MAP_SECONDS,
        "status_counts": {s: status.count(s) for s in sorted(set(status))},
        "max_impulse_Ns_min": float(ok.min()) if ok.size else None,
        "max_impulse_Ns_max": float(ok.max()) if ok.size else None,
        "boundary": [
            {k: r[k] for k in ("direction_deg", "max_impulse_Ns", "upper_bracket_Ns", "status")}
            for r in rows
        ],
    }


def main(argv: list[str] | None = None) -> int:
    from benchmarks.common import configure_jax

    configure_jax()
    ap = argparse.ArgumentParser(prog="region_bench.py", description=__doc__.splitlines()[0])
    ap.add_argument("--directions", type=int, default=72, help="evenly spaced from 0 deg")
    ap.add_argument("--resolution", type=float, default=0.5, help="N s, bracket width")
    ap.add_argument("--horizon", type=float, default=3.0, help="s, simulated time per rollout")
    ap.add_argument(
        "--batch",
        default="4096",
        help="rollouts per call, at most; auto or 0: a whole round per call",
    )
    ap.add_argument("--cam", action="store_true", help="with the CAM hip strategy")
    ap.add_argument("--max-impulse", type=float, default=64.0, help="N s, top of the range")
    ap.add_argument("--support", default="double", choices=["double", "single_right"])
    ap.add_argument("--search", default="multisection", choices=["multisection", "bisection"])
    ap.add_argument("--points", type=int, default=None, help="force impulses per case and round")
    ap.add_argument(
        "--rounds",
        type=int,
        default=None,
        help="multisection in at most this many rounds (1: a grid at the resolution)",
    )
    controller_qp.add_arguments(ap)
    ap.add_argument("--push-start", type=float, default=None, help="s (default min(1, T/3))")
    ap.add_argument(
        "--share-prefix",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="simulate the ticks before the push once for all directions (region's share_prefix)",
    )
    ap.add_argument(
        "--min-prefix-steps",
        type=int,
        default=None,
        help="share the ticks before the push only when they are at least this many "
        "(default: region.MIN_PREFIX_STEPS, 200)",
    )
    ap.add_argument(
        "--freeze-qps-after-fall",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a fallen rollout's QPs stop iterating (region's freeze_qps_after_fall)",
    )
    ap.add_argument("--json", default=None, help="write the result here")
    ap.add_argument(
        "--cache-all",
        action="store_true",
        help="write every compiled program to the persistent cache, also those under 0.5 s",
    )
    args = ap.parse_args(argv)
    from cam_push.studies.config import ConfigError

    if args.cache_all:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

    try:
        args.batch = batch_arg(args.batch)
    except ValueError as e:
        _log(f"error: {e}")
        return 2
    try:
        args.controller_qp = controller_qp.from_args(args)
    except ValueError as e:
        _log(f"error: {e}")
        return 2
    if args.directions < 1 or any(v is not None and v < 1 for v in (args.points, args.rounds)):
        _log("error: --directions, --points and --rounds must be >= 1")
        return 2
    if args.rounds is not None and (args.points is not None or args.search != "multisection"):
        _log("error: --rounds needs --search multisection and no --points")
        return 2
    try:
        with CompileStats() as stats:
            row = bench(args)
    except ConfigError as e:
        _log(f"error: {e}")
        return 2
    out = device_info() | row | {"process_compiles": stats.as_dict()}
    if args.json:
        Path(args.json).write_text(_files.dumps(out, indent=2))
    print(_files.dumps({k: v for k, v in out.items() if k != "boundary"}, indent=None), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
