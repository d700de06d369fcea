"""Control flow that keeps batched and single solves alike under ``vmap``.

Under ``vmap`` a ``while_loop`` runs as long as some problem's predicate holds and keeps the
others' carry (their iterates stay frozen), and a ``cond`` on a batched predicate runs both
branches for the whole batch. The helpers below build every early exit of the solvers on the
former.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def loop_unroll(unroll: bool, trips: int) -> bool | None:
    """``fori_loop``'s ``unroll`` for ``QPSettings.unrolled()`` (a loop of 0 trips has nothing
    to unroll, and ``unroll=True`` needs at least one)."""
    return True if unroll and trips > 0 else None


def admm_steps(step, x, z, y, count: int, unroll: bool):
    """``count`` ADMM steps ``step((x, z, y)) -> (x, z, y)`` as one ``fori_loop``: returns the
    last iterate ``(x, z, y)`` and the one before it ``(x_prev, y_prev)``, whose difference the
    infeasibility certificates use (OSQP, Sec. 3.4).

    Shared by the general ADMM (``admm.run``) and the box QP's (``box.solve_box_qp``).
    """

    def one(_, c):
        xk, zk, yk, _, _ = c
        xn, zn, yn = step((xk, zk, yk))
        return xn, zn, yn, xk, yk

    return lax.fori_loop(0, count, one, (x, z, y, x, y), unroll=loop_unroll(unroll, count))


def tree_where(c, a, b):
    """``jnp.where(c, a, b)`` leaf by leaf of two pytrees of the same structure."""
    return jax.tree_util.tree_map(lambda u, v: jnp.where(c, u, v), a, b)


def finite_or(v, fallback):
    """``v`` where finite, else ``fallback``."""
    return jnp.where(jnp.isfinite(v), v, fallback)


def run_if(pred, fn, operand):
    """``fn(operand)`` where ``pred`` (() bool), else ``operand`` (same pytree structure).

    Written as a while loop of at most one trip rather than ``lax.cond``: under ``vmap`` a
    ``cond`` on a batched predicate runs both branches for the whole batch, while a batched
    ``while_loop`` runs its body only as long as some problem's predicate holds and keeps the
    others' carry. So ``fn`` costs nothing in a batch where no problem needs it, and where one
    does, every other problem still gets ``operand`` (batched and single solves agree).
    """

    def body(c):
        _, x = c
        return jnp.zeros((), bool), fn(x)

    return lax.while_loop(lambda c: c[0], body, (jnp.asarray(pred), operand))[1]
