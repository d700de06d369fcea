"""Forward-mode gradients of the margin vs central differences over a set of pushes.

    python sweeps/grad_check.py configs/grad.yaml --directions 0,15,30 --impulses 14,16,18 \
        --out results/tuning/grad_check

The base config is a ``cam-push grad`` config (design, support, horizon, push timing), with
``--set KEY=VALUE`` overrides as ``cam-push grad`` takes them; its push direction and impulse
are replaced by the grid ``--directions`` x ``--impulses``. Per push it
compares the forward-mode gradient ``d margin / d theta`` (``gradients.make_margin_grad``, every
``grad.params`` name) with central differences at two steps, ``h`` and ``2 h``
(``h = fd_rel_step * max(|theta|, 0.1)``, ``gradients.fd_gradient``):

* ``smooth``: the margin is smooth in theta across the step, judged from the differences alone
  (``|fd_h - fd_2h| <= 0.05 |fd_h|``: a phase switch or contact event inside the step makes a
  difference quotient scale like 1/h, so the two disagree), and it depends on theta at all
  (``|fd_h| > 1e-6``; a push that starts no CAM phase has a zero gradient, and then
  neither the cosine nor a relative error is defined);
* ``cosine`` and ``rel_err = |ad - fd_h| / |fd_h|`` over theta; ``pass``: cosine >= 0.95 and
  rel_err <= 0.10 (on the smooth pushes).

Writes ``OUT/grad_check.csv`` (one row per push, the AD and FD vectors included) and
``OUT/grad_check.json`` (summary, device, precision, timings). float64 unless
``CAM_PUSH_PRECISION=float32``; matmuls at full precision.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from cam_push.studies import files as _files


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config", help="a cam-push grad config (configs/grad.yaml)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        metavar="KEY=VALUE",
        help="change one setting of the config, as cam-push grad --set does (repeatable)",
    )
    ap.add_argument("--directions", default="0,180", help="deg, comma separated")
    ap.add_argument("--impulses", default="16", help="N s, comma separated")
    ap.add_argument("--out", required=True, help="output directory")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", os.environ.get("CAM_PUSH_PRECISION") != "float32")
    jax.config.update("jax_default_matmul_precision", "highest")
    import jax.numpy as jnp
    import pandas as pd

    from cam_push import _cache
    from cam_push._device import device_label
    from cam_push.studies import config, gradients, simulate

    _cache.enable_compilation_cache()
    try:
        cfg = gradients.load_grad_config(config.apply_overrides(args.config, args.overrides))
        dirs, imps = _floats(args.directions), _floats(args.impulses)
    except (config.ConfigError, ValueError) as e:
        given = config.override_source(getattr(e, "field", ""), args.overrides)
        print(
            f"grad_check: error: {e}" + (f" (from --set {given})" if given else ""),
            file=sys.stderr,
        )
        return 2
    if not dirs or not imps:
        print("grad_check: error: --directions and --impulses need a value each", file=sys.stderr)
        return 2
    sim = gradients._sim_for(cfg.sim, cfg.grad)
    dt = sim.total_mass.dtype
    base = simulate.rollout_params(sim, cfg.sim)
    theta = gradients.design_to_vector(simulate.design_from_config(cfg.sim.controller, dt))
    grid = [(d, i) for d in dirs for i in imps]
    b = len(grid)
    pushes = jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *jnp.shape(x))), base.push)
    pushes = pushes._replace(
        direction_deg=jnp.asarray([g[0] for g in grid], dt),
        impulse_Ns=jnp.asarray([g[1] for g in grid], dt),
    )
    names = cfg.grad.params
    t0 = time.perf_counter()
    g = jax.tree.map(np.asarray, gradients.make_margin_grad(sim, base, names)(theta, pushes))
    t_ad = time.perf_counter() - t0
    print(f"forward mode: {b} pushes x {len(names)} tangents in {t_ad:.1f} s", flush=True)
    mb = gradients.make_margin_batch(sim, base)  # in blocks on the CPU (rollout.CPU_BLOCK)
    t0 = time.perf_counter()
    step = cfg.grad.fd_rel_step
    fd1 = gradients.fd_gradient(mb, theta, pushes, names, step)
    fd2 = gradients.fd_gradient(mb, theta, pushes, names, 2.0 * step)
    t_fd = time.perf_counter() - t0
    print(f"central differences: {4 * len(names) * b} rollouts in {t_fd:.1f} s", flush=True)

    rows = []
    for j, (d, i) in enumerate(grid):
        ad, f1, f2 = g.dtheta[j], fd1[j], fd2[j]
        n1 = float(np.linalg.norm(f1))
        depends = n1 > 1e-6
        step_ok = float(np.linalg.norm(f1 - f2)) <= 0.05 * n1
        smooth = bool(depends and step_ok)
        na = float(np.linalg.norm(ad))
        # Guarded divisions: an all-zero vector has no direction (cosine NaN, not 0/0).
        cos = float(ad @ f1 / (na * n1)) if na > 0 and depends else float("nan")
        rel = float(np.linalg.norm(ad - f1) / n1) if depends else float("nan")
        rows.append(
            {
                "direction_deg": d,
                "impulse_Ns": i,
                "margin": float(g.margin[j]),
                "recovered": bool(g.recovered[j]),
                "depends_on_theta": bool(depends),
                "fd_steps_agree": bool(step_ok),
                "smooth": smooth,
                "cosine": cos,
                "rel_err": rel,
                "pass": bool(smooth and cos >= 0.95 and rel <= 0.10),
                "ad_norm": na,
                "fd_norm": n1,
                "largest": names[int(np.argmax(np.abs(f1)))],
            }
            | {f"ad_{n}": float(ad[k]) for k, n in enumerate(names)}
            | {f"fd_{n}": float(f1[k]) for k, n in enumerate(names)}
            | {f"fd2h_{n}": float(f2[k]) for k, n in enumerate(names)}
        )
    df = pd.DataFrame(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    df.to_csv(out / "grad_check.csv", index=False, float_format="%.6g")
    sm = df[df.smooth]
    summary = {
        "config": args.config,
        "set": list(args.overrides),
        "pushes": b,
        "smooth": int(df.smooth.sum()),
        "smooth_pass": int(sm["pass"].sum()),
        "not_smooth_reasons": {
            "no_dependence_on_theta": int((~df.depends_on_theta).sum()),
            "fd_steps_disagree": int((df.depends_on_theta & ~df.fd_steps_agree).sum()),
        },
        "worst_smooth_cosine": float(sm.cosine.min()) if len(sm) else None,
        "worst_smooth_rel_err": float(sm.rel_err.max()) if len(sm) else None,
        "names": list(names),
        "fd_rel_step": step,
        "ad_seconds": t_ad,
        "fd_seconds": t_fd,
        "device": device_label(),
        "dtype": str(dt),
        "cam_smoothing_Nm": cfg.grad.cam_smoothing,
    }
    (out / "grad_check.json").write_text(_files.dumps(summary, indent=2) + "\n")
    with pd.option_context("display.width", 160):
        cols = ["direction_deg", "impulse_Ns", "margin", "smooth", "cosine", "rel_err", "pass"]
        print(df[cols].to_string(index=False))
    print(
        f"{summary['smooth_pass']} of {summary['smooth']} smooth pushes pass "
        f"({b} pushes); wrote {out}/grad_check.csv, grad_check.json"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
