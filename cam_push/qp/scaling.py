"""Scaling of a QP and the residuals of a scaled iterate in the problem's own units.

Ruiz equilibration of the KKT matrix ``[[P, A'], [A, 0]]`` plus cost scaling (OSQP): with
``D (n,)``, ``E (m,)`` and ``c > 0`` the scaled problem is ``Ps = c D P D``, ``qs = c D q``,
``As = E A D``, ``ls = E l``, ``us = E u``; its solution maps back as ``x = D xs``,
``y = E ys / c``, ``z = zs / E``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cam_push.qp.control import loop_unroll
from cam_push.qp.linalg import inf_norm, safe_div
from cam_push.qp.types import INF, QPSettings


class Scaled(NamedTuple):
    """A scaled problem (one problem's shapes), with its scaling and row classes."""

    P: jax.Array  # (n, n) c D P D, symmetrized
    q: jax.Array  # (n,) c D q
    A: jax.Array  # (m, n) E A D
    l: jax.Array  # (m,) E l (-INF where infinite)
    u: jax.Array  # (m,) E u (+INF where infinite)
    D: jax.Array  # (n,) column scaling
    E: jax.Array  # (m,) row scaling
    c: jax.Array  # () cost scaling
    eq: jax.Array  # (m,) bool equality rows
    free: jax.Array  # (m,) bool rows with both bounds infinite
    l_inf: jax.Array  # (m,) bool l = -inf
    u_inf: jax.Array  # (m,) bool u = +inf


def ruiz(P, q, A, iters: int, unroll: bool = False):
    """Ruiz equilibration of ``[[P, A'], [A, 0]]`` and cost scaling, ``iters`` passes (static).
    Returns ``(D (n,), E (m,), c ())``."""
    n, m = P.shape[0], A.shape[0]
    dt = P.dtype
    D = jnp.ones(n, dt)
    E = jnp.ones(m, dt)
    c = jnp.ones((), dt)

    def clip_norm(v):
        # Zero (padding) columns/rows get scale 1, huge ones are capped like OSQP.
        return jnp.where(v < 1e-4, 1.0, jnp.minimum(v, 1e4))

    def body(_, carry):
        D, E, c = carry
        Ps = c * D[:, None] * P * D[None, :]
        As = E[:, None] * A * D[None, :]
        col = jnp.maximum(jnp.max(jnp.abs(Ps), axis=0), jnp.max(jnp.abs(As), axis=0, initial=0.0))
        row = jnp.max(jnp.abs(As), axis=1, initial=0.0)
        dD = 1.0 / jnp.sqrt(clip_norm(col))
        dE = 1.0 / jnp.sqrt(clip_norm(row)) if m else E
        D = D * dD
        E = E * dE
        Ps = c * D[:, None] * P * D[None, :]
        qs = c * D * q
        gamma = jnp.maximum(jnp.mean(jnp.max(jnp.abs(Ps), axis=0)), inf_norm(qs))
        c = c / clip_norm(gamma)
        return D, E, c

    return lax.fori_loop(0, iters, body, (D, E, c), unroll=loop_unroll(unroll, iters))


def scale_problem(P, q, A, l, u, s: QPSettings) -> Scaled:
    """The scaled problem of ``P (n, n)`` (symmetric), ``q (n,)``, ``A (m, n)``, ``l, u (m,)``
    with ``s.scaling_iter`` Ruiz passes (0: unscaled). Bounds beyond ``INF`` are infinite;
    a row is an equality where ``|u - l| <= 1e-9 max(1, |l|)``."""
    dt = P.dtype
    l_inf = l <= -INF
    u_inf = u >= INF
    eq = (~l_inf) & (~u_inf) & (jnp.abs(u - l) <= 1e-9 * jnp.maximum(1.0, jnp.abs(l)))
    free = l_inf & u_inf
    if s.scaling_iter > 0:
        D, E, c = ruiz(P, q, A, s.scaling_iter, s.unrolled())
    else:
        D, E, c = jnp.ones(P.shape[0], dt), jnp.ones(A.shape[0], dt), jnp.ones((), dt)
    Ps = c * D[:, None] * P * D[None, :]
    Ps = 0.5 * (Ps + Ps.T)
    qs = c * D * q
    As = E[:, None] * A * D[None, :]
    ls = jnp.where(l_inf, -INF, E * jnp.maximum(l, -INF))
    us = jnp.where(u_inf, INF, E * jnp.minimum(u, INF))
    return Scaled(Ps, qs, As, ls, us, D, E, c, eq, free, l_inf, u_inf)


class Residuals(NamedTuple):
    """Residuals of a scaled iterate (x, z, y)."""

    primal: jax.Array  # () |Ax - z|_inf, unscaled
    primal_norm: jax.Array  # () max(|Ax|_inf, |z|_inf), unscaled (the relative test's scale)
    dual: jax.Array  # () |Px + q + A'y|_inf, unscaled
    dual_norm: jax.Array  # () max(|Px|_inf, |A'y|_inf, |q|_inf), unscaled
    primal_rel: jax.Array  # () scaled |Ax - z| / max(|Ax|, |z|) (OSQP's rho rule)
    dual_rel: jax.Array  # () scaled |Px + q + A'y| / max(|Px|, |A'y|, |q|)


def residuals(x, z, y, sc: Scaled) -> Residuals:
    """Unscaled residuals and their normalizers from the scaled iterate ``x (n,), z (m,),
    y (m,)``: ``A x = E^-1 (As xs)``, ``z = E^-1 zs``, ``Px + q + A'y = D^-1 c^-1 (Ps xs +
    qs + As' ys)``."""
    Dinv_E = 1.0 / sc.E
    Ax = sc.A @ x
    Px = sc.P @ x
    Aty = sc.A.T @ y
    r_prim = inf_norm(Dinv_E * (Ax - z))
    n_prim = jnp.maximum(inf_norm(Dinv_E * Ax), inf_norm(Dinv_E * z))
    cinv_Dinv = 1.0 / (sc.c * sc.D)
    r_dual = inf_norm(cinv_Dinv * (Px + sc.q + Aty))
    n_dual = jnp.maximum(
        jnp.maximum(inf_norm(cinv_Dinv * Px), inf_norm(cinv_Dinv * Aty)),
        inf_norm(cinv_Dinv * sc.q),
    )
    sp = safe_div(inf_norm(Ax - z), jnp.maximum(inf_norm(Ax), inf_norm(z)), 1e-30)
    sd = safe_div(
        inf_norm(Px + sc.q + Aty),
        jnp.maximum(jnp.maximum(inf_norm(Px), inf_norm(Aty)), inf_norm(sc.q)),
        1e-30,
    )
    return Residuals(r_prim, n_prim, r_dual, n_dual, sp, sd)
