"""QP solver benchmark: ``python benchmarks/qp_bench.py --batch 1,256 --json out.json``.

Throughput (QPs per second) of :func:`cam_push.qp.solve_qp` under ``jit(vmap)`` (and of
:func:`cam_push.qp.solve_qp_batch`, ``--our-entry``) for several batch sizes, of jaxopt's
``BoxOSQP`` on the same device at the same tolerance, and of qpsolvers' CPU solvers (daqp,
osqp, proxqp, quadprog) looping over the same problems; accuracy of each vs quadprog. The
problems are ``cam_push.qp.problems.random_qp_batch(1000 + n, ..., n, m)``. jaxopt and
qpsolvers are development dependencies (``pip install -e .[dev]``); without them their rows
are skipped (and without qpsolvers, accuracy needs ``--refs`` from a machine that has it).
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable, Sequence

# Run as a script (``python benchmarks/NAME.py``) or imported as ``benchmarks.NAME``: the
# repository root on the path, so that ``benchmarks`` and this checkout's ``cam_push`` import.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np

from cam_push.qp.problems import random_qp_batch, to_qpsolvers
from cam_push.studies import files as _files

DEFAULT_BATCHES = (1, 256, 4096, 16384)
DEFAULT_SIZES = ((12, 24), (15, 30))


# ---------------------------------------------------------------------------------------------
# Problems and references
# ---------------------------------------------------------------------------------------------


def reference_solve(P, q, A, l, u, solver: str = "quadprog", **kw):
    """Solve one problem with qpsolvers (returns x or None if the solver failed)."""
    import qpsolvers

    Pn, qn, G, h, A_eq, b_eq = to_qpsolvers(P, q, A, l, u)
    if solver in ("osqp", "proxqp"):
        kw = {"eps_abs": 1e-9, "eps_rel": 1e-9, **kw}
        if solver == "osqp":
            kw = {"max_iter": 100000, "polish": True, **kw}
    return qpsolvers.solve_qp(Pn, qn, G, h, A_eq, b_eq, solver=solver, **kw)


def rel_error(x, x_ref):
    """|x - x_ref|_inf / (1 + |x_ref|_inf) (the acceptance metric)."""
    x, x_ref = np.asarray(x, np.float64), np.asarray(x_ref, np.float64)
    return float(np.max(np.abs(x - x_ref)) / (1.0 + np.max(np.abs(x_ref))))


# ---------------------------------------------------------------------------------------------
# Benchmark
# ---------------------------------------------------------------------------------------------


def _time(fn: Callable[[], object], reps: int, budget_s: float) -> float:
    """Median wall time of ``fn`` (already compiled) over up to ``reps`` runs within a budget."""
    times = []
    t_end = time.perf_counter() + budget_s
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        if time.perf_counter() > t_end:
            break
    return float(np.median(times))


def _acc_stats(errs: Sequence[float]) -> dict:
    e = np.asarray(errs, np.float64)
    if e.size == 0:
        return {}
    return {
        "median": float(np.median(e)),
        "p99": float(np.quantile(e, 0.99)),
        "max": float(np.max(e)),
        "pass_1e-4": float(np.mean(e <= 1e-4)),
        "count": int(e.size),
    }


def tile(arrs, B):
    N = arrs[0].shape[0]
    idx = np.arange(B) % N
    return tuple(a[idx] for a in arrs)


def _timing_row(solver: str, dtype, B: int, t: float, t_first: float, x, refs) -> dict:
    """One result row: timings of a batch of ``B`` QPs and the accuracy of ``x`` vs ``refs``."""
    x = np.asarray(x, np.float64)
    k = min(B, len(refs))
    errs = [rel_error(x[i], refs[i]) for i in range(k) if refs[i] is not None]
    return {
        "solver": solver,
        "dtype": str(np.dtype(dtype)),
        "batch": B,
        "seconds_per_batch": t,
        "qps_per_s": B / t,
        "us_per_qp": 1e6 * t / B,
        "first_call_s": t_first,
        "accuracy": _acc_stats(errs),
    }


def _row_settings(options: dict):
    """The ``QPSettings`` of one row's options (the command line's names: ``eps_abs``,
    ``eps_rel``, ``polish_active_set_iter``, ``method``, ``unroll``, ``ipm_max_iter``,
    ``ipm_polish_after``; absent ones keep the defaults)."""
    import dataclasses

    from cam_push import qp

    ipm = qp.IPMSettings()
    if "ipm_max_iter" in options:
        ipm = dataclasses.replace(ipm, max_iter=options["ipm_max_iter"])
    if "ipm_polish_after" in options:
        ipm = dataclasses.replace(ipm, polish_after=options["ipm_polish_after"])
    tol = qp.Tolerances()
    if "eps_abs" in options or "eps_rel" in options:
        tol = qp.Tolerances(
            eps_abs=options.get("eps_abs", tol.eps_abs), eps_rel=options.get("eps_rel", tol.eps_rel)
        )
    return qp.QPSettings(
        method=options.get("method", "admm"),
        tolerances=tol,
        ipm=ipm,
        polish=qp.PolishSettings(active_set_iter=options.get("polish_active_set_iter", 0)),
        unroll=options.get("unroll"),
    )


def _bench_ours(
    probs, batches, dtype, refs, reps, budget, log, label_tol=None, entry=None, **options
):
    """Our solver's rows; the name carries ``eps=...`` when ``eps_abs`` is not ``label_tol``.
    ``entry``: None for ``jit(vmap(solve_qp))``, or ``(first_iter, first_corrections)`` for
    ``jit(solve_qp_batch)`` with that first pass. ``options``: see :func:`_row_settings`."""
    import jax
    import jax.numpy as jnp

    from cam_push.qp import BatchSettings, solve_qp, solve_qp_batch

    settings = _row_settings(options)
    if entry is None:
        f = jax.jit(jax.vmap(lambda P, q, A, l, u: solve_qp(P, q, A, l, u, settings=settings)))
    else:
        fi, fc = entry
        first = BatchSettings(ipm_steps=fi, admm_iter=fi, corrections=fc)
        f = jax.jit(
            lambda P, q, A, l, u: solve_qp_batch(P, q, A, l, u, settings=settings, batch=first)
        )
    out = []
    for B in batches:
        args = tuple(jnp.asarray(a, dtype) for a in tile(probs, B))
        t0 = time.perf_counter()
        sol = jax.block_until_ready(f(*args))
        t_first = time.perf_counter() - t0
        t = _time(lambda args=args: jax.block_until_ready(f(*args)), reps, budget)
        eps = options.get("eps_abs")
        name = "cam_push.solve_qp" if entry is None else "cam_push.solve_qp_batch"
        if entry is not None:
            name += f" first={entry[0]} corr={entry[1]}"
        name += f" eps={eps:g}" if eps not in (None, label_tol) else ""
        k = options.get("polish_active_set_iter", 0)
        name += f" as={k}" if k else ""
        method = options.get("method", "admm")
        name += f" {method}" if method != "admm" else ""
        unroll = settings.unrolled()
        name += " unrolled" if unroll else ""
        ipm_cap = options.get("ipm_max_iter")
        name += f" ipm_max_iter={ipm_cap}" if ipm_cap is not None else ""
        if "ipm_polish_after" in options:
            name += f" polish_after={options['ipm_polish_after']}"
        row = _timing_row(name, dtype, B, t, t_first, sol.x, refs)
        row.update(
            entry="vmap" if entry is None else "batch",
            first_iter=None if entry is None else entry[0],
            first_corrections=None if entry is None else entry[1],
            eps=eps,
            method=method,
            polish_active_set_iter=k,
            unroll=unroll,
            ipm_max_iter=settings.ipm.max_iter if method == "ipm" else None,
            ipm_polish_after=settings.ipm.polish_after if method == "ipm" else None,
            iterations_mean=float(np.mean(np.asarray(sol.iterations))),
            iterations_max=int(np.max(np.asarray(sol.iterations))),
            solved_fraction=float(np.mean(np.asarray(sol.status) == 0)),
        )
        log(row)
        out.append(row)
    return out


def _bench_jaxopt(probs, batches, dtype, refs, reps, budget, log, tol, max_seconds, variants):
    import jax
    import jax.numpy as jnp

    try:
        from jaxopt import BoxOSQP
    except ImportError:
        log({"solver": "jaxopt.BoxOSQP", "skipped": "jaxopt not installed"})
        return []
    out = []
    for eq_qp_solve in variants:
        solver = BoxOSQP(tol=tol, maxiter=4000, eq_qp_solve=eq_qp_solve, jit=True)

        def one(P, q, A, l, u, solver=solver):
            return solver.run(
                params_obj=(P, q), params_eq=A, params_ineq=(jnp.maximum(l, -1e20), u)
            ).params.primal[0]

        f = jax.jit(jax.vmap(one))
        for B in batches:
            args = tuple(jnp.asarray(a, dtype) for a in tile(probs, B))
            t0 = time.perf_counter()
            try:
                x = jax.block_until_ready(f(*args))
            except Exception as e:  # e.g. BoxOSQP's float32 cond dtype mismatch under x64
                log(
                    {
                        "solver": f"jaxopt.BoxOSQP(eq_qp_solve={eq_qp_solve!r})",
                        "batch": B,
                        "dtype": str(jnp.dtype(dtype)),
                        "skipped": f"{type(e).__name__}: {e}"[:200],
                    }
                )
                break
            t_first = time.perf_counter() - t0
            t = _time(lambda args=args, f=f: jax.block_until_ready(f(*args)), reps, budget)
            name = f"jaxopt.BoxOSQP(eq_qp_solve={eq_qp_solve!r}, tol={tol:g})"
            row = _timing_row(name, dtype, B, t, t_first, x, refs)
            log(row)
            out.append(row)
            if t > max_seconds:  # larger batches would only take longer
                break
    return out


def _bench_cpu_solvers(probs, count, refs, log):
    try:
        import qpsolvers
    except ImportError:
        log({"solver": "qpsolvers", "skipped": "qpsolvers not installed"})
        return []
    out = []
    for name in ("daqp", "osqp", "proxqp", "quadprog"):
        if name not in qpsolvers.available_solvers:
            log({"solver": f"qpsolvers.{name}", "skipped": "not installed"})
            continue
        kw = {}
        if name == "osqp":
            kw = {"eps_abs": 1e-6, "eps_rel": 1e-6, "polish": True}
        elif name == "proxqp":
            kw = {"eps_abs": 1e-9}
        conv = [to_qpsolvers(*(a[i] for a in probs)) for i in range(count)]
        xs = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # osqp's dense -> csc conversion notices
            t0 = time.perf_counter()
            for c in conv:
                xs.append(qpsolvers.solve_qp(*c, solver=name, **kw))
            t = (time.perf_counter() - t0) / count
        errs = [
            rel_error(x, r) if x is not None else np.inf
            for x, r in zip(xs, refs[:count], strict=True)
            if r is not None
        ]
        row = {
            "solver": f"qpsolvers.{name}",
            "dtype": "float64",
            "batch": 1,
            "loop_count": count,
            "seconds_per_batch": t,
            "qps_per_s": 1.0 / t,
            "us_per_qp": 1e6 * t,
            "accuracy": _acc_stats(errs),
        }
        log(row)
        out.append(row)
    return out


def _usage_error(msg: str) -> int:
    """One-line error on stderr, exit status 2 (as the other benchmarks)."""
    print(f"qp_bench.py: error: {msg}", file=sys.stderr, flush=True)
    return 2


def _parse_batches(values: list[str] | None) -> list[int]:
    if not values:
        return list(DEFAULT_BATCHES)
    out = []
    for v in values:
        out += [int(s) for s in v.split(",") if s.strip()]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="qp_bench.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", action="append", help="batch size(s); repeatable or comma list")
    p.add_argument("--json", metavar="OUT", help="write all results to this JSON file")
    p.add_argument("--quick", action="store_true", help="small batches and few repetitions")
    p.add_argument("--dtype", default="float64", help="comma list of float32,float64")
    p.add_argument("--sizes", default=",".join(f"{n}x{m}" for n, m in DEFAULT_SIZES))
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--budget", type=float, default=10.0, help="seconds of timing per row")
    p.add_argument("--tol", type=float, default=1e-6, help="eps_abs = eps_rel for all solvers")
    p.add_argument(
        "--our-tols",
        default=None,
        help="comma list of eps_abs = eps_rel for our solver's rows (default: --tol); looser"
        " ones measure our throughput at jaxopt's accuracy (the polish restores most digits)",
    )
    p.add_argument(
        "--our-active-set-iter",
        type=int,
        default=0,
        help="PolishSettings.active_set_iter of our solver's rows (0: the default single polish)",
    )
    p.add_argument(
        "--our-methods",
        default="admm",
        help="comma list of QPSettings.method values for our solver's rows (admm, ipm)",
    )
    p.add_argument(
        "--our-unroll",
        default="auto",
        help="comma list of auto / 0 / 1: our solver's rows with QPSettings.unroll None (its "
        "default: unrolled on a GPU only) / off / on (the fixed-count inner loops as "
        "straight-line code)",
    )
    p.add_argument(
        "--our-ipm-max-iter",
        default=None,
        help="comma list of IPMSettings.max_iter values for our IPM rows (default: the "
        "solver's); under vmap the IPM's batch runs as long as its slowest problem, a lower "
        "cap hands the few slow ones to the polish and the ADMM",
    )
    p.add_argument(
        "--our-ipm-polish-after",
        default=None,
        help="comma list of IPMSettings.polish_after values for our IPM rows: integers >= 1,"
        " or none (one phase to convergence); default: the solver's",
    )
    p.add_argument(
        "--our-entry",
        default="vmap",
        help="comma list of our solver's entry points: vmap (jit(vmap(solve_qp))), batch "
        "(jit(solve_qp_batch), its default first pass) or batch:F:C (first pass of F "
        "iterations and C active-set corrections); e.g. vmap,batch:6:2,batch:5:2",
    )
    p.add_argument("--no-jaxopt", action="store_true")
    p.add_argument("--jaxopt-variants", default="lu,cg", help="BoxOSQP eq_qp_solve values")
    p.add_argument(
        "--refs",
        metavar="NPZ",
        help="quadprog reference solutions: loaded if the file exists, else computed and saved"
        " (lets a machine without qpsolvers report accuracy)",
    )
    p.add_argument("--no-cpu-solvers", action="store_true")
    p.add_argument("--cpu-count", type=int, default=500, help="problems per CPU-solver loop")
    p.add_argument("--ref-count", type=int, default=512, help="problems checked vs quadprog")
    p.add_argument(
        "--jaxopt-max-seconds",
        type=float,
        default=20.0,
        help="stop growing jaxopt's batch once one call takes longer",
    )
    args = p.parse_args(argv)

    import jax

    from cam_push._cache import enable_compilation_cache

    if "float64" in args.dtype:
        jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()

    try:
        batches = _parse_batches(args.batch)
    except ValueError:
        return _usage_error(f"--batch: positive integers, got {args.batch!r}")
    if not batches or min(batches) < 1:
        return _usage_error(f"--batch: positive integers, got {args.batch!r}")
    reps, budget = args.reps, args.budget
    if args.quick:
        batches = [b for b in batches if b <= 256] or [min(batches)]
        reps, budget = 3, 2.0
        args.cpu_count = min(args.cpu_count, 50)
        args.ref_count = min(args.ref_count, 64)
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    try:
        our_tols = [float(v) for v in (args.our_tols or str(args.tol)).split(",") if v.strip()]
    except ValueError:
        return _usage_error(f"--our-tols: comma list of positive numbers, got {args.our_tols!r}")
    from cam_push.qp import METHODS, BatchSettings

    methods = [v.strip() for v in args.our_methods.split(",") if v.strip()]
    if not methods or any(v not in METHODS for v in methods):
        return _usage_error(
            f"--our-methods: comma list of {', '.join(METHODS)}, got {args.our_methods!r}"
        )
    if args.our_active_set_iter < 0:
        return _usage_error(
            f"--our-active-set-iter: an integer >= 0, got {args.our_active_set_iter}"
        )
    if not our_tols or min(our_tols) <= 0:
        return _usage_error(f"--our-tols: comma list of positive numbers, got {args.our_tols!r}")
    unrolls = [v.strip() for v in args.our_unroll.split(",") if v.strip()]
    if not unrolls or any(v not in ("auto", "0", "1") for v in unrolls):
        return _usage_error(f"--our-unroll: comma list of auto, 0, 1, got {args.our_unroll!r}")
    ipm_caps: list[int | None] = [None]
    if args.our_ipm_max_iter is not None:
        try:
            ipm_caps = [int(v) for v in args.our_ipm_max_iter.split(",") if v.strip()]
        except ValueError:
            ipm_caps = []
        if not ipm_caps or min(ipm_caps) < 1:
            return _usage_error(
                f"--our-ipm-max-iter: comma list of integers >= 1, got {args.our_ipm_max_iter!r}"
            )
    polish_afters: list[dict] = [{}]  # {}: the solver's default
    if args.our_ipm_polish_after is not None:
        try:
            polish_afters = [
                {"ipm_polish_after": None if v.strip() == "none" else int(v)}
                for v in args.our_ipm_polish_after.split(",")
                if v.strip()
            ]
        except ValueError:
            polish_afters = []
        if not polish_afters or any(
            d["ipm_polish_after"] is not None and d["ipm_polish_after"] < 1 for d in polish_afters
        ):
            return _usage_error(
                "--our-ipm-polish-after: comma list of integers >= 1 or none, got "
                f"{args.our_ipm_polish_after!r}"
            )
    entries: list[tuple[int, int] | None] = []
    for v in (v.strip() for v in args.our_entry.split(",")):
        if v == "vmap":
            entries.append(None)
        elif v == "batch":
            first = BatchSettings()  # solve_qp_batch's defaults for "ipm"
            entries.append((first.ipm_steps, first.corrections))
        else:
            parts = v.split(":")
            try:
                fi, fc = int(parts[1]), int(parts[2])
                ok = parts[0] == "batch" and len(parts) == 3 and fi >= 1 and fc >= 0
            except (IndexError, ValueError):
                ok = False
            if not ok:
                return _usage_error(
                    "--our-entry: comma list of vmap, batch, batch:F:C (F >= 1, C >= 0), got "
                    f"{args.our_entry!r}"
                )
            entries.append((fi, fc))
    dtypes = [d.strip() for d in args.dtype.split(",") if d.strip()]
    dev = jax.devices()[0]
    results = {
        "device": {"platform": dev.platform, "kind": dev.device_kind, "count": jax.device_count()},
        "host": platform.node(),
        "jax": jax.__version__,
        "tol": args.tol,
        "runs": [],
    }

    def log(row):
        row = {"n": cur[0], "m": cur[1], **row}
        results["runs"].append(row)
        if args.json:  # incremental, so a run cut short keeps what it measured
            with open(args.json, "w") as fh:
                fh.write(_files.dumps(results, indent=1))
        acc = row.get("accuracy", {})
        print(
            f"{row['n']:3d}x{row['m']:<3d} {row.get('solver', ''):50s} {row.get('dtype', ''):8s} "
            f"B={row.get('batch', '-')!s:>6} {row.get('qps_per_s', float('nan')):12.0f} QP/s "
            f"{row.get('us_per_qp', float('nan')):10.3f} us/QP  "
            f"err med {acc.get('median', float('nan')):.1e} max {acc.get('max', float('nan')):.1e}"
            f" pass {acc.get('pass_1e-4', float('nan')):.3f}"
            + (f"  [{row['skipped']}]" if "skipped" in row else ""),
            flush=True,
        )

    for n, m in sizes:
        cur = (n, m)
        n_probs = max(max(batches), args.ref_count, args.cpu_count)
        n_probs = min(n_probs, 4096)  # larger batches tile these
        probs = random_qp_batch(1000 + n, n_probs, n, m)
        k_ref = min(max(args.ref_count, args.cpu_count), n_probs)
        key = f"{n}x{m}"
        stored = {}
        if args.refs and os.path.exists(args.refs):
            stored = dict(np.load(args.refs))
        if key in stored and len(stored[key]) >= k_ref:
            refs = list(stored[key][:k_ref])
        else:
            try:
                refs = [reference_solve(*(a[i] for a in probs)) for i in range(k_ref)]
            except ImportError:
                refs = []
            if args.refs and refs and all(r is not None for r in refs):
                stored[key] = np.stack(refs)
                np.savez(args.refs, **stored)
        for dt in dtypes:
            common = (probs, batches, dt, refs, reps, budget, log)  # both benches' first args
            for method in methods:
                for tol in our_tols:
                    for unroll in unrolls:
                        for cap, after, entry in itertools.product(
                            ipm_caps if method == "ipm" else [None],
                            polish_afters if method == "ipm" else [{}],
                            entries,
                        ):
                            _bench_ours(
                                *common,
                                label_tol=args.tol,
                                entry=entry,
                                eps_abs=tol,
                                eps_rel=tol,
                                polish_active_set_iter=args.our_active_set_iter,
                                method=method,
                                unroll={"auto": None, "0": False, "1": True}[unroll],
                                **({} if cap is None else {"ipm_max_iter": cap}),
                                **after,
                            )
            if not args.no_jaxopt:
                _bench_jaxopt(
                    *common,
                    args.tol,
                    args.jaxopt_max_seconds,
                    args.jaxopt_variants.split(","),
                )
        if not args.no_cpu_solvers:
            _bench_cpu_solvers(probs, min(args.cpu_count, len(refs)), refs, log)

    if args.json:
        with open(args.json, "w") as fh:
            fh.write(_files.dumps(results, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
