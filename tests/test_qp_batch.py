"""Tests of cam_push.qp.solve_qp_batch: a first pass over the whole batch, the polish's
corrections on the compacted unverified problems, the unsolved tail compacted and solved by
solve_qp (the same problem buckets as test_qp.py and test_qp_ipm.py).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_qp import (
    BUCKETS,
    SAME_SOLVE_TOL,
    _bucket_problems,
    _directions,
    _fd,
    _infeasible_batch,
    _smooth_instances,
    assert_matches_reference,
    assert_same_solve,
)

from cam_push import qp
from cam_push._bench_qp import random_qp_batch
from cam_push.qp import (
    _BATCH_FIRST_IPM_REFINE,
    _SCHUR_REFINE,
    DUAL_INFEASIBLE,
    MAX_ITER_REACHED,
    PRIMAL_INFEASIBLE,
    SOLVED,
    QPSettings,
    _active_score,
    _active_sets,
    _batch_first_pass,
    _batch_first_settings,
    _ipm,
    _ipm_system,
    _polish_solve,
    _polish_solve_schur,
    _scale_problem,
    solve_qp,
    solve_qp_batch,
)

IPM = {"method": "ipm", "polish_active_set_iter": 4}
FIRST = 3  # a short first pass, so that the tail holds feasible problems too
TAIL = 5  # fewer than the tail's problems: the tail loop runs several times
CORR = 6  # fewer than the correction stage's problems: it runs several trips too


@pytest.fixture(scope="module")
def mixed():
    """120 feasible problems of bucket 0 (n 6..12 padded to 12 x 24) with 8 primal- and 8
    dual-infeasible ones, solved by vmap(solve_qp) and by solve_qp_batch."""
    probs, _ = _bucket_problems(1, 120, *BUCKETS[0], 6)
    prim, dual = _infeasible_batch(11, 8)
    batch = tuple(np.concatenate(v) for v in zip(probs, prim, dual, strict=True))
    ref = jax.jit(jax.vmap(lambda *a: solve_qp(*a, **IPM)))(*batch)
    f = jax.jit(
        lambda *a: solve_qp_batch(*a, first_iter=FIRST, tail_size=TAIL, correction_size=CORR, **IPM)
    )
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
    assert_same_solve(jax.tree.map(pick, sol), jax.tree.map(pick, ref), QPSettings().check_interval)
    assert np.all(np.asarray(sol.status)[first] == SOLVED)


def test_batch_correction_stage_is_the_first_pass_corrections(mixed):
    """The correction stage polishes the problems the first pass did not verify again, from
    the same iterate, with the corrections: exactly what corrections inside the first pass
    over the whole batch (correction_size=0) give, here in several trips of CORR problems of
    which some were solved there (their iteration count is the first pass's)."""
    batch, _, sol = mixed
    unsplit = jax.jit(
        lambda *a: solve_qp_batch(*a, first_iter=FIRST, tail_size=TAIL, correction_size=0, **IPM)
    )(*batch)
    # the same operations per problem, in other programs: equal up to what two compilations
    # of one solve promise (test_qp.assert_same_solve), exits one check apart at most
    assert_same_solve(sol, unsplit, QPSettings().check_interval)
    # the problems the first pass sent to the correction stage: its polish, verified, without
    # corrections
    s1 = _batch_first_settings(QPSettings(**IPM), FIRST, 0)
    first = jax.jit(jax.vmap(lambda *a: _batch_first_pass(*a, s1, True)[2]))(*batch)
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
    probs = _smooth_instances(6)
    dirs = _directions(np.random.default_rng(4), *probs)

    def fx(*a):
        return solve_qp_batch(*a, first_iter=FIRST, tail_size=2, **IPM).x

    jvp = jax.jit(lambda p, d: jax.jvp(fx, p, d))
    _, tx = jvp(probs, dirs)
    # the finite differences from the same compiled program's primal output
    fd = _fd(lambda *p: jvp(p, dirs)[0], probs, dirs)
    rel = np.abs(np.asarray(tx) - fd).max(axis=1) / np.abs(fd).max(axis=1)
    print("solve_qp_batch JVP rel. error vs central FD:", rel)
    assert np.all(rel <= 1e-4), rel


def test_batch_admm_method():
    """Method "admm": the first pass runs first_iter ADMM iterations, the rest is solve_qp's."""
    probs = _smooth_instances(6)
    ref = jax.jit(jax.vmap(lambda *a: solve_qp(*a)))(*probs)
    first = jax.jit(jax.vmap(lambda *a: solve_qp(*a, max_iter=25)))(*probs)
    assert np.any(np.asarray(first.status) == MAX_ITER_REACHED)  # the tail is not empty
    sol = jax.jit(lambda *a: solve_qp_batch(*a, first_iter=25, tail_size=2))(*probs)
    np.testing.assert_array_equal(np.asarray(sol.status), np.asarray(ref.status))
    np.testing.assert_allclose(np.asarray(sol.x), np.asarray(ref.x), rtol=1e-6, atol=1e-6)


def test_batch_bad_arguments_raise():
    probs = _smooth_instances(2)
    with pytest.raises(ValueError, match="shapes"):
        solve_qp_batch(*(a[0] for a in probs))
    with pytest.raises(ValueError, match="shapes"):
        solve_qp_batch(probs[0], probs[1], probs[2][:, :3], probs[3], probs[4])
    for kw, field in (
        ({"first_iter": 0}, "first_iter"),
        ({"tail_size": 0}, "tail_size"),
        ({"first_corrections": -1}, "first_corrections"),
        ({"correction_size": -1}, "correction_size"),
    ):
        with pytest.raises(ValueError, match=field):
            solve_qp_batch(*probs, **kw, **IPM)


def test_batch_empty():
    """An empty batch gives empty results (no correction stage, no tail to gather)."""
    n, m = 4, 6
    P, q, A = np.zeros((0, n, n)), np.zeros((0, n)), np.zeros((0, m, n))
    sol = solve_qp_batch(P, q, A, np.zeros((0, m)), np.zeros((0, m)), **IPM)
    assert sol.x.shape == (0, n) and sol.y.shape == (0, m) and sol.status.shape == (0,)


@pytest.mark.parametrize(
    "rows, enlarged", [("all", False), ("gathered", False), ("gathered", True)]
)
def test_polish_schur_solve_is_the_kkt_solution(monkeypatch, rows, enlarged):
    """The first pass's first polish solve through the IPM's Schur complement
    (_polish_solve_schur) is the KKT solution at the active set the interior-point iterate
    points to: that of the LU solve (_polish_solve) and numpy's solve of the exact KKT system
    [[P, A_W'], [A_W, 0]] of the active rows W (float64, scaled problems of bucket 0, padded
    with free variables and free rows). Gathered (qp._SCHUR_ROWS), a set of more than n rows
    keeps its n of largest score, and the solve is that of the set it returns: ``enlarged``
    adds every inactive row with a finite lower bound to the lower set (scores random, inf on
    equality rows), so that many sets hold more than n rows."""
    monkeypatch.setattr(qp, "_SCHUR_ROWS", rows)
    probs, _ = _bucket_problems(3, 120, *BUCKETS[0], 6)
    rand = np.random.default_rng(5).uniform(size=probs[3].shape)  # (B, m)
    s = QPSettings(**IPM)

    def solves(P, q, A, l, u, rand):
        sc = _scale_problem(0.5 * (P + P.T), q, A, l, u, s)
        ist = _ipm(sc, s, *s.eps_for(P.dtype))
        z = jnp.clip(jnp.where(sc.free, sc.A @ ist.x, ist.w), sc.l, sc.u)
        lower, upper = _active_sets(z, ist.y, sc.l, sc.u, sc.l_inf, sc.u_inf)
        delta = s.delta_for(P.dtype)
        score = _active_score(z, ist.y, lower, sc)
        if enlarged:
            lower = lower | (~(lower | upper) & ~sc.l_inf & ~sc.eq)
            score = jnp.where(sc.eq, jnp.inf, rand)
        lu = _polish_solve(lower, upper, sc, s, delta)
        schur = _polish_solve_schur(
            lower, upper, sc, _ipm_system(sc), s, delta, _SCHUR_REFINE, score
        )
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


def _first_pass_unverified(s1, probs) -> int:
    """How many of ``probs`` solve_qp_batch's first pass (settings ``s1``, Schur first solve)
    leaves with its polish not KKT-verified (compiled afresh: module constants are read at
    trace time)."""
    f = jax.jit(jax.vmap(lambda *a: _batch_first_pass(*a, s1, True, True)[2].status))
    return int(np.sum(np.asarray(f(*probs)) != SOLVED))


def test_batch_first_pass_dual_form_refines_the_predictor(monkeypatch):
    """The first pass's steps in the dual form (qp._BATCH_FIRST_FORM = None: the settings')
    need the predictor's solve refined: in float32 its explicit m x m inverse is too
    inaccurate without, and far more of the first pass's polishes fail the KKT test (the
    settings reach the steps: QPSettings.ipm_predictor_refine_iter). Read at trace time."""
    monkeypatch.setattr(qp, "_BATCH_FIRST_FORM", None)
    probs = tuple(np.asarray(v, np.float32) for v in random_qp_batch(1012, 64, 12, 24))
    s1 = _batch_first_settings(QPSettings(**IPM), 7, 0)
    refine = (s1.ipm_predictor_refine_iter, s1.ipm_refine_iter)
    assert refine == _BATCH_FIRST_IPM_REFINE["dual"] == (1, 2)
    assert s1.ipm_form == "dual"
    left = {}
    for p in (0, 1):
        left[p] = _first_pass_unverified(
            dataclasses.replace(s1, ipm_predictor_refine_iter=p), probs
        )
    print("dual first pass unverified by predictor refinements:", left)
    assert left[0] >= 2 * left[1] + 10, left


@pytest.mark.parametrize("form", ["primal", None])
def test_batch_first_pass_forms(monkeypatch, form):
    """The first pass's steps in the primal form (the default, qp._BATCH_FIRST_FORM) or the
    settings' (dual) form, the tail's always in the settings' form: every problem solved to
    quadprog's answer (float32, the benchmark's problems, the first pass's default budget)."""
    s = QPSettings(**IPM)
    assert qp._BATCH_FIRST_FORM == "primal" and s.ipm_form == "dual"
    monkeypatch.setattr(qp, "_BATCH_FIRST_FORM", form)  # read at trace time
    assert _batch_first_settings(s, 7, 0).ipm_form == (form or "dual")
    probs = tuple(np.asarray(v, np.float32) for v in random_qp_batch(1012, 64, 12, 24))
    sol = jax.jit(lambda *a: solve_qp_batch(*a, correction_size=16, **IPM))(*probs)
    assert np.all(np.asarray(sol.status) == SOLVED)
    assert_matches_reference(*probs, x=np.asarray(sol.x, np.float64), min_pass_rate=1.0)


def test_primal_form_caps_its_matrix_in_float32(monkeypatch):
    """The primal form's n x n matrix caps D^-1 in float32 (qp._ipm_primal_cap): uncapped
    (equality rows' D^-1 = 1 / delta), its unrolled float32 inverse (as on a GPU) is too
    inaccurate for the steps' refinement, and far more of the first pass's polishes fail the
    KKT test (read at trace time)."""
    assert qp._BATCH_FIRST_FORM == "primal"
    assert qp._ipm_primal_cap(jnp.float32) == 1e4 and qp._ipm_primal_cap(jnp.float64) == np.inf
    probs = tuple(np.asarray(v, np.float32) for v in random_qp_batch(7, 128, 12, 24))
    s1 = _batch_first_settings(QPSettings(**IPM, unroll=True), 8, 0)
    left = {}
    for cap in (1e4, np.inf):
        monkeypatch.setattr(qp, "_IPM_PRIMAL_CAP_F32", cap)
        left[cap] = _first_pass_unverified(s1, probs)
    print("primal first pass unverified by cap:", left)
    assert left[np.inf] >= 2 * left[1e4] + 10, left
