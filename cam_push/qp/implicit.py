"""Derivatives of the solvers' solutions: implicit differentiation of the KKT conditions at the
final active set, one ``jax.custom_jvp`` rule for :func:`cam_push.qp.solve_qp` and
:func:`cam_push.qp.solve_box_qp`.

The primal function is the identity on ``(x, y)``, the solution the (never differentiated)
solver returned; its JVP differentiates the KKT conditions with the active sides fixed
(``lower`` / ``upper``, from the final iterate)::

    P dx + A_a' dy_a = -(dP_sym x + dq + dA' y)
    A_a dx           = db_a - dA_a x           (db = dl on lower-active, du on upper-active rows)
    dy_i = 0 on inactive rows

Forward mode is native; reverse mode is JAX's transposition of this linear tangent map. The
cost of a derivative is one factorization, independent of the iteration count. P is
symmetrized, so derivatives w.r.t. P are those of its symmetric part. Exact where the active
set is locally constant (strict complementarity); at a weakly active row it is a one-sided
derivative (the side the solver found).

Two constraint structures (``structure``, static):

* ``"rows"`` (``l <= A x <= u``): one LU of the (n + m) KKT matrix
  (:func:`cam_push.qp.linalg.kkt_matrix`), regularized by ``delta (1 + |P|_inf)`` to keep
  degenerate sets (dependent rows) finite, and one refinement step against the exact matrix.
* ``"box"`` (``A = I``, ``A`` passed as None): the active variables' tangents are ``db`` and
  the free ones solve ``P_FF dx_F = -(dP x + dq + P dx_A)_F``: one SPD system
  ``(F P F + diag(a) + delta (1 + |P|_inf) I) dx = rhs`` (F = diag(free)), by Cholesky;
  ``dy = a (-(dP x + P dx + dq))``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve, lu_factor, lu_solve

from cam_push.qp.linalg import inf_norm, kkt_matrix
from cam_push.qp.types import PRECISION

STRUCTURES = ("rows", "box")


def tangent_delta(dt) -> float:
    """Regularization of the tangent system, relative to ``1 + |P|_inf``."""
    return 1e-12 if jnp.dtype(dt) == jnp.float64 else 1e-7


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def implicit_solution(structure: str, P, q, A, l, u, x, y, lower, upper):
    """Identity on ``(x, y)``, differentiable w.r.t. ``P, q, A, l, u`` (module docstring).

    Args:
      structure: ``"rows"`` or ``"box"`` (static).
      P: (n, n); q: (n,); A: (m, n), or None for ``"box"`` (m = n); l, u: (m,).
      x: (n,), y: (m,): the solution (its own tangents are ignored).
      lower, upper: (m,) float 0/1, the active sides (floats, so that they can be arguments
        of the rule; their tangents are ignored).
    """
    del structure, P, q, A, l, u, lower, upper
    return x, y


@implicit_solution.defjvp
@jax.default_matmul_precision(PRECISION)
def _implicit_solution_jvp(structure, primals, tangents):
    P, _q, A, _l, _u, x, y, lower, upper = primals
    dP, dq, dA, dl, du = tangents[:5]  # tangents of x, y and the masks are ignored
    n = P.shape[0]
    Ps = 0.5 * (P + P.T)
    dPs = 0.5 * (dP + dP.T)
    delta = tangent_delta(P.dtype) * (1.0 + inf_norm(Ps))
    if structure == "box":
        a = jnp.maximum(lower, upper)
        f = 1.0 - a
        # x_A = b_A;  P_FF dx_F = -(dP x + dq + P dx_A)_F  -> one SPD system M dx = rhs with
        # M = F P F + diag(a), F = diag(free).
        db = lower * dl + upper * du
        rhs = f * (-(dPs @ x + dq) - Ps @ (a * db)) + a * db
        M = f[:, None] * Ps * f[None, :] + jnp.diag(a)
        M = M + delta * jnp.eye(n, dtype=P.dtype)
        cf = cho_factor(M, lower=True)
        dx = cho_solve(cf, rhs)
        # y = -(P x + q) on active bounds, 0 on free ones.
        dy = a * (-(dPs @ x + Ps @ dx + dq))
        return (x, y), (dx, dy)
    lower = lower > 0.5
    upper = upper > 0.5
    active = lower | upper
    a = active.astype(P.dtype)
    r1 = -(dPs @ x + dq + dA.T @ y)
    db = jnp.where(lower, dl, jnp.where(upper, du, 0.0))
    r2 = a * (db - dA @ x)
    rhs = jnp.concatenate([r1, r2])
    # The regularization keeps degenerate active sets (dependent rows) finite; one step of
    # iterative refinement against the exact matrix removes its first-order effect.
    Kd = kkt_matrix(Ps, A, active, delta)
    K = kkt_matrix(Ps, A, active, 0.0)
    lu = lu_factor(Kd)
    t = lu_solve(lu, rhs)
    t = t + lu_solve(lu, rhs - K @ t)
    dx = t[:n]
    dy = a * t[n:]
    return (x, y), (dx, dy)
