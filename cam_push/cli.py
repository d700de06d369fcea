"""The ``cam-push`` command line.

Bad input never produces a traceback: it prints one line naming the field and what is allowed,
and exits with status 2 (see ``cam_push.config.ConfigError``); no result file is written then.
"""

from __future__ import annotations

import argparse
import json
import sys


class UsageError(Exception):
    """A user error: printed as one line, exit status 2."""


def _cmd_model(args: argparse.Namespace) -> int:
    """Print the TORO model's facts; with --check, also simulate a 2 s joint-PD hold."""
    import mujoco
    import numpy as np

    from cam_push import toro

    m = toro.load_model()
    d = mujoco.MjData(m)
    facts = {
        "mass_kg": float(m.body_subtreemass[0]),
        "nq": int(m.nq),
        "nv": int(m.nv),
        "actuators": int(m.nu),
        "timestep_s": float(m.opt.timestep),
        "keyframes": {},
    }
    for name in toro.KEYFRAMES:
        mujoco.mj_resetDataKeyframe(m, d, m.key(name).id)
        mujoco.mj_forward(m, d)
        kf = {
            "com_m": [round(float(v), 4) for v in d.subtree_com[0]],
            "head_height_m": round(float(d.site(toro.HEAD_SITE).xpos[2]), 4),
            "sole_contacts": int(d.ncon),
        }
        if args.check:
            q0 = d.qpos[7:].copy()
            lo, hi = m.actuator_ctrlrange.T
            for _ in range(int(2.0 / m.opt.timestep)):
                d.ctrl[:] = np.clip(-800.0 * (d.qpos[7:] - q0) - 20.0 * d.qvel[6:], lo, hi)
                mujoco.mj_step(m, d)
            kf["pd_hold_2s_pelvis_height_m"] = round(float(d.qpos[2]), 4)
        facts["keyframes"][name] = kf
    print(json.dumps(facts, indent=2))
    return 0


def _prepare(args: argparse.Namespace, loader=None):
    """Shared preamble of the commands that write results: validate the config (if ``loader``)
    and ``--out`` before anything is computed or written, then enable the compile cache.

    Returns ``(config or None, output directory)``; bad input raises ``UsageError``.
    """
    from pathlib import Path

    from cam_push import config
    from cam_push._cache import enable_compilation_cache

    cfg = None
    if loader is not None:
        try:
            cfg = loader(args.config)
        except config.ConfigError as e:
            raise UsageError(str(e)) from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a directory")
    enable_compilation_cache()
    return cfg, out


def _cmd_simulate(args: argparse.Namespace) -> int:
    """Validate the config first (no files on bad input), then simulate and write results."""
    from cam_push import config, simulate

    cfg, out = _prepare(args, config.load_config)
    _log(f"simulating {cfg.name}: {cfg.support} support, {cfg.horizon_s:g} s ...")
    summary, df, poly = simulate.run(cfg)
    simulate.write_outputs(out, summary, df, poly)
    _log(
        f"{summary['status']} (margin {summary['margin']:.4f}); wrote {out}/summary.json, "
        "trajectory.parquet, run.png"
    )
    return 0


def _cmd_region(args: argparse.Namespace) -> int:
    """Validate first (no files on bad input), then search and write the boundary table."""
    import time

    from cam_push import config, region
    from cam_push._device import device_label

    cfg, out = _prepare(args, region.load_region_config)
    start = time.strftime("%Y-%m-%dT%H:%M:%S")
    df = region.run_region(cfg, log=region.log_stderr)
    meta = {
        "config": config.to_dict(cfg),
        "device": device_label(),
        "start": start,
        "end": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    region.write_region(out, cfg, df, meta)
    _log(f"wrote {out}/boundary.parquet ({len(df)} rows), region.png, meta.json")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    """Run one of the paper's figures (fig3 | exp1 | exp2) and write its PNGs and JSON."""
    import time

    from cam_push import reproduce

    _, out = _prepare(args)
    t0 = time.perf_counter()
    reproduce.run(args.target, out, log=_log)
    _log(f"{args.target} done in {time.perf_counter() - t0:.0f} s")
    return 0


# Benchmarks: `cam-push bench NAME ARGS...` runs ``cam_push._bench_NAME.main(ARGS)``.
BENCHMARKS = ("qp", "rollout", "region", "grad", "profile")


def _cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    if args.what not in BENCHMARKS:
        allowed = ", ".join(BENCHMARKS)
        raise UsageError(f"bench: unknown benchmark {args.what!r} (allowed: {allowed})")
    from cam_push._cache import enable_compilation_cache

    enable_compilation_cache()
    mod = importlib.import_module(f"cam_push._bench_{args.what}")
    return int(mod.main(args.rest))


def _cmd_sweep(args: argparse.Namespace) -> int:
    """Validate first (no files on bad input), then run the chunks not yet on disk."""
    from cam_push import sweep

    cfg, out = _prepare(args, sweep.load_sweep_config)
    try:
        return int(sweep.main(cfg, out, args, log=_log))
    except sweep.SweepError as e:
        raise UsageError(str(e)) from None


def _cmd_grad(args: argparse.Namespace) -> int:
    from cam_push import tune

    cfg, out = _prepare(args, tune.load_grad_config)
    return int(tune.grad_main(cfg, out, args, log=_log))


def _cmd_tune(args: argparse.Namespace) -> int:
    from cam_push import tune

    cfg, out = _prepare(args, tune.load_tune_config)
    try:
        return int(tune.tune_main(cfg, out, args, log=_log))
    except tune.TuneError as e:
        raise UsageError(str(e)) from None


def _log(msg: str) -> None:
    print(f"cam-push: {msg}", file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cam-push", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    pm = sub.add_parser("model", help="print the TORO model's facts")
    pm.add_argument("--check", action="store_true", help="also run a 2 s joint-PD hold")
    pm.set_defaults(func=_cmd_model)
    ps = sub.add_parser("simulate", help="one closed-loop push-recovery run")
    ps.add_argument("config", help="YAML config (see configs/simulate.yaml)")
    ps.add_argument("--out", required=True, help="output directory")
    ps.set_defaults(func=_cmd_simulate)
    pr = sub.add_parser("region", help="max recoverable impulse per push direction (bisection)")
    pr.add_argument("config", help="YAML config (see configs/region.yaml)")
    pr.add_argument("--out", required=True, help="output directory")
    pr.set_defaults(func=_cmd_region)
    pp = sub.add_parser("reproduce", help="the paper's Fig. 3 and experiments #1, #2")
    pp.add_argument("target", choices=("fig3", "exp1", "exp2"), help="which figure")
    pp.add_argument("--out", required=True, help="output directory")
    pp.set_defaults(func=_cmd_reproduce)
    pw = sub.add_parser("sweep", help="batched parameter sweep -> DIR/results.parquet (resumable)")
    pw.add_argument("config", help="YAML config (see configs/quickstart.yaml)")
    pw.add_argument("--out", required=True, help="output directory")
    pw.add_argument(
        "--fresh", action="store_true", help="discard DIR's results of a different config"
    )
    pw.add_argument("--backend", choices=("local", "ray"), default="local", help="where chunks run")
    pw.add_argument("--ray-address", default=None, help="Ray cluster address (default: local)")
    pw.set_defaults(func=_cmd_sweep)
    pg = sub.add_parser("grad", help="forward-mode gradient of the recovery margin")
    pg.add_argument("config", help="YAML config (see configs/grad.yaml)")
    pg.add_argument("--out", required=True, help="output directory")
    pg.add_argument("--fd", action="store_true", help="also central finite differences")
    pg.set_defaults(func=_cmd_grad)
    pt = sub.add_parser("tune", help="gradient-based tuning of the design parameters")
    pt.add_argument("config", help="YAML config (see configs/tune_paper_ds.yaml)")
    pt.add_argument(
        "--out", required=True, help="output directory (resumes a run of the same config)"
    )
    pt.add_argument(
        "--fresh", action="store_true", help="start over in a DIR that holds another run"
    )
    pt.set_defaults(func=_cmd_tune)
    pb = sub.add_parser("bench", help="benchmarks (" + ", ".join(BENCHMARKS) + ")")
    pb.add_argument("what", help="which benchmark: " + " | ".join(BENCHMARKS))
    pb.add_argument("rest", nargs=argparse.REMAINDER, help="arguments of the benchmark")
    pb.set_defaults(func=_cmd_bench)
    return p


def _configure_precision() -> None:
    """float64 unless CAM_PUSH_PRECISION=float32 (the GPU speed setting, accuracy measured in
    docs/performance.md)."""
    import os

    import jax

    precision = os.environ.get("CAM_PUSH_PRECISION", "float64")
    if precision not in ("float32", "float64"):
        raise UsageError(f"CAM_PUSH_PRECISION: must be float32 or float64, got {precision!r}")
    jax.config.update("jax_enable_x64", precision == "float64")
    # Full float32 matmuls everywhere (the GPU default is TensorFloat-32, too coarse for the
    # dynamics and the QPs; see Simulator.rollout).
    jax.config.update("jax_default_matmul_precision", "highest")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        _configure_precision()
        return int(args.func(args))
    except UsageError as e:
        print(f"cam-push: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
