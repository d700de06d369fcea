"""Tests of the batched differentiable QP solver (cam_push.qp): solve_qp's ADMM path and the
box QP.

Random problems of different (n, m) are padded into two fixed-shape buckets so each compiled
function is built once and vmapped over all instances (tests/helpers.py: the problem sets and
``assert_matches_reference``, reusable for other problem families).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    BUCKETS,
    F32_PASS,
    F32_TOL,
    SAME_SOLVE_TOL,
    assert_matches_reference,
    assert_same_solve,
    box_problems,
    bucket_problems,
    central_difference,
    directions,
    infeasible_batch,
    pad_qp,
    random_feasible_qp,
    row,
    smooth_instances,
)

from cam_push.qp import (
    DUAL_INFEASIBLE,
    PRIMAL_INFEASIBLE,
    SKIPPED,
    SOLVED,
    ADMMSettings,
    BoxSettings,
    IPMSettings,
    PolishSettings,
    QPSettings,
    QPSolution,
    Tolerances,
    solve_box_qp,
    solve_qp,
)

CHECK = QPSettings().admm.check_interval  # one termination check: an exit that moved
IPM4 = QPSettings(method="ipm", polish=PolishSettings(active_set_iter=4))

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


def _vsolve(settings: QPSettings):
    """``jit(vmap(solve_qp))`` with ``settings``."""
    return jax.jit(jax.vmap(lambda *a: solve_qp(*a, settings=settings)))


# ---------------------------------------------------------------------------------------------
# Problem sets
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def random_sets():
    """>= 200 random QPs (n 6..40, m up to 2n) in two padded buckets, with float64 solutions."""
    sets = []
    for (N, M), (seed, count, n_min) in zip(BUCKETS, ((1, 120, 6), (2, 100, 13)), strict=True):
        probs, sizes = bucket_problems(seed, count, N, M, n_min)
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
        assert_same_solve(s, row(sol, i), CHECK)


def test_without_polish_admm_alone_is_accurate(random_sets):
    probs, _, _ = random_sets[0]
    sol = _vsolve(QPSettings(polish=PolishSettings(enabled=False)))(*probs)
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
    """The ADMM's other KKT solves (``ADMMSettings.linear_solver``) are as accurate as the
    default inverse: float64 to 1e-4 on >= 99 %, float32 to the documented bound."""
    probs, _, ref = random_sets[0]
    f = _vsolve(QPSettings(admm=ADMMSettings(linear_solver=linear_solver)))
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
    loose = Tolerances(eps_abs=1e-3, eps_rel=1e-3)
    probs, _, _ = random_sets[1]  # (40, 80) bucket: n 13..40

    def solve(k, dtype=jnp.float64, probs=probs):
        f = _vsolve(QPSettings(tolerances=loose, polish=PolishSettings(active_set_iter=k)))
        sol = f(*(jnp.asarray(a, dtype) for a in probs))
        assert np.all(np.isfinite(np.asarray(sol.x))) and np.all(np.isfinite(np.asarray(sol.y)))
        return sol

    rates, sols = {}, {}
    for k in (0, 8):
        sols[k] = sol = solve(k)
        errs = assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.0)
        rates[k] = min(float(np.mean(e <= 1e-4)) for e in errs.values())
    print("pass rate at eps 1e-3, active_set_iter 0 / 8:", rates)
    assert rates[8] >= 0.96 and rates[8] > rates[0]
    # post-processing only: the same ADMM run (in another compiled program: its exit may move
    # by one check, see assert_same_solve), and the residuals reported are the returned point's
    it0, it8 = np.asarray(sols[0].iterations), np.asarray(sol.iterations)
    assert np.all(np.abs(it0 - it8) <= CHECK)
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


def test_infeasible_and_unbounded_are_flagged():
    prim, dual = infeasible_batch(11, 16)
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
            assert_same_solve(s, row(sb, i), CHECK)


def test_gradients_finite_on_infeasible():
    prim, _ = infeasible_batch(12, 6)
    g = _batched_grad(np.ones(prim[1].shape), *prim)
    for gi in g:
        assert np.all(np.isfinite(np.asarray(gi)))


# ---------------------------------------------------------------------------------------------
# Derivatives
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def smooth_set():
    probs = smooth_instances(6)
    dirs = directions(np.random.default_rng(4), *probs)
    return probs, dirs


def _fx(*a):
    return _batched_solve(*a).x


def _fy(*a):
    return _batched_solve(*a).y


def test_jvp_matches_finite_differences(smooth_set):
    probs, dirs = smooth_set
    _, (tx, ty) = _batched_jvp(probs, dirs)
    fd = central_difference(_fx, probs, dirs)
    rel = np.abs(np.asarray(tx) - fd).max(axis=1) / np.abs(fd).max(axis=1)
    print("JVP rel. error vs central FD:", rel)
    assert np.all(rel <= 1e-4), rel
    fdy = central_difference(_fy, probs, dirs)
    rel_y = np.abs(np.asarray(ty) - fdy).max(axis=1) / np.abs(fdy).max(axis=1)
    assert np.all(rel_y <= 1e-4), rel_y
    # per-argument directions too (P, q, A, l, u separately)
    for k in range(5):
        d_k = tuple(d if i == k else np.zeros_like(d) for i, d in enumerate(dirs))
        _, (tk, _) = _batched_jvp(probs, d_k)
        fdk = central_difference(_fx, probs, d_k)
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
    fd = np.sum(w * central_difference(_fx, probs, dirs), axis=1)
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
    st = IPM4 if method == "ipm" else QPSettings()

    def one(P, q, A, l, u, init, a):
        return solve_qp(P, q, A, l, u, init=init, active=a, settings=st)

    with_arg = jax.jit(jax.vmap(one))
    out = with_arg(P, q2, A, l, u, init, active)
    ref = jax.jit(jax.vmap(lambda *a: solve_qp(*a[:5], init=a[5], settings=st)))(
        P, q2, A, l, u, init
    )
    on, off = active, ~active
    # out and ref are two compiled programs (assert_same_solve); one interior-point iteration
    # or one ADMM check is an exit that moved
    slack = 1 if method == "ipm" else CHECK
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
        lambda q: (
            jax.vmap(lambda *a: solve_qp(*a[:5], init=a[5], settings=st))(P, q, A, l, u, init).x
        ),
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
    st = QPSettings(box=BoxSettings(active_set_iter=active_set_iter))
    init = jax.jit(jax.vmap(lambda *a: solve_box_qp(*a, settings=st)))(P, q, lb, ub)
    q2 = q + 0.5 * np.random.default_rng(33).standard_normal(q.shape)
    active = np.array([False, True, True, False, True, False])
    out = jax.jit(
        jax.vmap(
            lambda P, q, lb, ub, i, a: solve_box_qp(P, q, lb, ub, init=i, active=a, settings=st)
        )
    )(P, q2, lb, ub, init, active)
    ref = jax.jit(
        jax.vmap(lambda P, q, lb, ub, i: solve_box_qp(P, q, lb, ub, init=i, settings=st))
    )(P, q2, lb, ub, init)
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
    st = IPM4 if method == "ipm" else QPSettings()
    loops = _vsolve(st)(*args)
    unrolled = _vsolve(dataclasses.replace(st, unroll=True))(*args)
    assert np.all(np.asarray(loops.status) == SOLVED)
    # exits one chunk apart at most (an interior-point exit moves by less), x to the polish's
    # round-off
    assert_same_solve(unrolled, loops, CHECK)


def test_settings_are_static_and_validated():
    s = QPSettings(admm=ADMMSettings(max_iter=100))
    assert hash(s) == hash(QPSettings(admm=ADMMSettings(max_iter=100)))
    assert s != QPSettings()
    with pytest.raises(ValueError, match="alpha"):
        ADMMSettings(alpha=2.5)
    with pytest.raises(ValueError, match="linear_solver"):
        ADMMSettings(linear_solver="lu")
    for field in ("max_iter", "check_interval", "adaptive_rho_interval"):
        with pytest.raises(ValueError, match=field):
            ADMMSettings(**{field: 0})
    with pytest.raises(ValueError, match="unroll"):
        QPSettings(unroll="yes")
    with pytest.raises(ValueError, match="admm"):
        QPSettings(admm=IPMSettings())
    with pytest.raises(ValueError, match="active_set_iter"):
        PolishSettings(active_set_iter=-1)
    # unroll=None (the default) unrolls on a GPU only; explicit values are kept
    assert QPSettings().unrolled() == (jax.default_backend() == "gpu")
    assert QPSettings(unroll=True).unrolled() and not QPSettings(unroll=False).unrolled()
    with pytest.raises(ValueError):
        solve_qp(np.eye(3), np.zeros(3), np.zeros((2, 4)), np.zeros(2), np.ones(2))
    # a tiny budget ends with MAX_ITER_REACHED and a finite x
    rng = np.random.default_rng(2)
    prob = random_feasible_qp(rng, 12, 24)
    tiny = QPSettings(admm=ADMMSettings(max_iter=25), polish=PolishSettings(enabled=False))
    sol = jax.jit(lambda *a: solve_qp(*a, settings=tiny))(*prob)
    assert int(sol.status) == 1 and int(sol.iterations) == 25
    assert np.all(np.isfinite(np.asarray(sol.x)))


def test_traced_tolerances_are_the_static_ones(random_sets):
    """``tolerances`` passed as an argument (traced under jit): the results of the same
    tolerances held in the static settings, for the ADMM, the interior-point method and the
    box QP, and one compiled program for every value."""
    probs, _, _ = random_sets[0]
    args = tuple(v[:16] for v in probs)
    loose = Tolerances(eps_abs=1e-3, eps_rel=1e-3)
    box = box_problems(count=8)
    for st in (QPSettings(polish=PolishSettings(active_set_iter=4)), IPM4):
        traced = jax.jit(
            jax.vmap(
                lambda *a, st=st: solve_qp(*a[:5], settings=st, tolerances=a[5]),
                in_axes=(0, 0, 0, 0, 0, None),
            )
        )
        static = _vsolve(dataclasses.replace(st, tolerances=loose))(*args)
        assert_same_solve(traced(*args, loose), static, 0)
        tight = traced(*args, Tolerances())
        assert traced._cache_size() == 1  # a new value is not a new program
        assert np.mean(np.asarray(tight.iterations)) > np.mean(np.asarray(static.iterations))
    traced_box = jax.jit(
        jax.vmap(lambda *a: solve_box_qp(*a[:4], tolerances=a[4]), in_axes=(0, 0, 0, 0, None))
    )
    static_box = jax.jit(
        jax.vmap(lambda *a: solve_box_qp(*a, settings=QPSettings(tolerances=loose)))
    )(*box)
    out = traced_box(*box, loose)
    np.testing.assert_array_equal(np.asarray(out.status), np.asarray(static_box.status))
    np.testing.assert_allclose(
        np.asarray(out.x), np.asarray(static_box.x), rtol=0, atol=SAME_SOLVE_TOL
    )


# ---------------------------------------------------------------------------------------------
# Box QP
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def box_set():
    return box_problems()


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
    fd = central_difference(_box_x, probs, dirs)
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
    st = QPSettings(unroll=True)
    unrolled = jax.jit(jax.vmap(lambda *a: solve_box_qp(*a, settings=st)))(P, q, lb, ub)
    assert np.all(np.asarray(loops.status) == SOLVED)
    # two compiled programs: the same statuses, x to the polish's round-off (assert_same_solve)
    np.testing.assert_array_equal(np.asarray(unrolled.status), np.asarray(loops.status))
    np.testing.assert_allclose(
        np.asarray(unrolled.x), np.asarray(loops.x), rtol=0, atol=SAME_SOLVE_TOL
    )


def test_box_active_set_iter_solves_exactly_without_admm(box_set):
    """``BoxSettings.active_set_iter``: active-set steps reach the exact solution (no ADMM
    iteration) cold within 8 steps on these problems, warm (after a small change of q) within
    2; the derivatives are those of the ADMM path; an empty box is still flagged."""
    P, q, lb, ub = box_set
    s = QPSettings(box=BoxSettings(active_set_iter=8))
    solve = jax.jit(jax.vmap(lambda *a: solve_box_qp(*a, settings=s)))
    sol = solve(P, q, lb, ub)
    assert np.all(np.asarray(sol.status) == SOLVED)
    assert np.all(np.asarray(sol.iterations) == 0)
    eye = np.broadcast_to(np.eye(P.shape[1]), P.shape)
    assert_matches_reference(P, q, eye, lb, ub, x=np.asarray(sol.x), tol=1e-8)
    y_admm = np.asarray(_batched_box(P, q, lb, ub).y)
    np.testing.assert_allclose(np.asarray(sol.y), y_admm, atol=1e-5)

    q2 = q + 0.05 * np.random.default_rng(23).standard_normal(q.shape)
    s2 = QPSettings(box=BoxSettings(active_set_iter=2))
    warm = jax.jit(
        jax.vmap(lambda p, qq, lo, hi, init: solve_box_qp(p, qq, lo, hi, init=init, settings=s2))
    )(P, q2, lb, ub, sol)
    assert np.all(np.asarray(warm.iterations) == 0)
    assert_matches_reference(P, q2, eye, lb, ub, x=np.asarray(warm.x), tol=1e-8)

    # with one step only, most cold problems fall back to ADMM and still solve
    s1 = QPSettings(box=BoxSettings(active_set_iter=1))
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
    with pytest.raises(ValueError, match="active_set_iter"):
        BoxSettings(active_set_iter=-1)
