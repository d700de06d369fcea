"""Tests of the interior-point method of cam_push.qp (``QPSettings.method = "ipm"``).

The same random problem buckets as test_qp.py (tests/helpers.py: free variables and free rows
from the padding, equality and one-sided rows), checked against qpsolvers' quadprog / daqp; the
problems the IPM does not solve (infeasible, unbounded) go on to the ADMM, which flags them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    BUCKETS,
    F32_PASS,
    F32_TOL,
    assert_matches_reference,
    assert_same_solve,
    bucket_problems,
    central_difference,
    directions,
    infeasible_batch,
    random_feasible_qp,
    row,
    smooth_instances,
)

from cam_push import qp
from cam_push.qp import (
    DUAL_INFEASIBLE,
    PRIMAL_INFEASIBLE,
    SOLVED,
    IPMSettings,
    PolishSettings,
    QPSettings,
    linalg,
    scaling,
    solve_qp,
)
from cam_push.qp import ipm as ipm_mod

IPM = QPSettings(method="ipm")
CHECK = QPSettings().admm.check_interval
MAX_ITER = IPMSettings().max_iter


def _solve(*a):
    return solve_qp(*a, settings=IPM)


_batched = jax.jit(jax.vmap(_solve))
_single = jax.jit(_solve)


def _x(*a):
    return _solve(*a).x


_batched_jvp = jax.jit(lambda p, d: jax.jvp(jax.vmap(_x), p, d))


@pytest.fixture(scope="module")
def ipm_sets():
    """The two padded buckets of test_qp.py (220 problems, n 6..40), solved by the IPM."""
    sets = []
    for (N, M), (seed, count, n_min) in zip(BUCKETS, ((1, 120, 6), (2, 100, 13)), strict=True):
        probs, _ = bucket_problems(seed, count, N, M, n_min)
        sets.append((probs, _batched(*probs)))
    return sets


def test_ipm_float64_matches_quadprog_and_daqp(ipm_sets):
    for probs, sol in ipm_sets:
        assert np.all(np.isfinite(np.asarray(sol.x)))
        assert np.mean(np.asarray(sol.status) == SOLVED) >= 0.99
        errs = assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.99)
        print("IPM worst rel. error:", {k: float(e.max()) for k, e in errs.items()})
        # residuals reported are those of the returned point
        P, q, A, _, _ = probs
        x, y = np.asarray(sol.x), np.asarray(sol.y)
        dual = np.einsum("bij,bj->bi", P, x) + q + np.einsum("bji,bj->bi", A, y)
        np.testing.assert_allclose(
            np.abs(dual).max(axis=1), np.asarray(sol.dual_residual), rtol=1e-3, atol=1e-9
        )


def test_ipm_needs_few_iterations_and_no_admm(ipm_sets):
    """The point of the method: tens of iterations where ADMM needs hundreds to thousands, and
    (almost) no problem left to the ADMM fallback, so a batch is not held up by a slow tail."""
    for _, sol in ipm_sets:
        it = np.asarray(sol.iterations)
        print("IPM iterations: mean", it.mean(), "max", it.max())
        assert np.mean(it <= MAX_ITER) >= 0.99
        assert it.mean() <= 20
        assert np.all(it >= 1)


def test_ipm_single_and_batched_agree(ipm_sets):
    """Two compiled programs (test_qp.assert_same_solve): exits one interior-point iteration
    apart at most, the polished solutions to round-off."""
    probs, sol = ipm_sets[0]
    for i in (0, 7, 31):
        s = _single(*(a[i] for a in probs))
        assert_same_solve(s, row(sol, i), 1)


def test_ipm_float32_with_active_set_polish():
    """float32: the IPM stalls just short of its tolerance on a few problems (the m x m system
    loses digits near the solution); the polish from its last iterate, with single-row
    corrections, then finds the exact active set, and no problem needs the ADMM."""
    probs, _ = bucket_problems(1, 120, *BUCKETS[0], 6)
    st = QPSettings(method="ipm", polish=PolishSettings(active_set_iter=4))
    f = jax.jit(jax.vmap(lambda *a: solve_qp(*a, settings=st)))
    sol = f(*(jnp.asarray(a, jnp.float32) for a in probs))
    assert sol.x.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(sol.x)))
    errs = assert_matches_reference(
        *probs, x=np.asarray(sol.x), tol=F32_TOL, min_pass_rate=F32_PASS, references=("quadprog",)
    )
    it = np.asarray(sol.iterations)
    print(
        f"IPM float32: pass 1e-4 {np.mean(errs['quadprog'] <= 1e-4):.3f}, "
        f"max err {errs['quadprog'].max():.1e}, iterations mean {it.mean():.1f} max {it.max()}"
    )
    assert np.mean(errs["quadprog"] <= 1e-4) >= 0.97
    assert np.mean(it <= MAX_ITER) >= 0.97


def test_ipm_infeasible_and_unbounded_are_flagged():
    prim, dual = infeasible_batch(11, 16)
    sp, sd = _batched(*prim), _batched(*dual)
    assert np.all(np.asarray(sp.status) == PRIMAL_INFEASIBLE), np.asarray(sp.status)
    assert np.all(np.asarray(sd.status) == DUAL_INFEASIBLE), np.asarray(sd.status)
    for s in (sp, sd):
        for leaf in (s.x, s.y, s.z, s.primal_residual, s.dual_residual):
            assert np.all(np.isfinite(np.asarray(leaf)))
        # the IPM ran its full budget before handing over to the ADMM
        assert np.all(np.asarray(s.iterations) > MAX_ITER // 2)
    # single and batched (two compiled programs): the ADMM fallback's exit one check apart at
    # most, its last iterate's x where both stopped at the same iteration
    s = _single(*(a[0] for a in prim))
    assert_same_solve(s, row(sp, 0), CHECK)


def test_ipm_jvp_matches_finite_differences():
    probs = smooth_instances(6)
    dirs = directions(np.random.default_rng(4), *probs)
    _, tx = _batched_jvp(probs, dirs)
    fd = central_difference(jax.jit(jax.vmap(_x)), probs, dirs)
    rel = np.abs(np.asarray(tx) - fd).max(axis=1) / np.abs(fd).max(axis=1)
    print("IPM JVP rel. error vs central FD:", rel)
    assert np.all(rel <= 1e-4), rel


def test_ipm_unconstrained_and_no_rows():
    rng = np.random.default_rng(5)
    P, q, _, _, _ = qp_problem(rng)
    x_ref = -np.linalg.solve(P, q)
    s = jax.jit(_solve)(P, q, np.zeros((0, P.shape[0])), np.zeros(0), np.zeros(0))
    np.testing.assert_allclose(np.asarray(s.x), x_ref, atol=1e-8)
    assert int(s.status) == SOLVED


def test_spd_inverse_matches_numpy():
    rng = np.random.default_rng(0)
    for k, cond in ((1, 1.0), (7, 1e3), (30, 1e6)):
        Q, _ = np.linalg.qr(rng.standard_normal((k, k)))
        ev = np.geomspace(1.0, cond, k)
        d = np.exp(rng.uniform(-4, 4, k))  # badly scaled rows: the Jacobi scaling's job
        M = d[:, None] * (Q * ev) @ Q.T * d[None, :]
        Minv = np.asarray(jax.jit(lambda M: linalg.spd_inverse(M, False, 1))(jnp.asarray(M)))
        np.testing.assert_allclose(Minv @ M, np.eye(k), atol=1e-7 * cond)
        np.testing.assert_allclose(Minv, Minv.T, atol=0)
        # unrolled, several pivots per pass (the GPU default; k need not divide by the block)
        for block in (1, 2, 3, 4):
            f = jax.jit(lambda M, b=block: linalg.spd_inverse(M, True, b))
            Mb = np.asarray(f(jnp.asarray(M)))
            np.testing.assert_allclose(Mb @ M, np.eye(k), atol=1e-7 * cond)
            np.testing.assert_allclose(Mb, Minv, rtol=0, atol=1e-9 * cond * np.abs(Minv).max())


def test_blocked_spd_inverse_float32_as_accurate_as_single_pivots():
    """The default block of the unrolled inverse keeps single pivots' float32 accuracy on
    ill-conditioned, badly scaled SPD matrices (the IPM's Schur matrices are such)."""
    rng = np.random.default_rng(1)
    for k in (12, 24):
        Ms, refs = [], []
        for _ in range(30):
            Q, _ = np.linalg.qr(rng.standard_normal((k, k)))
            d = np.exp(rng.uniform(-6, 6, k))
            M = d[:, None] * (Q * np.geomspace(1.0, 1e-5, k)) @ Q.T * d[None, :]
            Ms.append(M)
            refs.append((d, np.linalg.inv(M)))
        M32 = jnp.asarray(np.stack(Ms), jnp.float32)

        def errors(block, M32=M32, refs=refs):
            f = jax.jit(jax.vmap(lambda A: linalg.spd_inverse(A, True, block)))
            X = np.asarray(f(M32), np.float64)
            return np.array(
                [
                    np.linalg.norm(d[:, None] * (x - r) * d[None, :])
                    / np.linalg.norm(d[:, None] * r * d[None, :])
                    for x, (d, r) in zip(X, refs, strict=True)
                ]
            )

        one, dflt = errors(1), errors(IPMSettings().gj_block)
        assert np.median(one) < 1e-2  # cond 1e5 in float32: a few digits
        assert np.median(dflt) <= 2.0 * np.median(one)
        assert np.max(dflt) <= 4.0 * np.max(one)


def test_ipm_stops_at_the_last_finite_iterate_on_breakdown():
    """A step that comes out non-finite ends the loop with the last finite iterate."""
    rng = np.random.default_rng(6)
    P, q, A, l, u = (jnp.asarray(v) for v in qp_problem(rng))
    s = QPSettings(method="ipm")
    tol = s.tolerances.cast(jnp.float64)
    sc = scaling.scale_problem(P, q, A, l, u, s)
    sc = sc._replace(q=sc.q.at[0].set(jnp.nan))  # every step is NaN from the first one
    st = jax.jit(lambda sc: ipm_mod.run(sc, s, tol))(sc)
    start = ipm_mod.start(sc)
    assert bool(st.failed) and not bool(st.converged) and int(st.iteration) == 1
    for a, b in zip((st.x, st.w, st.y, st.z_l, st.z_u), start[1:6], strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a healthy problem does not set the flag
    st = jax.jit(lambda sc: ipm_mod.run(sc, s, tol))(scaling.scale_problem(P, q, A, l, u, s))
    assert bool(st.converged) and not bool(st.failed)


def qp_problem(rng):
    return random_feasible_qp(rng, 8, 12)


def test_ipm_settings_are_validated():
    assert hash(QPSettings(method="ipm")) == hash(QPSettings(method="ipm"))
    assert QPSettings(method="ipm") != QPSettings()
    with pytest.raises(ValueError, match="method"):
        QPSettings(method="simplex")
    with pytest.raises(ValueError, match="max_iter"):
        IPMSettings(max_iter=0)
    for field in ("refine_iter", "predictor_refine_iter"):
        with pytest.raises(ValueError, match=field):
            IPMSettings(**{field: -1})
    with pytest.raises(ValueError, match="form"):
        IPMSettings(form="normal")
    with pytest.raises(ValueError, match="gj_block"):
        IPMSettings(gj_block=0)
    assert "ipm" in qp.METHODS


def test_ipm_polish_after_phases_agree(ipm_sets):
    """IPMSettings.polish_after: the first phase stops after k steps (or at a near iterate)
    for the polish, and only the problems it did not solve resume. k = 2 sends most problems
    to the second phase, None runs one phase to convergence: both find the same solutions as
    the default, batched and single solves agree (the second phase runs inside a batch-level
    "if", control.run_if), and one phase needs at least as many steps."""
    probs, sol_default = ipm_sets[0]
    for after in (2, None):
        st = QPSettings(method="ipm", ipm=IPMSettings(polish_after=after))
        sol = jax.jit(jax.vmap(lambda *a, st=st: solve_qp(*a, settings=st)))(*probs)
        assert np.mean(np.asarray(sol.status) == SOLVED) >= 0.99
        assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.99)
        both = (np.asarray(sol.status) == SOLVED) & (np.asarray(sol_default.status) == SOLVED)
        scale = 1.0 + np.abs(np.asarray(sol_default.x)).max(axis=1)
        diff = np.abs(np.asarray(sol.x) - np.asarray(sol_default.x)).max(axis=1) / scale
        assert np.mean(diff[both] <= 1e-6) >= 0.99, np.sort(diff[both])[-5:]
        it = np.asarray(sol.iterations)
        if after is None:
            assert it.mean() >= np.asarray(sol_default.iterations).mean()
        else:
            # phase 2 ran on some problems, and those were solved
            resumed = (it > after) & (np.asarray(sol.status) == SOLVED)
            assert resumed.any() and (it <= after).any()
            single = jax.jit(lambda *a, st=st: solve_qp(*a, settings=st))
            for i in (int(np.argmax(it > after)), int(np.argmax(it <= after))):
                s = single(*(a[i] for a in probs))
                assert_same_solve(s, row(sol, i), 1)  # two compiled programs


def test_ipm_polish_after_is_validated():
    with pytest.raises(ValueError, match="polish_after"):
        IPMSettings(polish_after=0)
    assert IPMSettings(polish_after=None).first_phase == IPMSettings().max_iter


def test_ipm_mixed_batch_keeps_the_solved_problems(ipm_sets):
    """A batch where some problems need the ADMM (infeasible ones) and the rest were solved by
    the IPM path: the ADMM stage runs (``control.run_if``) but leaves the solved problems'
    results as they are in a batch where no problem needs it, and the infeasible ones are
    flagged."""
    probs, sol = ipm_sets[0]
    prim, _ = infeasible_batch(11, 8)
    k = 8
    mixed = tuple(np.concatenate([a[:k], b]) for a, b in zip(probs, prim, strict=True))
    s = _batched(*mixed)
    st = np.asarray(s.status)
    assert np.all(st[k:] == PRIMAL_INFEASIBLE), st
    # another batch shape, so another compiled program (test_qp.assert_same_solve)
    first_k = lambda v: np.asarray(v)[:k]  # noqa: E731
    assert_same_solve(jax.tree.map(first_k, s), jax.tree.map(first_k, sol), 1)


def test_ipm_primal_form_step_is_the_dual_step():
    """IPMSettings.form: the primal n x n form of the Newton system gives the same step as the
    dual m x m form (float64, from the same iterates of bucket 0's problems, padded with free
    variables and free rows). Both solve the same regularized system and refine against the
    same true one; with 4 refinements they agree to 1e-12 (with the default 2, to 2e-8 on a
    first step from the start point: the refinement's residual contraction differs). Not the
    equality rows' duals: the primal form recovers them as ``(A dx - r2) / delta``, which
    amplifies dx's rounding by ``1 / delta`` (1e10 in float64; the next steps' dual residual
    corrects them)."""
    probs, _ = bucket_problems(5, 16, *BUCKETS[0], 6)
    s = QPSettings(method="ipm")
    tol = s.tolerances.cast(jnp.float64)
    near = s.ipm.near_factor
    forms = {
        f: IPMSettings(form=f, refine_iter=4, predictor_refine_iter=4) for f in ("dual", "primal")
    }

    def steps(P, q, A, l, u):
        sc = scaling.scale_problem(0.5 * (P + P.T), q, A, l, u, s)
        ks = ipm_mod.system(sc, False, 1)
        st = ipm_mod.init(sc, tol, near)
        out = []
        for _ in range(4):  # from the start and from three later iterates
            dual = ipm_mod.step(st, sc, ks, forms["dual"], False)
            primal = ipm_mod.step(st, sc, ks, forms["primal"], False)
            out.append((dual, primal))
            st = ipm_mod.measure(dual, sc, tol, near)
        return out, sc.eq

    out, eq = jax.jit(jax.vmap(steps))(*probs)
    eq = np.asarray(eq)
    assert eq.any() and (~eq).any()
    for dual, primal in out:
        for name in ("x", "w", "y", "z_l", "z_u"):
            a, b = np.asarray(getattr(dual, name)), np.asarray(getattr(primal, name))
            scale = 1.0 + np.abs(a).max(axis=1, keepdims=True)
            err = np.abs(a - b) / scale
            if name == "y":
                err = np.where(eq, 0.0, err)
            np.testing.assert_array_less(err, 1e-10, err_msg=name)


def test_ipm_primal_form_matches_quadprog():
    """solve_qp with the primal form's steps, float64: the answers of quadprog and daqp."""
    probs, _ = bucket_problems(6, 40, *BUCKETS[0], 6)
    st = QPSettings(method="ipm", ipm=IPMSettings(form="primal"))
    sol = jax.jit(jax.vmap(lambda *a: solve_qp(*a, settings=st)))(*probs)
    assert np.mean(np.asarray(sol.status) == SOLVED) >= 0.99
    assert np.asarray(sol.iterations).mean() <= 20  # no ADMM fallback to speak of
    assert_matches_reference(*probs, x=np.asarray(sol.x), min_pass_rate=0.99)
