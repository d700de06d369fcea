"""The box QP ``min 1/2 x'Px + q'x  s.t.  lb <= x <= ub`` (:func:`solve_box_qp`), cheaper than
the general solver.

Pipeline (one problem; vmap for batches):

1. Jacobi scaling ``x = D xs`` (``D = diag(P)^-1/2``) plus cost scaling ``c``.
2. Optionally (``BoxSettings.active_set_iter``) primal-dual active-set steps from the warm
   start's active set (:func:`active_set_steps`); a problem they solve exactly runs no ADMM.
3. ADMM with ``A = I`` and a scalar rho: one eigendecomposition ``Ps = V diag(lambda) V'`` gives
   ``(Ps + (sigma + rho) I)^-1 = V diag(1 / (lambda + sigma + rho)) V'`` for every rho, so rho
   is adapted at every check without re-factoring and an iteration is two n x n matvecs.
4. Polish: the SPD system of the free variables at the active set (:func:`fixed_solve`).
5. Unscale; derivatives by :mod:`cam_push.qp.implicit` (structure ``"box"``).

``lb > ub`` anywhere gives ``PRIMAL_INFEASIBLE`` at once (x: 0 clipped to the box's hull).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve

from cam_push.qp.control import admm_steps, finite_or
from cam_push.qp.implicit import implicit_solution
from cam_push.qp.linalg import inf_norm, safe_div
from cam_push.qp.polish import active_sets, kkt_tol, row_kkt_errors
from cam_push.qp.types import (
    DUAL_INFEASIBLE,
    INF,
    MAX_ITER_REACHED,
    PRECISION,
    PRIMAL_INFEASIBLE,
    RUNNING,
    SKIPPED,
    SOLVED,
    QPSettings,
    QPSolution,
    QPState,
    Tolerances,
)


def fixed_solve(Ps, qs, xb, act, s: QPSettings):
    """x of ``min 1/2 x'Ps x + qs'x`` with the variables ``act (n,)`` fixed at ``xb (n,)``
    (scaled box QP).

    One SPD system ``M x = rhs``, ``M = F Ps F + diag(act)`` (F = diag(free)), regularized by
    :meth:`PolishSettings.delta_for` and refined ``polish.refine_iter`` times against the
    exact M; shared by the polish and the active-set steps.
    """
    dt = Ps.dtype
    delta = s.polish.delta_for(dt)
    eye = jnp.eye(Ps.shape[0], dtype=dt)
    fa = act.astype(dt)
    M = (1.0 - fa)[:, None] * Ps * (1.0 - fa)[None, :] + jnp.diag(fa)
    M = M + delta * eye
    rhs = (1.0 - fa) * (-qs - Ps @ xb) + fa * xb
    cf = cho_factor(M, lower=True)
    x = cho_solve(cf, rhs)
    for _ in range(s.polish.refine_iter):
        Mex = M - delta * eye
        x = x + cho_solve(cf, rhs - Mex @ x)
    return x


class ActiveSetCarry(NamedTuple):
    """Carry of the active-set loop (scaled problem, one problem's shapes)."""

    k: jax.Array  # () int32 steps taken
    x: jax.Array  # (n,) solution of the equality-constrained problem of the current set
    y: jax.Array  # (n,) its bound duals (OSQP sign; 0 off the set)
    lower: jax.Array  # (n,) bool, at the lower bound
    upper: jax.Array  # (n,) bool, at the upper bound
    ok: jax.Array  # () bool, (x, y) satisfies the KKT conditions


def active_set_steps(
    Ps, qs, ls, us, l_inf, u_inf, lower, upper, s: QPSettings, stop=None
) -> ActiveSetCarry:
    """Primal-dual active-set method for ``min 1/2 x'Ps x + qs'x, ls <= x <= us`` (scaled).

    Starting from the guessed sets ``lower`` / ``upper``, each step fixes their variables at
    the bounds, solves ``Ps_FF x_F = -(qs + Ps x_A)_F`` for the free ones (:func:`fixed_solve`),
    takes the duals ``y_A = -(Ps x + qs)_A`` and re-guesses the sets by the semismooth-Newton
    rule ``upper: y + (x - us) > 0``, ``lower: y + (x - ls) < 0`` (equal weights: the problem
    is Jacobi-scaled). It stops at a KKT point (free variables inside their bounds, duals of
    the right sign, to :func:`cam_push.qp.polish.kkt_tol`) or after
    ``box.active_set_iter`` steps. Finite termination holds for M-matrices; in general it can
    cycle, hence the step budget and the ADMM fallback. ``stop`` (() bool or None): True
    takes no step (a skipped problem).
    """
    tol = kkt_tol(Ps.dtype)
    lf = jnp.where(l_inf, 0.0, ls)  # finite stand-ins: infinite bounds are never active
    uf = jnp.where(u_inf, 0.0, us)
    no_eq = jnp.zeros(l_inf.shape, bool)

    def solve(lower, upper):
        act = lower | upper
        xb = jnp.where(lower, lf, jnp.where(upper, uf, 0.0))
        x = jnp.where(act, xb, fixed_solve(Ps, qs, xb, act, s))
        y = jnp.where(act, -(Ps @ x + qs), 0.0)
        return x, y

    def kkt_ok(x, y, lower, upper):
        errs = row_kkt_errors(x, y, lower, upper, ls, us, l_inf, u_inf, no_eq, qs)
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
        return finite & (jnp.max(jnp.stack(errs)) <= tol)

    def step(c: ActiveSetCarry) -> ActiveSetCarry:
        upper = (~u_inf) & (c.y + (c.x - uf) > 0.0)
        lower = (~l_inf) & (c.y + (c.x - lf) < 0.0) & ~upper
        x, y = solve(lower, upper)
        return ActiveSetCarry(c.k + 1, x, y, lower, upper, kkt_ok(x, y, lower, upper))

    x, y = solve(lower, upper)
    ok0 = kkt_ok(x, y, lower, upper)
    # a stopped (skipped) problem takes no step: its ok only ends the loop, nobody uses it
    c0 = ActiveSetCarry(
        jnp.ones((), jnp.int32), x, y, lower, upper, ok0 if stop is None else ok0 | stop
    )
    return lax.while_loop(lambda c: (c.k < s.box.active_set_iter) & ~c.ok, step, c0)


def solve_primal(P, q, lb, ub, init, s: QPSettings, tol: Tolerances, skip=None):
    """The box QP's primal solve (never differentiated; module docstring, steps 1-4).

    Args:
      P: (n, n), q: (n,), lb, ub: (n,) of one dtype; init: warm start or None.
      s: settings (``admm``, ``polish``, ``box``, ``scaling_iter``, ``unroll``); tol: the
        tolerances cast to the dtype.
      skip: () bool or None, see :func:`solve_box_qp`'s ``active``.

    Returns ``(lower, upper, QPSolution)``: the active sides ((n,) bool) for the derivative and
    the unscaled solution.
    """
    a = s.admm
    dt = P.dtype
    n = P.shape[0]
    P = 0.5 * (P + P.T)
    l_inf = lb <= -INF
    u_inf = ub >= INF
    # 1. scaling
    dg = jnp.diag(P)
    D = jnp.where(dg > 1e-8, 1.0 / jnp.sqrt(jnp.maximum(dg, 1e-8)), 1.0) if s.scaling_iter else 1.0
    D = jnp.ones(n, dt) * D
    Ps = D[:, None] * P * D[None, :]
    qs = D * q
    c = 1.0 / jnp.clip(jnp.maximum(jnp.mean(jnp.max(jnp.abs(Ps), axis=0)), inf_norm(qs)), 1e-4, 1e4)
    Ps, qs = c * Ps, c * qs
    ls = jnp.where(l_inf, -INF, jnp.maximum(lb, -INF) / D)
    us = jnp.where(u_inf, INF, jnp.minimum(ub, INF) / D)
    lam, V = jnp.linalg.eigh(Ps)
    lam = jnp.maximum(lam, 0.0)
    pinf = jnp.any(lb > ub)

    def kinv(rho, b):
        return V @ ((V.T @ b) / (lam + a.sigma + rho))

    if init is None:
        x0 = jnp.clip(jnp.zeros(n, dt), ls, us)
        y0 = jnp.zeros(n, dt)
        rho0 = jnp.asarray(a.rho, dt)
    else:
        x0 = finite_or(init.x.astype(dt) / D, 0.0)
        y0 = finite_or(init.y.astype(dt) * D * c, 0.0)
        rho0 = jnp.asarray(a.rho, dt) if init.rho is None else init.rho.astype(dt)
        rho0 = jnp.clip(finite_or(rho0, a.rho), a.rho_min, a.rho_max)
    z0 = jnp.clip(x0, ls, us)
    # 2. active-set steps: exact where they reach a KKT point; the ADMM only continues (from
    # their last iterate) where they did not
    pre_solved = jnp.zeros((), bool)
    if s.box.active_set_iter > 0:
        lo0, up0 = active_sets(z0, y0, ls, us, l_inf, u_inf)
        pre = active_set_steps(Ps, qs, ls, us, l_inf, u_inf, lo0, up0, s, stop=skip)
        pre_solved = pre.ok & ~pinf
        take = jnp.ones((), bool) if skip is None else ~skip  # a skipped problem keeps its start
        x0 = jnp.where(take & jnp.all(jnp.isfinite(pre.x)), pre.x, x0)
        y0 = jnp.where(take & jnp.all(jnp.isfinite(pre.y)), pre.y, y0)
        z0 = jnp.clip(x0, ls, us)

    # 3. ADMM
    def step(rho, c3):
        x, z, y = c3
        xt = kinv(rho, a.sigma * x - qs + rho * z - y)
        xn = a.alpha * xt + (1.0 - a.alpha) * x
        zeta = a.alpha * xt + (1.0 - a.alpha) * z
        zn = jnp.clip(zeta + y / rho, ls, us)
        yn = y + rho * (zeta - zn)
        return xn, zn, yn

    def residuals(x, z, y):
        Px = Ps @ x
        rp = inf_norm(D * (x - z))
        npn = jnp.maximum(inf_norm(D * x), inf_norm(D * z))
        w = 1.0 / (c * D)
        rd = inf_norm(w * (Px + qs + y))
        nd = jnp.maximum(jnp.maximum(inf_norm(w * Px), inf_norm(w * y)), inf_norm(w * qs))
        sp = safe_div(inf_norm(x - z), jnp.maximum(inf_norm(x), inf_norm(z)), 1e-30)
        sd = safe_div(
            inf_norm(Px + qs + y),
            jnp.maximum(jnp.maximum(inf_norm(Px), inf_norm(y)), inf_norm(qs)),
            1e-30,
        )
        return rp, npn, rd, nd, sp, sd

    def chunk(st: QPState):
        x, z, y, xp, yp = admm_steps(
            lambda c: step(st.rho, c), st.x, st.z, st.y, a.check_interval, s.unrolled()
        )
        it = st.iteration + a.check_interval
        rp, npn, rd, nd, sp, sd = residuals(x, z, y)
        converged = (rp <= tol.eps_abs + tol.eps_rel * npn) & (rd <= tol.eps_abs + tol.eps_rel * nd)
        dx = x - xp
        dxn = inf_norm(D * dx)
        eps = tol.eps_dinf * dxn
        Adx = D * dx
        rec = jnp.all(
            jnp.where(
                l_inf & u_inf,
                True,
                jnp.where(u_inf, Adx >= -eps, jnp.where(l_inf, Adx <= eps, jnp.abs(Adx) <= eps)),
            )
        )
        dinf = (
            (dxn > 1e-30)
            & (inf_norm((Ps @ dx) / D) / c <= eps)
            & (jnp.dot(qs, dx) / c <= -eps)
            & rec
        )
        status = jnp.where(
            converged,
            SOLVED,
            jnp.where(
                dinf, DUAL_INFEASIBLE, jnp.where(it >= a.max_iter, MAX_ITER_REACHED, RUNNING)
            ),
        ).astype(jnp.int32)
        rho = st.rho
        if a.adaptive_rho:
            ratio = jnp.where((sp > 0) & (sd > 0), jnp.sqrt(safe_div(sp, sd, 1e-30)), 1.0)
            change = (ratio > a.adaptive_rho_tolerance) | (ratio < 1.0 / a.adaptive_rho_tolerance)
            rho = jnp.where(
                change & (status == RUNNING), jnp.clip(rho * ratio, a.rho_min, a.rho_max), rho
            )
        return QPState(it, x, z, y, xp, yp, rp, rd, status, rho)

    if s.box.active_set_iter > 0 or skip is not None:
        rp0, _, rd0, _, _, _ = residuals(x0, z0, y0)
        if s.box.active_set_iter == 0:  # only a skipped problem reports its start's residuals
            rp0, rd0 = (jnp.where(skip, r, jnp.inf) for r in (rp0, rd0))
    else:
        rp0 = rd0 = jnp.asarray(jnp.inf, dt)
    status0 = jnp.where(pinf, PRIMAL_INFEASIBLE, jnp.where(pre_solved, SOLVED, RUNNING))
    if skip is not None:  # frozen at the warm start: the loop only runs while RUNNING
        status0 = jnp.where(skip, SKIPPED, status0)
    st0 = QPState(
        jnp.zeros((), jnp.int32), x0, z0, y0, x0, y0, rp0, rd0, status0.astype(jnp.int32), rho0
    )
    st = lax.while_loop(lambda st: st.status == RUNNING, chunk, st0)
    xs, zs, ys = st.x, st.z, st.y
    status, rp, rd = st.status, st.primal_residual, st.dual_residual

    # 4. polish
    if s.polish.enabled:
        lower = (~l_inf) & (zs - ls < -ys)
        upper = (~u_inf) & (us - zs < ys) & ~lower
        act = lower | upper
        fa = act.astype(dt)
        xb = jnp.where(lower, ls, jnp.where(upper, us, 0.0))
        xp_ = jnp.clip(fixed_solve(Ps, qs, xb, act, s), ls, us)
        yp_ = fa * (-(Ps @ xp_ + qs))
        rpp, _, rdp, ndp, _, _ = residuals(xp_, xp_, yp_)
        sign_bad = inf_norm(
            jnp.where(lower, jnp.maximum(yp_, 0.0), 0.0)
            + jnp.where(upper, jnp.maximum(-yp_, 0.0), 0.0)
        )
        good = ((status == SOLVED) | (status == MAX_ITER_REACHED)) & jnp.all(jnp.isfinite(xp_))
        good = good & (rdp <= jnp.maximum(rd, tol.eps_abs))
        good = good & (sign_bad / c <= tol.eps_abs + tol.eps_rel * ndp)
        good = good & ~pre_solved  # already exact
        xs = jnp.where(good, xp_, xs)
        zs = jnp.where(good, xp_, zs)
        ys = jnp.where(good, yp_, ys)
        rp = jnp.where(good, rpp, rp)
        rd = jnp.where(good, rdp, rd)
        status = jnp.where(good, SOLVED, status).astype(jnp.int32)

    # 5. unscale; a primal infeasible box (lb > ub somewhere) reports the clipped 0
    x = finite_or(D * xs, 0.0)
    x_inf = jnp.clip(jnp.zeros_like(x), jnp.minimum(lb, ub), jnp.maximum(lb, ub))
    x = jnp.where(pinf, finite_or(x_inf, 0.0), x)
    y = finite_or(ys / (c * D), 0.0)
    z = finite_or(D * zs, 0.0)
    lower = (~l_inf) & (zs - ls < -ys) & ~pinf
    upper = (~u_inf) & (us - zs < ys) & ~lower & ~pinf
    return lower, upper, QPSolution(x, y, z, status, rp, rd, st.iteration, st.rho)


@jax.default_matmul_precision(PRECISION)
def solve_box_qp(
    P: jax.Array,
    q: jax.Array,
    lb: jax.Array,
    ub: jax.Array,
    *,
    init: QPSolution | None = None,
    settings: QPSettings | None = None,
    tolerances: Tolerances | None = None,
    active: jax.Array | None = None,
) -> QPSolution:
    """Solve ``min 1/2 x'Px + q'x  s.t.  lb <= x <= ub`` (one problem; vmap for batches).

    Args:
      P: (n, n) symmetric PSD; q: (n,); lb, ub: (n,) (``-inf`` / ``+inf`` allowed).
      init, settings, tolerances, active: as for :func:`cam_push.qp.solve_qp` (``settings``:
        its ``admm``, ``polish`` and ``box`` fields apply).

    Returns:
      :class:`QPSolution` with ``y: (n,)`` the bound duals (``y > 0``: upper bound active) and
      ``z`` the projected x; ``x`` and ``y`` differentiable w.r.t. P, q, lb, ub.
      ``lb > ub`` anywhere gives ``PRIMAL_INFEASIBLE``.
    """
    s = QPSettings() if settings is None else settings
    P, q, lb, ub = (jnp.asarray(v) for v in (P, q, lb, ub))
    dt = jnp.dtype(s.dtype) if s.dtype is not None else jnp.result_type(P, q, lb, ub, jnp.float32)
    P, q, lb, ub = (v.astype(dt) for v in (P, q, lb, ub))
    n = q.shape[-1]
    if P.shape != (n, n) or lb.shape != (n,) or ub.shape != (n,):
        raise ValueError(f"shapes: P {P.shape}, q {q.shape}, lb {lb.shape}, ub {ub.shape}")
    tol = (s.tolerances if tolerances is None else tolerances).cast(dt)
    sg = lax.stop_gradient
    if init is not None:
        init = jax.tree_util.tree_map(sg, init)
    skip = None if active is None else ~jnp.asarray(active, bool)
    lower, upper, sol = solve_primal(sg(P), sg(q), sg(lb), sg(ub), init, s, tol, skip)
    x, y = implicit_solution(
        "box", P, q, None, lb, ub, sol.x, sol.y, lower.astype(dt), upper.astype(dt)
    )
    if skip is not None:  # a skipped problem's x is its (stop-gradient) warm start
        x, y = jnp.where(skip, sol.x, x), jnp.where(skip, sol.y, y)
    return sol._replace(x=x, y=y)
