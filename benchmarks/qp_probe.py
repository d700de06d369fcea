"""Where the QP solver's GPU time goes: stage timings of the interior-point path and A/B runs
of its settings, each printed as one JSON line and written to ``--json``.

Parts (``--parts``, comma-separated):
  stages   ``vmap(solve_qp)``, ``solve_qp_batch``, its first pass alone and that pass's pieces
           (scaling, the fixed system, one and six interior-point steps, the polish with
           0 / 2 / 4 corrections, the step's m x m inverse beside an n x n one) and batched
           primitives (Gauss-Jordan inverse, LU factor + solves, matvecs), per size and batch;
  blocks   the unrolled Gauss-Jordan inverse with 1-4 pivots per pass (``IPMSettings.gj_block``),
           alone and inside ``solve_qp_batch`` (unrolled), with its accuracy against ``--refs``;
  refine   ``solve_qp_batch`` with 3 and 1 refinements of the first pass's polish solves
           (``BatchSettings.polish_refine_iter``), compiled once each and timed alternately
           twice;
  split    ``solve_qp_batch`` with and without its correction stage (``correction_size`` 0),
           over first passes of 6-8 steps and correction / tail trips of B/8 - B/64
           problems, compiled once each and timed in turn twice, with the first pass alone
           (its polish verified, no corrections), how many problems it leaves, and one
           correction trip alone (B/8 of them, 0 and 2 corrections);
  first    the first pass's steps in the dual or primal form (``BatchSettings.ipm_form``), its
           first polish solve by LU or through the IPM's Schur complement (m x m, or its n x n
           gathered active rows: ``schur_first_solve``, ``schur_rows``), the refinements of its
           steps' predictor / corrector solves and the trips of its correction stage and tail:
           the first pass alone and ``solve_qp_batch`` (``FIRSTS``, ``FIRST_BATCHES``;
           ``--sizes``, ``--first-batches``, ``--no-first-alone``).

Times are medians of ``--reps`` calls divided by the batch (us per QP or per matrix). The
problems are the benchmark's (``random_qp_batch(1000 + n, 512, n, m)``) tiled to the batch;
``--refs`` is the quadprog reference file of ``qp_bench.py --refs``. E.g.::

    python benchmarks/qp_probe.py --parts stages --batch 16384,65536 --json OUT/probe.json
    python benchmarks/qp_probe.py --parts blocks,refine --batch 65536 --refs .whl/qp_refs.npz
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import lu_factor, lu_solve

from benchmarks.qp_bench import tile
from cam_push import qp as Q
from cam_push.qp import (
    BatchSettings,
    IPMSettings,
    PolishSettings,
    QPSettings,
    ipm,
    linalg,
    polish,
    scaling,
)
from cam_push.qp import batch as qp_batch
from cam_push.qp.problems import random_qp_batch
from cam_push.studies import files as _files

SIZES = ((12, 24), (15, 30))


class Probe:
    def __init__(self, reps: int, path: str | None):
        self.reps, self.path, self.rows = reps, path, []

    def time(self, g, args) -> float:
        ts = []
        for _ in range(self.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(g(*args))
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    def row(self, **row):
        print(_files.dumps(row, indent=None), flush=True)
        self.rows.append(row)
        if self.path:  # after every row: a run cut short keeps what it measured
            with open(self.path, "w") as f:
                f.write(_files.dumps(self.rows, indent=1))

    def run(self, name, f, args, check=None):
        """Time ``jit(f)(*args)``; ``check(out)`` (a dict) adds fields to the row."""
        g = jax.jit(f)
        out = jax.block_until_ready(g(*args))
        B = jax.tree_util.tree_leaves(args)[0].shape[0]
        extra = {} if check is None else check(out)
        self.row(name=name, B=B, us_per=1e6 * self.time(g, args) / B, **extra)
        return out


def problems(n, m, B, dt):
    return tuple(jnp.asarray(a, dt) for a in tile(random_qp_batch(1000 + n, 512, n, m), B))


def accuracy(x, ref):
    x = np.asarray(x, np.float64)
    rr = ref[np.arange(x.shape[0]) % len(ref)]
    err = np.max(np.abs(x - rr), 1) / (1 + np.max(np.abs(rr), 1))
    return dict(pass_1e4=float(np.mean(err <= 1e-4)), max_err=float(err.max()))


def spd_batch(B, k, dt, seed=0):
    X = jax.random.normal(jax.random.PRNGKey(seed), (B, k, k), dt)
    return X @ jnp.swapaxes(X, 1, 2) + k * jnp.eye(k, dtype=dt)


IPM4 = QPSettings(method="ipm", polish=PolishSettings(active_set_iter=4))


def first_pass(s1: QPSettings, b: BatchSettings, verify: bool, *prob):
    """solve_qp_batch's first pass on one problem (settings ``s1``, stages ``b``)."""
    tol = s1.tolerances.cast(prob[0].dtype)
    return qp_batch.first_pass(*prob, s1, tol, b, verify)


def stages(pr: Probe, B, dt):
    s = IPM4
    un, block, near = s.unrolled(), s.ipm.gj_block, s.ipm.near_factor
    tol = s.tolerances.cast(dt)
    # solve_qp_batch's default first pass (its settings as solve_qp_batch derives them)
    fb = BatchSettings()
    s1 = qp_batch.first_pass_settings(s, fb, fb.corrections)
    for n, m in SIZES:
        prob = problems(n, m, B, dt)
        t = f"{n}x{m}"
        pr.run(f"{t} vmap solve_qp", jax.vmap(lambda *a: Q.solve_qp(*a, settings=s).x), prob)
        pr.run(f"{t} solve_qp_batch", lambda *a: Q.solve_qp_batch(*a, settings=s).x, prob)
        # solve_qp_batch's first pass alone, without a correction stage (correction_size=0)
        pr.run(
            f"{t} first pass",
            jax.vmap(lambda *a: first_pass(s1, fb, False, *a).primal.solution.x),
            prob,
        )
        sc = pr.run(
            f"{t} scale",
            jax.vmap(lambda P, q, A, l, u: scaling.scale_problem(0.5 * (P + P.T), q, A, l, u, s)),
            prob,
        )
        ks = pr.run(f"{t} ipm_system", jax.vmap(lambda sc: ipm.system(sc, un, block)), (sc,))
        st = pr.run(f"{t} ipm_init", jax.vmap(lambda sc: ipm.init(sc, tol, near)), (sc,))

        def steps(st, sc, ks, k):
            for _ in range(k):
                st = ipm.measure(ipm.step(st, sc, ks, s.ipm, un), sc, tol, near)
            return st

        pr.run(f"{t} 1 step", jax.vmap(lambda *a: steps(*a, 1)), (st, sc, ks))
        st6 = pr.run(f"{t} 6 steps", jax.vmap(lambda *a: steps(*a, 6)), (st, sc, ks))
        for c in (0, 2, 4):
            sa = QPSettings(method="ipm", polish=PolishSettings(active_set_iter=c))

            def polished(ist, sc, sa=sa):
                zi = jnp.clip(jnp.where(sc.free, sc.A @ ist.x, ist.w), sc.l, sc.u)
                return polish.polish_checked(ist.x, zi, ist.y, sc, sa, tol)

            pr.run(f"{t} polish, {c} corrections", jax.vmap(polished), (st6, sc))
        # the dual form's m x m inverse against the primal form's n x n one, on the same
        # scaled problems
        sig = jnp.abs(jax.random.normal(jax.random.PRNGKey(2), (B, m), dt)) + 0.1
        pr.run(
            f"{t} m x m inverse (G + D)",
            jax.vmap(lambda G, d: linalg.spd_inverse(G + jnp.diag(d), un, block)),
            (ks.G, sig),
        )
        pr.run(
            f"{t} n x n inverse (P + A' D^-1 A)",
            jax.vmap(lambda P, A, d: linalg.spd_inverse(P + A.T @ (d[:, None] * A), un, block)),
            (sc.P, sc.A, sig),
        )
        for k in (n, m, n + m):
            M = spd_batch(B, k, dt)
            b = M[:, 0]
            pr.run(
                f"k={k} gauss-jordan inverse",
                jax.vmap(lambda M: linalg.spd_inverse(M, un, block)),
                (M,),
            )
            pr.run(
                f"k={k} lu_factor + solve", jax.vmap(lambda M, b: lu_solve(lu_factor(M), b)), (M, b)
            )
            pr.run(
                f"k={k} lu_factor + 3 solves",
                jax.vmap(
                    lambda M, b: sum(lu_solve(f, b * i) for f in [lu_factor(M)] for i in range(3))
                ),
                (M, b),
            )
            pr.run(
                f"k={k} 6 matvecs",
                jax.vmap(lambda M, b: sum(M @ (b * i) for i in range(6))),
                (M, b),
            )


def blocks(pr: Probe, B, dt, refs):
    for k in (24, 30):
        M = spd_batch(B, k, dt, 1)
        for b in (1, 2, 3, 4):
            pr.run(
                f"k={k} gauss-jordan, {b} pivots per pass",
                jax.vmap(lambda M, b=b: linalg.spd_inverse(M, True, b)),
                (M,),
            )
    for n, m in SIZES:
        prob = problems(n, m, B, dt)
        for b in (1, 2, 3, 4):
            # unrolled: the blocks apply only there (the GPU default; forced on CPU)
            s = dataclasses.replace(IPM4, unroll=True, ipm=IPMSettings(gj_block=b))
            ref = refs[f"{n}x{m}"]
            pr.run(
                f"{n}x{m} solve_qp_batch, block {b}",
                lambda *a, s=s: Q.solve_qp_batch(*a, settings=s),
                prob,
                check=lambda sol, ref=ref: accuracy(sol.x, ref),
            )


def refine(pr: Probe, B, dt, refs):
    for n, m in SIZES:
        prob = problems(n, m, B, dt)
        compiled = {}
        for r in (3, 1):
            b = BatchSettings(polish_refine_iter=r)
            g = jax.jit(lambda *a, b=b: Q.solve_qp_batch(*a, settings=IPM4, batch=b))
            compiled[r] = (g, jax.block_until_ready(g(*prob)))
        for rep in range(2):
            for r, (g, sol) in compiled.items():
                pr.row(
                    name=f"{n}x{m} solve_qp_batch, first-pass refinements {r}",
                    B=B,
                    rep=rep,
                    us_per=1e6 * pr.time(g, prob) / B,
                    **accuracy(sol.x, refs[f"{n}x{m}"]),
                )


# (first_iter, B / correction_size (0: no correction stage), B / tail_size)
SPLITS = (
    (6, 0, 16),
    (6, 8, 16),
    (6, 16, 16),
    (7, 8, 16),
    (7, 16, 16),
    (8, 8, 16),
    (8, 16, 16),
    (7, 8, 32),
    (7, 16, 64),
)


def trip(pr: Probe, B, prob, s1, b, status, size):
    """One trip of the correction stage alone: ``ceil(B / 8)`` of the problems the first pass
    (settings ``s1``, stages ``b``) left, polished again from its iterate with 0 and 2
    corrections; us per problem of the trip and per problem of the whole batch."""
    C = -(-B // 8)
    left = np.flatnonzero(status != Q.SOLVED)
    if left.size == 0:
        return
    idx = jnp.asarray(left[np.arange(C) % left.size])
    full = jax.jit(jax.vmap(lambda *a: first_pass(s1, b, True, *a)))
    res = full(*prob)
    args = (
        *(v[idx] for v in prob),
        jax.tree_util.tree_map(lambda v: v[idx], res.iterate),
        res.primal.solution.iterations[idx],
    )
    tol = s1.tolerances.cast(prob[0].dtype)
    for c in (0, 2):
        s2 = dataclasses.replace(s1, polish=dataclasses.replace(s1.polish, active_set_iter=c))
        g = jax.jit(jax.vmap(lambda *a, s2=s2: qp_batch.correct(*a, s2, tol).solution.status))
        st2 = jax.block_until_ready(g(*args))
        t = pr.time(g, args)
        pr.row(
            name=f"{size} correction trip alone, B/8 problems, {c} corrections",
            B=B,
            trip=C,
            us_per=1e6 * t / C,
            us_per_batch_qp=1e6 * t / B,
            still_unverified=int(np.sum(np.asarray(st2) != Q.SOLVED)),
        )


def split(pr: Probe, B, dt, refs):
    s = IPM4
    for n, m in SIZES:
        prob = problems(n, m, B, dt)
        for k in (6, 7, 8):
            b = BatchSettings(ipm_steps=k)
            s1 = qp_batch.first_pass_settings(s, b, 0)
            f = jax.vmap(lambda *a, s1=s1, b=b: first_status(s1, b, *a))
            st = pr.run(
                f"{n}x{m} first pass alone, {k} steps, verified polish",
                f,
                prob,
                check=lambda st: dict(unverified=int(np.sum(np.asarray(st) != Q.SOLVED))),
            )
            if k == BatchSettings().ipm_steps:
                trip(pr, B, prob, s1, b, np.asarray(st), f"{n}x{m}")
        compiled = {}
        for k, cdiv, tdiv in SPLITS:
            cs = 0 if cdiv == 0 else -(-B // cdiv)
            b = BatchSettings(ipm_steps=k, correction_size=cs, tail_size=-(-B // tdiv))
            g = jax.jit(lambda *a, b=b: Q.solve_qp_batch(*a, settings=s, batch=b))
            t0 = time.perf_counter()
            sol = jax.block_until_ready(g(*prob))
            compiled[(k, cdiv, tdiv)] = (g, sol, time.perf_counter() - t0)
        for rep in range(2):
            for (k, cdiv, tdiv), entry in compiled.items():
                name = (
                    f"{n}x{m} solve_qp_batch, {k} steps, corrections "
                    + ("in the first pass" if cdiv == 0 else f"B/{cdiv}")
                    + f", tail B/{tdiv}"
                )
                batch_row(pr, name, B, prob, refs[f"{n}x{m}"], entry, rep)


def first_status(s1, b, *prob):
    """Status of solve_qp_batch's first pass (settings ``s1``, stages ``b``) on one problem:
    SOLVED where its polish is KKT-verified."""
    return first_pass(s1, b, True, *prob).primal.solution.status


# The first pass alone: (steps, form of the steps' Newton system, first polish solve ("lu",
# "schur": the m x m Schur system, "schur-n": its n active rows of largest score gathered,
# n x n), predictor refinements, corrector refinements)
FIRSTS = (
    (7, "primal", "schur-n", 0, 0),
    (7, "primal", "schur-n", 1, 1),
    (7, "primal", "schur", 1, 1),
    (8, "primal", "schur-n", 0, 0),
)
# solve_qp_batch: (steps, form, first solve, predictor, corrector refinements,
# B / correction_size, B / tail_size); the first row is BatchSettings' defaults.
FIRST_BATCHES = (
    (7, "primal", "schur-n", 0, 0, 6, 64),
    (7, "primal", "schur-n", 0, 0, 8, 64),
    (7, "primal", "schur-n", 0, 0, 6, 128),
    (8, "primal", "schur-n", 0, 0, 8, 64),
    (7, "primal", "schur", 1, 1, 8, 16),
)
SOLVES = ("lu", "schur", "schur-n")


def first_settings(k, form, solve, p, c, **sizes) -> BatchSettings:
    """The ``BatchSettings`` of a first pass of ``k`` steps in ``form``, its first polish
    solve ``solve`` (``SOLVES``) and ``p`` / ``c`` predictor / corrector refinements."""
    return BatchSettings(
        ipm_steps=k,
        ipm_form=form,
        schur_first_solve=solve != "lu",
        schur_rows="gathered" if solve == "schur-n" else "all",
        ipm_predictor_refine_iter=p,
        ipm_refine_iter=c,
        **sizes,
    )


def batch_row(pr: Probe, name, B, prob, ref, entry, rep):
    """One timed ``solve_qp_batch`` row: ``entry`` is (compiled function, its solution, compile
    seconds), ``ref`` the quadprog solutions."""
    g, sol, first_s = entry
    pr.row(
        name=name,
        B=B,
        rep=rep,
        us_per=1e6 * pr.time(g, prob) / B,
        first_s=first_s,
        unsolved=int(np.sum(np.asarray(sol.status) != Q.SOLVED)),
        it_mean=float(np.mean(np.asarray(sol.iterations))),
        **accuracy(sol.x, ref),
    )


def first_row(pr: Probe, B, size, prob, refs, key, entry, rep):
    """One timed row of part ``first``: configuration ``key``."""
    k, form, solve, p, c, cdiv, tdiv = key
    name = (
        f"{size} solve_qp_batch, {k} {form} steps, {solve} first solve, "
        f"refinements {p} / {c}, corrections B/{cdiv}, tail B/{tdiv}"
    )
    batch_row(pr, name, B, prob, refs[size], entry, rep)


def first(pr: Probe, B, dt, refs, sizes=SIZES, batches=FIRST_BATCHES, alone=True):
    """The first pass's choices: the form of its steps' Newton system (dual or primal), its
    first polish solve by LU or through the IPM's Schur complement (m x m or gathered n x n)
    and the refinements of its steps' predictor and corrector solves (``first_settings``).
    The first pass alone (``FIRSTS``; verified polish: time and how many problems it leaves),
    then ``solve_qp_batch`` in the configurations ``batches`` (default ``FIRST_BATCHES``), each
    timed once right after its compile (a run cut short keeps those rows) and once more in
    turn after all compiled. ``alone``: False skips the first-pass rows. The tail keeps the
    settings' (dual) form and 2 / 2 refinements."""
    s = IPM4
    for n, m in sizes:
        prob = problems(n, m, B, dt)
        for k, form, solve, p, c in FIRSTS if alone else ():
            b = first_settings(k, form, solve, p, c)
            s1 = qp_batch.first_pass_settings(s, b, 0)
            pr.run(
                f"{n}x{m} first pass alone, {k} {form} steps, {solve} first solve, "
                f"refinements {p} / {c}",
                jax.vmap(lambda *a, s1=s1, b=b: first_status(s1, b, *a)),
                prob,
                check=lambda st: dict(unverified=int(np.sum(np.asarray(st) != Q.SOLVED))),
            )
        compiled = {}
        for key in batches:
            k, form, solve, p, c, cdiv, tdiv = key
            b = first_settings(
                k, form, solve, p, c, correction_size=-(-B // cdiv), tail_size=-(-B // tdiv)
            )
            g = jax.jit(lambda *a, b=b: Q.solve_qp_batch(*a, settings=s, batch=b))
            t0 = time.perf_counter()
            sol = jax.block_until_ready(g(*prob))
            compiled[key] = (g, sol, time.perf_counter() - t0)
            first_row(pr, B, f"{n}x{m}", prob, refs, key, compiled[key], 0)
        for key, entry in compiled.items():
            first_row(pr, B, f"{n}x{m}", prob, refs, key, entry, 1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default="stages,blocks,refine,split,first")
    ap.add_argument("--batch", default="65536", help="comma-separated batch sizes")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument(
        "--refs",
        default=".whl/qp_refs.npz",
        help="quadprog references (blocks, refine, split)",
    )
    ap.add_argument("--json", default=None)
    ap.add_argument("--sizes", default=None, help="part first: e.g. 15x30 (default both)")
    ap.add_argument(
        "--first-batches",
        default=None,
        help="part first: configurations steps:dual|primal:lu|schur|schur-n:predictor:"
        "corrector:B/corr:B/tail, comma-separated (default FIRST_BATCHES)",
    )
    ap.add_argument("--no-first-alone", action="store_true", help="part first: no first-pass rows")
    a = ap.parse_args(argv)
    parts = a.parts.split(",")
    bad = sorted(set(parts) - {"stages", "blocks", "refine", "split", "first"})
    if bad:
        ap.error(f"--parts: unknown {bad}; allowed: stages, blocks, refine, split, first")
    try:
        batches = [int(b) for b in a.batch.split(",")]
    except ValueError:
        batches = [0]
    if min(batches) < 1:
        ap.error(f"--batch: comma-separated positive integers, got {a.batch!r}")
    if a.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dt = jnp.dtype(a.dtype)
    refs = None
    if {"blocks", "refine", "split", "first"} & set(parts):
        if not os.path.exists(a.refs):
            ap.error(f"--refs: no file {a.refs} (write it with qp_bench.py --refs)")
        refs = dict(np.load(a.refs))
    sizes, configs = SIZES, FIRST_BATCHES
    try:
        if a.sizes:
            sizes = tuple(tuple(int(v) for v in t.split("x")) for t in a.sizes.split(","))
        if a.first_batches:
            configs = []
            for spec in a.first_batches.split(","):
                k, form, solve, p, c, cdiv, tdiv = spec.split(":")
                if solve not in SOLVES or form not in Q.IPM_FORMS:
                    raise ValueError(spec)
                configs.append((int(k), form, solve, int(p), int(c), int(cdiv), int(tdiv)))
    except ValueError:
        ap.error(
            "--sizes NxM,...; --first-batches steps:dual|primal:lu|schur|schur-n:p:c:div:div,..."
        )
    pr = Probe(a.reps, a.json)
    for B in batches:
        if "stages" in parts:
            stages(pr, B, dt)
        if "blocks" in parts:
            blocks(pr, B, dt, refs)
        if "refine" in parts:
            refine(pr, B, dt, refs)
        if "split" in parts:
            split(pr, B, dt, refs)
        if "first" in parts:
            first(pr, B, dt, refs, sizes, configs, not a.no_first_alone)


if __name__ == "__main__":
    main()
