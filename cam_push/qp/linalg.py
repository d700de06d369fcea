"""Dense linear algebra of the solvers: norms, the ADMM's reduced KKT factorizations, the
Gauss-Jordan inverse of SPD matrices and the active-set KKT matrix.

Every function handles one problem (vmap for batches) and uses plain array operations or
jax.scipy's LAPACK wrappers; none is differentiated (the solvers' derivatives are implicit,
:mod:`cam_push.qp.implicit`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve

from cam_push.qp.control import loop_unroll


def inf_norm(v):
    """``max |v_i|`` (0 for an empty ``v``)."""
    return jnp.max(jnp.abs(v), initial=0.0)


def safe_div(a, b, tiny):
    """``a / max(b, tiny)``: the primal path is never differentiated, so a plain clamp of the
    denominator suffices."""
    return a / jnp.maximum(b, tiny)


# ---------------------------------------------------------------------------------------------
# The ADMM's reduced KKT matrix K = P + sigma I + A' diag(rho) A (ADMMSettings.linear_solver)
# ---------------------------------------------------------------------------------------------


def factor(K, linear_solver: str):
    """Factor the SPD ``K (n, n)`` for :func:`solve`: its inverse ``(n, n)``
    (``"inverse"``), its lower Cholesky factor ``(n, n)`` (``"cholesky"``), or the inverse
    stacked on K itself, ``(2, n, n)`` (``"inverse_refined"``; one array, so that a
    ``jnp.where`` swaps both at once)."""
    n = K.shape[0]
    cf = cho_factor(K, lower=True)
    if linear_solver == "cholesky":
        return cf[0]
    Kinv = cho_solve(cf, jnp.eye(n, dtype=K.dtype))
    Kinv = 0.5 * (Kinv + Kinv.T)
    if linear_solver == "inverse_refined":
        return jnp.stack([Kinv, K])
    return Kinv


def solve(F, b, linear_solver: str):
    """``K^-1 b`` with ``F = factor(K, linear_solver)``."""
    if linear_solver == "inverse":
        return F @ b
    if linear_solver == "inverse_refined":
        x = F[0] @ b
        # The residual is computed with K itself (its entries are exact to eps in float32), so
        # it is accurate where the inverse's product is not (ADMMSettings.linear_solver).
        return x + F[0] @ (b - F[1] @ x)
    return cho_solve((F, True), b)


# ---------------------------------------------------------------------------------------------
# Gauss-Jordan inverse of SPD matrices (the interior-point steps, the Schur polish)
# ---------------------------------------------------------------------------------------------


def gj_pivot(S, j, idx, tiny):
    """One Gauss-Jordan step of the in-place inverse: eliminate pivot ``j`` of ``S (k, k)``
    (``idx``: ``arange(k)``; ``tiny``: the clamp of a vanishing pivot)."""
    p = S[j, j]
    p = jnp.where(jnp.abs(p) > tiny, p, tiny)  # clamp before the divide (breakdown only)
    r = S[j, :] / p
    c = S[:, j]
    upd = S - c[:, None] * r[None, :]
    rj = idx[:, None] == j
    cj = idx[None, :] == j
    return jnp.where(
        rj & cj, 1.0 / p, jnp.where(rj, r[None, :], jnp.where(cj, -c[:, None] / p, upd))
    )


def gj_block(S, j0, b, tiny):
    """Eliminate the pivots ``j0 .. j0 + b - 1`` of ``S (k, k)`` in one pass (static ``j0``,
    ``b``).

    Mathematically ``b`` single steps, reassociated: the b x b pivot block's own inverse
    ``Pi`` (single steps on b x b), then the rest of the matrix updated by the rank-b term
    ``S - C Pi R`` written as b outer products, so that it is one elementwise pass over S
    instead of b (under vmap each pass reads and writes the whole batch of matrices). The
    reassociation costs float32 accuracy as b grows (``IPMSettings.gj_block``).
    """
    k = S.shape[0]
    J = slice(j0, j0 + b)
    Pi = S[J, J]
    ib = jnp.arange(b)
    for j in range(b):
        Pi = gj_pivot(Pi, j, ib, tiny)
    C = S[:, J]  # (k, b)
    R = S[J, :]  # (b, k)
    PR = sum(Pi[:, a][:, None] * R[a][None, :] for a in range(b))  # (b, k): Pi R
    CP = sum(C[:, a][:, None] * Pi[a][None, :] for a in range(b))  # (k, b): C Pi
    upd = S - sum(C[:, a][:, None] * PR[a][None, :] for a in range(b))
    rows = jnp.pad(PR, ((j0, k - j0 - b), (0, 0)))
    cols = jnp.pad(-CP, ((0, 0), (j0, k - j0 - b)))
    blk = jnp.pad(Pi, ((j0, k - j0 - b), (j0, k - j0 - b)))
    idx = jnp.arange(k)
    inJ = (idx >= j0) & (idx < j0 + b)
    return jnp.where(
        inJ[:, None] & inJ[None, :],
        blk,
        jnp.where(inJ[:, None], rows, jnp.where(inJ[None, :], cols, upd)),
    )


def spd_inverse(M, unroll: bool, block: int):
    """Inverse of a symmetric positive definite ``(k, k)`` matrix by Gauss-Jordan elimination
    on its Jacobi-scaled form (no pivoting: every pivot of an SPD matrix is a positive Schur
    complement). Returns the symmetrized ``(k, k)`` inverse.

    Written with plain array operations rather than LAPACK: jaxlib's batched LAPACK kernels on
    CPU each block on the shared intra-op thread pool, and two running at once (the interior-
    point loop beside the ADMM's factorizations) can deadlock it; on GPU it is fused rank-1
    (unrolled: rank-``block``) updates instead of a batched library call per iteration. The
    Jacobi scaling makes the pivots O(1), so rows with huge diagonals (inactive constraints,
    ``1 / Sigma`` large) neither overflow nor swamp the others. ``unroll`` (static): the pivots
    as straight-line code, ``block`` (static, ``IPMSettings.gj_block``) of them per pass
    (:func:`gj_block`); as a loop, one per trip.
    """
    k = M.shape[0]
    if k == 0:  # a problem without rows: nothing to invert (and nothing to index)
        return M
    dt = M.dtype
    tiny = jnp.finfo(dt).tiny
    # d > 0 for SPD M; the clamp keeps a broken-down (non-SPD) input finite up to here, the
    # caller's finiteness check catches the rest.
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(M), tiny))
    S = d[:, None] * M * d[None, :]
    idx = jnp.arange(k)
    if unroll and block > 1:
        for j0 in range(0, k, block):
            S = gj_block(S, j0, min(block, k - j0), tiny)
        Sinv = S
    else:
        Sinv = lax.fori_loop(
            0, k, lambda j, S: gj_pivot(S, j, idx, tiny), S, unroll=loop_unroll(unroll, k)
        )
    Minv = d[:, None] * Sinv * d[None, :]
    return 0.5 * (Minv + Minv.T)


# ---------------------------------------------------------------------------------------------
# Active-set KKT matrix (the polish, the derivatives)
# ---------------------------------------------------------------------------------------------


def kkt_matrix(P, A, active, delta):
    """``[[P, A' Da], [Da A, -(I - Da) - delta Da]]`` with ``Da = diag(active)``: the KKT
    matrix of the rows ``active (m,)`` at their bounds, the others' duals held at 0,
    ``(n + m, n + m)``."""
    m = A.shape[0]
    a = active.astype(P.dtype)
    Aa = a[:, None] * A
    br = -jnp.diag((1.0 - a) + delta * a) if m else jnp.zeros((0, 0), P.dtype)
    top = jnp.concatenate([P, Aa.T], axis=1)
    bot = jnp.concatenate([Aa, br], axis=1)
    return jnp.concatenate([top, bot], axis=0)
