"""Do two processes running the same closed-loop program on one GPU get the same results?

``python benchmarks/determinism_bench.py --json OUT [--processes 2] [--directions 55,65,75,285,305]
[--impulses 20:50:0.5] [--horizon 2.5]``. For each setting of ``CAM_PUSH_GPU_DETERMINISTIC``
(1: XLA's deterministic GPU ops, the default of ``cam-push`` and the benchmarks; 0: off) it
starts ``--processes`` child processes side by side, each with an empty compilation cache of
its own (so each compiles, and autotunes, the program itself), and each runs the same batch:
double support, CAM on, the paper's design, 0.1 s half-sine pushes at hip height starting at
0.5 s, one per direction and impulse (``--impulses START:STOP:STEP`` N s), ``--horizon`` s
rollouts with fallen rollouts' QPs frozen, as a stability map runs them. The batch runs twice
in each child: the first call compiles, the second is timed (``run_seconds``).

The JSON reports, per setting, every pair of processes: how many rollouts' margins are
bit-equal, the largest margin difference, and the pushes whose verdict (recovered or not)
differs, with each child's provenance (``cam_push.studies.provenance``; its ``device`` entry
records the flag). The default directions are where the paper design's side pushes cross the
sole's slide windows (docs/tuning.md), where round-off decides recovery. On a CPU the flag is
never set (``cam_push._device``) and both settings run the same program.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np


def _range(text: str) -> np.ndarray:
    start, stop, step = (float(v) for v in text.split(":"))
    return np.arange(start, stop + step / 2, step)


def child(args) -> int:
    from benchmarks.common import configure_jax

    configure_jax()
    import jax
    import jax.numpy as jnp

    from cam_push.sim import push, rollout
    from cam_push.studies import provenance

    t0 = time.perf_counter()
    sim = rollout.make_simulator(
        rollout.RolloutConfig(
            support="double", cam_enabled=True, horizon_s=args.horizon, freeze_qps_after_fall=True
        )
    )
    dt = sim.total_mass.dtype
    dirs = np.array([float(v) for v in args.directions.split(",")])
    imp = _range(args.impulses)
    d, i = np.repeat(dirs, len(imp)), np.tile(imp, len(dirs))
    n = len(d)
    pushes = push.PushParams(
        impulse_Ns=jnp.asarray(i, dt),
        direction_deg=jnp.asarray(d, dt),
        duration_s=jnp.full(n, 0.1, dt),
        start_s=jnp.full(n, 0.5, dt),
        height_offset_m=jnp.zeros(n, dt),
    )
    base = rollout.default_params(sim)
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), base)
    params = params._replace(push=pushes)
    run = jax.jit(rollout.batched(sim))
    jax.block_until_ready(run(params))
    t1 = time.perf_counter()
    m = jax.block_until_ready(run(params).metrics)
    t2 = time.perf_counter()
    np.savez(
        args.child,
        margin=np.asarray(m.margin),
        recovered=np.asarray(m.recovered),
        direction_deg=d,
        impulse_Ns=i,
    )
    info = {
        "first_call_seconds": t1 - t0,
        "run_seconds": t2 - t1,
        "rollouts": n,
        "provenance": provenance.record(),
    }
    Path(args.child).with_suffix(".json").write_text(json.dumps(info))
    return 0


def compare(files: list[Path]) -> list[dict]:
    loaded = [np.load(f) for f in files]
    pairs = []
    for a in range(len(loaded)):
        for b in range(a + 1, len(loaded)):
            x, y = loaded[a], loaded[b]
            differ = x["recovered"] != y["recovered"]
            pairs.append(
                {
                    "processes": [a, b],
                    "bit_equal_margins": int(np.sum(x["margin"] == y["margin"])),
                    "max_margin_difference": float(np.max(np.abs(x["margin"] - y["margin"]))),
                    "verdicts_differ": [
                        {"direction_deg": float(dd), "impulse_Ns": float(ii)}
                        for dd, ii in zip(
                            x["direction_deg"][differ], x["impulse_Ns"][differ], strict=True
                        )
                    ],
                }
            )
    return pairs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the report here")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--directions", default="55,65,75,285,305", help="deg, comma-separated")
    ap.add_argument("--impulses", default="20:50:0.5", help="START:STOP:STEP, N s")
    ap.add_argument("--horizon", type=float, default=2.5, help="s")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args)
    if args.processes < 2:
        ap.error("--processes: must be an integer >= 2")
    report = {
        "processes": args.processes,
        "directions_deg": args.directions,
        "impulses_Ns": args.impulses,
        "horizon_s": args.horizon,
        "settings": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for setting in ("1", "0"):
            files, procs = [], []
            for p in range(args.processes):
                out = Path(tmp) / f"det{setting}_{p}.npz"
                env = dict(
                    os.environ,
                    CAM_PUSH_GPU_DETERMINISTIC=setting,
                    CAM_PUSH_CACHE_DIR=str(Path(tmp) / f"cache{setting}_{p}"),
                    XLA_PYTHON_CLIENT_PREALLOCATE="false",
                )
                cmd = [
                    sys.executable,
                    __file__,
                    "--child",
                    str(out),
                    "--directions",
                    args.directions,
                    "--impulses",
                    args.impulses,
                    "--horizon",
                    str(args.horizon),
                ]
                procs.append(subprocess.Popen(cmd, env=env))
                files.append(out)
            if any(p.wait() != 0 for p in procs):
                print("determinism_bench: a child process failed", file=sys.stderr)
                return 1
            children = [json.loads(f.with_suffix(".json").read_text()) for f in files]
            report["settings"][f"CAM_PUSH_GPU_DETERMINISTIC={setting}"] = {
                "pairs": compare(files),
                "children": children,
            }
    for name, s in report["settings"].items():
        for pair in s["pairs"]:
            print(
                f"{name}: processes {pair['processes']}: "
                f"{pair['bit_equal_margins']}/{s['children'][0]['rollouts']} margins bit-equal, "
                f"max diff {pair['max_margin_difference']:.3g}, "
                f"{len(pair['verdicts_differ'])} verdicts differ"
            )
        print(
            f"{name}: run seconds {[round(c['run_seconds'], 1) for c in s['children']]}, "
            f"device {s['children'][0]['provenance']['device']['label']}"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
