"""Tests of the batched differentiable QP solver (cam_push.qp).

Random problems of different (n, m) are padded into two fixed-shape buckets so each compiled
function is built once and vmapped over all instances. ``assert_matches_reference`` is meant to be
reused by other tests (e.g. on the controller's wrench-distribution / motion-optimization QPs):
``from test_qp import assert_matches_reference``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cam_push._bench_qp import random_feasible_qp, reference_solve, rel_error
from cam_push.qp import (
    DUAL_INFEASIBLE,
    PRIMAL_INFEASIBLE,
    SKIPPED,
    SOLVED,
    QPSettings,
    QPSolution,
    solve_box_qp,
    solve_qp,
)

BUCKETS = ((12, 24), (40, 80))  # (n, m) padded shapes
F32_TOL = 5e-3  # documented float32 accuracy (docs/qp.md): rel. error bound on >= 97% of QPs
F32_PASS = 0.97


# ---------------------------------------------------------------------------------------------
# Reusable helper
# ---------------------------------------------------------------------------------------------

_batched_solve = jax.jit(jax.vmap(solve_qp))
_single_solve = jax.jit(solve_qp)


def _xy(*a):
    s = solve_qp(*a)
    return s.x, s.y


_batched_xy = jax.vmap(_xy)
# Shared compiled derivative functions (one compile each for the (12, 24) bucket).
_batched_jvp = jax.jit(lambda p, d: jax.jvp(_batched_xy, p, d))
_batched_grad = jax.jit(
    jax.grad(lambda w, *a: jnp.sum(w * _batched_xy(*a)[0]), argnums=(1, 2, 3, 4, 5))
)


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
#   bound (measured: 0, the programs happened to round alike). Where no polish was accepted
#   (an infeasible problem's last iterate) only x is compared, where both programs stopped at
#   the same iteration, relative to 1 + |x|_inf: the ADMM's x settles there while its duals
#   grow without bound and amplify round-off (measured: y 7e-8 apart, relative, at 8e3).
POLISHED_RESIDUAL = 1e-12
SAME_SOLVE_TOL = 1e-9


def _row(sol: QPSolution, i: int) -> QPSolution:
    """Problem ``i`` of a batched solution."""
    return jax.tree.map(lambda v: v[i], sol)


def assert_same_solve(a: QPSolution, b: QPSolution, exit_slack: int) -> None:
    """``a``, ``b``: one problem or a batch of the same problems, solved by two compiled
    programs of the same solver settings: the same statuses, exits at most ``exit_slack``
    iterations apart, x, y, z within ``SAME_SOLVE_TOL`` where both are polished KKT points
    and, where not, x within ``SAME_SOLVE_TOL (1 + |x|_inf)`` if both stopped at the same
    iteration (see above)."""
    st_a, st_b = np.asarray(a.status), np.asarray(b.status)
    np.testing.assert_array_equal(st_a, st_b, err_msg="status")
    it_a, it_b = np.asarray(a.iterations), np.asarray(b.iterations)
    assert np.all(np.abs(it_a - it_b) <= exit_slack), (it_a, it_b)
    solved = st_a == SOLVED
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


# ---------------------------------------------------------------------------------------------
# Problem sets
# ---------------------------------------------------------------------------------------------


def pad_qp(P, q, A, l, u, N, M):
    """Pad to (N, M): free variables (P = I, q = 0) and free rows (0 <= +-inf)."""
    n, m = q.size, l.size
    Pp = np.eye(N)
    Pp[:n, :n] = P
    qp = np.zeros(N)
    qp[:n] = q
    Ap = np.zeros((M, N))
    Ap[:m, :n] = A
    lp = np.full(M, -np.inf)
    up = np.full(M, np.inf)
    lp[:m], up[:m] = l, u
    return Pp, qp, Ap, lp, up


def _bucket_problems(seed, count, N, M, n_min):
    rng = np.random.default_rng(seed)
    probs, sizes = [], []
    for _ in range(count):
        n = int(rng.integers(n_min, N + 1))
        m = int(rng.integers(n // 2, 2 * n + 1))
        probs.append(pad_qp(*random_feasible_qp(rng, n, m), N, M))
        sizes.append((n, m))
    return tuple(np.stack(v) for v in zip(*probs, strict=True)), sizes


@pytest.fixture(scope="module")
def random_sets():
    """>= 200 random QPs (n 6..40, m up to 2n) in two padded buckets, with float64 solutions."""
    sets = []
    for (N, M), (seed, count, n_min) in zip(BUCKETS, ((1, 120, 6), (2, 100, 13)), strict=True):
        probs, sizes = _bucket_problems(seed, count, N, M, n_min)
        sol = _batched_solve(*probs)
        sets.append((probs, sizes, sol))
    return sets


# ---------------------------------------------------------------------------------------------
# Accuracy
# ---------------------------------------------------------------------------------------------


def test_problem_set_covers_the_spec(random_sets):
    sizes = [s for _, ss, _ in random_sets for s in ss]
    assert len(sizes) >= 200
    ns = [n for n, _ in sizes]
    assert min(ns) == 6 and max(ns) == 40
    assert max(m / n for n, m in sizes) == 2.0
    for probs, _, _ in random_sets:
        _, _, _, l, u = probs
        fin = np.isfinite(l) & np.isfinite(u)
        assert np.any(fin & (l == u)), "equality rows"
        assert np.any(np.isfinite(l) ^ np.isfinite(u)), "one-sided rows"


def test_float64_matches_quadprog_and_daqp(random_sets):
    worst = []
    for probs, _, sol in random_sets:
        assert np.all(np.isfinite(np.asarray(sol.x)))
        errs = assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.99)
        worst.append(max(e.max() for e in errs.values()))
        assert np.mean(np.asarray(sol.status) == SOLVED) >= 0.99
        # residuals reported are those of the returned point
        P, q, A, _, _ = probs
        x, y = np.asarray(sol.x), np.asarray(sol.y)
        dual = np.einsum("bij,bj->bi", P, x) + q + np.einsum("bji,bj->bi", A, y)
        np.testing.assert_allclose(
            np.abs(dual).max(axis=1), np.asarray(sol.dual_residual), rtol=1e-3, atol=1e-9
        )
    print("worst rel. error per bucket:", worst)


def test_helper_detects_wrong_solutions(random_sets):
    probs, _, sol = random_sets[0]
    P, q, A, l, u = (a[:3] for a in probs)
    x = np.asarray(sol.x[:3]) + 1e-2
    with pytest.raises(AssertionError):
        assert_matches_reference(P, q, A, l, u, x=x, references=("quadprog",))


def test_single_problem_and_batched_agree(random_sets):
    probs, _, sol = random_sets[0]
    f = _single_solve
    for i in (0, 7, 31):
        s = f(*(a[i] for a in probs))
        assert_same_solve(s, _row(sol, i), QPSettings().check_interval)


def test_without_polish_admm_alone_is_accurate(random_sets):
    probs, _, _ = random_sets[0]
    sol = jax.jit(jax.vmap(lambda *a: solve_qp(*a, polish=False)))(*probs)
    assert np.mean(np.asarray(sol.status) == SOLVED) >= 0.99
    assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.99, references=("daqp",))


def test_float32_accuracy(random_sets):
    probs, _, _ = random_sets[0]
    f32 = tuple(jnp.asarray(a, jnp.float32) for a in probs)
    sol = _batched_solve(*f32)
    assert sol.x.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(sol.x)))
    errs = assert_matches_reference(
        *probs, x=np.asarray(sol.x), tol=F32_TOL, min_pass_rate=F32_PASS, references=("quadprog",)
    )
    med, p99 = np.quantile(errs["quadprog"], [0.5, 0.99])
    print(f"float32 rel. error: median {med:.1e} p99 {p99:.1e}")


@pytest.mark.parametrize("linear_solver", ["inverse_refined", "cholesky"])
def test_linear_solvers_match_quadprog(random_sets, linear_solver):
    """The ADMM's other KKT solves (``QPSettings.linear_solver``) are as accurate as the
    default inverse: float64 to 1e-4 on >= 99 %, float32 to the documented bound."""
    probs, _, ref = random_sets[0]
    f = jax.jit(jax.vmap(lambda *a: solve_qp(*a, linear_solver=linear_solver)))
    sol = f(*probs)
    assert np.mean(np.asarray(sol.status) == SOLVED) >= 0.99
    assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.99)
    # same problems, same tolerance: at most as many iterations as the inverse plus one chunk
    assert np.mean(np.asarray(sol.iterations)) <= np.mean(np.asarray(ref.iterations)) + 25
    sol = f(*(jnp.asarray(a, jnp.float32) for a in probs))
    assert sol.x.dtype == jnp.float32
    assert_matches_reference(
        *probs, x=np.asarray(sol.x), tol=F32_TOL, min_pass_rate=F32_PASS, references=("quadprog",)
    )


def test_polish_active_set_iter_recovers_loose_admm(random_sets):
    """ADMM at eps 1e-3 stops early; OSQP's active-set guess is then often a row or two off
    (mostly the optimal set plus nearly active rows: a singular KKT system), and the polish
    alone is rejected. The single-row corrections recover the exact solution."""
    loose = {"eps_abs": 1e-3, "eps_rel": 1e-3}
    probs, _, _ = random_sets[1]  # (40, 80) bucket: n 13..40

    def solve(k, dtype=jnp.float64, probs=probs):
        f = jax.jit(jax.vmap(lambda *a: solve_qp(*a, polish_active_set_iter=k, **loose)))
        sol = f(*(jnp.asarray(a, dtype) for a in probs))
        assert np.all(np.isfinite(np.asarray(sol.x))) and np.all(np.isfinite(np.asarray(sol.y)))
        return sol

    rates, sols = {}, {}
    for k in (0, 8):
        sols[k] = sol = solve(k)
        errs = assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.0)
        rates[k] = min(float(np.mean(e <= 1e-4)) for e in errs.values())
    print("pass rate at eps 1e-3, polish_active_set_iter 0 / 8:", rates)
    assert rates[8] >= 0.96 and rates[8] > rates[0]
    # post-processing only: the same ADMM run (in another compiled program: its exit may move
    # by one check, see assert_same_solve), and the residuals reported are the returned point's
    it0, it8 = np.asarray(sols[0].iterations), np.asarray(sol.iterations)
    assert np.all(np.abs(it0 - it8) <= QPSettings().check_interval)
    P, q, A, _, _ = probs
    x, y = np.asarray(sol.x), np.asarray(sol.y)
    dual = np.einsum("bij,bj->bi", P, x) + q + np.einsum("bji,bj->bi", A, y)
    np.testing.assert_allclose(
        np.abs(dual).max(axis=1), np.asarray(sol.dual_residual), rtol=1e-3, atol=1e-9
    )
    # float32 too (small bucket)
    probs32, _, _ = random_sets[0]
    sol = solve(8, jnp.float32, probs32)
    assert_matches_reference(
        *probs32, x=np.asarray(sol.x), min_pass_rate=0.96, references=("quadprog",)
    )


def test_unconstrained_and_no_rows():
    rng = np.random.default_rng(5)
    P, q, _, _, _ = random_feasible_qp(rng, 12, 4)
    x_ref = -np.linalg.solve(P, q)
    s = _single_solve(*pad_qp(P, q, np.zeros((0, 12)), np.zeros(0), np.zeros(0), 12, 24))
    np.testing.assert_allclose(np.asarray(s.x), x_ref, atol=1e-8)
    assert int(s.status) == SOLVED
    s = jax.jit(solve_qp)(P, q, np.zeros((0, 12)), np.zeros(0), np.zeros(0))
    np.testing.assert_allclose(np.asarray(s.x), x_ref, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# Infeasible / unbounded
# ---------------------------------------------------------------------------------------------


def _infeasible_batch(seed, count, N=12, M=24):
    """Primal-infeasible (two contradicting rows) and dual-infeasible (a flat, unbounded
    direction) problems built from random feasible ones."""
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
    stack = lambda ps: tuple(np.stack(v) for v in zip(*ps, strict=True))  # noqa: E731
    return stack(prim), stack(dual)


def test_infeasible_and_unbounded_are_flagged():
    prim, dual = _infeasible_batch(11, 16)
    sp = _batched_solve(*prim)
    sd = _batched_solve(*dual)
    assert np.all(np.asarray(sp.status) == PRIMAL_INFEASIBLE), np.asarray(sp.status)
    assert np.all(np.asarray(sd.status) == DUAL_INFEASIBLE), np.asarray(sd.status)
    for s in (sp, sd):
        for leaf in (s.x, s.y, s.z, s.primal_residual, s.dual_residual):
            assert np.all(np.isfinite(np.asarray(leaf)))
    # batched and single solves agree on infeasible problems too (their last iterates where
    # both stopped at the same check)
    f = _single_solve
    for probs, sb in ((prim, sp), (dual, sd)):
        for i in (0, 5):
            s = f(*(a[i] for a in probs))
            assert_same_solve(s, _row(sb, i), QPSettings().check_interval)


def test_gradients_finite_on_infeasible():
    prim, _ = _infeasible_batch(12, 6)
    g = _batched_grad(np.ones(prim[1].shape), *prim)
    for gi in g:
        assert np.all(np.isfinite(np.asarray(gi)))


# ---------------------------------------------------------------------------------------------
# Derivatives
# ---------------------------------------------------------------------------------------------


def _smooth_instances(count, n=10, m=16, seed=3, margin=1e-3):
    """Random QPs whose active set is strictly complementary by ``margin`` (FD-safe)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        P, q, A, l, u = pad_qp(*random_feasible_qp(rng, n, m, cond=1e2), *BUCKETS[0])
        s = _single_solve(P, q, A, l, u)
        y, Ax = np.asarray(s.y), A @ np.asarray(s.x)
        eq = l == u
        act = np.abs(y) > margin
        slack = np.minimum(Ax - l, u - Ax)
        if int(s.status) != SOLVED or np.any(~act & ~eq & (slack < margin)):
            continue
        if act.sum() >= n - 1:  # keep some free directions so dx depends on everything
            continue
        out.append((P, q, A, l, u))
    return tuple(np.stack(v) for v in zip(*out, strict=True))


def _directions(rng, P, q, A, l, u):
    dP = rng.standard_normal(P.shape)
    dP = dP + np.swapaxes(dP, -1, -2)
    dq, dA, dl, du = (rng.standard_normal(v.shape) for v in (q, A, l, u))
    dl = np.where(np.isfinite(l), dl, 0.0)
    du = np.where(np.isfinite(u), du, 0.0)
    du = np.where(l == u, dl, du)  # keep equalities equalities
    return dP, dq, dA, dl, du


@pytest.fixture(scope="module")
def smooth_set():
    probs = _smooth_instances(6)
    dirs = _directions(np.random.default_rng(4), *probs)
    return probs, dirs


def _fd(f, probs, dirs, h=1e-6):
    plus = f(*(p + h * d for p, d in zip(probs, dirs, strict=True)))
    minus = f(*(p - h * d for p, d in zip(probs, dirs, strict=True)))
    return (np.asarray(plus) - np.asarray(minus)) / (2 * h)


def _fx(*a):
    return _batched_solve(*a).x


def _fy(*a):
    return _batched_solve(*a).y


def test_jvp_matches_finite_differences(smooth_set):
    probs, dirs = smooth_set
    _, (tx, ty) = _batched_jvp(probs, dirs)
    fd = _fd(_fx, probs, dirs)
    rel = np.abs(np.asarray(tx) - fd).max(axis=1) / np.abs(fd).max(axis=1)
    print("JVP rel. error vs central FD:", rel)
    assert np.all(rel <= 1e-4), rel
    fdy = _fd(_fy, probs, dirs)
    rel_y = np.abs(np.asarray(ty) - fdy).max(axis=1) / np.abs(fdy).max(axis=1)
    assert np.all(rel_y <= 1e-4), rel_y
    # per-argument directions too (P, q, A, l, u separately)
    for k in range(5):
        d_k = tuple(d if i == k else np.zeros_like(d) for i, d in enumerate(dirs))
        _, (tk, _) = _batched_jvp(probs, d_k)
        fdk = _fd(_fx, probs, d_k)
        scale = np.maximum(np.abs(fdk).max(axis=1), 1e-12)
        assert np.all(np.abs(np.asarray(tk) - fdk).max(axis=1) / scale <= 1e-4), k


def test_vjp_matches_finite_differences(smooth_set):
    probs, dirs = smooth_set
    w = np.random.default_rng(9).standard_normal(probs[1].shape)
    grads = _batched_grad(w, *probs)
    directional = sum(
        np.sum(np.asarray(g) * d, axis=tuple(range(1, d.ndim)))
        for g, d in zip(grads, dirs, strict=True)
    )
    fd = np.sum(w * _fd(_fx, probs, dirs), axis=1)
    rel = np.abs(directional - fd) / np.abs(fd)
    print("VJP rel. error vs central FD:", rel)
    assert np.all(rel <= 1e-4), rel


def test_jacfwd_equals_jacrev(smooth_set):
    probs, _ = smooth_set
    P, q, A, l, u = (a[0] for a in probs)
    jac = jax.jit(
        lambda q: (
            jax.jacfwd(lambda q: solve_qp(P, q, A, l, u).x)(q),
            jax.jacrev(lambda q: solve_qp(P, q, A, l, u).x)(q),
        )
    )
    Jx, Jr = (np.asarray(J) for J in jac(jnp.asarray(q)))
    np.testing.assert_allclose(Jx, Jr, atol=1e-9)
    # dx/dq is minus the inverse reduced Hessian: symmetric negative semidefinite, not zero
    np.testing.assert_allclose(Jx, Jx.T, atol=1e-8)
    ev = np.linalg.eigvalsh(Jx)
    assert ev.max() <= 1e-9 and ev.min() < -1e-3


# ---------------------------------------------------------------------------------------------
# Warm start, settings
# ---------------------------------------------------------------------------------------------


def test_warm_start_reduces_iterations(random_sets):
    probs, _, sol = random_sets[0]
    rng = np.random.default_rng(8)
    P, q, A, l, u = probs
    q2 = q + 1e-3 * rng.standard_normal(q.shape)
    f = jax.jit(jax.vmap(lambda P, q, A, l, u, init: solve_qp(P, q, A, l, u, init=init)))
    cold = _batched_solve(P, q2, A, l, u)
    warm = f(P, q2, A, l, u, sol)
    print("iterations cold / warm:", np.mean(cold.iterations), np.mean(warm.iterations))
    assert np.mean(np.asarray(warm.iterations)) < 0.5 * np.mean(np.asarray(cold.iterations))
    np.testing.assert_allclose(np.asarray(warm.x), np.asarray(cold.x), atol=1e-5)
    # x and y only (no z / rho) are accepted too
    part = QPSolution(sol.x[0], sol.y[0], None, None, None, None, None, None)
    warm2 = jax.jit(lambda *a: solve_qp(*a, init=part))(P[0], q2[0], A[0], l[0], u[0])
    np.testing.assert_allclose(np.asarray(warm2.x), np.asarray(cold.x[0]), atol=1e-5)


@pytest.mark.parametrize("method", ["admm", "ipm"])
def test_inactive_problems_keep_their_warm_start(random_sets, method):
    """``active=False`` rows return their warm start (status SKIPPED, 0 iterations, their own
    residuals, zero derivatives); the active rows of the same batch solve as without it."""
    probs, _, sol = random_sets[0]
    P, q, A, l, u = (v[:6] for v in probs)
    init = jax.tree.map(lambda v: v[:6], sol)
    q2 = q + 1e-2 * np.random.default_rng(31).standard_normal(q.shape)
    active = np.array([True, False, True, False, False, True])
    opts = {"method": method, "polish_active_set_iter": 4 if method == "ipm" else 0}

    def one(P, q, A, l, u, init, a):
        return solve_qp(P, q, A, l, u, init=init, active=a, **opts)

    with_arg = jax.jit(jax.vmap(one))
    out = with_arg(P, q2, A, l, u, init, active)
    ref = jax.jit(jax.vmap(lambda *a: solve_qp(*a[:5], init=a[5], **opts)))(P, q2, A, l, u, init)
    on, off = active, ~active
    # out and ref are two compiled programs (assert_same_solve); one interior-point iteration
    # or one ADMM check is an exit that moved
    slack = 1 if method == "ipm" else QPSettings().check_interval
    pick = lambda s: jax.tree.map(lambda v: np.asarray(v)[on], s)  # noqa: E731
    assert_same_solve(pick(out), pick(ref), slack)
    assert np.all(np.asarray(ref.status)[on] == SOLVED)
    np.testing.assert_allclose(np.asarray(out.x)[off], np.asarray(init.x)[off], atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.y)[off], np.asarray(init.y)[off], atol=1e-12)
    assert np.all(np.asarray(out.status)[off] == SKIPPED)
    assert np.all(np.asarray(out.iterations)[off] == 0)
    # the residuals reported are the warm start's on the new problem (computed here directly)
    x0, y0, z0 = (np.asarray(v)[off] for v in (init.x, init.y, init.z))
    Pm, qm, Am, lm, um = (np.asarray(v)[off] for v in (P, q2, A, l, u))
    Ax = np.einsum("bij,bj->bi", Am, x0)
    r_prim = np.abs(Ax - np.clip(z0, lm, um)).max(axis=1)
    r_dual = np.abs(np.einsum("bij,bj->bi", Pm, x0) + qm + np.einsum("bji,bj->bi", Am, y0))
    np.testing.assert_allclose(np.asarray(out.primal_residual)[off], r_prim, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(out.dual_residual)[off], r_dual.max(axis=1), rtol=1e-8, atol=1e-12
    )
    assert np.all(np.asarray(out.dual_residual)[off] > 1e-6)  # q changed: not a solution
    # derivatives: zero where skipped, those of the plain solve where active
    dq = np.random.default_rng(32).standard_normal(q.shape)
    _, tx = jax.jvp(lambda q: with_arg(P, q, A, l, u, init, active).x, (q2,), (dq,))
    _, tr = jax.jvp(
        lambda q: jax.vmap(lambda *a: solve_qp(*a[:5], init=a[5], **opts))(P, q, A, l, u, init).x,
        (q2,),
        (dq,),
    )
    assert np.all(np.asarray(tx)[off] == 0.0)
    # the tangents solve the KKT system at the same active set: its round-off, as x's
    np.testing.assert_allclose(np.asarray(tx)[on], np.asarray(tr)[on], rtol=0, atol=SAME_SOLVE_TOL)
    assert np.abs(np.asarray(tr)[on]).max() > 1e-3


@pytest.mark.parametrize("active_set_iter", [0, 4])
def test_inactive_box_problems_keep_their_warm_start(box_set, active_set_iter):
    P, q, lb, ub = (a[:6] for a in box_set)
    opts = {"box_active_set_iter": active_set_iter}
    init = jax.jit(jax.vmap(lambda *a: solve_box_qp(*a, **opts)))(P, q, lb, ub)
    q2 = q + 0.5 * np.random.default_rng(33).standard_normal(q.shape)
    active = np.array([False, True, True, False, True, False])
    out = jax.jit(
        jax.vmap(lambda P, q, lb, ub, i, a: solve_box_qp(P, q, lb, ub, init=i, active=a, **opts))
    )(P, q2, lb, ub, init, active)
    ref = jax.jit(jax.vmap(lambda P, q, lb, ub, i: solve_box_qp(P, q, lb, ub, init=i, **opts)))(
        P, q2, lb, ub, init
    )
    on, off = active, ~active
    # two compiled programs: x to the polish's round-off (assert_same_solve; the box QP's
    # polish, from the same kind of problems: cond(P) <= 1e3)
    np.testing.assert_allclose(
        np.asarray(out.x)[on], np.asarray(ref.x)[on], rtol=0, atol=SAME_SOLVE_TOL
    )
    assert np.all(np.asarray(ref.status)[on] == SOLVED)
    np.testing.assert_allclose(np.asarray(out.x)[off], np.asarray(init.x)[off], atol=1e-12)
    assert np.all(np.asarray(out.status)[off] == SKIPPED)
    assert np.all(np.asarray(out.iterations)[off] == 0)
    x0, y0 = np.asarray(init.x)[off], np.asarray(init.y)[off]
    r_dual = np.einsum("bij,bj->bi", P[off], x0) + q2[off] + y0
    np.testing.assert_allclose(
        np.asarray(out.dual_residual)[off], np.abs(r_dual).max(axis=1), rtol=1e-8, atol=1e-12
    )
    assert np.all(np.asarray(out.primal_residual)[off] <= 1e-12)  # x0 inside its box


@pytest.mark.parametrize("method", ["admm", "ipm"])
def test_unrolled_inner_loops_give_the_same_solutions(random_sets, method):
    """``QPSettings.unroll`` changes the program, not the algorithm: the same solutions and
    statuses as the loops (float64; only the order of float operations may differ)."""
    probs, _, _ = random_sets[0]
    args = tuple(v[:24] for v in probs)
    opts = {"method": method, "polish_active_set_iter": 4 if method == "ipm" else 0}
    loops = jax.jit(jax.vmap(lambda *a: solve_qp(*a, **opts)))(*args)
    unrolled = jax.jit(jax.vmap(lambda *a: solve_qp(*a, unroll=True, **opts)))(*args)
    assert np.all(np.asarray(loops.status) == SOLVED)
    # exits one chunk apart at most (an interior-point exit moves by less), x to the polish's
    # round-off
    assert_same_solve(unrolled, loops, QPSettings().check_interval)


def test_settings_are_static_and_validated():
    s = QPSettings(max_iter=100)
    assert hash(s) == hash(QPSettings(max_iter=100))
    with pytest.raises(ValueError):
        QPSettings(alpha=2.5)
    with pytest.raises(ValueError, match="unroll"):
        QPSettings(unroll="yes")
    # unroll=None (the default) unrolls on a GPU only; explicit values are kept
    assert QPSettings().unrolled() == (jax.default_backend() == "gpu")
    assert QPSettings(unroll=True).unrolled() and not QPSettings(unroll=False).unrolled()
    with pytest.raises(ValueError):
        solve_qp(np.eye(3), np.zeros(3), np.zeros((2, 4)), np.zeros(2), np.ones(2))
    # a tiny budget ends with MAX_ITER_REACHED and a finite x
    rng = np.random.default_rng(2)
    prob = random_feasible_qp(rng, 12, 24)
    sol = jax.jit(lambda *a: solve_qp(*a, max_iter=25, polish=False))(*prob)
    assert int(sol.status) == 1 and int(sol.iterations) == 25
    assert np.all(np.isfinite(np.asarray(sol.x)))


# ---------------------------------------------------------------------------------------------
# Box QP
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def box_set():
    rng = np.random.default_rng(21)
    B, n = 40, 12
    P = np.stack([random_feasible_qp(rng, n, 1)[0] for _ in range(B)])
    q = 10.0 * rng.standard_normal((B, n))
    lb = -rng.uniform(0.1, 1.0, (B, n))
    ub = rng.uniform(0.1, 1.0, (B, n))
    lb[:, :2] = -np.inf
    ub[:, 2:4] = np.inf
    return P, q, lb, ub


_batched_box = jax.jit(jax.vmap(solve_box_qp))


def _box_x(*a):
    return _batched_box(*a).x


def test_box_qp_matches_reference(box_set):
    P, q, lb, ub = box_set
    sol = _batched_box(P, q, lb, ub)
    assert np.all(np.asarray(sol.status) == SOLVED)
    eye = np.broadcast_to(np.eye(P.shape[1]), P.shape)
    assert_matches_reference(P, q, eye, lb, ub, x=np.asarray(sol.x), tol=1e-6)
    # same answer as the general solver (A = I padded into the bucket), fewer flops per iteration
    padded = [pad_qp(P[i], q[i], np.eye(12), lb[i], ub[i], *BUCKETS[0]) for i in range(len(q))]
    gen = _batched_solve(*(np.stack(v) for v in zip(*padded, strict=True)))
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(gen.x), atol=1e-6)
    np.testing.assert_allclose(np.asarray(sol.y), np.asarray(gen.y)[:, :12], atol=1e-5)


def test_box_qp_gradients_and_infeasible(box_set):
    P, q, lb, ub = (a[:6] for a in box_set)
    rng = np.random.default_rng(22)
    dP = rng.standard_normal(P.shape)
    dP = dP + np.swapaxes(dP, -1, -2)
    dirs = (
        dP,
        rng.standard_normal(q.shape),
        rng.standard_normal(lb.shape),
        rng.standard_normal(ub.shape),
    )
    dirs = (
        dirs[0],
        dirs[1],
        np.where(np.isfinite(lb), dirs[2], 0.0),
        np.where(np.isfinite(ub), dirs[3], 0.0),
    )
    fx = jax.vmap(lambda *a: solve_box_qp(*a).x)
    probs = (P, q, lb, ub)
    _, tx = jax.jit(lambda p, d: jax.jvp(fx, p, d))(probs, dirs)
    fd = _fd(_box_x, probs, dirs)
    rel = np.abs(np.asarray(tx) - fd).max(axis=1) / np.abs(fd).max(axis=1)
    assert np.all(rel <= 1e-4), rel
    w = rng.standard_normal(q.shape)
    g = jax.jit(jax.grad(lambda *a: jnp.sum(w * fx(*a)), argnums=(0, 1, 2, 3)))(*probs)
    directional = sum(np.sum(np.asarray(gi) * d) for gi, d in zip(g, dirs, strict=True))
    assert abs(directional - np.sum(w * fd)) <= 1e-4 * abs(np.sum(w * fd))
    # lb > ub: flagged, finite
    bad = _batched_box(*box_set[:2], box_set[3] + 1.0, box_set[3])
    assert np.all(np.asarray(bad.status) == PRIMAL_INFEASIBLE)
    assert np.all(np.isfinite(np.asarray(bad.x)))


def test_box_qp_unrolled_gives_the_same_solutions(box_set):
    P, q, lb, ub = (a[:12] for a in box_set)
    loops = _batched_box(P, q, lb, ub)
    unrolled = jax.jit(jax.vmap(lambda *a: solve_box_qp(*a, unroll=True)))(P, q, lb, ub)
    assert np.all(np.asarray(loops.status) == SOLVED)
    # two compiled programs: the same statuses, x to the polish's round-off (assert_same_solve)
    np.testing.assert_array_equal(np.asarray(unrolled.status), np.asarray(loops.status))
    np.testing.assert_allclose(
        np.asarray(unrolled.x), np.asarray(loops.x), rtol=0, atol=SAME_SOLVE_TOL
    )


def test_box_active_set_iter_solves_exactly_without_admm(box_set):
    """``box_active_set_iter``: active-set steps reach the exact solution (no ADMM iteration)
    cold within 8 steps on these problems, warm (after a small change of q) within 2; the
    derivatives are those of the ADMM path; an empty box is still flagged."""
    P, q, lb, ub = box_set
    s = QPSettings(box_active_set_iter=8)
    solve = jax.jit(jax.vmap(lambda *a: solve_box_qp(*a, settings=s)))
    sol = solve(P, q, lb, ub)
    assert np.all(np.asarray(sol.status) == SOLVED)
    assert np.all(np.asarray(sol.iterations) == 0)
    eye = np.broadcast_to(np.eye(P.shape[1]), P.shape)
    assert_matches_reference(P, q, eye, lb, ub, x=np.asarray(sol.x), tol=1e-8)
    y_admm = np.asarray(_batched_box(P, q, lb, ub).y)
    np.testing.assert_allclose(np.asarray(sol.y), y_admm, atol=1e-5)

    q2 = q + 0.05 * np.random.default_rng(23).standard_normal(q.shape)
    s2 = QPSettings(box_active_set_iter=2)
    warm = jax.jit(
        jax.vmap(lambda p, qq, lo, hi, init: solve_box_qp(p, qq, lo, hi, init=init, settings=s2))
    )(P, q2, lb, ub, sol)
    assert np.all(np.asarray(warm.iterations) == 0)
    assert_matches_reference(P, q2, eye, lb, ub, x=np.asarray(warm.x), tol=1e-8)

    # with one step only, most cold problems fall back to ADMM and still solve
    s1 = QPSettings(box_active_set_iter=1)
    one = jax.jit(jax.vmap(lambda *a: solve_box_qp(*a, settings=s1)))(P, q, lb, ub)
    assert np.any(np.asarray(one.iterations) > 0)
    assert_matches_reference(P, q, eye, lb, ub, x=np.asarray(one.x), tol=1e-6)

    Pd, qd, lbd, ubd = (a[:6] for a in box_set)
    rng = np.random.default_rng(24)
    zero = np.zeros_like
    dirs = (zero(Pd), rng.standard_normal(qd.shape), zero(lbd), zero(ubd))
    fa = jax.vmap(lambda *a: solve_box_qp(*a, settings=s).x)
    fb = jax.vmap(lambda *a: solve_box_qp(*a).x)
    _, ta = jax.jit(lambda p, d: jax.jvp(fa, p, d))((Pd, qd, lbd, ubd), dirs)
    _, tb = jax.jit(lambda p, d: jax.jvp(fb, p, d))((Pd, qd, lbd, ubd), dirs)
    np.testing.assert_allclose(np.asarray(ta), np.asarray(tb), atol=1e-6)

    bad = solve(P, q, ub + 1.0, ub)
    assert np.all(np.asarray(bad.status) == PRIMAL_INFEASIBLE)
    assert np.all(np.isfinite(np.asarray(bad.x)))
    with pytest.raises(ValueError, match="box_active_set_iter"):
        QPSettings(box_active_set_iter=-1)
