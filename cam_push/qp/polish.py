"""The polish: the KKT system solved at the active set an iterate points to (scaled problem).

From the iterate ``(x, z, y)`` OSQP's rule guesses the active rows (:func:`active_sets`); the
equality-constrained KKT system of that set, regularized by ``delta`` and refined against the
exact one, gives ``x`` and ``y`` to round-off (:func:`lu_solve`; :func:`schur_solve` is the
same solve through the interior-point method's Schur complement). Optionally single-row
corrections of the set follow (``PolishSettings.active_set_iter``), kept only where they reach
a KKT point (:func:`polish`). :func:`polish_checked` adds the residuals and tests that decide
whether the candidate replaces the iterate.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import lu_factor
from jax.scipy.linalg import lu_solve as _lu_solve

from cam_push.qp.control import tree_where
from cam_push.qp.ipm import IPMSystem
from cam_push.qp.linalg import inf_norm, kkt_matrix, spd_inverse
from cam_push.qp.scaling import Scaled, residuals
from cam_push.qp.types import QPSettings, Tolerances


def active_sets(z, y, l, u, l_inf, u_inf):
    """OSQP's polish rule: lower active where ``z - l < -y``, upper active where ``u - z < y``
    (scaled units; all ``(m,)``). Returns ``(lower, upper)``, (m,) bool, disjoint."""
    lower = (~l_inf) & (z - l < -y)
    upper = (~u_inf) & (u - z < y) & ~lower
    return lower, upper


def active_score(z, y, lower, sc: Scaled):
    """(m,) how clearly each row of the set :func:`active_sets` gives is active: the margin of
    its rule, ``-y - (z - l)`` on the lower side (``y - (u - z)`` on the upper one; inf on
    equality rows, which every set keeps). Finite on the set's rows; elsewhere it may be -inf
    (an infinite bound), never NaN (z is finite)."""
    score = jnp.where(lower, -y - (z - sc.l), y - (sc.u - z))
    return jnp.where(sc.eq, jnp.inf, score)


class Candidate(NamedTuple):
    """A polish candidate (scaled): the KKT solution x (n,), y (m,) (0 off the set) of the set
    lower, upper ((m,) bool) it solves for."""

    x: jax.Array
    y: jax.Array
    lower: jax.Array
    upper: jax.Array


def lu_solve(lower, upper, sc: Scaled, refine: int, delta) -> Candidate:
    """The KKT solution with the rows ``lower`` / ``upper`` at their bounds: one LU
    factorization of the regularized KKT matrix (:func:`cam_push.qp.linalg.kkt_matrix`,
    ``delta``) and ``refine`` (static) steps of iterative refinement against the exact one."""
    n = sc.P.shape[0]
    active = lower | upper
    b = jnp.where(lower, sc.l, jnp.where(upper, sc.u, 0.0))
    rhs = jnp.concatenate([-sc.q, b])
    Kd = kkt_matrix(sc.P, sc.A, active, delta)
    K = kkt_matrix(sc.P, sc.A, active, 0.0)
    lu = lu_factor(Kd)
    sol = _lu_solve(lu, rhs)
    for _ in range(refine):
        sol = sol + _lu_solve(lu, rhs - K @ sol)
    xp, yp = sol[:n], sol[n:]
    return Candidate(xp, jnp.where(active, yp, 0.0), lower, upper)


class SchurOptions(NamedTuple):
    """The first solve of :func:`polish` through the Schur complement (static): its rows
    (``BatchSettings.schur_rows``) and refinement steps (``BatchSettings.schur_refine_iter``)."""

    rows: str
    refine: int


def schur_solve(
    lower,
    upper,
    sc: Scaled,
    ks: IPMSystem,
    opts: SchurOptions,
    delta,
    score,
    unroll: bool,
    block: int,
) -> Candidate:
    """:func:`lu_solve` through the interior-point method's Schur complement: the same
    regularized KKT system ``[[P, A_a'], [A_a, -(I - D_a) - delta D_a]]`` (D_a = diag(active)),
    with x eliminated by the method's ``P^-1`` (``ks.Pinv``, of ``P + delta_ipm I``),
    leaves the SPD system ``(A_a P^-1 A_a' + delta I) y_a = A_a P^-1 r1 - r2`` on the active
    rows (the inactive ones have y = 0). One Gauss-Jordan inverse (:func:`cam_push.qp.linalg.
    spd_inverse`, ``unroll``, ``block``) and matvecs instead of an LU factorization of the
    (n + m) matrix and its triangular solves; ``opts.refine`` steps of iterative refinement
    against the exact KKT matrix (delta 0, the true P) recover what ``delta_ipm`` and the
    explicit inverses cost. Forming ``A_a P^-1 A_a'`` squares the conditioning where active
    rows are nearly dependent, so :func:`cam_push.qp.solve_qp_batch` uses it only for the
    first pass's first solve, whose candidate counts only where KKT-verified.

    ``opts.rows`` "all": the system is m x m, ``D_a G D_a + delta D_a + I - D_a`` with ``G =
    A P^-1 A'``. "gathered" (where n < m): at most ``n`` active rows are gathered into an n x n
    system (padding slots: a zero row of A and a unit diagonal), whose inverse costs (n / m)^3
    of the m x m one, without ``G``. Where more than n rows are active (the set then holds
    nearly active rows besides the optimal ones, and its KKT system is singular), the n of
    largest ``score`` (:func:`active_score`; ties by index) are kept and the rest leave the
    set.

    Args:
      lower, upper: (m,) bool, the rows at their lower / upper bound.
      sc: the scaled problem; ks: its :class:`cam_push.qp.ipm.IPMSystem`.
      delta: the polish's regularization; score: (m,).

    Returns the :class:`Candidate` of the set solved for.
    """
    dt = sc.P.dtype
    n, m = sc.A.shape[1], sc.A.shape[0]
    active = lower | upper
    b = jnp.where(lower, sc.l, jnp.where(upper, sc.u, 0.0))
    gathered = opts.rows == "gathered" and n < m  # static
    if gathered:
        # keep the n active rows of largest score: rank_i = active rows ahead of i (larger
        # score, ties by index), counted pairwise (m x m comparisons, no sort)
        key = jnp.where(active, score, -jnp.inf)
        i = jnp.arange(m)
        ahead = (key[None, :] > key[:, None]) | (
            (key[None, :] == key[:, None]) & (i[None, :] < i[:, None])
        )
        rank = jnp.sum(ahead & active[None, :], axis=1)
        active = active & (rank < n)
        idx = jnp.nonzero(active, size=n, fill_value=m)[0]  # (n,), m on the padding slots
        a = (idx < m).astype(dt)
        ic = jnp.minimum(idx, m - 1)  # an in-range index to gather from (masked by a)
        # free rows are never active (both bounds infinite), so rows of A are those of Ar
        Aa = a[:, None] * ks.Ar[ic]  # (n, n)
        r2 = a * b[ic]
        S = Aa @ ks.Pinv @ Aa.T + jnp.diag(delta * a + (1.0 - a))
        used = jnp.zeros(m, bool).at[idx].set(True, mode="drop")
        lower, upper = lower & used, upper & used
    else:
        a = active.astype(dt)
        Aa = a[:, None] * ks.Ar
        r2 = b
        S = a[:, None] * ks.G * a[None, :] + jnp.diag(delta * a + (1.0 - a))
    Sinv = spd_inverse(S, unroll, block)

    def once(r1, r2):
        # y = S^-1 (A_a P^-1 r1 - r2), x = P^-1 (r1 - A_a' y)
        v = ks.Pinv @ r1
        y = Sinv @ (Aa @ v - r2)
        return v - ks.Pinv @ (Aa.T @ y), y

    r1 = -sc.q
    x, y = once(r1, r2)
    for _ in range(opts.refine):
        # residuals of the exact system: P x + A_a' y = r1, A_a x - (I - D_a) y = r2
        dx, dy = once(r1 - (sc.P @ x + Aa.T @ y), r2 - (Aa @ x - (1.0 - a) * y))
        x, y = x + dx, y + dy
    if gathered:
        y = jnp.zeros(m, dt).at[idx].set(a * y, mode="drop")
    return Candidate(x, jnp.where(lower | upper, y, 0.0), lower, upper)


def kkt_tol(dt) -> float:
    """KKT tolerance of an active-set candidate (scaled, normalized units; see
    :func:`kkt_errors`)."""
    return 1e-9 if jnp.dtype(dt) == jnp.float64 else 1e-5


def kkt_errors(xp, yp, lower, upper, sc: Scaled):
    """Per-row KKT errors of the exact solution ``(xp, yp)`` for the set ``lower`` / ``upper``.

    Returns ``(v_lo, v_up, r_act, w)``, each (m,): bound violations of the rows outside the set
    (lower / upper side), ``|a_i x - b_i|`` of the rows in it (nonzero when the set's rows are
    inconsistent) and the wrong-sign parts of the duals (``y > 0`` on a lower-active row,
    ``y < 0`` on an upper-active one; equality rows have no sign). Primal terms are relative to
    ``1 + |b_i|``, dual ones to ``1 + |q|_inf`` (scaled problem).
    """
    return row_kkt_errors(sc.A @ xp, yp, lower, upper, sc.l, sc.u, sc.l_inf, sc.u_inf, sc.eq, sc.q)


def row_kkt_errors(ax, yp, lower, upper, l, u, l_inf, u_inf, eq, q):
    """:func:`kkt_errors` given the row values ``ax = A x`` (the box QP passes ``x``)."""
    act = lower | upper
    lf = jnp.where(l_inf, 0.0, l)
    uf = jnp.where(u_inf, 0.0, u)
    nb = 1.0 + jnp.maximum(jnp.abs(lf), jnp.abs(uf))
    v_lo = jnp.where(act | l_inf, 0.0, jnp.maximum(lf - ax, 0.0)) / nb
    v_up = jnp.where(act | u_inf, 0.0, jnp.maximum(ax - uf, 0.0)) / nb
    r_act = jnp.where(act, jnp.abs(ax - jnp.where(lower, lf, uf)), 0.0) / nb
    w = jnp.where(lower & ~eq, jnp.maximum(yp, 0.0), 0.0)
    w = w + jnp.where(upper & ~eq, jnp.maximum(-yp, 0.0), 0.0)
    return v_lo, v_up, r_act, w / (1.0 + inf_norm(q))


def polish(
    x_it,
    z_it,
    y_it,
    sc: Scaled,
    s: QPSettings,
    delta,
    verify: bool = False,
    first: Candidate | None = None,
    schur: SchurOptions | None = None,
    system: IPMSystem | None = None,
):
    """Solve the KKT system at the active set of the iterate ``(x_it, z_it, y_it)`` (scaled),
    then up to ``s.polish.active_set_iter`` single-row corrections of that set.

    Each correction changes one row and solves again: while some active row's dual has the
    wrong sign, it drops one; otherwise, while some row outside the set is violated, it adds
    one. Which one is decided by ratio tests from the iterate (which is close to optimal, with
    duals of the right sign): the row dropped is the one whose dual, moving from the iterate's
    ``y`` towards the solved ``y``, crosses zero first (``|y_it| / wrong part`` smallest); the
    row added is the one that, moving from the iterate's ``Ax`` towards the solved ``Ax``,
    leaves its bound first (``slack_it / violation`` smallest). With a loose ADMM tolerance
    the guessed set typically holds the optimal one plus a row or two that are nearly active
    (more rows than variables: the KKT system is singular and its duals are huge along the
    rows' dependency); the dual ratio test is then the dual simplex step and drops exactly the
    extra row. Changing every flagged row at once (plain primal-dual active-set steps) cycles
    on such sets.

    A corrected candidate is returned only when it is KKT-optimal (every error of
    :func:`kkt_errors` below :func:`kkt_tol`); otherwise the first solve is returned, so the
    result with corrections differs from the one without only where a verified optimum was
    found.

    Args:
      verify: (static) test the first candidate even without corrections.
      first: None, or the first solve at the set the iterate points to, already computed (as
        that solve returned it: a gathered Schur solve may leave rows out), which is then not
        solved again (:func:`cam_push.qp.batch.correct`).
      schur, system: None (LU), or the first solve through the Schur complement of the
        interior-point system ``system`` (:func:`schur_solve`); the corrections' solves stay
        LU.

    Returns ``(candidate, verified)``: the :class:`Candidate` and () bool, whether it is
    KKT-optimal; ``verified`` is None where nothing tested it (no corrections and not
    ``verify``, static, or no rows, where the solve is exact).
    """
    refine = s.polish.refine_iter
    lower, upper = active_sets(z_it, y_it, sc.l, sc.u, sc.l_inf, sc.u_inf)
    if first is not None:
        cand = first
    elif schur is not None:
        score = active_score(z_it, y_it, lower, sc)
        unroll, block = s.unrolled(), s.ipm.gj_block
        cand = schur_solve(lower, upper, sc, system, schur, delta, score, unroll, block)
    else:
        cand = lu_solve(lower, upper, sc, refine, delta)
    corrections = s.polish.active_set_iter
    if sc.l.shape[0] == 0 or (corrections <= 0 and not verify):
        return cand, None
    dt = sc.P.dtype
    tol = kkt_tol(dt)
    tiny = jnp.finfo(dt).tiny
    row = jnp.arange(sc.l.shape[0])
    # the iterate's references for the ratio tests: dual magnitude on its side, slack to each
    # bound
    ax_it = sc.A @ x_it
    nb = 1.0 + jnp.maximum(
        jnp.abs(jnp.where(sc.l_inf, 0.0, sc.l)), jnp.abs(jnp.where(sc.u_inf, 0.0, sc.u))
    )
    slack_lo = jnp.maximum(ax_it - sc.l, 0.0) / nb
    slack_up = jnp.maximum(sc.u - ax_it, 0.0) / nb
    ny = 1.0 + inf_norm(sc.q)
    y_lo = jnp.maximum(-y_it, 0.0) / ny  # lower side: y <= 0
    y_up = jnp.maximum(y_it, 0.0) / ny

    def errors(c: Candidate):
        v_lo, v_up, r_act, w = kkt_errors(c.x, c.y, c.lower, c.upper, sc)
        finite = jnp.all(jnp.isfinite(c.x)) & jnp.all(jnp.isfinite(c.y))
        err = jnp.max(jnp.maximum(jnp.maximum(v_lo, v_up), jnp.maximum(r_act, w)), initial=0.0)
        return v_lo, v_up, w, finite & (err <= tol)

    # Every factorization here depends on the previous solve (one chain): with jaxlib 0.10.2
    # on CPU, a vmapped program holding a batched lu_factor and an independent batched
    # cho_factor can hang in block_until_ready.
    v_lo, v_up, w, done = errors(cand)
    if corrections <= 0:
        return cand, done

    def correct(c):
        k, cur, v_lo, v_up, w, _ = c
        # drop: the wrong-sign row whose dual crosses zero first (ties: the larger wrong part)
        y_ref = jnp.where(cur.lower, y_lo, y_up)
        t_drop = jnp.where(w > tol, (y_ref + tol) / jnp.maximum(w, tiny), jnp.inf)
        drop = jnp.any(w > tol) & (row == jnp.argmin(t_drop))
        # add: the violated row that leaves its bound first (ties: the larger violation)
        v = jnp.maximum(v_lo, v_up)
        s_ref = jnp.where(v_lo > 0.0, slack_lo, slack_up)
        t_add = jnp.where(v > tol, (s_ref + tol) / jnp.maximum(v, tiny), jnp.inf)
        add = ~jnp.any(w > tol) & jnp.any(v > tol) & (row == jnp.argmin(t_add))
        lo = (cur.lower & ~drop) | (add & (v_lo > 0.0))
        up = (cur.upper & ~drop) | (add & (v_up > 0.0))
        cur = lu_solve(lo, up, sc, refine, delta)
        v_lo, v_up, w, ok = errors(cur)
        return k + 1, cur, v_lo, v_up, w, ok

    # An early-exit loop: a KKT-optimal candidate stops its problem (under vmap it stays
    # frozen), and a batch runs only as many corrections as its worst problem needs (most
    # need none; each correction is a factorization of the (n + m) KKT matrix).
    k0 = jnp.zeros((), jnp.int32)
    _, cur, _, _, _, done = lax.while_loop(
        lambda c: ~c[5] & (c[0] < corrections),
        correct,
        (k0, cand, v_lo, v_up, w, done),
    )
    return tree_where(done, cur, cand), done


class Polished(NamedTuple):
    """A polish (scaled x, z, y) with its unscaled residuals and checks."""

    x: jax.Array  # (n,)
    z: jax.Array  # (m,) A x clipped to [l, u]
    y: jax.Array  # (m,)
    primal_residual: jax.Array  # ()
    dual_residual: jax.Array  # ()
    finite: jax.Array  # () bool
    sign_ok: jax.Array  # () bool, duals of the active rows on the right side
    ok: jax.Array  # () bool, finite, right signs and both residuals within the tolerances
    lower: jax.Array  # (m,) bool, the rows at their lower bound in the candidate's set
    upper: jax.Array  # (m,) bool, at their upper bound


def polish_checked(
    x,
    z,
    y,
    sc: Scaled,
    s: QPSettings,
    tol: Tolerances,
    verify: bool = False,
    first: Candidate | None = None,
    schur: SchurOptions | None = None,
    system: IPMSystem | None = None,
) -> Polished:
    """:func:`polish` from the scaled iterate ``(x, z, y)``, with the residuals and checks that
    decide whether it replaces that iterate. ``verify`` (static): ``ok`` also asks for a
    KKT-optimal candidate (:func:`polish`'s test), not only for residuals within the
    tolerances. ``first``, ``schur``, ``system``: see :func:`polish`."""
    dt = sc.P.dtype
    delta = s.polish.delta_for(dt)
    cand, verified = polish(x, z, y, sc, s, delta, verify, first, schur, system)
    xp, yp, lower, upper = cand
    zp = jnp.clip(sc.A @ xp, sc.l, sc.u)
    r = residuals(xp, zp, yp, sc)
    # Duals of the reduced system must have the right sign for the active side.
    sign_bad = jnp.where(sc.eq, 0.0, jnp.where(lower, jnp.maximum(yp, 0.0), 0.0))
    sign_bad = sign_bad + jnp.where(sc.eq, 0.0, jnp.where(upper, jnp.maximum(-yp, 0.0), 0.0))
    sign_ok = inf_norm(sign_bad * sc.E / sc.c) <= tol.eps_abs + tol.eps_rel * r.dual_norm
    finite = jnp.all(jnp.isfinite(xp)) & jnp.all(jnp.isfinite(yp))
    ok = (
        finite
        & sign_ok
        & (r.primal <= tol.eps_abs + tol.eps_rel * r.primal_norm)
        & (r.dual <= tol.eps_abs + tol.eps_rel * r.dual_norm)
    )
    if verify and verified is not None:
        ok = ok & verified
    return Polished(xp, zp, yp, r.primal, r.dual, finite, sign_ok, ok, lower, upper)
