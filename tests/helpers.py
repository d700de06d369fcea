"""Helpers shared by the tests: the QP problem sets and reference checks (test_qp*.py,
test_golden.py, test_motion_opt.py), and ``load_script`` for the scripts under ``sweeps/``.

Random QPs in OSQP form (``l <= Ax <= u``, float64 numpy; the generator is the benchmark's,
``cam_push.qp.problems``), padded into fixed-shape buckets (free variables and free rows),
infeasible and unbounded variants, problems with a strictly complementary solution for finite
differences, and the comparisons with qpsolvers' references and between two compiled programs
of one solve.
"""

from __future__ import annotations

import jax
import numpy as np

from cam_push import qp
from cam_push.qp.problems import random_feasible_qp, random_qp_batch, to_qpsolvers

__all__ = [
    "BUCKETS",
    "F32_PASS",
    "F32_TOL",
    "POLISHED_RESIDUAL",
    "SAME_SOLVE_TOL",
    "assert_matches_reference",
    "assert_same_solve",
    "box_problems",
    "bucket_problems",
    "central_difference",
    "directions",
    "infeasible_batch",
    "load_script",
    "pad_qp",
    "random_feasible_qp",
    "random_qp_batch",
    "reference_solve",
    "rel_error",
    "row",
    "smooth_instances",
    "stack",
]

BUCKETS = ((12, 24), (40, 80))  # (n, m) padded shapes
F32_TOL = 5e-3  # documented float32 accuracy (docs/qp.md): rel. error bound on >= 97% of QPs
F32_PASS = 0.97

_batched_solve = jax.jit(jax.vmap(qp.solve_qp))
_single_solve = jax.jit(qp.solve_qp)


# ---------------------------------------------------------------------------------------------
# Problem sets
# ---------------------------------------------------------------------------------------------


def pad_qp(P, q, A, l, u, N, M):
    """Pad to (N, M): free variables (P = I, q = 0) and free rows (0 <= +-inf)."""
    n, m = q.size, l.size
    Pp = np.eye(N)
    Pp[:n, :n] = P
    qp_ = np.zeros(N)
    qp_[:n] = q
    Ap = np.zeros((M, N))
    Ap[:m, :n] = A
    lp = np.full(M, -np.inf)
    up = np.full(M, np.inf)
    lp[:m], up[:m] = l, u
    return Pp, qp_, Ap, lp, up


def stack(problems):
    """A list of problem tuples as one tuple of arrays with a leading batch axis."""
    return tuple(np.stack(v) for v in zip(*problems, strict=True))


def bucket_problems(seed, count, N, M, n_min):
    """``count`` random feasible QPs (n in n_min..N, m in n/2..2n) padded to (N, M); returns
    ``(problems, sizes)``."""
    rng = np.random.default_rng(seed)
    probs, sizes = [], []
    for _ in range(count):
        n = int(rng.integers(n_min, N + 1))
        m = int(rng.integers(n // 2, 2 * n + 1))
        probs.append(pad_qp(*random_feasible_qp(rng, n, m), N, M))
        sizes.append((n, m))
    return stack(probs), sizes


def infeasible_batch(seed, count, N=12, M=24):
    """Primal-infeasible (two contradicting rows) and dual-infeasible (a flat, unbounded
    direction) problems built from random feasible ones, padded to (N, M)."""
    rng = np.random.default_rng(seed)
    prim, dual = [], []
    for _ in range(count):
        n = int(rng.integers(6, N + 1))
        P, q, A, l, u = random_feasible_qp(rng, n, n)
        a = rng.standard_normal(n)
        A2 = np.vstack([A, a, a])
        lo = rng.uniform(1.0, 2.0)
        l2 = np.concatenate([l, [-np.inf, lo]])
        u2 = np.concatenate([u, [lo - rng.uniform(0.5, 1.0), np.inf]])
        prim.append(pad_qp(P, q, A2, l2, u2, N, M))
        # dual infeasible: P loses one direction d, no row restricts d, q'd < 0
        d = rng.standard_normal(n)
        d /= np.linalg.norm(d)
        Pd = (np.eye(n) - np.outer(d, d)) @ P @ (np.eye(n) - np.outer(d, d))
        Ad = A - np.outer(A @ d, d)  # rows orthogonal to d
        qd = q - (q @ d + 1.0) * d
        dual.append(pad_qp(Pd, qd, Ad, l, u, N, M))
    return stack(prim), stack(dual)


def box_problems(seed=21, count=40, n=12):
    """Box QPs ``lb <= x <= ub`` (P from random_feasible_qp, some bounds infinite)."""
    rng = np.random.default_rng(seed)
    P = np.stack([random_feasible_qp(rng, n, 1)[0] for _ in range(count)])
    q = 10.0 * rng.standard_normal((count, n))
    lb = -rng.uniform(0.1, 1.0, (count, n))
    ub = rng.uniform(0.1, 1.0, (count, n))
    lb[:, :2] = -np.inf
    ub[:, 2:4] = np.inf
    return P, q, lb, ub


def smooth_instances(count, n=10, m=16, seed=3, margin=1e-3):
    """Random QPs padded into the first bucket whose active set is strictly complementary by
    ``margin`` (safe for finite differences)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        P, q, A, l, u = pad_qp(*random_feasible_qp(rng, n, m, cond=1e2), *BUCKETS[0])
        s = _single_solve(P, q, A, l, u)
        y, Ax = np.asarray(s.y), A @ np.asarray(s.x)
        eq = l == u
        act = np.abs(y) > margin
        slack = np.minimum(Ax - l, u - Ax)
        if int(s.status) != qp.SOLVED or np.any(~act & ~eq & (slack < margin)):
            continue
        if act.sum() >= n - 1:  # keep some free directions so dx depends on everything
            continue
        out.append((P, q, A, l, u))
    return stack(out)


def directions(rng, P, q, A, l, u):
    """Random tangent directions of a problem batch: symmetric dP, finite bounds only,
    equalities kept equalities."""
    dP = rng.standard_normal(P.shape)
    dP = dP + np.swapaxes(dP, -1, -2)
    dq, dA, dl, du = (rng.standard_normal(v.shape) for v in (q, A, l, u))
    dl = np.where(np.isfinite(l), dl, 0.0)
    du = np.where(np.isfinite(u), du, 0.0)
    du = np.where(l == u, dl, du)  # keep equalities equalities
    return dP, dq, dA, dl, du


def central_difference(f, probs, dirs, h=1e-6):
    """``(f(probs + h dirs) - f(probs - h dirs)) / 2h``."""
    plus = f(*(p + h * d for p, d in zip(probs, dirs, strict=True)))
    minus = f(*(p - h * d for p, d in zip(probs, dirs, strict=True)))
    return (np.asarray(plus) - np.asarray(minus)) / (2 * h)


# ---------------------------------------------------------------------------------------------
# References
# ---------------------------------------------------------------------------------------------


def reference_solve(P, q, A, l, u, solver: str = "quadprog"):
    """Solve one problem with qpsolvers (returns x, or None if the solver failed)."""
    import qpsolvers

    return qpsolvers.solve_qp(*to_qpsolvers(P, q, A, l, u), solver=solver)


def rel_error(x, x_ref):
    """|x - x_ref|_inf / (1 + |x_ref|_inf) (the acceptance metric)."""
    x, x_ref = np.asarray(x, np.float64), np.asarray(x_ref, np.float64)
    return float(np.max(np.abs(x - x_ref)) / (1.0 + np.max(np.abs(x_ref))))


def assert_matches_reference(
    P,
    q,
    A,
    l,
    u,
    *,
    x=None,
    tol: float = 1e-4,
    min_pass_rate: float = 1.0,
    references: tuple[str, ...] = ("quadprog", "daqp"),
) -> dict:
    """Assert that solve_qp matches qpsolvers' references on one problem or a batch.

    Args:
      P: (n, n) or (B, n, n); q: (n,) or (B, n); A: (m, n) or (B, m, n); l, u: (m,) or (B, m).
      x: optional solutions (n,) / (B, n) to check instead of calling ``solve_qp`` (float64,
        default settings, ``jit(vmap)``).
      tol: bound on ``|x - x_ref|_inf / (1 + |x_ref|_inf)``.
      min_pass_rate: fraction of problems that must be within ``tol`` for each reference.
      references: qpsolvers solver names.

    Returns:
      ``{reference: per-problem relative errors (np.ndarray)}``.
    """
    P, q, A, l, u = (np.asarray(v, np.float64) for v in (P, q, A, l, u))
    single = q.ndim == 1
    if single:
        P, q, A, l, u = P[None], q[None], A[None], l[None], u[None]
        x = None if x is None else np.asarray(x)[None]
    if x is None:
        x = np.asarray(_batched_solve(P, q, A, l, u).x)
    out = {}
    for ref in references:
        errs = []
        for i in range(q.shape[0]):
            xr = reference_solve(P[i], q[i], A[i], l[i], u[i], solver=ref)
            assert xr is not None, f"{ref} failed on problem {i}"
            errs.append(rel_error(x[i], xr))
        errs = np.asarray(errs)
        rate = float(np.mean(errs <= tol))
        assert rate >= min_pass_rate, (
            f"{ref}: only {rate:.3f} of {errs.size} within {tol:g} "
            f"(worst {np.sort(errs)[-5:]}, indices {np.argsort(errs)[-5:]})"
        )
        out[ref] = errs
    return out


# Two compilations of one solve (jit against jit(vmap), another batch shape, unrolled inner
# loops, an ``active`` argument) run the same iterations with other rounding: fusion and
# summation order change each result by ~eps = 2.2e-16 relative, and the CPU's vector width
# changes it from one machine to the next. What that can change (``assert_same_solve``):
# * the exit: a residual that passes its test at a check by less than its round-off passes in
#   one program and not in the other, which moves the exit by one check: ``check_interval``
#   ADMM iterations, one interior-point iteration (``exit_slack``).
# * the solution: the polish solves the KKT system at the active set the last iterate points
#   to. Where it is accepted in both (status SOLVED, residuals <= POLISHED_RESIDUAL, asserted:
#   measured <= 6e-14 on bucket 0), both x solve the problem's KKT conditions (P is positive
#   definite: one solution) to that residual, so they lie within |K^-1| (r_a + r_b) of each
#   other: on bucket 0 cond(K) <= 1.2e3 and |K| ~ 10 (measured), <= 2.4e-10 at the bound, the
#   duals alike, z = Ax by |A| (~8) more. SAME_SOLVE_TOL (absolute; z: 10x) leaves 4x at the
#   bound. Where no polish was accepted (an infeasible problem's last iterate) only x is
#   compared, where both programs stopped at the same iteration, relative to 1 + |x|_inf:
#   the ADMM's x settles there while its duals grow without bound and amplify round-off
#   (measured: y 7e-8 apart, relative, at 8e3).
POLISHED_RESIDUAL = 1e-12
SAME_SOLVE_TOL = 1e-9


def row(sol: qp.QPSolution, i: int) -> qp.QPSolution:
    """Problem ``i`` of a batched solution."""
    return jax.tree.map(lambda v: v[i], sol)


def assert_same_solve(a: qp.QPSolution, b: qp.QPSolution, exit_slack: int) -> None:
    """``a``, ``b``: one problem or a batch of the same problems, solved by two compiled
    programs of the same solver settings: the same statuses, exits at most ``exit_slack``
    iterations apart, x, y, z within ``SAME_SOLVE_TOL`` where both are polished KKT points
    and, where not, x within ``SAME_SOLVE_TOL (1 + |x|_inf)`` if both stopped at the same
    iteration (see above)."""
    st_a, st_b = np.asarray(a.status), np.asarray(b.status)
    np.testing.assert_array_equal(st_a, st_b, err_msg="status")
    it_a, it_b = np.asarray(a.iterations), np.asarray(b.iterations)
    assert np.all(np.abs(it_a - it_b) <= exit_slack), (it_a, it_b)
    solved = st_a == qp.SOLVED
    for s in (a, b):
        r = np.maximum(np.asarray(s.primal_residual), np.asarray(s.dual_residual))
        assert np.all(r[solved] <= POLISHED_RESIDUAL), r[solved]
    same_exit = ~solved & (it_a == it_b)
    for name, scale in (("x", 1.0), ("y", 1.0), ("z", 10.0)):
        va, vb = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        err = np.abs(va - vb).max(axis=-1)
        size = 1.0 + np.maximum(np.abs(va), np.abs(vb)).max(axis=-1)
        tol = SAME_SOLVE_TOL * scale * np.where(solved, 1.0, size)
        bad = (solved | (same_exit & (name == "x"))) & (err > tol)
        assert not np.any(bad), (name, err, tol)


def load_script(name: str):
    """The module of ``sweeps/<name>.py`` (scripts outside the package, imported by path)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "sweeps" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
