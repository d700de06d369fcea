"""Tests of cam_push.qp.solve_qp_batch: a first pass over the whole batch, the polish's
corrections on the compacted unverified problems, the unsolved tail compacted and solved by
solve_qp (the same problem buckets as test_qp.py and test_qp_ipm.py, tests/helpers.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    BUCKETS,
    SAME_SOLVE_TOL,
    assert_matches_reference,
    assert_same_solve,
    bucket_problems,
    central_difference,
    directions,
    infeasible_batch,
    random_qp_batch,
    smooth_instances,
)

from cam_push.qp import (
    DUAL_INFEASIBLE,
    MAX_ITER_REACHED,
    PRIMAL_INFEASIBLE,
    SOLVED,
    ADMMSettings,
    BatchSettings,
    IPMSettings,
    PolishSettings,
    QPSettings,
    ipm,
    polish,
    scaling,
    solve_qp,
    solve_qp_batch,
)
from cam_push.qp.batch import first_pass, first_pass_settings

IPM = QPSettings(method="ipm", polish=PolishSettings(active_set_iter=4))
CHECK = QPSettings().admm.check_interval
FIRST = 3  # a short first pass, so that the tail holds feasible problems too
TAIL = 5  # fewer than the tail's problems: the tail loop runs several times
CORR = 6  # fewer than the correction stage's problems: it runs several trips too
SHORT = BatchSettings(ipm_steps=FIRST, tail_size=TAIL, correction_size=CORR)


@pytest.fixture(scope="module")
def mixed():
    """120 feasible problems of bucket 0 (n 6..12 padded to 12 x 24) with 8 primal- and 8
    dual-infeasible ones, solved by vmap(solve_qp) and by solve_qp_batch."""
    probs, _ = bucket_problems(1, 120, *BUCKETS[0], 6)
    prim, dual = infeasible_batch(11, 8)
    batch = tuple(np.concatenate(v) for v in zip(probs, prim, dual, strict=True))
    ref = jax.jit(jax.vmap(lambda *a: solve_qp(*a, settings=IPM)))(*batch)
    f = jax.jit(lambda *a: solve_qp_batch(*a, settings=IPM, batch=SHORT))
    return batch, ref, f(*batch)


def test_batch_matches_vmap_solve(mixed):
    batch, ref, sol = mixed
    st, st_ref = np.asarray(sol.status), np.asarray(ref.status)
    np.testing.assert_array_equal(st, st_ref)
    assert np.all(st[120:128] == PRIMAL_INFEASIBLE) and np.all(st[128:] == DUAL_INFEASIBLE)
    assert np.mean(st[:120] == SOLVED) >= 0.99
    for leaf in (sol.x, sol.y, sol.z, sol.primal_residual, sol.dual_residual):
        assert np.all(np.isfinite(np.asarray(leaf)))
    x, x_ref = np.asarray(sol.x), np.asarray(ref.x)
    # a problem the first pass solved has the polish's KKT solution, as solve_qp's; the tail's
    # are solve_qp's own
    diff = np.abs(x - x_ref).max(axis=1) / (1.0 + np.abs(x_ref).max(axis=1))
    assert np.all(diff[:120][st[:120] == SOLVED] <= 1e-8), np.sort(diff[:120])[-5:]
    assert_matches_reference(*(a[:120] for a in batch), x=x[:120], min_pass_rate=0.99)


def test_batch_tail_is_solve_qp(mixed):
    """The tail's problems (those the first pass of FIRST steps left) went through solve_qp
    itself, in several trips of TAIL problems: their iteration counts and infeasibility
    certificates are solve_qp's, while the first pass's problems took at most FIRST steps."""
    _, ref, sol = mixed
    it = np.asarray(sol.iterations)
    first = it <= FIRST
    assert first[:120].sum() >= 10, "the first pass should solve some problems"
    tail = ~first
    assert tail.sum() > 2 * TAIL
    # solve_qp in trips of TAIL against the whole batch's vmap: two compiled programs, whose
    # exits may be one check apart (test_qp.assert_same_solve)
    pick = lambda v: np.asarray(v)[tail]  # noqa: E731
    assert_same_solve(jax.tree.map(pick, sol), jax.tree.map(pick, ref), CHECK)
    assert np.all(np.asarray(sol.status)[first] == SOLVED)


def test_batch_correction_stage_is_the_first_pass_corrections(mixed):
    """The correction stage polishes the problems the first pass did not verify again, from
    the same iterate, with the corrections: exactly what corrections inside the first pass
    over the whole batch (correction_size=0) give, here in several trips of CORR problems of
    which some were solved there (their iteration count is the first pass's)."""
    batch, _, sol = mixed
    unsplit_settings = dataclasses.replace(SHORT, correction_size=0)
    unsplit = jax.jit(lambda *a: solve_qp_batch(*a, settings=IPM, batch=unsplit_settings))(*batch)
    # the same operations per problem, in other programs: equal up to what two compilations
    # of one solve promise (test_qp.assert_same_solve), exits one check apart at most
    assert_same_solve(sol, unsplit, CHECK)
    # the problems the first pass sent to the correction stage: its polish, verified, without
    # corrections
    s1 = first_pass_settings(IPM, SHORT, 0)
    tol = IPM.tolerances.cast(jnp.float64)
    first = jax.jit(jax.vmap(lambda *a: first_pass(*a, s1, tol, SHORT, True).primal.solution))(
        *batch
    )
    sent = np.asarray(first.status) == MAX_ITER_REACHED
    assert sent.sum() > 2 * CORR
    it, st = np.asarray(sol.iterations), np.asarray(sol.status)
    corrected = sent & (st == SOLVED) & (it == np.asarray(first.iterations))
    assert corrected.sum() >= 3, corrected.sum()
    # and where the first pass verified a polish, that is the result (computed by another
    # compiled program here: to the polish's round-off)
    kept = ~sent
    np.testing.assert_allclose(
        np.asarray(sol.x)[kept], np.asarray(first.x)[kept], rtol=0, atol=SAME_SOLVE_TOL
    )


def test_batch_jvp_matches_finite_differences():
    probs = smooth_instances(6)
    dirs = directions(np.random.default_rng(4), *probs)

    def fx(*a):
        return solve_qp_batch(*a, settings=IPM, batch=BatchSettings(ipm_steps=FIRST, tail_size=2)).x

    jvp = jax.jit(lambda p, d: jax.jvp(fx, p, d))
    _, tx = jvp(probs, dirs)
    # the finite differences from the same compiled program's primal output
    fd = central_difference(lambda *p: jvp(p, dirs)[0], probs, dirs)
    rel = np.abs(np.asarray(tx) - fd).max(axis=1) / np.abs(fd).max(axis=1)
    print("solve_qp_batch JVP rel. error vs central FD:", rel)
    assert np.all(rel <= 1e-4), rel


def test_batch_admm_method():
    """Method "admm": the first pass runs first_iter ADMM iterations, the rest is solve_qp's."""
    probs = smooth_instances(6)
    ref = jax.jit(jax.vmap(lambda *a: solve_qp(*a)))(*probs)
    short = QPSettings(admm=ADMMSettings(max_iter=25))
    first = jax.jit(jax.vmap(lambda *a: solve_qp(*a, settings=short)))(*probs)
    assert np.any(np.asarray(first.status) == MAX_ITER_REACHED)  # the tail is not empty
    b = BatchSettings(admm_iter=25, tail_size=2)
    sol = jax.jit(lambda *a: solve_qp_batch(*a, batch=b))(*probs)
    np.testing.assert_array_equal(np.asarray(sol.status), np.asarray(ref.status))
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(ref.x), rtol=1e-6, atol=1e-6)


def test_batch_bad_arguments_raise():
    probs = smooth_instances(2)
    with pytest.raises(ValueError, match="shapes"):
        solve_qp_batch(*(a[0] for a in probs))
    with pytest.raises(ValueError, match="shapes"):
        solve_qp_batch(probs[0], probs[1], probs[2][:, :3], probs[3], probs[4])
    for field, value in (
        ("ipm_steps", 0),
        ("admm_iter", 0),
        ("tail_size", 0),
        ("corrections", -1),
        ("correction_size", -1),
        ("ipm_form", "normal"),
        ("schur_rows", "some"),
    ):
        with pytest.raises(ValueError, match=field):
            BatchSettings(**{field: value})


def test_batch_empty():
    """An empty batch gives empty results (no correction stage, no tail to gather)."""
    n, m = 4, 6
    P, q, A = np.zeros((0, n, n)), np.zeros((0, n)), np.zeros((0, m, n))
    sol = solve_qp_batch(P, q, A, np.zeros((0, m)), np.zeros((0, m)), settings=IPM)
    assert sol.x.shape == (0, n) and sol.y.shape == (0, m) and sol.status.shape == (0,)


@pytest.mark.parametrize(
    "rows, enlarged", [("all", False), ("gathered", False), ("gathered", True)]
)
def test_polish_schur_solve_is_the_kkt_solution(rows, enlarged):
    """The first pass's first polish solve through the IPM's Schur complement
    (polish.schur_solve) is the KKT solution at the active set the interior-point iterate
    points to: that of the LU solve (polish.lu_solve) and numpy's solve of the exact KKT system
    [[P, A_W'], [A_W, 0]] of the active rows W (float64, scaled problems of bucket 0, padded
    with free variables and free rows). Gathered (BatchSettings.schur_rows), a set of more than
    n rows keeps its n of largest score, and the solve is that of the set it returns:
    ``enlarged`` adds every inactive row with a finite lower bound to the lower set (scores
    random, inf on equality rows), so that many sets hold more than n rows."""
    probs, _ = bucket_problems(3, 120, *BUCKETS[0], 6)
    rand = np.random.default_rng(5).uniform(size=probs[3].shape)  # (B, m)
    s = IPM
    tol = s.tolerances.cast(jnp.float64)
    opts = polish.SchurOptions(rows, BatchSettings().schur_refine_iter)

    def solves(P, q, A, l, u, rand):
        sc = scaling.scale_problem(0.5 * (P + P.T), q, A, l, u, s)
        ist = ipm.run(sc, s, tol)
        z = jnp.clip(jnp.where(sc.free, sc.A @ ist.x, ist.w), sc.l, sc.u)
        lower, upper = polish.active_sets(z, ist.y, sc.l, sc.u, sc.l_inf, sc.u_inf)
        delta = s.polish.delta_for(P.dtype)
        score = polish.active_score(z, ist.y, lower, sc)
        if enlarged:
            lower = lower | (~(lower | upper) & ~sc.l_inf & ~sc.eq)
            score = jnp.where(sc.eq, jnp.inf, rand)
        lu = polish.lu_solve(lower, upper, sc, s.polish.refine_iter, delta)[:2]
        ks = ipm.system(sc, False, 1)
        schur = polish.schur_solve(lower, upper, sc, ks, opts, delta, score, False, 1)
        return lower, upper, score, sc.P, sc.q, sc.A, sc.l, sc.u, lu, schur

    out = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(solves))(*probs, rand))
    lower, upper, score, P, q, A, l, u, (x_lu, y_lu), (x_s, y_s, lo_s, up_s) = out
    n = q.shape[1]
    checked = kept = kept_checked = 0
    for i in range(len(q)):
        W_all = np.flatnonzero(lower[i] | upper[i])
        W = np.flatnonzero(lo_s[i] | up_s[i])
        if rows == "all" or W_all.size <= n:
            assert np.array_equal(W, W_all)
            assert np.array_equal(lo_s[i], lower[i]) and np.array_equal(up_s[i], upper[i])
        else:  # the n rows of largest score, on their sides
            assert np.array_equal(
                W, np.sort(W_all[np.argsort(-score[i][W_all], kind="stable")[:n]])
            )
            assert not np.any(lo_s[i] & ~lower[i]) and not np.any(up_s[i] & ~upper[i])
            kept += 1
        K = np.block([[P[i], A[i][W].T], [A[i][W], np.zeros((W.size, W.size))]])
        if np.linalg.cond(K) > 1e8:  # nearly dependent active rows: no sharp reference
            continue
        b = np.where(lo_s[i], l[i], u[i])[W]
        sol = np.linalg.solve(K, np.concatenate([-q[i], b]))
        y_ref = np.zeros(A.shape[1])
        y_ref[W] = sol[n:]
        scale = 1.0 + np.abs(sol).max()
        pairs = [(x_s[i], y_s[i])] + ([(x_lu[i], y_lu[i])] if W.size == W_all.size else [])
        for x, y in pairs:
            assert np.abs(x - sol[:n]).max() <= 1e-9 * scale
            assert np.abs(y - y_ref).max() <= 1e-9 * scale
        checked += 1
        kept_checked += W.size < W_all.size
    print(rows, "enlarged" if enlarged else "", "checked", checked, "truncated", kept, kept_checked)
    assert checked >= (20 if enlarged else 30), checked
    if enlarged:
        assert kept_checked >= 6, (kept, kept_checked)  # 33 of 120 larger than n, 9 checked


def _first_pass_unverified(s: QPSettings, b: BatchSettings, probs) -> int:
    """How many of ``probs`` solve_qp_batch's first pass (settings derived from ``s`` and
    ``b``) leaves with its polish not KKT-verified."""
    s1 = first_pass_settings(s, b, 0)
    tol = s.tolerances.cast(probs[0].dtype)
    f = jax.jit(jax.vmap(lambda *a: first_pass(*a, s1, tol, b, True).primal.solution.status))
    return int(np.sum(np.asarray(f(*probs)) != SOLVED))


def test_batch_first_pass_dual_form_refines_the_predictor():
    """The first pass's steps in the dual form need the predictor's solve refined: in float32
    its explicit m x m inverse is too inaccurate without, and far more of the first pass's
    polishes fail the KKT test (BatchSettings.ipm_predictor_refine_iter reaches the steps)."""
    probs = tuple(np.asarray(v, np.float32) for v in random_qp_batch(1012, 64, 12, 24))
    left = {}
    for p in (0, 1):
        b = BatchSettings(ipm_form="dual", ipm_predictor_refine_iter=p, ipm_refine_iter=2)
        s1 = first_pass_settings(IPM, b, 0)
        assert (s1.ipm.form, s1.ipm.predictor_refine_iter, s1.ipm.refine_iter) == ("dual", p, 2)
        left[p] = _first_pass_unverified(IPM, b, probs)
    print("dual first pass unverified by predictor refinements:", left)
    assert left[0] >= 2 * left[1] + 10, left


@pytest.mark.parametrize(
    "first",
    [
        BatchSettings(),
        BatchSettings(ipm_form="dual", ipm_predictor_refine_iter=1, ipm_refine_iter=2),
    ],
)
def test_batch_first_pass_forms(first):
    """The first pass's steps in the primal form or the dual one, the tail's in the settings'
    form: every problem solved to quadprog's answer (float32, the benchmark's problems, the
    first pass's default budget)."""
    assert first_pass_settings(IPM, first, 0).ipm.form == first.ipm_form
    b = dataclasses.replace(first, correction_size=16)
    probs = tuple(np.asarray(v, np.float32) for v in random_qp_batch(1012, 64, 12, 24))
    sol = jax.jit(lambda *a: solve_qp_batch(*a, settings=IPM, batch=b))(*probs)
    assert np.all(np.asarray(sol.status) == SOLVED)
    assert_matches_reference(*probs, x=np.asarray(sol.x, np.float64), min_pass_rate=1.0)


def test_primal_form_caps_its_matrix_in_float32():
    """The primal form's n x n matrix caps D^-1 in float32 (IPMSettings.primal_cap_f32; float64
    is uncapped): uncapped (equality rows' D^-1 = 1 / delta), its unrolled float32 inverse (as
    on a GPU) is too inaccurate for the steps' refinement, and far more of the first pass's
    polishes fail the KKT test."""
    assert IPMSettings(primal_cap_f32=5.0).primal_cap(jnp.float32) == 5.0
    assert IPMSettings(primal_cap_f32=5.0).primal_cap(jnp.float64) == np.inf
    probs = tuple(np.asarray(v, np.float32) for v in random_qp_batch(7, 128, 12, 24))
    b = BatchSettings(ipm_steps=8, ipm_form="primal")
    left = {}
    for cap in (1e4, np.inf):
        s = dataclasses.replace(IPM, unroll=True, ipm=IPMSettings(primal_cap_f32=cap))
        left[cap] = _first_pass_unverified(s, b, probs)
    print("primal first pass unverified by cap:", left)
    assert left[np.inf] >= 2 * left[1e4] + 10, left
