"""The OSQP-style ADMM on a scaled problem (``QPSettings.method = "admm"``, and the fallback of
the interior-point method).

One iteration, with per-row step sizes ``rho`` (x ``rho_eq_scale`` on equality rows,
``rho_min`` on free rows) and the reduced KKT matrix ``K = P + sigma I + A' diag(rho) A``
(factored once per rho value, :func:`cam_push.qp.linalg.factor`)::

    xt    = K^-1 (sigma x - q + A'(rho z - y))
    x    <- alpha xt + (1 - alpha) x                 (over-relaxation)
    zeta  = alpha A xt + (1 - alpha) z
    z    <- clip(zeta + y / rho, l, u)
    y    <- y + rho (zeta - z)

Early exit: a ``while_loop`` over chunks of ``check_interval`` iterations, with the termination
test and the infeasibility certificates after every chunk; under ``vmap`` converged problems
are frozen, so batched and single solves agree. rho is adapted (OSQP's rule) and K re-factored
only at the static iteration points of :func:`phase_end`, so each phase is a loop with one
factorization.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cam_push.qp import linalg
from cam_push.qp.control import admm_steps
from cam_push.qp.linalg import inf_norm, safe_div
from cam_push.qp.scaling import Scaled, residuals
from cam_push.qp.types import (
    DUAL_INFEASIBLE,
    MAX_ITER_REACHED,
    PRIMAL_INFEASIBLE,
    RUNNING,
    SOLVED,
    ADMMSettings,
    QPSettings,
    QPState,
    Tolerances,
)


class Start(NamedTuple):
    """A start point of the scaled problem: x (n,), z (m,), y (m,) and the scalar rho ()."""

    x: jax.Array
    z: jax.Array
    y: jax.Array
    rho: jax.Array


def rho_vector(rho, sc: Scaled, s: ADMMSettings):
    """(m,) per-row step sizes for the scalar ``rho``."""
    return jnp.where(sc.free, s.rho_min, jnp.where(sc.eq, rho * s.rho_eq_scale, rho))


def factor(rho, sc: Scaled, s: ADMMSettings):
    """The factored reduced KKT matrix ``K = P + sigma I + A' diag(rho) A`` of the scalar
    ``rho`` (:func:`cam_push.qp.linalg.factor`, by ``s.linear_solver``)."""
    n = sc.P.shape[0]
    rv = rho_vector(rho, sc, s)
    K = sc.P + s.sigma * jnp.eye(n, dtype=sc.P.dtype) + (sc.A.T * rv[None, :]) @ sc.A
    return linalg.factor(K, s.linear_solver)


def primal_infeasible(dy, sc: Scaled, eps):
    """OSQP's certificate on the scaled problem from the dual step ``dy (m,)``:
    ``A'dy ~ 0`` and ``u'dy+ + l'dy- < 0`` (relative to ``eps |dy|``). () bool."""
    dy_unsc = sc.E * dy  # unscaled dual direction (up to the positive factor 1/c)
    norm = inf_norm(dy_unsc)
    At_dy = inf_norm((sc.A.T @ dy) / sc.D)
    pos = jnp.maximum(dy, 0.0)
    neg = jnp.minimum(dy, 0.0)
    # Infinite bounds contribute +inf when dy points into them: then not a certificate.
    bad = jnp.any((sc.u_inf & (pos * sc.E > eps * norm)) | (sc.l_inf & (-neg * sc.E > eps * norm)))
    support = jnp.sum(jnp.where(sc.u_inf, 0.0, sc.u * pos)) + jnp.sum(
        jnp.where(sc.l_inf, 0.0, sc.l * neg)
    )
    return (norm > 1e-30) & (At_dy <= eps * norm) & (support <= -eps * norm) & ~bad


def dual_infeasible(dx, sc: Scaled, eps):
    """OSQP's certificate from the primal step ``dx (n,)``: ``P dx ~ 0``, ``q'dx < 0`` and
    ``A dx`` in the recession cone of [l, u]. () bool."""
    dxu = sc.D * dx
    norm = inf_norm(dxu)
    Pdx = inf_norm((sc.P @ dx) / sc.D) / sc.c
    qdx = jnp.dot(sc.q, dx) / sc.c
    Adx = (sc.A @ dx) / sc.E
    tol = eps * norm
    ok_rows = jnp.where(
        sc.free,
        True,
        jnp.where(sc.u_inf, Adx >= -tol, jnp.where(sc.l_inf, Adx <= tol, jnp.abs(Adx) <= tol)),
    )
    return (norm > 1e-30) & (Pdx <= tol) & (qdx <= -tol) & jnp.all(ok_rows)


def step(F, rv, xzy, sc: Scaled, s: ADMMSettings):
    """One ADMM iteration (module docstring) with the factored ``F`` of the step sizes
    ``rv (m,)``; returns the new ``(x, z, y)``."""
    x, z, y = xzy
    rhs = s.sigma * x - sc.q + sc.A.T @ (rv * z - y)
    xt = linalg.solve(F, rhs, s.linear_solver)
    zt = sc.A @ xt
    x_new = s.alpha * xt + (1.0 - s.alpha) * x
    zeta = s.alpha * zt + (1.0 - s.alpha) * z
    z_new = jnp.clip(zeta + y / rv, sc.l, sc.u)
    y_new = y + rv * (zeta - z_new)
    return x_new, z_new, y_new


def check(state: QPState, sc: Scaled, s: ADMMSettings, tol: Tolerances) -> QPState:
    """The termination test and the certificates after a chunk: the state with its residuals
    and status (``RUNNING`` while none applies)."""
    r = residuals(state.x, state.z, state.y, sc)
    converged = (r.primal <= tol.eps_abs + tol.eps_rel * r.primal_norm) & (
        r.dual <= tol.eps_abs + tol.eps_rel * r.dual_norm
    )
    pinf = primal_infeasible(state.y - state.y_prev, sc, tol.eps_pinf)
    dinf = dual_infeasible(state.x - state.x_prev, sc, tol.eps_dinf)
    out_of_iter = state.iteration >= s.max_iter
    status = jnp.where(
        converged,
        SOLVED,
        jnp.where(
            pinf,
            PRIMAL_INFEASIBLE,
            jnp.where(dinf, DUAL_INFEASIBLE, jnp.where(out_of_iter, MAX_ITER_REACHED, RUNNING)),
        ),
    ).astype(jnp.int32)
    return state._replace(primal_residual=r.primal, dual_residual=r.dual, status=status)


def phase_end(p: int, s: ADMMSettings) -> int:
    """Iteration at which rho is adapted for the ``p``-th time (static): every
    ``adaptive_rho_interval`` iterations, rounded up to whole chunks."""
    k = max(1, -(-s.adaptive_rho_interval // s.check_interval))
    return s.check_interval * k * (p + 1)


def run(sc: Scaled, start: Start, s: QPSettings, tol: Tolerances, status0=None) -> QPState:
    """ADMM from ``start`` until a status applies (``s.admm``; ``tol`` cast to the problem's
    dtype). ``status0`` (() int32, default ``RUNNING``) other than ``RUNNING`` freezes the
    problem at its start: the interior-point path passes ``SOLVED`` for the problems it solved
    and ``SKIPPED`` for skipped ones, so under ``vmap`` only the others iterate."""
    a = s.admm
    dt = sc.P.dtype
    n_phases = 1
    while phase_end(n_phases - 1, a) < a.max_iter:
        n_phases += 1
    if not a.adaptive_rho:
        n_phases = 1

    state = QPState(
        iteration=jnp.zeros((), jnp.int32),
        x=start.x,
        z=start.z,
        y=start.y,
        x_prev=start.x,
        y_prev=start.y,
        primal_residual=jnp.asarray(jnp.inf, dt),
        dual_residual=jnp.asarray(jnp.inf, dt),
        status=jnp.asarray(RUNNING if status0 is None else status0, jnp.int32),
        rho=start.rho,
    )

    def chunk(F, rv, st: QPState):
        x, z, y, xp, yp = admm_steps(
            lambda c: step(F, rv, c, sc, a), st.x, st.z, st.y, a.check_interval, s.unrolled()
        )
        st = st._replace(
            x=x, z=z, y=y, x_prev=xp, y_prev=yp, iteration=st.iteration + a.check_interval
        )
        return check(st, sc, a, tol)

    def phase(carry):
        p, st, F = carry
        end = jnp.minimum(phase_end(p, a), a.max_iter) if n_phases > 1 else a.max_iter
        rv = rho_vector(st.rho, sc, a)
        st = lax.while_loop(
            lambda st: (st.status == RUNNING) & (st.iteration < end),
            lambda st: chunk(F, rv, st),
            st,
        )
        if n_phases > 1:
            # OSQP's rho rule on the scaled residuals, at this static point only.
            r = residuals(st.x, st.z, st.y, sc)
            sp, sd = r.primal_rel, r.dual_rel
            ratio = jnp.sqrt(safe_div(sp, sd, 1e-30))
            ratio = jnp.where((sp > 0) & (sd > 0), ratio, 1.0)
            rho_new = jnp.clip(st.rho * ratio, a.rho_min, a.rho_max)
            change = (ratio > a.adaptive_rho_tolerance) | (ratio < 1.0 / a.adaptive_rho_tolerance)
            update = change & (st.status == RUNNING)
            rho_new = jnp.where(update, rho_new, st.rho)
            F_new = factor(rho_new, sc, a)
            F = jnp.where(update, F_new, F)
            st = st._replace(rho=rho_new)
        return p + 1, st, F

    F0 = factor(start.rho, sc, a)
    carry = (jnp.zeros((), jnp.int32), state, F0)
    if n_phases == 1:
        _, state, _ = phase(carry)
    else:
        _, state, _ = lax.while_loop(
            lambda c: (c[1].status == RUNNING) & (c[0] < n_phases), phase, carry
        )
    return state
