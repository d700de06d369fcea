"""The primal-dual interior-point method on a scaled problem (``QPSettings.method = "ipm"``).

Each row's value is a variable ``w`` (``A x = w``, ``l <= w <= u``): a row with a finite lower
bound has the slack ``s_l = w - l > 0`` and its multiplier ``z_l > 0``, one with a finite upper
bound ``s_u = u - w > 0`` and ``z_u > 0``; ``y = z_u - z_l`` is then OSQP's dual. Equality rows
hold ``w = l`` (y free), free rows ``y = 0``. Mehrotra predictor-corrector steps
(:func:`step`) solve the Newton system through explicit inverses (:func:`cam_push.qp.linalg.
spd_inverse`, Gauss-Jordan, no LAPACK), with iterative refinement against the true system.
The loop (:func:`iterate`) stops at convergence (OSQP's residuals with ``z = w`` and the
complementarity within the tolerances), after its budget, or at the last finite iterate where a
step breaks down.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cam_push.qp.control import tree_where
from cam_push.qp.linalg import safe_div, spd_inverse
from cam_push.qp.scaling import Scaled, residuals
from cam_push.qp.types import INF, IPMSettings, QPSettings, Tolerances


class IPMState(NamedTuple):
    """Primal-dual interior-point iterate of the scaled problem (one problem).

    Attributes:
      iteration: () int32 iterations run.
      x: (n,), w: (m,), y: (m,), z_l: (m,), z_u: (m,) (z_l, z_u are 0 on rows without that bound).
      primal_residual, dual_residual: () unscaled residuals (:func:`cam_push.qp.scaling.
        residuals` with ``z = w``).
      complementarity: () unscaled max_i of (w - l) z_l and (u - w) z_u.
      converged: () bool, residuals and complementarity within the tolerances.
      near: () bool, residuals and complementarity within ``IPMSettings.near_factor`` times the
        tolerances: where the method stops unconverged, its iterate is then worth starting the
        ADMM from (not so on infeasible or unbounded problems, whose iterates diverge).
      failed: () bool, a step came out non-finite (a factorization broke down, e.g. in float32
        close to the solution); the iterate is the last finite one and the loop stops.
    """

    iteration: jax.Array
    x: jax.Array
    w: jax.Array
    y: jax.Array
    z_l: jax.Array
    z_u: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    complementarity: jax.Array
    converged: jax.Array
    near: jax.Array
    failed: jax.Array


class IPMSystem(NamedTuple):
    """Iteration-independent parts of the Newton system (scaled problem), also used by the
    Schur polish (:mod:`cam_push.qp.polish`)."""

    Pinv: jax.Array  # (n, n) (P + delta I)^-1
    Ar: jax.Array  # (m, n) A with free rows zeroed
    G: jax.Array  # (m, m) Ar Pinv Ar'


def kkt_delta(dt) -> float:
    """Regularization of the Newton system (scaled units), added to P and to every row's D:
    keeps a singular P, dependent equality rows and more nearly-active rows than n
    (``A P^-1 A'`` has rank <= n) factorizable, also in float32; the step is then slightly
    inexact, which costs an iteration at most (the residuals and the stopping test are always
    those of the true problem)."""
    return 1e-10 if jnp.dtype(dt) == jnp.float64 else 1e-6


def rows(sc: Scaled):
    """``(has_lower, has_upper, lf, uf)``: inequality rows with a finite lower / upper bound,
    and the bounds with infinities replaced by 0 (so no inf ever enters an arithmetic
    branch)."""
    lo = ~sc.l_inf & ~sc.eq
    hi = ~sc.u_inf & ~sc.eq
    lf = jnp.where(sc.l_inf, 0.0, sc.l)
    uf = jnp.where(sc.u_inf, 0.0, sc.u)
    return lo, hi, lf, uf


def slacks(w, lo, hi, lf, uf):
    """``(s_l, s_u)``, 1 where a row has no such bound, so the divisions stay finite (masked
    anyway)."""
    return jnp.where(lo, w - lf, 1.0), jnp.where(hi, uf - w, 1.0)


def measure(st: IPMState, sc: Scaled, tol: Tolerances, near_factor: float) -> IPMState:
    """The iterate with its residuals, complementarity and tests."""
    lo, hi, lf, uf = rows(sc)
    sl, su = slacks(st.w, lo, hi, lf, uf)
    # OSQP's residuals with z = w (w is inside [l, u]: it is interior, or l on equality rows);
    # free rows' w is A x.
    z = jnp.where(sc.free, sc.A @ st.x, st.w)
    r = residuals(st.x, z, st.y, sc)
    # complementarity in unscaled units: slack / E times multiplier E / c
    comp = jnp.maximum(jnp.where(lo, sl * st.z_l, 0.0), jnp.where(hi, su * st.z_u, 0.0)) / sc.c
    comp = jnp.max(comp, initial=0.0)
    tol_p = tol.eps_abs + tol.eps_rel * r.primal_norm
    tol_d = tol.eps_abs + tol.eps_rel * r.dual_norm
    finite = jnp.all(jnp.isfinite(st.x)) & jnp.all(jnp.isfinite(st.y))
    ok = (r.primal <= tol_p) & (r.dual <= tol_d) & (comp <= tol.eps_abs) & finite
    # complementarity too: an infeasible problem's residuals can look small relative to its
    # diverging iterate, its complementarity cannot
    near = (r.primal <= near_factor * tol_p) & (r.dual <= near_factor * tol_d) & finite
    near = near & (comp <= near_factor * tol.eps_abs)
    return st._replace(
        primal_residual=r.primal,
        dual_residual=r.dual,
        complementarity=comp,
        converged=ok,
        near=near,
    )


def start(sc: Scaled) -> IPMState:
    """x = 0; each inequality row's w a unit (or half the gap) inside its bounds, multipliers 1."""
    dt = sc.P.dtype
    n, m = sc.P.shape[0], sc.A.shape[0]
    lo, hi, lf, uf = rows(sc)
    gap = jnp.where(lo & hi, uf - lf, 2.0)
    margin = jnp.minimum(1.0, 0.5 * gap)
    w = jnp.clip(
        jnp.zeros(m, dt), jnp.where(lo, lf + margin, -INF), jnp.where(hi, uf - margin, INF)
    )
    w = jnp.where(sc.eq, lf, jnp.where(sc.free, 0.0, w))
    z_l = jnp.where(lo, 1.0, 0.0).astype(dt)
    z_u = jnp.where(hi, 1.0, 0.0).astype(dt)
    inf = jnp.asarray(jnp.inf, dt)
    return IPMState(
        iteration=jnp.zeros((), jnp.int32),
        x=jnp.zeros(n, dt),
        w=w,
        y=z_u - z_l,
        z_l=z_l,
        z_u=z_u,
        primal_residual=inf,
        dual_residual=inf,
        complementarity=inf,
        converged=jnp.zeros((), bool),
        near=jnp.zeros((), bool),
        failed=jnp.zeros((), bool),
    )


def init(sc: Scaled, tol: Tolerances, near_factor: float, stop=None) -> IPMState:
    """The measured start point. ``stop``: () bool or None; True marks the problem failed (a
    skipped one: it runs no iteration and nothing takes its iterate)."""
    st = measure(start(sc), sc, tol, near_factor)
    if stop is not None:
        st = st._replace(failed=stop, converged=st.converged & ~stop, near=st.near & ~stop)
    return st


def max_step(v, dv, mask, fraction):
    """Largest alpha in (0, 1] with ``v + alpha dv >= (1 - fraction) v`` on the masked
    entries."""
    ratio = jnp.where(mask & (dv < 0.0), -fraction * v / jnp.where(dv < 0.0, dv, -1.0), 1.0)
    return jnp.minimum(1.0, jnp.min(ratio, initial=1.0))


def system(sc: Scaled, unroll: bool, block: int) -> IPMSystem:
    """The iteration-independent inverse ``(P + delta I)^-1`` and ``A P^-1 A'``."""
    dt = sc.P.dtype
    n = sc.P.shape[0]
    Pinv = spd_inverse(sc.P + kkt_delta(dt) * jnp.eye(n, dtype=dt), unroll, block)
    Ar = jnp.where(sc.free[:, None], 0.0, sc.A)
    G = Ar @ Pinv @ Ar.T
    return IPMSystem(Pinv, Ar, 0.5 * (G + G.T))


def step(st: IPMState, sc: Scaled, ks: IPMSystem, ipm: IPMSettings, unroll: bool) -> IPMState:
    """One Mehrotra predictor-corrector step (both solves share one inverse).

    With Sigma = z_l / s_l + z_u / s_u per inequality row, the Newton system of
    ``P x + q + A'y = 0``, ``A x = w``, ``y + z_l - z_u = 0``, ``s_l z_l = s_u z_u = sigma mu``
    reduces to ``[[P, A'], [A, -D]] [dx; dy] = [-r_d; -r_p + (r_y - r_l/s_l + r_u/s_u) / Sigma]``
    with ``D = Sigma^-1`` on inequality rows, ``delta`` on equality rows (w fixed) and 1 on free
    rows (whose A row is zeroed, so y stays 0). D > 0 makes it quasi-definite. ``ipm.form``
    "dual" eliminates dx, leaving the SPD system ``(A P^-1 A' + D) dy = A P^-1 r1 - r2``
    (m x m; ``A P^-1 A'`` is ``ks.G``), "primal" eliminates dy, leaving
    ``(P + delta I + A' D^-1 A) dx = r1 + A' D^-1 r2`` (n x n, formed every step;
    ``dy = D^-1 (A dx - r2)``; in float32 ``D^-1`` is capped, ``IPMSettings.primal_cap_f32``,
    so that only the refinement solves the true system). Each step is one inversion
    (:func:`cam_push.qp.linalg.spd_inverse`, ``unroll`` and ``ipm.gj_block`` static) and
    matvecs; the predictor's and corrector's solves are refined
    ``ipm.predictor_refine_iter`` / ``ipm.refine_iter`` times against the system with the
    true P.
    """
    dt = sc.P.dtype
    lo, hi, lf, uf = rows(sc)
    ineq = lo | hi
    x, w, y, zl, zu = st.x, st.w, st.y, st.z_l, st.z_u
    sl, su = slacks(w, lo, hi, lf, uf)
    n_comp = jnp.maximum(jnp.sum(lo) + jnp.sum(hi), 1)
    mu = (jnp.sum(jnp.where(lo, sl * zl, 0.0)) + jnp.sum(jnp.where(hi, su * zu, 0.0))) / n_comp

    r_d = sc.P @ x + sc.q + sc.A.T @ y
    r_p = jnp.where(sc.free, 0.0, sc.A @ x - w)
    r_y = jnp.where(ineq, y + zl - zu, 0.0)
    sig = jnp.where(lo, zl / sl, 0.0) + jnp.where(hi, zu / su, 0.0)
    # Sigma > 0 on inequality rows (interior iterate); the clamp keeps 1 / Sigma finite where
    # it underflows in float32 (a row far from its bounds with a vanishing multiplier).
    sig = jnp.maximum(sig, jnp.finfo(dt).tiny)
    d22 = jnp.where(ineq, 1.0 / sig, 0.0) + jnp.where(sc.free, 1.0, kkt_delta(dt))
    if ipm.form == "dual":
        Minv = spd_inverse(ks.G + jnp.diag(d22), unroll, ipm.gj_block)

        def kkt_once(r1, r2):
            # [[P, Ar'], [Ar, -D]] [dx; dy] = [r1; r2]:
            # dy = (G + D)^-1 (Ar P^-1 r1 - r2), dx = P^-1 (r1 - Ar' dy)
            dy = Minv @ (ks.Ar @ (ks.Pinv @ r1) - r2)
            return ks.Pinv @ (r1 - ks.Ar.T @ dy), dy

    else:
        # D >= delta on every row, so D^-1 <= 1 / delta stays finite; free rows' Ar rows are 0.
        # In float32 D^-1 is capped: kkt_once then solves a nearby system, the refinement
        # below the true one.
        dinv = jnp.minimum(1.0 / d22, ipm.primal_cap(dt))
        n = sc.P.shape[0]
        H = sc.P + kkt_delta(dt) * jnp.eye(n, dtype=dt) + ks.Ar.T @ (dinv[:, None] * ks.Ar)
        Hinv = spd_inverse(0.5 * (H + H.T), unroll, ipm.gj_block)

        def kkt_once(r1, r2):
            # dx = (P + Ar' D^-1 Ar)^-1 (r1 + Ar' D^-1 r2), dy = D^-1 (Ar dx - r2) (D^-1
            # capped)
            dx = Hinv @ (r1 + ks.Ar.T @ (dinv * r2))
            return dx, dinv * (ks.Ar @ dx - r2)

    def kkt(r1, r2, refine):
        dx, dy = kkt_once(r1, r2)
        # Iterative refinement against the system with the true P: the explicit inverses are
        # accurate to about cond * eps, which float32 needs to recover (float64 keeps it too,
        # at two matvecs a step).
        for _ in range(refine):
            e1 = r1 - (sc.P @ dx + ks.Ar.T @ dy)
            e2 = r2 - (ks.Ar @ dx - d22 * dy)
            ddx, ddy = kkt_once(e1, e2)
            dx, dy = dx + ddx, dy + ddy
        return dx, dy

    def solve(r_l, r_u, refine):
        corr = jnp.where(lo, r_l / sl, 0.0) - jnp.where(hi, r_u / su, 0.0)
        rhs2 = jnp.where(ineq, -r_p + (r_y - corr) / sig, -r_p)
        rhs2 = jnp.where(sc.free, 0.0, rhs2)
        dx, dy = kkt(-r_d, rhs2, refine)
        # dw from the row equation A dx - dw = -r_p (stable where Sigma is tiny); 0 on equality
        # rows (w = l stays), free rows carry no w.
        dw = jnp.where(ineq, sc.A @ dx + r_p, 0.0)
        dzl = jnp.where(lo, (-r_l - zl * dw) / sl, 0.0)
        dzu = jnp.where(hi, (-r_u + zu * dw) / su, 0.0)
        return dx, dy, dw, dzl, dzu

    def step_length(dw, dzl, dzu):
        f = ipm.step_fraction
        a_p = jnp.minimum(max_step(sl, dw, lo, f), max_step(su, -dw, hi, f))
        a_d = jnp.minimum(max_step(zl, dzl, lo, f), max_step(zu, dzu, hi, f))
        return jnp.minimum(a_p, a_d)

    # predictor (affine scaling, sigma = 0); its direction only sets the step length and
    # the centring, so it may be refined less than the corrector's (the step taken)
    _, _, dw_a, dzl_a, dzu_a = solve(
        jnp.where(lo, sl * zl, 0.0), jnp.where(hi, su * zu, 0.0), ipm.predictor_refine_iter
    )
    a_aff = step_length(dw_a, dzl_a, dzu_a)
    mu_aff = (
        jnp.sum(jnp.where(lo, (sl + a_aff * dw_a) * (zl + a_aff * dzl_a), 0.0))
        + jnp.sum(jnp.where(hi, (su - a_aff * dw_a) * (zu + a_aff * dzu_a), 0.0))
    ) / n_comp
    sigma = jnp.clip(safe_div(mu_aff, mu, jnp.finfo(dt).tiny), 0.0, 1.0) ** 3
    # corrector: centring plus Mehrotra's second-order term
    r_l = jnp.where(lo, sl * zl + dw_a * dzl_a - sigma * mu, 0.0)
    r_u = jnp.where(hi, su * zu - dw_a * dzu_a - sigma * mu, 0.0)
    dx, dy, dw, dzl, dzu = solve(r_l, r_u, ipm.refine_iter)
    a = step_length(dw, dzl, dzu)
    return st._replace(
        iteration=st.iteration + 1,
        x=x + a * dx,
        w=w + a * dw,
        y=jnp.where(sc.free, 0.0, y + a * dy),
        z_l=zl + a * dzl,
        z_u=zu + a * dzu,
    )


def iterate(
    st: IPMState, sc: Scaled, ks: IPMSystem, s: QPSettings, tol: Tolerances, limit: int, go
) -> IPMState:
    """Steps while ``go`` (() bool) and the iterate is neither converged nor failed, up to
    ``limit`` iterations in all (static; early exit: under vmap the stopped problems stay
    frozen, and the loop runs no iteration when none has ``go``)."""

    def body(st):
        new = measure(step(st, sc, ks, s.ipm, s.unrolled()), sc, tol, s.ipm.near_factor)
        finite = jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(v)) for v in (new.x, new.w, new.y, new.z_l, new.z_u)])
        )
        # a non-finite step keeps the last finite iterate and ends the loop (ADMM takes over)
        return tree_where(finite, new, st._replace(iteration=new.iteration, failed=True))

    return lax.while_loop(
        lambda st: go & ~st.converged & ~st.failed & (st.iteration < limit), body, st
    )


def run(sc: Scaled, s: QPSettings, tol: Tolerances, stop=None) -> IPMState:
    """Iterations from the start point until converged or ``s.ipm.max_iter`` in one phase
    (``stop``: see :func:`init`)."""
    st = init(sc, tol, s.ipm.near_factor, stop)
    ks = system(sc, s.unrolled(), s.ipm.gj_block)
    return iterate(st, sc, ks, s, tol, s.ipm.max_iter, jnp.ones((), bool))
