"""The recovery margin as a distance to falling, and how well its gradients predict it.

    python sweeps/margin_check.py monotone --out results/tuning/margin_check [--margin KIND]
    python sweeps/margin_check.py gradients --out results/tuning/margin_check [--margin KIND]
    python sweeps/margin_check.py boundary --out results/tuning/margin_check [--margin KIND]
    python sweeps/margin_check.py smoothing --out results/tuning/margin_check [--margin KIND]

``--margin``: ``reserve`` (the default margin), ``capture`` or ``criteria`` (``metrics``).
Double support, CAM on, the paper's design (alpha 0.9, beta 0.4, unit gain scalings, mu 0.5),
3 s rollouts, half-sine pushes at hip height starting at 1 s; float64 unless
``CAM_PUSH_PRECISION=float32`` (matmuls at full precision). docs/tuning.md cites the outputs.

``monotone``: the margin along 8 directions (every 45 deg, 0.1 s pushes) at fractions 0, 0.05,
..., 1.1 of each direction's largest recoverable impulse I* (``--istar``, N s, 8 values; default:
the 72-direction map of results/map72, CAM on). Writes ``monotone_<margin>.csv`` (direction,
fraction, impulse, recovered, margin, capture slack, torque reserve) and
``monotone_<margin>.json`` (per direction: the margin at half of I* over the margin without a
push, and whether the margin falls strictly up to I*).

``gradients``: 12 pushes k = 0 .. 11 at 30 k deg, 14 + 4 (k mod 4) N s over 0.1 + 0.1 (k mod 3)
s (a grid fixed in advance, not selected for smoothness). For alpha_y, beta_y, kp and mu: the
forward-mode derivative of the margin (``gradients.make_margin_grad``; exact, and with
``gradients.GradSmoothing`` for each ``--pairs`` x ``--rel-sigma``), against central differences of
the exact margin at each relative step of ``--steps`` (``gradients.fd_gradient``:
``h = step * max(|theta|, 0.1)``). Writes ``gradients_<margin>.csv`` (one row per push and
parameter) and ``gradients_<margin>.json`` (the agreement counts of docs/tuning.md: pairs whose
difference at step 0.01 exceeds 0.02 in magnitude, and how many of them each gradient predicts
within 25 % or 0.02, ``gradients.ad_agrees``; timings; device; provenance).
``--logic-smoothing K``: also the exact derivative of the rollout with the smoothed phase
logic (``RolloutConfig.cam_smoothing`` = K N m), against the same differences of the exact
margin (columns ``ad_logic_kK``). Each row also has ``metrics_change_0.01``: the largest
change, between the two rollouts of the 0.01 step, of anything the margin reads;
``unmoved_at_0.01`` counts the pairs where it is at most 1e-9, so that no margin computed from
the rollout could have a difference there.

``boundary``: the boundary gradient dI*/dtheta by the implicit function theorem
(``gradients.boundary_gradient``: I* bisected, then ``-(dm/dtheta) / (dm/dI)`` at it) against
the central difference of the bisected I* at theta +- h (``h = --boundary-step * max(|theta|,
0.1)``), for alpha_y, beta_y, kp and mu, on ``--boundary-directions`` (0.1 s pushes; I* in
``[0, 64]`` N s to ``64 / 2**--rounds``). Writes ``boundary_<margin>.csv`` (one row per
direction and parameter) and ``boundary_<margin>.json`` (how many pairs agree within 25 % or
0.02 N s per unit).

``smoothing``: what the smoothed phase logic (``RolloutConfig.cam_smoothing`` = k N m) does to
the margin itself, on the 12 pushes of ``gradients``: the margin and the verdict at each k of
``--temperatures`` beside the exact logic (k = 0). Writes ``smoothing_<margin>.csv`` (one row
per push and k) and ``smoothing_<margin>.json`` (per k: the largest |margin change| over the
pushes recovered with the exact logic, and how many verdicts change).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

NAMES = ("alpha_y", "beta_y", "kp", "mu")
DIRECTIONS = tuple(45.0 * i for i in range(8))
MAP72 = Path(__file__).resolve().parents[1] / "results" / "map72" / "boundary_ds.csv"
FRACTIONS = tuple(np.round(np.arange(0.0, 1.1001, 0.05), 3))
REL_TOL, ABS_TOL = 0.25, 0.02  # the agreement rule (docs/tuning.md)
# A step whose two rollouts differ by no more than this in everything the margin reads counts
# as leaving the rollout unmoved (the parameter does not act on that push).
NO_EFFECT = 1e-9


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def _setup(margin: str, cam_smoothing: float = 0.0):
    import jax.numpy as jnp

    from cam_push.sim import metrics, push, rollout
    from cam_push.studies import gradients

    sim = rollout.make_simulator(
        rollout.RolloutConfig(
            support="double",
            cam_enabled=True,
            horizon_s=3.0,
            criteria=metrics.RecoveryCriteria(margin=margin),
            cam_smoothing=cam_smoothing,
        )
    )
    base = rollout.default_params(sim)
    theta = gradients.design_to_vector(rollout.default_design(sim.total_mass.dtype))
    dt = sim.total_mass.dtype

    def pushes(directions, impulses, durations):
        n = len(directions)
        return push.PushParams(
            impulse_Ns=jnp.asarray(impulses, dt),
            direction_deg=jnp.asarray(directions, dt),
            duration_s=jnp.asarray(durations, dt),
            start_s=jnp.full(n, 1.0, dt),
            height_offset_m=jnp.zeros(n, dt),
        )

    return sim, base, theta, pushes


def monotone(out: Path, istar: list[float], margin: str) -> dict:
    import jax
    import pandas as pd

    from cam_push.sim import rollout

    sim, base, _, pushes = _setup(margin)
    d = np.repeat(DIRECTIONS, len(FRACTIONS))
    f = np.tile(FRACTIONS, len(DIRECTIONS))
    i = np.repeat(istar, len(FRACTIONS)) * f
    pp = pushes(d, i, np.full(len(d), 0.1))
    params = jax.tree.map(lambda x: np.broadcast_to(x, (len(d), *np.shape(x))), base)
    t0 = time.perf_counter()
    res = rollout.to_numpy(rollout.batched(sim)(params._replace(push=pp)).metrics)
    seconds = time.perf_counter() - t0
    table = pd.DataFrame(
        {
            "direction_deg": d,
            "fraction": f,
            "impulse_Ns": i,
            "recovered": res.recovered,
            "margin": res.margin,
            "capture_slack": res.capture,
            "torque_reserve": res.torque_reserve,
        }
    )
    table.to_csv(out / f"monotone_{margin}.csv", index=False)
    per = {}
    for deg, g in table.groupby("direction_deg"):
        g = g.sort_values("fraction")
        upto = g[g.fraction <= 1.0]
        m0 = float(g.margin.iloc[0])
        half = float(g.margin[np.isclose(g.fraction, 0.5)].iloc[0])
        per[f"{deg:g}"] = {
            "istar_Ns": float(istar[DIRECTIONS.index(deg)]),
            "margin_0": m0,
            "margin_half_over_0": half / m0,
            "falls_strictly_to_istar": bool(np.all(np.diff(upto.margin) < 0)),
            "recovered_to_istar": bool(upto.recovered.all()),
        }
    return {"monotone": per, "monotone_seconds": seconds}


def _effects(sim, base, theta, pushes, rel_step: float) -> np.ndarray:
    """(B, k): the largest change, between the rollouts at theta + h e_i and theta - h e_i
    (``gradients.fd_designs`` at ``rel_step``), of anything the margin reads (the margin, the
    five slacks, the capture slack, the torque reserve). 0 where the parameter does not act on
    the push (the hip strategy's axis not triggered, the friction cone not reached)."""
    import jax
    import jax.numpy as jnp

    from cam_push.sim import rollout
    from cam_push.studies import gradients

    f = gradients.make_margin_fn(sim, base)
    th, _ = gradients.fd_designs(theta, NAMES, rel_step)
    b = int(np.shape(pushes.impulse_Ns)[0])
    th_b = jnp.asarray(np.repeat(th, b, axis=0), jnp.asarray(theta).dtype)
    pu = jax.tree.map(lambda x: jnp.tile(jnp.asarray(x), 2 * len(NAMES)), pushes)
    m = jax.jit(rollout.vmap_blocks(f))(th_b, pu)  # blocks of rows on the CPU (rollout)
    read = np.concatenate(
        [
            np.asarray(a).reshape(len(th_b), -1)
            for a in (m.margin, m.slacks, m.capture, m.torque_reserve)
        ],
        axis=1,
    ).reshape(len(NAMES), 2, b, -1)
    return np.abs(read[:, 0] - read[:, 1]).max(axis=-1).T


def _twelve_pushes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 12 pushes of ``gradients`` (direction deg, impulse N s, duration s)."""
    k = np.arange(12)
    return 30.0 * k, 14.0 + 4.0 * (k % 4), 0.1 + 0.1 * (k % 3)


def gradients(out: Path, margin: str, steps, pairs, sigmas, logic=()) -> dict:
    import jax
    import pandas as pd

    from cam_push.studies import gradients

    sim, base, theta, pushes = _setup(margin)
    d, i, t = _twelve_pushes()
    pp = pushes(d, i, t)
    grads, seconds = {}, {}
    # (label, simulator, its base params, smoothing): the exact gradient, randomized smoothing,
    # and the exact derivative of the rollout with the smoothed phase logic (cam_smoothing = k)
    variants = [("exact", sim, base, None)]
    variants += [
        (f"smooth_p{p}_s{s:g}", sim, base, gradients.GradSmoothing(pairs=p, rel_sigma=s))
        for p in pairs
        for s in sigmas
    ]
    variants += [(f"logic_k{k:g}", *_setup(margin, cam_smoothing=k)[:2], None) for k in logic]
    for label, sim_v, base_v, sm in variants:
        t0 = time.perf_counter()
        fn = gradients.make_margin_grad(sim_v, base_v, NAMES, wrt_impulse=True, smoothing=sm)
        grads[label] = jax.tree.map(np.asarray, fn(theta, pp))
        seconds[label] = time.perf_counter() - t0
    mb = gradients.make_margin_batch(sim, base)
    effect = _effects(sim, base, theta, pp, 0.01)
    fds = {}
    for h in steps:
        t0 = time.perf_counter()
        fds[h] = gradients.fd_gradient(mb, theta, pp, NAMES, h)
        seconds[f"fd_{h:g}"] = time.perf_counter() - t0
    rows = []
    exact = grads["exact"]
    for p in range(12):
        for j, n in enumerate(NAMES):
            row = {
                "direction_deg": d[p],
                "impulse_Ns": i[p],
                "duration_s": t[p],
                "margin": exact.margin[p],
                "recovered": bool(exact.recovered[p]),
                "dmargin_dimpulse": exact.dimpulse[p],
                "name": n,
            }
            row["metrics_change_0.01"] = effect[p, j]
            row |= {f"ad_{lab}": g.dtheta[p, j] for lab, g in grads.items()}
            row |= {f"fd_{h:g}": fd[p, j] for h, fd in fds.items()}
            rows.append(row)
    table = pd.DataFrame(rows)
    table.to_csv(out / f"gradients_{margin}.csv", index=False)
    ref = table["fd_0.01"] if "fd_0.01" in table else table[f"fd_{steps[0]:g}"]
    big = np.abs(ref) > ABS_TOL
    agree = {}
    for lab in grads:
        ok = gradients.ad_agrees(table[f"ad_{lab}"].to_numpy(), ref.to_numpy(), REL_TOL, ABS_TOL)
        agree[lab] = {
            "of_significant": int(np.sum(ok & big)),
            "per_step": {
                f"{h:g}": int(
                    np.sum(
                        gradients.ad_agrees(
                            table[f"ad_{lab}"].to_numpy(),
                            table[f"fd_{h:g}"].to_numpy(),
                            REL_TOL,
                            ABS_TOL,
                        )
                        & (np.abs(table[f"fd_{h:g}"].to_numpy()) > ABS_TOL)
                    )
                )
                for h in steps
            },
        }
    unmoved = table["metrics_change_0.01"].to_numpy() <= NO_EFFECT
    return {
        f"gradients_{margin}": {
            "pairs": len(table),
            "unmoved_at_0.01": int(unmoved.sum()),
            "significant_at_0.01": int(big.sum()),
            "significant_per_step": {
                f"{h:g}": int(np.sum(np.abs(table[f"fd_{h:g}"]) > ABS_TOL)) for h in steps
            },
            "agree": agree,
            "all_recovered": bool(table.recovered.all()),
            "dmargin_dimpulse_max": float(table.dmargin_dimpulse.max()),
            "seconds": seconds,
        }
    }


def boundary(out: Path, margin: str, directions, rel_step: float, rounds: int) -> dict:
    import jax.numpy as jnp
    import pandas as pd

    from cam_push.studies import gradients

    sim, base, theta, pushes = _setup(margin)
    theta = np.asarray(theta)
    idx = [gradients.NAMES.index(n) for n in NAMES]
    nd = len(directions)
    pp = pushes(directions, np.zeros(nd), np.full(nd, 0.1))
    mb = gradients.make_margin_batch(sim, base)
    mg = gradients.make_margin_grad(sim, base, NAMES, wrt_impulse=True)
    t0 = time.perf_counter()
    bg = gradients.boundary_gradient(mb, mg, jnp.asarray(theta), pp, 0.0, 64.0, rounds)
    ift_s = time.perf_counter() - t0
    # theta +- h per parameter, every direction, in one bisection
    h = rel_step * np.maximum(np.abs(theta[idx]), 0.1)
    designs = []
    for j, i in enumerate(idx):
        for sign in (1.0, -1.0):
            th = theta.copy()
            th[i] += sign * h[j]
            designs.append(th)
    k = len(designs)
    thetas = np.repeat(np.asarray(designs), nd, axis=0)  # (k nd, 11): design-major
    tiled = pushes(np.tile(directions, k), np.zeros(k * nd), np.full(k * nd, 0.1))
    t0 = time.perf_counter()
    br = gradients.bisect_istar(mb, jnp.asarray(thetas), tiled, 0.0, 64.0, rounds)
    fd_s = time.perf_counter() - t0
    lo = np.where(br.status == 0, br.lo, np.nan).reshape(k, nd)
    rows = []
    for j, n in enumerate(NAMES):
        plus, minus = lo[2 * j], lo[2 * j + 1]
        for p, deg in enumerate(directions):
            rows.append(
                {
                    "direction_deg": deg,
                    "name": n,
                    "h": h[j],
                    "istar_Ns": bg.istar[p],
                    "status": int(bg.status[p]),
                    "ift": bg.dtheta[p, j],
                    "dm_dimpulse": bg.dm_dI[p],
                    "istar_plus_Ns": plus[p],
                    "istar_minus_Ns": minus[p],
                    "fd": (plus[p] - minus[p]) / (2.0 * h[j]),
                }
            )
    table = pd.DataFrame(rows)
    table.to_csv(out / f"boundary_{margin}.csv", index=False)
    ok = gradients.ad_agrees(table.ift.to_numpy(), table.fd.to_numpy(), REL_TOL, ABS_TOL)
    return {
        "boundary": {
            "pairs": len(table),
            "agree": int(np.sum(ok)),
            "resolution_Ns": 64.0 / 2**rounds,
            "rel_step": rel_step,
            "directions_deg": list(map(float, directions)),
            "seconds": {"ift": ift_s, "fd": fd_s},
        }
    }


def smoothing(out: Path, margin: str, temperatures) -> dict:
    import jax
    import pandas as pd

    from cam_push.sim import rollout

    d, i, t = _twelve_pushes()
    rows, seconds = [], {}
    for k in [0.0, *temperatures]:
        sim, base, _, pushes = _setup(margin, cam_smoothing=k)
        params = jax.tree.map(lambda x: np.broadcast_to(x, (len(d), *np.shape(x))), base)
        t0 = time.perf_counter()
        res = rollout.to_numpy(rollout.batched(sim)(params._replace(push=pushes(d, i, t))).metrics)
        seconds[f"{k:g}"] = time.perf_counter() - t0
        for p in range(len(d)):
            rows.append(
                {
                    "direction_deg": d[p],
                    "impulse_Ns": i[p],
                    "duration_s": t[p],
                    "cam_smoothing_Nm": k,
                    "margin": res.margin[p],
                    "recovered": bool(res.recovered[p]),
                }
            )
    table = pd.DataFrame(rows)
    exact = table[table.cam_smoothing_Nm == 0.0].reset_index(drop=True)
    per = {}
    for k in temperatures:
        sm = table[table.cam_smoothing_Nm == k].reset_index(drop=True)
        change = (sm.margin - exact.margin).to_numpy()
        rec = exact.recovered.to_numpy()
        table.loc[table.cam_smoothing_Nm == k, "margin_change"] = change
        per[f"{k:g}"] = {
            "max_abs_margin_change_recovered": float(np.max(np.abs(change[rec])))
            if rec.any()
            else None,
            "verdicts_changed": int(np.sum(sm.recovered.to_numpy() != rec)),
        }
    table.loc[table.cam_smoothing_Nm == 0.0, "margin_change"] = 0.0
    table.to_csv(out / f"smoothing_{margin}.csv", index=False)
    return {
        f"smoothing_{margin}": {
            "pushes": len(d),
            "recovered_exact": int(exact.recovered.sum()),
            "per_temperature_Nm": per,
            "seconds": seconds,
        }
    }


def map72_istar(path: Path = MAP72) -> str:
    """The default ``--istar``: the curated double-support map's CAM-on I* (N s) at
    DIRECTIONS, to 0.01 N s, read so that it follows the map when the map is regenerated."""
    import pandas as pd

    t = pd.read_csv(path)
    on = t[t.cam_enabled.astype(bool)].set_index("direction_deg").max_impulse_Ns
    return ",".join(f"{on[d]:.2f}" for d in DIRECTIONS)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("monotone", "gradients", "boundary", "smoothing"))
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--margin", default="reserve", choices=("reserve", "capture", "criteria"))
    ap.add_argument("--istar", default=None, help="N s, 8 values (default: results/map72)")
    ap.add_argument("--steps", default="0.005,0.01,0.02,0.05", help="relative FD steps")
    ap.add_argument("--pairs", default="4", help="GradSmoothing pairs, comma separated")
    ap.add_argument("--rel-sigma", default="0.01,0.02", help="GradSmoothing rel_sigma values")
    ap.add_argument("--boundary-directions", default="0,180", help="deg, comma separated")
    ap.add_argument("--boundary-step", type=float, default=0.02, help="relative FD step of I*")
    ap.add_argument("--rounds", type=int, default=16, help="bisection rounds over 0-64 N s")
    ap.add_argument(
        "--temperatures", default="1,3,10", help="N m, cam_smoothing values, comma separated"
    )
    ap.add_argument(
        "--logic-smoothing",
        default="",
        help="gradients: also the derivative with cam_smoothing = these (N m, comma separated)",
    )
    args = ap.parse_args(argv)
    istar = _floats(map72_istar() if args.istar is None else args.istar)
    if len(istar) != len(DIRECTIONS):
        print(f"margin_check: --istar: 8 values (N s), got {len(istar)}", file=sys.stderr)
        return 2

    import jax

    jax.config.update("jax_enable_x64", os.environ.get("CAM_PUSH_PRECISION") != "float32")
    jax.config.update("jax_default_matmul_precision", "highest")

    from cam_push import _cache
    from cam_push._device import device_label
    from cam_push.studies import files as _files
    from cam_push.studies import provenance

    _cache.enable_compilation_cache()
    prov = provenance.record()  # the code as it is when the run starts
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.what == "monotone":
        summary = monotone(out, istar, args.margin)
    elif args.what == "boundary":
        dirs = _floats(args.boundary_directions)
        summary = boundary(out, args.margin, dirs, args.boundary_step, args.rounds)
    elif args.what == "smoothing":
        temps = _floats(args.temperatures)
        if not temps or min(temps) <= 0.0:
            print("margin_check: --temperatures: N m, numbers > 0", file=sys.stderr)
            return 2
        summary = smoothing(out, args.margin, temps)
    else:
        steps = _floats(args.steps)
        logic = _floats(args.logic_smoothing)
        if any(k <= 0.0 for k in logic):
            print("margin_check: --logic-smoothing: N m, numbers > 0", file=sys.stderr)
            return 2
        summary = gradients(
            out, args.margin, steps, _ints(args.pairs), _floats(args.rel_sigma), logic
        )
    summary |= {
        "command": " ".join(["python", "sweeps/margin_check.py", *(argv or sys.argv[1:])]),
        "device": device_label(),
        "dtype": str(jax.numpy.zeros(()).dtype),
        "provenance": prov,
    }
    name = f"{args.what}_{args.margin}.json"
    _files.write_json(out / name, summary)
    print(f"wrote {out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
