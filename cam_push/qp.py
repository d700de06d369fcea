"""Batched, differentiable dense QP solver (OSQP-style ADMM) for the controller's QPs.

Problem (OSQP form)::

    minimize    1/2 x'Px + q'x
    subject to  l <= Ax <= u          (equalities: l = u; one-sided rows: -inf / +inf)

with ``P: (n, n)`` symmetric positive semidefinite, ``q: (n,)``, ``A: (m, n)``, ``l, u: (m,)``.

:func:`solve_qp` solves one problem; every argument can be :func:`jax.vmap`-ed (the controller
solves thousands of them per 1 kHz tick), the whole solver is pure and jit-able, and the iteration
budget is static (:class:`QPSettings` is a frozen, hashable dataclass).

Method (see docs/qp.md for the derivation and the measured accuracy):

* Ruiz equilibration of the KKT matrix plus cost scaling (fixed number of passes).
* Dense ADMM in the OSQP form with over-relaxation ``alpha`` and a per-row step size ``rho``
  (x1e3 on equality rows, ``rho_min`` on free rows). The reduced KKT matrix
  ``P + sigma I + A' diag(rho) A`` is factored once per rho value (Cholesky; by default its
  explicit inverse is formed so each iteration is three small matvecs, which batch well on GPU).
* Early exit: a ``while_loop`` over chunks of ``check_interval`` iterations with convergence and
  infeasibility checks after every chunk; under ``vmap`` converged problems are frozen (masked),
  so batched and single solves agree. rho is adapted (OSQP rule) and the matrix re-factored only
  at the static iteration points ``check_interval * 2**k``.
* Infeasibility certificates per OSQP (``delta y`` / ``delta x``); status codes below. ``x`` is
  always finite.
* Polish: with the active set guessed from the ADMM iterate, one solve of the equality-constrained
  KKT system (regularized, with iterative refinement) gives ``x`` to machine precision; it is
  accepted only where it does not worsen the residuals. Optionally (``polish_active_set_iter``)
  single-row corrections of the guessed set follow, kept only where they reach a KKT point;
  with them a loose ADMM tolerance (1e-3) still gives the exact solution on most problems.
* Derivatives: implicit differentiation of the KKT conditions at the final active set with
  :func:`jax.custom_jvp` (forward mode native, reverse mode by JAX's transposition of the linear
  tangent map). The ADMM loop itself is never differentiated.

:func:`solve_box_qp` handles ``lb <= x <= ub`` with a cheaper method (Jacobi scaling, one
eigendecomposition of P so rho can be adapted every check without re-factoring, no A matvecs).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve, lu_factor, lu_solve

__all__ = [
    "DUAL_INFEASIBLE",
    "IPM_FORMS",
    "LINEAR_SOLVERS",
    "MAX_ITER_REACHED",
    "METHODS",
    "PRIMAL_INFEASIBLE",
    "SKIPPED",
    "SOLVED",
    "QPSettings",
    "QPSolution",
    "QPState",
    "solve_box_qp",
    "solve_qp",
    "solve_qp_batch",
]

# Status codes (int32 in QPSolution.status).
SOLVED = 0  #: primal and dual residuals within tolerance
MAX_ITER_REACHED = 1  #: iteration budget spent; x is the last (finite) iterate
PRIMAL_INFEASIBLE = 2  #: OSQP certificate: no x satisfies l <= Ax <= u
DUAL_INFEASIBLE = 3  #: OSQP certificate: objective unbounded below on the feasible set
SKIPPED = 4  #: not solved (``active=False``): x, y, z are the warm start's, residuals its own
_RUNNING = -1

# Full float32 precision in every matmul: on GPUs the default (TF32 / bf16 passes) has ~1e-3
# relative error, which stalls ADMM's residuals above any useful tolerance.
_PRECISION = "highest"

# Bounds beyond this magnitude are treated as infinite (OSQP uses 1e30; 1e20 stays finite after
# scaling in float32 too).
_INF = 1e20


# ``QPSettings.linear_solver`` values (the benchmarks' ``--wrench-linear-solver`` too).
LINEAR_SOLVERS = ("inverse", "inverse_refined", "cholesky")
# ``QPSettings.method`` values.
METHODS = ("admm", "ipm")
# Forms of the interior-point Newton system (QPSettings.ipm_form).
IPM_FORMS = ("dual", "primal")


@dataclasses.dataclass(frozen=True)
class QPSettings:
    """Static solver settings (hashable; part of the jit cache key).

    Attributes:
      max_iter: ADMM iteration budget (static).
      eps_abs, eps_rel: OSQP termination tolerances on the unscaled residuals
        ``|Ax - z|_inf <= eps_abs + eps_rel max(|Ax|, |z|)`` and
        ``|Px + q + A'y|_inf <= eps_abs + eps_rel max(|Px|, |A'y|, |q|)``.
      eps_pinf, eps_dinf: infeasibility-certificate tolerances.
      rho: initial step size (scaled problem); ``rho_eq_scale`` multiplies it on equality rows.
      rho_min, rho_max: clip range of rho (``rho_min`` is also used on free rows).
      adaptive_rho: adapt rho at the static points ``check_interval * 2**k``.
      adaptive_rho_tolerance: only re-factor when rho changes by more than this factor.
      sigma: proximal regularization of x.
      alpha: over-relaxation parameter in (0, 2).
      check_interval: iterations per chunk between termination checks.
      scaling_iter: Ruiz equilibration passes (0 disables scaling).
      polish: solve the KKT system at the guessed active set after ADMM.
      polish_refine_iter: iterative-refinement steps of the (regularized) polish solve.
      polish_active_set_iter: active-set corrections after the first polish solve (0: OSQP's
        single guess). Each drops one active row whose dual has the wrong sign or else adds one
        row the polished x violates (chosen by ratio tests from the ADMM iterate) and
        re-solves; a corrected solution is used only when it satisfies the KKT conditions.
        With a loose ADMM tolerance (1e-3, 1e-4) the guess is often a row or two off, and 4-8
        corrections recover the exact solution (see docs/qp.md).
      box_active_set_iter: :func:`solve_box_qp` only: primal-dual active-set (semismooth
        Newton) iterations before ADMM, from the warm start's active set (0: ADMM alone). Each
        fixes the set's variables at their bounds, solves for the free ones and re-guesses the
        set from the primal violations and dual signs; where an iterate satisfies the KKT
        conditions the problem is solved exactly and runs no ADMM iteration (under ``vmap`` the
        ADMM loop then only runs for the problems the active-set steps did not solve, starting
        from their last iterate). With 8 steps the controller's motion QP needed no ADMM
        iteration on 99.9 % of its ticks (CPU measurement, docs/qp.md).
      delta: regularization of the active-set KKT system (polish and derivatives), relative to
        the dtype (``delta * 1`` for float64, ``sqrt(delta)`` floor for float32, see
        :meth:`delta_for`).
      linear_solver: ``"inverse"`` (explicit inverse of the reduced KKT matrix: one matvec per
        iteration, fastest on GPU), ``"inverse_refined"`` (the same inverse plus one step of
        iterative refinement against the matrix itself: three matvecs per iteration) or
        ``"cholesky"`` (two triangular solves per iteration). An explicit inverse is not
        backward stable: in float32 its residual ``|b - K x|`` is about ``cond(K) eps |b|``,
        and on the wrench QP (cond 2e6) the ADMM then stalls at a dual residual far above
        its tolerance and runs its whole budget (docs/performance.md). One refinement step
        multiplies that residual by about ``cond(K) eps`` again. Measured on the 40 wrench QPs
        of tests/test_qp_sim.py (float32, cold starts, at most 1000 iterations): 75
        iterations for ``"inverse_refined"`` and ``"cholesky"`` alike, against a mean of 450
        for ``"inverse"``.
      method: ``"admm"`` (the OSQP-style ADMM above; warm-startable, the controller's choice) or
        ``"ipm"``: a primal-dual interior-point method (Mehrotra predictor-corrector on the
        scaled problem, one m x m SPD inversion per iteration, at most ``ipm_max_iter``
        iterations, no warm start), followed by the polish from its iterate. It needs 6-20
        iterations where the ADMM needs hundreds to thousands, so a batch's time is not set by
        its slowest problem's ADMM tail; pair it with ``polish_active_set_iter=4`` in float32.
        Problems it does not solve (infeasible or unbounded ones among them) continue with the
        ADMM, which flags them with its certificates; the polish, status codes and derivatives
        are those of the ADMM path (docs/qp.md).
      ipm_max_iter: iteration budget of the interior-point method (static).
      ipm_polish_after: the interior-point method's first phase (static): each problem
        iterates until it converges or for this many iterations; then the polish. Only the
        problems the polish did not solve resume the method, up to ``ipm_max_iter`` in all,
        and are polished again. Under ``vmap`` a batch iterates as long as its slowest
        problem, and the polish finds the exact solution from an unconverged iterate on nearly
        every problem, so the first phase cuts the slow tail (4096 random 15 x 30 problems on
        an NVIDIA H200, float32: mean 7.6, at most 40 iterations to convergence; the polish
        after 10 solved every one, 2.3x faster than one phase, docs/performance.md).
        ``None`` (or a value >= ``ipm_max_iter``): one phase to convergence, as before
        2026-12-21's thirty-third session.
      ipm_refine_iter, ipm_predictor_refine_iter: iterative-refinement steps of each
        interior-point step's corrector solve (the step taken) and predictor solve (the
        affine-scaling direction, which sets the step length and the centring). The steps
        solve through explicit inverses, accurate to about ``cond * eps``, which float32
        needs to recover: with 0 / 1 / 2 predictor refinements the first pass of
        :func:`solve_qp_batch` (6 steps, float32, 512 problems of 12 x 24) left 479 / 135 /
        137 problems unverified (docs/qp.md).
      ipm_form: how each interior-point step solves its Newton system: ``"dual"`` (the m x m
        system ``(A P^-1 A' + D) dy = ...``, ``A P^-1 A'`` formed once) or ``"primal"`` (the
        n x n system ``(P + A' D^-1 A) dx = ...``, formed every step: a smaller inverse where
        m > n; ``D^-1`` spans many decades near a solution, so in float32 it is capped at 1e4
        in the matrix, ``_ipm_primal_cap``). The refinements above are against the same full
        system in both. In float32 on the benchmark's 512 problems of 12 x 24 (CPU, unrolled),
        :func:`solve_qp_batch`'s first pass (m x m Schur polish) left 45 problems unverified
        after 7 primal steps, 49 after 7 dual ones; it takes its steps in the primal form
        (docs/qp.md, "Batches").
      dtype: ``None`` keeps the promoted input dtype; ``"float32"`` / ``"float64"`` casts.
      f32_eps_floor: float32 cannot reach tighter residuals reliably; eps_abs/eps_rel are raised
        to at least this value for float32 inputs.
      unroll: unroll the fixed-count inner loops (the ``check_interval`` iterations of an ADMM
        chunk, the Ruiz passes, the interior-point method's Gauss-Jordan steps) into straight-
        line code: True, False, or None (the default) for True where JAX's default backend is
        a GPU and False elsewhere (:meth:`unrolled`). The results are the same up to the
        compiler's order of float operations; the program is larger and compiles slower. On a
        GPU each loop iteration launches its few small kernels separately, and a loop splits
        the CUDA graphs of the kernels around it: unrolled, the controller's CAM-on map took
        23.4 s instead of 27.1 s and every QP benchmark row was 1.2-1.75x faster (NVIDIA
        H200). On a CPU it was 1.4-3x slower (docs/performance.md, docs/qp.md).
    """

    max_iter: int = 4000
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    eps_pinf: float = 1e-5
    eps_dinf: float = 1e-5
    rho: float = 0.1
    rho_eq_scale: float = 1e3
    rho_min: float = 1e-6
    rho_max: float = 1e6
    adaptive_rho: bool = True
    adaptive_rho_tolerance: float = 5.0
    adaptive_rho_interval: int = 50
    sigma: float = 1e-6
    alpha: float = 1.6
    check_interval: int = 25
    scaling_iter: int = 10
    polish: bool = True
    polish_refine_iter: int = 3
    polish_active_set_iter: int = 0
    box_active_set_iter: int = 0
    delta: float = 1e-9
    linear_solver: str = "inverse"
    method: str = "admm"
    ipm_max_iter: int = 40
    ipm_polish_after: int | None = 10
    ipm_refine_iter: int = 2
    ipm_predictor_refine_iter: int = 2
    ipm_form: str = "dual"
    dtype: str | None = None
    f32_eps_floor: float = 1e-4
    unroll: bool | None = None

    def __post_init__(self):
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(
                f"linear_solver must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}"
            )
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.ipm_max_iter < 1:
            raise ValueError(f"ipm_max_iter must be >= 1, got {self.ipm_max_iter}")
        if self.ipm_polish_after is not None and self.ipm_polish_after < 1:
            raise ValueError(f"ipm_polish_after must be >= 1 or None, got {self.ipm_polish_after}")
        if not 0.0 < self.alpha < 2.0:
            raise ValueError(f"alpha must be in (0, 2), got {self.alpha}")
        if self.max_iter < 1 or self.check_interval < 1:
            raise ValueError("max_iter and check_interval must be >= 1")
        if self.ipm_form not in IPM_FORMS:
            raise ValueError(f"ipm_form must be one of {IPM_FORMS}, got {self.ipm_form!r}")
        if self.ipm_refine_iter < 0 or self.ipm_predictor_refine_iter < 0:
            raise ValueError(
                "ipm_refine_iter and ipm_predictor_refine_iter must be >= 0, got "
                f"{self.ipm_refine_iter} and {self.ipm_predictor_refine_iter}"
            )
        if self.polish_active_set_iter < 0 or self.box_active_set_iter < 0:
            raise ValueError("polish_active_set_iter and box_active_set_iter must be >= 0")
        if self.unroll not in (None, False, True):
            raise ValueError(f"unroll must be True, False or None, got {self.unroll!r}")

    def unrolled(self) -> bool:
        """Whether the inner loops are unrolled: ``unroll``, or where it is None, whether JAX's
        default backend (the one a plain ``jit`` compiles for) is a GPU."""
        if self.unroll is None:
            return jax.default_backend() in ("gpu", "cuda", "rocm")
        return self.unroll

    def eps_for(self, dtype) -> tuple[float, float]:
        """(eps_abs, eps_rel) actually used for inputs of ``dtype``."""
        if jnp.dtype(dtype) == jnp.float32:
            return max(self.eps_abs, self.f32_eps_floor), max(self.eps_rel, self.f32_eps_floor)
        return self.eps_abs, self.eps_rel

    def delta_for(self, dtype) -> float:
        """KKT regularization for ``dtype`` (float32 needs more to stay well conditioned)."""
        if jnp.dtype(dtype) == jnp.float32:
            return max(self.delta, 1e-6)
        return self.delta


class QPSolution(NamedTuple):
    """Result of :func:`solve_qp` / :func:`solve_box_qp` (a pytree; batched under vmap).

    Attributes:
      x: (n,) primal solution (differentiable w.r.t. P, q, A, l, u).
      y: (m,) duals of ``l <= Ax <= u`` (OSQP sign: y > 0 upper bound active, y < 0 lower);
        differentiable. For the box QP, m = n (duals of the bounds).
      z: (m,) ``Ax`` projected on [l, u] (warm-start data; not differentiated).
      status: () int32 status code (SOLVED, MAX_ITER_REACHED, PRIMAL_INFEASIBLE, DUAL_INFEASIBLE,
        SKIPPED).
      primal_residual: () ``|Ax - z|_inf`` (unscaled).
      dual_residual: () ``|Px + q + A'y|_inf`` (unscaled).
      iterations: () int32 iterations run (``method="ipm"``: interior-point iterations plus
        those of the ADMM fallback, which are 0 where the interior-point method or the polish
        from its iterate solved the problem).
      rho: () final scalar step size of the scaled problem (warm-start data).
    """

    x: jax.Array
    y: jax.Array
    z: jax.Array
    status: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    iterations: jax.Array
    rho: jax.Array


class QPState(NamedTuple):
    """ADMM state of the scaled problem (internal; shapes for one problem).

    Attributes:
      iteration: () int32 iterations run.
      x: (n,), z: (m,), y: (m,) scaled iterates; x_prev, y_prev: previous iterate (certificates).
      primal_residual, dual_residual: () unscaled residuals at the last check.
      status: () int32, ``-1`` while running.
      rho: () scalar rho of the current factorization.
    """

    iteration: jax.Array
    x: jax.Array
    z: jax.Array
    y: jax.Array
    x_prev: jax.Array
    y_prev: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    status: jax.Array
    rho: jax.Array


def _settings(settings: QPSettings | None, options: dict) -> QPSettings:
    if settings is None:
        return QPSettings(**options)
    return dataclasses.replace(settings, **options) if options else settings


def _unroll(unroll: bool, trips: int) -> bool | None:
    """``fori_loop``'s ``unroll`` for ``QPSettings.unrolled()`` (a loop of 0 trips has nothing
    to unroll, and ``unroll=True`` needs at least one)."""
    return True if unroll and trips > 0 else None


def _inf_norm(v):
    return jnp.max(jnp.abs(v), initial=0.0)


def _safe_div(a, b, tiny):
    # Primal path only (never differentiated), so a plain clamp of the denominator suffices.
    return a / jnp.maximum(b, tiny)


# ---------------------------------------------------------------------------------------------
# Scaling
# ---------------------------------------------------------------------------------------------


def _ruiz(P, q, A, iters, unroll=False):
    """Ruiz equilibration of [[P, A'], [A, 0]] and cost scaling. Returns (D, E, c)."""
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
        gamma = jnp.maximum(jnp.mean(jnp.max(jnp.abs(Ps), axis=0)), _inf_norm(qs))
        c = c / clip_norm(gamma)
        return D, E, c

    return lax.fori_loop(0, iters, body, (D, E, c), unroll=_unroll(unroll, iters))


# ---------------------------------------------------------------------------------------------
# General QP
# ---------------------------------------------------------------------------------------------


class _Scaled(NamedTuple):
    P: jax.Array
    q: jax.Array
    A: jax.Array
    l: jax.Array
    u: jax.Array
    D: jax.Array
    E: jax.Array
    c: jax.Array
    eq: jax.Array  # (m,) bool equality rows
    free: jax.Array  # (m,) bool rows with both bounds infinite
    l_inf: jax.Array  # (m,) bool l = -inf
    u_inf: jax.Array  # (m,) bool u = +inf


def _rho_vec(rho, sc: _Scaled, s: QPSettings):
    return jnp.where(sc.free, s.rho_min, jnp.where(sc.eq, rho * s.rho_eq_scale, rho))


def _factor(rho, sc: _Scaled, s: QPSettings):
    """Factor K = P + sigma I + A' diag(rho) A: its inverse ``(n, n)``, its Cholesky factor
    ``(n, n)``, or (``"inverse_refined"``) the inverse stacked on K itself, ``(2, n, n)``."""
    n = sc.P.shape[0]
    rv = _rho_vec(rho, sc, s)
    K = sc.P + s.sigma * jnp.eye(n, dtype=sc.P.dtype) + (sc.A.T * rv[None, :]) @ sc.A
    cf = cho_factor(K, lower=True)
    if s.linear_solver == "cholesky":
        return cf[0]
    Kinv = cho_solve(cf, jnp.eye(n, dtype=K.dtype))
    Kinv = 0.5 * (Kinv + Kinv.T)
    if s.linear_solver == "inverse_refined":
        # One array, so that the rho update's jnp.where swaps both at once.
        return jnp.stack([Kinv, K])
    return Kinv


def _kkt_solve(F, b, s: QPSettings):
    if s.linear_solver == "inverse":
        return F @ b
    if s.linear_solver == "inverse_refined":
        x = F[0] @ b
        # The residual is computed with K itself (its entries are exact to eps in float32), so
        # it is accurate where the inverse's product is not; see QPSettings.linear_solver.
        return x + F[0] @ (b - F[1] @ x)
    return cho_solve((F, True), b)


def _residuals(x, z, y, sc: _Scaled):
    """Unscaled residuals and normalizers from scaled iterates."""
    Dinv_E = 1.0 / sc.E
    Ax = sc.A @ x
    Px = sc.P @ x
    Aty = sc.A.T @ y
    # unscaled: A x = E^-1 (As xs), z = E^-1 zs, Px+q+A'y = D^-1 c^-1 (Ps xs + qs + As' ys)
    r_prim = _inf_norm(Dinv_E * (Ax - z))
    n_prim = jnp.maximum(_inf_norm(Dinv_E * Ax), _inf_norm(Dinv_E * z))
    cinv_Dinv = 1.0 / (sc.c * sc.D)
    r_dual = _inf_norm(cinv_Dinv * (Px + sc.q + Aty))
    n_dual = jnp.maximum(
        jnp.maximum(_inf_norm(cinv_Dinv * Px), _inf_norm(cinv_Dinv * Aty)),
        _inf_norm(cinv_Dinv * sc.q),
    )
    # scaled quantities for the rho rule
    sp = _safe_div(_inf_norm(Ax - z), jnp.maximum(_inf_norm(Ax), _inf_norm(z)), 1e-30)
    sd = _safe_div(
        _inf_norm(Px + sc.q + Aty),
        jnp.maximum(jnp.maximum(_inf_norm(Px), _inf_norm(Aty)), _inf_norm(sc.q)),
        1e-30,
    )
    return r_prim, n_prim, r_dual, n_dual, sp, sd


def _primal_infeasible(dy, sc: _Scaled, eps):
    """OSQP certificate on the scaled problem: A'dy ~ 0 and u'dy+ + l'dy- < 0."""
    dy_unsc = sc.E * dy  # unscaled dual direction (up to the positive factor 1/c)
    norm = _inf_norm(dy_unsc)
    At_dy = _inf_norm((sc.A.T @ dy) / sc.D)
    pos = jnp.maximum(dy, 0.0)
    neg = jnp.minimum(dy, 0.0)
    # Infinite bounds contribute +inf when dy points into them: then not a certificate.
    bad = jnp.any((sc.u_inf & (pos * sc.E > eps * norm)) | (sc.l_inf & (-neg * sc.E > eps * norm)))
    support = jnp.sum(jnp.where(sc.u_inf, 0.0, sc.u * pos)) + jnp.sum(
        jnp.where(sc.l_inf, 0.0, sc.l * neg)
    )
    return (norm > 1e-30) & (At_dy <= eps * norm) & (support <= -eps * norm) & ~bad


def _dual_infeasible(dx, sc: _Scaled, eps):
    """OSQP certificate: P dx ~ 0, q'dx < 0, A dx in the recession cone of [l, u]."""
    dxu = sc.D * dx
    norm = _inf_norm(dxu)
    Pdx = _inf_norm((sc.P @ dx) / sc.D) / sc.c
    qdx = jnp.dot(sc.q, dx) / sc.c
    Adx = (sc.A @ dx) / sc.E
    tol = eps * norm
    ok_rows = jnp.where(
        sc.free,
        True,
        jnp.where(sc.u_inf, Adx >= -tol, jnp.where(sc.l_inf, Adx <= tol, jnp.abs(Adx) <= tol)),
    )
    return (norm > 1e-30) & (Pdx <= tol) & (qdx <= -tol) & jnp.all(ok_rows)


def _admm_step(F, rv, state_xzy, sc: _Scaled, s: QPSettings):
    x, z, y = state_xzy
    rhs = s.sigma * x - sc.q + sc.A.T @ (rv * z - y)
    xt = _kkt_solve(F, rhs, s)
    zt = sc.A @ xt
    x_new = s.alpha * xt + (1.0 - s.alpha) * x
    zeta = s.alpha * zt + (1.0 - s.alpha) * z
    z_new = jnp.clip(zeta + y / rv, sc.l, sc.u)
    y_new = y + rv * (zeta - z_new)
    return x_new, z_new, y_new


def _check(state: QPState, sc: _Scaled, s: QPSettings, eps_abs, eps_rel):
    r_prim, n_prim, r_dual, n_dual, _, _ = _residuals(state.x, state.z, state.y, sc)
    converged = (r_prim <= eps_abs + eps_rel * n_prim) & (r_dual <= eps_abs + eps_rel * n_dual)
    pinf = _primal_infeasible(state.y - state.y_prev, sc, s.eps_pinf)
    dinf = _dual_infeasible(state.x - state.x_prev, sc, s.eps_dinf)
    out_of_iter = state.iteration >= s.max_iter
    status = jnp.where(
        converged,
        SOLVED,
        jnp.where(
            pinf,
            PRIMAL_INFEASIBLE,
            jnp.where(dinf, DUAL_INFEASIBLE, jnp.where(out_of_iter, MAX_ITER_REACHED, _RUNNING)),
        ),
    ).astype(jnp.int32)
    return state._replace(primal_residual=r_prim, dual_residual=r_dual, status=status)


def _phase_end(p, s: QPSettings):
    """Iteration at which rho is adapted for the p-th time (static schedule)."""
    if s.adaptive_rho_interval > 0:
        k = max(1, -(-s.adaptive_rho_interval // s.check_interval))
        return s.check_interval * k * (p + 1)
    return s.check_interval * 2**p


def _admm(sc: _Scaled, x0, z0, y0, rho0, s: QPSettings, eps_abs, eps_rel, status0=None):
    """ADMM from (x0, z0, y0). ``status0`` (default running) other than ``_RUNNING`` freezes the
    problem at its start point: the IPM path passes SOLVED for the problems it solved, so under
    ``vmap`` only the others iterate."""
    dt = sc.P.dtype
    n_phases = 1
    while _phase_end(n_phases - 1, s) < s.max_iter:
        n_phases += 1
    if not s.adaptive_rho:
        n_phases = 1

    state = QPState(
        iteration=jnp.zeros((), jnp.int32),
        x=x0,
        z=z0,
        y=y0,
        x_prev=x0,
        y_prev=y0,
        primal_residual=jnp.asarray(jnp.inf, dt),
        dual_residual=jnp.asarray(jnp.inf, dt),
        status=jnp.asarray(_RUNNING if status0 is None else status0, jnp.int32),
        rho=rho0,
    )

    def chunk(F, rv, st: QPState):
        def one(_, c):
            x, z, y, _, _ = c
            xn, zn, yn = _admm_step(F, rv, (x, z, y), sc, s)
            return xn, zn, yn, x, y

        x, z, y, xp, yp = lax.fori_loop(
            0,
            s.check_interval,
            one,
            (st.x, st.z, st.y, st.x_prev, st.y_prev),
            unroll=_unroll(s.unrolled(), s.check_interval),
        )
        st = st._replace(
            x=x, z=z, y=y, x_prev=xp, y_prev=yp, iteration=st.iteration + s.check_interval
        )
        return _check(st, sc, s, eps_abs, eps_rel)

    def phase(carry):
        p, st, F = carry
        end = jnp.minimum(_phase_end(p, s), s.max_iter) if n_phases > 1 else s.max_iter
        rv = _rho_vec(st.rho, sc, s)
        st = lax.while_loop(
            lambda st: (st.status == _RUNNING) & (st.iteration < end),
            lambda st: chunk(F, rv, st),
            st,
        )
        if n_phases > 1:
            # OSQP rho rule on the scaled residuals, at this static point only.
            _, _, _, _, sp, sd = _residuals(st.x, st.z, st.y, sc)
            ratio = jnp.sqrt(_safe_div(sp, sd, 1e-30))
            ratio = jnp.where((sp > 0) & (sd > 0), ratio, 1.0)
            rho_new = jnp.clip(st.rho * ratio, s.rho_min, s.rho_max)
            change = (ratio > s.adaptive_rho_tolerance) | (ratio < 1.0 / s.adaptive_rho_tolerance)
            update = change & (st.status == _RUNNING)
            rho_new = jnp.where(update, rho_new, st.rho)
            F_new = _factor(rho_new, sc, s)
            F = jnp.where(update, F_new, F)
            st = st._replace(rho=rho_new)
        return p + 1, st, F

    F0 = _factor(rho0, sc, s)
    carry = (jnp.zeros((), jnp.int32), state, F0)
    if n_phases == 1:
        _, state, _ = phase(carry)
    else:
        _, state, _ = lax.while_loop(
            lambda c: (c[1].status == _RUNNING) & (c[0] < n_phases), phase, carry
        )
    return state


# ---------------------------------------------------------------------------------------------
# Interior-point method (QPSettings.method = "ipm")
# ---------------------------------------------------------------------------------------------


class IPMState(NamedTuple):
    """Primal-dual interior-point iterate of the scaled problem (one problem).

    The rows' values are a variable ``w`` (``A x = w``, ``l <= w <= u``): a row with a finite
    lower bound has the slack ``w - l > 0`` and its multiplier ``z_l > 0``, one with a finite upper
    bound ``u - w > 0`` and ``z_u > 0``; ``y = z_u - z_l`` is then OSQP's dual. Equality rows hold
    ``w = l`` (y free), free rows ``y = 0``.

    Attributes:
      iteration: () int32 iterations run.
      x: (n,), w: (m,), y: (m,), z_l: (m,), z_u: (m,) (z_l, z_u are 0 on rows without that bound).
      primal_residual, dual_residual: () unscaled residuals (as :func:`_residuals`).
      complementarity: () unscaled max_i of (w - l) z_l and (u - w) z_u.
      converged: () bool, residuals and complementarity within the tolerances.
      near: () bool, residuals and complementarity within ``_IPM_NEAR`` times the tolerances:
        where the IPM stops unconverged, its iterate is then worth starting the ADMM from (not
        so on infeasible or unbounded problems, whose iterates diverge).
      failed: () bool, a step came out non-finite (a factorization broke down, e.g. in
        float32 close to the solution); the iterate is the last finite one and the loop stops.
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


# Fraction of the distance to the boundary a step may go (keeps the iterate interior).
_IPM_TAU = 0.995
# See IPMState.near.
_IPM_NEAR = 100.0
# Iterative-refinement steps of the polish's Schur-complement solve (_polish_solve_schur).
_SCHUR_REFINE = 2


# The primal form's cap on D^-1 in float32 (QPSettings.ipm_form; see _ipm_primal_cap).
_IPM_PRIMAL_CAP_F32 = 1e4


def _ipm_primal_cap(dt) -> float:
    """Largest ``D^-1`` the primal form's n x n matrix ``P + delta I + A' D^-1 A`` takes (scaled
    units): float32 1e4 (``_IPM_PRIMAL_CAP_F32``), float64 none. Uncapped, equality rows
    (``D = delta``, so ``D^-1 = 1e6``) and nearly active rows make it so ill-conditioned that
    its float32 inverse is no preconditioner at all; capped, the inverse solves a nearby
    system and the step's iterative refinement against the true one (``D`` uncapped)
    converges where that row's Schur complement is well above 1 / cap. CPU, float32, 512
    problems of 12 x 24, 8 primal first-pass steps, unrolled inverse: 225 polishes unverified
    uncapped, 27 capped (one pivot per pass: 1e4 26, 1e3 25, 1e2 33); 7 steps 45 against the
    dual form's 49."""
    return _IPM_PRIMAL_CAP_F32 if jnp.dtype(dt) == jnp.float32 else float("inf")


def _ipm_delta(dt) -> float:
    """Regularization of the interior-point KKT matrix (scaled units), added to P and to every
    row's D: keeps a singular P, dependent equality rows and more nearly-active rows than n
    (``A P^-1 A'`` has rank <= n) factorizable, also in float32; the Newton step is then
    slightly inexact, which costs an iteration at most (the residuals and the stopping test
    are always those of the true problem)."""
    return 1e-10 if jnp.dtype(dt) == jnp.float64 else 1e-6


def _ipm_rows(sc: _Scaled):
    """(has_lower, has_upper, lf, uf): inequality rows with a finite lower / upper bound, and
    the bounds with infinities replaced by 0 (so no inf ever enters an arithmetic branch)."""
    lo = ~sc.l_inf & ~sc.eq
    hi = ~sc.u_inf & ~sc.eq
    lf = jnp.where(sc.l_inf, 0.0, sc.l)
    uf = jnp.where(sc.u_inf, 0.0, sc.u)
    return lo, hi, lf, uf


def _ipm_slacks(w, lo, hi, lf, uf):
    # 1 where a row has no such bound, so the divisions below stay finite (masked anyway).
    return jnp.where(lo, w - lf, 1.0), jnp.where(hi, uf - w, 1.0)


def _ipm_measure(st: IPMState, sc: _Scaled, eps_abs, eps_rel) -> IPMState:
    lo, hi, lf, uf = _ipm_rows(sc)
    sl, su = _ipm_slacks(st.w, lo, hi, lf, uf)
    # OSQP's residuals with z = w (w is inside [l, u]: it is interior, or l on equality rows);
    # free rows' w is A x.
    z = jnp.where(sc.free, sc.A @ st.x, st.w)
    r_prim, n_prim, r_dual, n_dual, _, _ = _residuals(st.x, z, st.y, sc)
    # complementarity in unscaled units: slack / E times multiplier E / c
    comp = jnp.maximum(jnp.where(lo, sl * st.z_l, 0.0), jnp.where(hi, su * st.z_u, 0.0)) / sc.c
    comp = jnp.max(comp, initial=0.0)
    tol_p, tol_d = eps_abs + eps_rel * n_prim, eps_abs + eps_rel * n_dual
    finite = jnp.all(jnp.isfinite(st.x)) & jnp.all(jnp.isfinite(st.y))
    ok = (r_prim <= tol_p) & (r_dual <= tol_d) & (comp <= eps_abs) & finite
    # complementarity too: an infeasible problem's residuals can look small relative to its
    # diverging iterate, its complementarity cannot
    near = (r_prim <= _IPM_NEAR * tol_p) & (r_dual <= _IPM_NEAR * tol_d) & finite
    near = near & (comp <= _IPM_NEAR * eps_abs)
    return st._replace(
        primal_residual=r_prim,
        dual_residual=r_dual,
        complementarity=comp,
        converged=ok,
        near=near,
    )


def _ipm_start(sc: _Scaled) -> IPMState:
    """x = 0; each inequality row's w a unit (or half the gap) inside its bounds, multipliers 1."""
    dt = sc.P.dtype
    n, m = sc.P.shape[0], sc.A.shape[0]
    lo, hi, lf, uf = _ipm_rows(sc)
    gap = jnp.where(lo & hi, uf - lf, 2.0)
    margin = jnp.minimum(1.0, 0.5 * gap)
    w = jnp.clip(
        jnp.zeros(m, dt), jnp.where(lo, lf + margin, -_INF), jnp.where(hi, uf - margin, _INF)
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


def _max_step(v, dv, mask):
    """Largest alpha in (0, 1] with v + alpha dv >= (1 - tau) v on the masked entries."""
    ratio = jnp.where(mask & (dv < 0.0), -_IPM_TAU * v / jnp.where(dv < 0.0, dv, -1.0), 1.0)
    return jnp.minimum(1.0, jnp.min(ratio, initial=1.0))


def _gj_pivot(S, j, idx, tiny):
    """One Gauss-Jordan step of the in-place inverse: eliminate pivot ``j`` of ``S``."""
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


# Pivots per pass of the unrolled Gauss-Jordan inverse (see _spd_inverse). 2: on an H100
# (float32, B = 65536) a 24 x 24 inverse took 0.037 us per matrix against 0.047 one pivot at a
# time (3: 0.034, 4: 0.030), solve_qp_batch 0.948 against 1.018 us per QP at 12 x 24 and 1.469
# against 1.616 at 15 x 30 (4: 0.975 / 1.459); float32 accuracy on ill-conditioned matrices
# as with single pivots at 2, worse at 4 (a 12 x 12 at cond 1e6: worst of 50 relative errors
# 1e1 against 2e-2).
_GJ_BLOCK = 2


def _gj_block(S, j0, b, tiny):
    """Eliminate the pivots ``j0 .. j0 + b - 1`` of ``S`` in one pass (static ``j0``, ``b``).

    Mathematically ``b`` single steps, reassociated: the b x b pivot block's own inverse
    ``Pi`` (single steps on b x b), then the rest of the matrix updated by the rank-b term
    ``S - C Pi R`` written as b outer products, so that it is one elementwise pass over S
    instead of b (under vmap each pass reads and writes the whole batch of matrices). The
    reassociation costs float32 accuracy as b grows (see ``_GJ_BLOCK``).
    """
    k = S.shape[0]
    J = slice(j0, j0 + b)
    Pi = S[J, J]
    ib = jnp.arange(b)
    for j in range(b):
        Pi = _gj_pivot(Pi, j, ib, tiny)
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


def _spd_inverse(M, unroll=False, block=None):
    """Inverse of a symmetric positive definite (k, k) matrix by Gauss-Jordan elimination on its
    Jacobi-scaled form (no pivoting: every pivot of an SPD matrix is a positive Schur
    complement).

    Written with plain array operations rather than LAPACK: jaxlib's batched LAPACK kernels on
    CPU each block on the shared intra-op thread pool, and two running at once (the interior-
    point loop beside the ADMM's factorizations) deadlocked it on 2 cores; on GPU it is fused
    rank-1 (unrolled: rank-``block``) updates instead of a batched library call per iteration.
    The Jacobi scaling makes the pivots O(1), so rows with huge diagonals (inactive
    constraints, ``1 / Sigma`` large) neither overflow nor swamp the others. Unrolled,
    ``block`` (static; None: ``_GJ_BLOCK``) pivots are eliminated per pass (:func:`_gj_block`).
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
    block = _GJ_BLOCK if block is None else block
    if unroll and block > 1:
        for j0 in range(0, k, block):
            S = _gj_block(S, j0, min(block, k - j0), tiny)
        Sinv = S
    else:
        Sinv = lax.fori_loop(
            0, k, lambda j, S: _gj_pivot(S, j, idx, tiny), S, unroll=_unroll(unroll, k)
        )
    Minv = d[:, None] * Sinv * d[None, :]
    return 0.5 * (Minv + Minv.T)


class _IPMSystem(NamedTuple):
    """Iteration-independent parts of the interior-point Newton system (scaled problem)."""

    Pinv: jax.Array  # (n, n) (P + delta I)^-1
    Ar: jax.Array  # (m, n) A with free rows zeroed
    G: jax.Array  # (m, m) Ar Pinv Ar'


def _ipm_system(sc: _Scaled, unroll=False) -> _IPMSystem:
    dt = sc.P.dtype
    n = sc.P.shape[0]
    Pinv = _spd_inverse(sc.P + _ipm_delta(dt) * jnp.eye(n, dtype=dt), unroll)
    Ar = jnp.where(sc.free[:, None], 0.0, sc.A)
    G = Ar @ Pinv @ Ar.T
    return _IPMSystem(Pinv, Ar, 0.5 * (G + G.T))


def _ipm_step(
    st: IPMState, sc: _Scaled, ks: _IPMSystem, unroll=False, refine=(2, 2), form="dual"
) -> IPMState:
    """One Mehrotra predictor-corrector step (both solves share one inverse).

    With Sigma = z_l / s_l + z_u / s_u per inequality row, the Newton system of
    ``P x + q + A'y = 0``, ``A x = w``, ``y + z_l - z_u = 0``, ``s_l z_l = s_u z_u = sigma mu``
    reduces to ``[[P, A'], [A, -D]] [dx; dy] = [-r_d; -r_p + (r_y - r_l/s_l + r_u/s_u) / Sigma]``
    with ``D = Sigma^-1`` on inequality rows, ``delta`` on equality rows (w fixed) and 1 on free
    rows (whose A row is zeroed, so y stays 0). D > 0 makes it quasi-definite: eliminating dx
    leaves the SPD system ``(A P^-1 A' + D) dy = A P^-1 r1 - r2`` (m x m; ``A P^-1 A'`` is
    formed once, outside the loop), so each step is one m x m inversion (:func:`_spd_inverse`)
    and matvecs. ``refine`` (static): iterative-refinement steps of the predictor's and the
    corrector's solve (``QPSettings.ipm_predictor_refine_iter``, ``ipm_refine_iter``).
    ``form`` (static, ``QPSettings.ipm_form``): "primal" eliminates dy instead, leaving the n x n
    SPD system ``(P + delta I + A' D^-1 A) dx = r1 + A' D^-1 r2`` (formed and inverted every
    step; ``dy = D^-1 (A dx - r2)``; in float32 with ``D^-1`` capped, :func:`_ipm_primal_cap`,
    so that only its refinement solves the true system).
    """
    dt = sc.P.dtype
    lo, hi, lf, uf = _ipm_rows(sc)
    ineq = lo | hi
    x, w, y, zl, zu = st.x, st.w, st.y, st.z_l, st.z_u
    sl, su = _ipm_slacks(w, lo, hi, lf, uf)
    n_comp = jnp.maximum(jnp.sum(lo) + jnp.sum(hi), 1)
    mu = (jnp.sum(jnp.where(lo, sl * zl, 0.0)) + jnp.sum(jnp.where(hi, su * zu, 0.0))) / n_comp

    r_d = sc.P @ x + sc.q + sc.A.T @ y
    r_p = jnp.where(sc.free, 0.0, sc.A @ x - w)
    r_y = jnp.where(ineq, y + zl - zu, 0.0)
    sig = jnp.where(lo, zl / sl, 0.0) + jnp.where(hi, zu / su, 0.0)
    # Sigma > 0 on inequality rows (interior iterate); the clamp keeps 1 / Sigma finite where
    # it underflows in float32 (a row far from its bounds with a vanishing multiplier).
    sig = jnp.maximum(sig, jnp.finfo(dt).tiny)
    d22 = jnp.where(ineq, 1.0 / sig, 0.0) + jnp.where(sc.free, 1.0, _ipm_delta(dt))
    if form == "dual":
        Minv = _spd_inverse(ks.G + jnp.diag(d22), unroll)

        def kkt_once(r1, r2):
            # [[P, Ar'], [Ar, -D]] [dx; dy] = [r1; r2]:
            # dy = (G + D)^-1 (Ar P^-1 r1 - r2), dx = P^-1 (r1 - Ar' dy)
            dy = Minv @ (ks.Ar @ (ks.Pinv @ r1) - r2)
            return ks.Pinv @ (r1 - ks.Ar.T @ dy), dy

    else:
        # D >= delta on every row, so D^-1 <= 1 / delta stays finite; free rows' Ar rows are 0.
        # In float32 D^-1 is capped (_ipm_primal_cap): kkt_once then solves a nearby system,
        # the refinement below the true one.
        dinv = jnp.minimum(1.0 / d22, _ipm_primal_cap(dt))
        n = sc.P.shape[0]
        H = sc.P + _ipm_delta(dt) * jnp.eye(n, dtype=dt) + ks.Ar.T @ (dinv[:, None] * ks.Ar)
        Hinv = _spd_inverse(0.5 * (H + H.T), unroll)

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
        a_p = jnp.minimum(_max_step(sl, dw, lo), _max_step(su, -dw, hi))
        a_d = jnp.minimum(_max_step(zl, dzl, lo), _max_step(zu, dzu, hi))
        return jnp.minimum(a_p, a_d)

    # predictor (affine scaling, sigma = 0); its direction only sets the step length and
    # the centring, so it is refined less than the corrector's (the step taken)
    _, _, dw_a, dzl_a, dzu_a = solve(
        jnp.where(lo, sl * zl, 0.0), jnp.where(hi, su * zu, 0.0), refine[0]
    )
    a_aff = step_length(dw_a, dzl_a, dzu_a)
    mu_aff = (
        jnp.sum(jnp.where(lo, (sl + a_aff * dw_a) * (zl + a_aff * dzl_a), 0.0))
        + jnp.sum(jnp.where(hi, (su - a_aff * dw_a) * (zu + a_aff * dzu_a), 0.0))
    ) / n_comp
    sigma = jnp.clip(_safe_div(mu_aff, mu, jnp.finfo(dt).tiny), 0.0, 1.0) ** 3
    # corrector: centring plus Mehrotra's second-order term
    r_l = jnp.where(lo, sl * zl + dw_a * dzl_a - sigma * mu, 0.0)
    r_u = jnp.where(hi, su * zu - dw_a * dzu_a - sigma * mu, 0.0)
    dx, dy, dw, dzl, dzu = solve(r_l, r_u, refine[1])
    a = step_length(dw, dzl, dzu)
    return st._replace(
        iteration=st.iteration + 1,
        x=x + a * dx,
        w=w + a * dw,
        y=jnp.where(sc.free, 0.0, y + a * dy),
        z_l=zl + a * dzl,
        z_u=zu + a * dzu,
    )


def _ipm_iterate(
    st: IPMState,
    sc: _Scaled,
    ks: _IPMSystem,
    s: QPSettings,
    eps_abs,
    eps_rel,
    limit: int,
    go,
) -> IPMState:
    """Interior-point iterations while ``go`` (() bool) and the iterate is neither converged nor
    failed, up to ``limit`` iterations in all (early exit; under vmap the stopped problems stay
    frozen, and the loop runs no iteration when none has ``go``)."""

    def body(st):
        refine = (s.ipm_predictor_refine_iter, s.ipm_refine_iter)
        step = _ipm_step(st, sc, ks, s.unrolled(), refine, s.ipm_form)
        new = _ipm_measure(step, sc, eps_abs, eps_rel)
        finite = jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(v)) for v in (new.x, new.w, new.y, new.z_l, new.z_u)])
        )
        # a non-finite step keeps the last finite iterate and ends the loop (ADMM takes over)
        return _tree_where(finite, new, st._replace(iteration=new.iteration, failed=True))

    return lax.while_loop(
        lambda st: go & ~st.converged & ~st.failed & (st.iteration < limit), body, st
    )


def _ipm(sc: _Scaled, s: QPSettings, eps_abs, eps_rel, stop=None) -> IPMState:
    """Interior-point iterations until converged or ``ipm_max_iter`` (early exit; under vmap
    the converged problems stay frozen). ``stop``: () bool or None, True runs no iteration
    (a skipped problem, marked failed so that nothing takes its iterate)."""
    st = _ipm_init(sc, eps_abs, eps_rel, stop)
    ks = _ipm_system(sc, s.unrolled())
    return _ipm_iterate(st, sc, ks, s, eps_abs, eps_rel, s.ipm_max_iter, jnp.ones((), bool))


def _ipm_init(sc: _Scaled, eps_abs, eps_rel, stop=None) -> IPMState:
    st = _ipm_measure(_ipm_start(sc), sc, eps_abs, eps_rel)
    if stop is not None:
        st = st._replace(failed=stop, converged=st.converged & ~stop, near=st.near & ~stop)
    return st


def _run_if(pred, fn, operand):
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


def _scale_problem(P, q, A, l, u, s: QPSettings) -> _Scaled:
    dt = P.dtype
    l_inf = l <= -_INF
    u_inf = u >= _INF
    eq = (~l_inf) & (~u_inf) & (jnp.abs(u - l) <= 1e-9 * jnp.maximum(1.0, jnp.abs(l)))
    free = l_inf & u_inf
    if s.scaling_iter > 0:
        D, E, c = _ruiz(P, q, A, s.scaling_iter, s.unrolled())
    else:
        D, E, c = jnp.ones(P.shape[0], dt), jnp.ones(A.shape[0], dt), jnp.ones((), dt)
    Ps = c * D[:, None] * P * D[None, :]
    Ps = 0.5 * (Ps + Ps.T)
    qs = c * D * q
    As = E[:, None] * A * D[None, :]
    ls = jnp.where(l_inf, -_INF, E * jnp.maximum(l, -_INF))
    us = jnp.where(u_inf, _INF, E * jnp.minimum(u, _INF))
    return _Scaled(Ps, qs, As, ls, us, D, E, c, eq, free, l_inf, u_inf)


def _active_sets(z, y, l, u, l_inf, u_inf):
    """OSQP polish rule: lower active if z - l < -y, upper active if u - z < y (scaled units)."""
    lower = (~l_inf) & (z - l < -y)
    upper = (~u_inf) & (u - z < y) & ~lower
    return lower, upper


def _active_score(z, y, lower, sc: _Scaled):
    """(m,) how clearly each row of the set :func:`_active_sets` gives is active: the margin of
    its rule, ``-y - (z - l)`` on the lower side (``y - (u - z)`` on the upper one; inf on
    equality rows, which every set keeps). Finite on the set's rows; elsewhere it may be -inf
    (an infinite bound), never NaN (z is finite)."""
    score = jnp.where(lower, -y - (z - sc.l), y - (sc.u - z))
    return jnp.where(sc.eq, jnp.inf, score)


def _kkt_matrix(P, A, active, delta):
    """[[P, A' Da], [Da A, -(I - Da) - delta Da]] with Da = diag(active): (n+m, n+m)."""
    m = A.shape[0]
    a = active.astype(P.dtype)
    Aa = a[:, None] * A
    br = -jnp.diag((1.0 - a) + delta * a) if m else jnp.zeros((0, 0), P.dtype)
    top = jnp.concatenate([P, Aa.T], axis=1)
    bot = jnp.concatenate([Aa, br], axis=1)
    return jnp.concatenate([top, bot], axis=0)


def _kkt_matrix_exact(P, A, active):
    return _kkt_matrix(P, A, active, 0.0)


def _polish_solve(lower, upper, sc: _Scaled, s: QPSettings, delta):
    """x, y of the KKT system with the rows ``lower`` / ``upper`` at their bounds (scaled)."""
    n = sc.P.shape[0]
    active = lower | upper
    b = jnp.where(lower, sc.l, jnp.where(upper, sc.u, 0.0))
    rhs = jnp.concatenate([-sc.q, b])
    Kd = _kkt_matrix(sc.P, sc.A, active, delta)
    K = _kkt_matrix_exact(sc.P, sc.A, active)
    lu = lu_factor(Kd)
    sol = lu_solve(lu, rhs)
    for _ in range(s.polish_refine_iter):
        sol = sol + lu_solve(lu, rhs - K @ sol)
    xp, yp = sol[:n], sol[n:]
    return xp, jnp.where(active, yp, 0.0)


# Rows of the polish's Schur-complement system (_polish_solve_schur; read at trace time): "all",
# the m x m system with the inactive rows an identity block, or "gathered", at most n active
# rows (the n of largest _active_score where more are active) in an n x n system. Gathered,
# solve_qp_batch took 0.730 -> 0.664 us per QP at 15 x 30 and 0.358 -> 0.276 at 12 x 24 (H100,
# float32, B = 65536, 2026-12-23, fortieth session; docs/qp.md, "Batches").
_SCHUR_ROWS = "gathered"


def _polish_solve_schur(
    lower, upper, sc: _Scaled, ks: _IPMSystem, s: QPSettings, delta, refine, score=None
):
    """:func:`_polish_solve` through the interior-point method's Schur complement: the same
    regularized KKT system ``[[P, A_a'], [A_a, -(I - D_a) - delta D_a]]`` (D_a = diag(active)),
    with x eliminated by the IPM's ``P^-1`` (``ks.Pinv``, of ``P + delta_ipm I``), leaves the
    SPD system ``(A_a P^-1 A_a' + delta I) y_a = A_a P^-1 r1 - r2`` on the active rows (the
    inactive ones have y = 0). One Gauss-Jordan inverse (:func:`_spd_inverse`) and matvecs
    instead of an LU factorization of the (n + m) matrix and its triangular solves; ``refine``
    (static) steps of iterative refinement against the exact KKT matrix (delta 0, the true P)
    recover what ``delta_ipm`` and the explicit inverses cost. Forming ``A_a P^-1 A_a'``
    squares the conditioning where active rows are nearly dependent, so
    :func:`solve_qp_batch` uses it only for the first pass's first solve, whose candidate
    counts only where KKT-verified (the rest go to the LU-based corrections).

    ``_SCHUR_ROWS`` "all": the system is m x m, ``D_a G D_a + delta D_a + I - D_a`` with ``G =
    A P^-1 A'`` (``ks.G``). "gathered" (n < m): at most ``n`` active rows are gathered into
    an n x n system (padding slots: a zero row of A and a unit diagonal), whose inverse costs
    (n / m)^3 of the m x m one, and ``G`` is not needed. Where more than n rows are active
    (the set then holds nearly active rows besides the optimal ones, and its KKT system is
    singular), the n of largest ``score`` are kept, the rest leave the set (returned
    ``lower``, ``upper``): CPU, float32, 512 problems of 15 x 30 after 7 primal steps, 46
    had such sets; the m x m solve left 98 problems unverified and 24 after 2 corrections,
    keeping the first n by index 98 / 36, by score 71 / 3.

    Args:
      lower, upper: (m,) bool, the rows at their lower / upper bound.
      sc: the scaled problem; ks: its :class:`_IPMSystem`; delta: the polish's regularization.
      score: None (the first n active rows by index) or (m,) the rows' :func:`_active_score`.

    Returns ``(x (n,), y (m,), lower, upper)`` in scaled units, y 0 on the inactive rows, and
    the set solved for.
    """
    dt = sc.P.dtype
    n, m = sc.A.shape[1], sc.A.shape[0]
    active = lower | upper
    b = jnp.where(lower, sc.l, jnp.where(upper, sc.u, 0.0))
    gathered = _SCHUR_ROWS == "gathered" and n < m  # static
    if gathered:
        if score is not None:
            # keep the n active rows of largest score: rank_i = active rows ahead of i
            # (larger score, ties by index), counted pairwise (m x m comparisons, no sort)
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
    Sinv = _spd_inverse(S, s.unrolled())

    def once(r1, r2):
        # y = S^-1 (A_a P^-1 r1 - r2), x = P^-1 (r1 - A_a' y)
        v = ks.Pinv @ r1
        y = Sinv @ (Aa @ v - r2)
        return v - ks.Pinv @ (Aa.T @ y), y

    r1 = -sc.q
    x, y = once(r1, r2)
    for _ in range(refine):
        # residuals of the exact system: P x + A_a' y = r1, A_a x - (I - D_a) y = r2
        dx, dy = once(r1 - (sc.P @ x + Aa.T @ y), r2 - (Aa @ x - (1.0 - a) * y))
        x, y = x + dx, y + dy
    if gathered:
        y = jnp.zeros(m, dt).at[idx].set(a * y, mode="drop")
    return x, jnp.where(lower | upper, y, 0.0), lower, upper


def _tree_where(c, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(c, u, v), a, b)


def _polish_kkt_tol(dt) -> float:
    """KKT tolerance of an active-set candidate (scaled, normalized units; see _kkt_errors)."""
    return 1e-9 if jnp.dtype(dt) == jnp.float64 else 1e-5


def _kkt_errors(xp, yp, lower, upper, sc: _Scaled):
    """Per-row KKT errors of the exact solution ``(xp, yp)`` for the set ``lower`` / ``upper``.

    Returns ``(v_lo, v_up, r_act, w)``: bound violations of the rows outside the set (lower /
    upper side), ``|a_i x - b_i|`` of the rows in it (nonzero when the set's rows are
    inconsistent) and the wrong-sign parts of the duals (``y > 0`` on a lower-active row,
    ``y < 0`` on an upper-active one; equality rows have no sign). Primal terms are relative to
    ``1 + |b_i|``, dual ones to ``1 + |q|_inf`` (scaled problem).
    """
    return _row_kkt_errors(sc.A @ xp, yp, lower, upper, sc.l, sc.u, sc.l_inf, sc.u_inf, sc.eq, sc.q)


def _row_kkt_errors(ax, yp, lower, upper, l, u, l_inf, u_inf, eq, q):
    """:func:`_kkt_errors` given the row values ``ax = A x`` (the box QP passes ``x``)."""
    act = lower | upper
    lf = jnp.where(l_inf, 0.0, l)
    uf = jnp.where(u_inf, 0.0, u)
    nb = 1.0 + jnp.maximum(jnp.abs(lf), jnp.abs(uf))
    v_lo = jnp.where(act | l_inf, 0.0, jnp.maximum(lf - ax, 0.0)) / nb
    v_up = jnp.where(act | u_inf, 0.0, jnp.maximum(ax - uf, 0.0)) / nb
    r_act = jnp.where(act, jnp.abs(ax - jnp.where(lower, lf, uf)), 0.0) / nb
    w = jnp.where(lower & ~eq, jnp.maximum(yp, 0.0), 0.0)
    w = w + jnp.where(upper & ~eq, jnp.maximum(-yp, 0.0), 0.0)
    return v_lo, v_up, r_act, w / (1.0 + _inf_norm(q))


def _polish(
    x_admm,
    z_admm,
    y_admm,
    sc: _Scaled,
    s: QPSettings,
    delta,
    verify=False,
    first_solve=None,
    schur=None,
):
    """Solve the KKT system at the ADMM active set (scaled problem), then up to
    ``polish_active_set_iter`` single-row corrections of that set.

    Each correction changes one row and re-solves: while some active row's dual has the wrong
    sign, it drops one; otherwise, while some row outside the set is violated, it adds one.
    Which one is decided by ratio tests from the ADMM iterate (which is close to optimal, with
    duals of the right sign): the row dropped is the one whose dual, moving from ADMM's
    ``y`` towards the solved ``y``, crosses zero first (``|y_admm| / wrong part`` smallest); the
    row added is the one that, moving from ADMM's ``Ax`` towards the solved ``Ax``, leaves its
    bound first (``slack_admm / violation`` smallest). With a loose ADMM tolerance the guessed
    set typically holds the optimal one plus a row or two that are nearly active (more rows than
    variables: the KKT system is singular and its duals are huge along the rows' dependency);
    the dual ratio test is then the dual simplex step and drops exactly the extra row.
    Changing every flagged row at once (plain PDAS) cycles on such sets.

    A candidate is returned only when it is KKT-optimal (every error of :func:`_kkt_errors`
    below :func:`_polish_kkt_tol`); otherwise the first solve is returned, so the result with
    corrections differs from the one without only where a verified optimum was found.

    ``first_solve``: None, or ``(x, y, lower, upper)`` of the first solve at the set the iterate
    points to (as that solve returned it: a gathered Schur solve may leave rows out),
    already computed (:func:`_polish_again`: the first pass's), which is then not solved again.
    ``schur``: None, or the interior-point :class:`_IPMSystem` of ``sc``: the first solve then
    goes through its Schur complement (:func:`_polish_solve_schur`), the corrections' solves
    stay LU.

    Returns ``(x, y, lower, upper, verified)``: ``verified`` () bool, the returned candidate
    is KKT-optimal; None where nothing tested it (no corrections and not ``verify``, static,
    or no rows, where the solve is exact).
    """
    lower, upper = _active_sets(z_admm, y_admm, sc.l, sc.u, sc.l_inf, sc.u_inf)
    if first_solve is not None:
        xp, yp, lower, upper = first_solve
    elif schur is not None:
        score = _active_score(z_admm, y_admm, lower, sc)
        xp, yp, lower, upper = _polish_solve_schur(
            lower, upper, sc, schur, s, delta, _SCHUR_REFINE, score
        )
    else:
        xp, yp = _polish_solve(lower, upper, sc, s, delta)
    if sc.l.shape[0] == 0 or (s.polish_active_set_iter <= 0 and not verify):
        return xp, yp, lower, upper, None
    dt = sc.P.dtype
    tol = _polish_kkt_tol(dt)
    tiny = jnp.finfo(dt).tiny
    rows = jnp.arange(sc.l.shape[0])
    # ADMM references for the ratio tests: dual magnitude on its side, slack to each bound.
    ax_admm = sc.A @ x_admm
    nb = 1.0 + jnp.maximum(
        jnp.abs(jnp.where(sc.l_inf, 0.0, sc.l)), jnp.abs(jnp.where(sc.u_inf, 0.0, sc.u))
    )
    slack_lo = jnp.maximum(ax_admm - sc.l, 0.0) / nb
    slack_up = jnp.maximum(sc.u - ax_admm, 0.0) / nb
    ny = 1.0 + _inf_norm(sc.q)
    y_lo = jnp.maximum(-y_admm, 0.0) / ny  # lower side: y <= 0
    y_up = jnp.maximum(y_admm, 0.0) / ny

    def errors(xp, yp, lower, upper):
        v_lo, v_up, r_act, w = _kkt_errors(xp, yp, lower, upper, sc)
        finite = jnp.all(jnp.isfinite(xp)) & jnp.all(jnp.isfinite(yp))
        err = jnp.max(jnp.maximum(jnp.maximum(v_lo, v_up), jnp.maximum(r_act, w)), initial=0.0)
        return v_lo, v_up, w, finite & (err <= tol)

    # Every factorization here depends on the previous solve (one chain): with jaxlib 0.10.2
    # on CPU, a vmapped program holding a batched lu_factor and an independent batched
    # cho_factor was seen to hang in block_until_ready (5 of 8 runs of a small repro).
    first = (xp, yp, lower, upper)
    v_lo, v_up, w, done = errors(*first)
    if s.polish_active_set_iter <= 0:
        return (*first, done)

    def correct(c):
        k, cur, v_lo, v_up, w, _ = c
        _, _, lower, upper = cur
        # drop: the wrong-sign row whose dual crosses zero first (ties: the larger wrong part)
        y_ref = jnp.where(lower, y_lo, y_up)
        t_drop = jnp.where(w > tol, (y_ref + tol) / jnp.maximum(w, tiny), jnp.inf)
        drop = jnp.any(w > tol) & (rows == jnp.argmin(t_drop))
        # add: the violated row that leaves its bound first (ties: the larger violation)
        v = jnp.maximum(v_lo, v_up)
        s_ref = jnp.where(v_lo > 0.0, slack_lo, slack_up)
        t_add = jnp.where(v > tol, (s_ref + tol) / jnp.maximum(v, tiny), jnp.inf)
        add = ~jnp.any(w > tol) & jnp.any(v > tol) & (rows == jnp.argmin(t_add))
        lo = (lower & ~drop) | (add & (v_lo > 0.0))
        up = (upper & ~drop) | (add & (v_up > 0.0))
        cur = (*_polish_solve(lo, up, sc, s, delta), lo, up)
        v_lo, v_up, w, ok = errors(*cur)
        return k + 1, cur, v_lo, v_up, w, ok

    # An early-exit loop: a KKT-optimal candidate stops its problem (under vmap it stays
    # frozen), and a batch runs only as many corrections as its worst problem needs (most
    # need none; each correction is a factorization of the (n + m) KKT matrix).
    k0 = jnp.zeros((), jnp.int32)
    _, cur, _, _, _, done = lax.while_loop(
        lambda c: ~c[5] & (c[0] < s.polish_active_set_iter),
        correct,
        (k0, first, v_lo, v_up, w, done),
    )
    return (*_tree_where(done, cur, first), done)


class _Polished(NamedTuple):
    """A polish (scaled x, z, y) with its unscaled residuals and checks."""

    x: jax.Array
    z: jax.Array
    y: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    finite: jax.Array  # () bool
    sign_ok: jax.Array  # () bool, duals of the active rows on the right side
    ok: jax.Array  # () bool, finite, right signs and both residuals within the tolerances
    lower: jax.Array  # (m,) bool, the rows at their lower bound in the candidate's set
    upper: jax.Array  # (m,) bool, at their upper bound


def _polish_checked(
    x,
    z,
    y,
    sc: _Scaled,
    s: QPSettings,
    eps_abs,
    eps_rel,
    verify=False,
    first_solve=None,
    schur=None,
) -> _Polished:
    """:func:`_polish` from the scaled iterate (x, z, y), with the residuals and checks that
    decide whether it replaces that iterate. ``verify`` (static): ``ok`` also asks for a
    KKT-optimal candidate (:func:`_polish`'s test), not only for residuals within the
    tolerances. ``first_solve``, ``schur``: see :func:`_polish`."""
    dt = sc.P.dtype
    xp, yp, lower, upper, verified = _polish(
        x, z, y, sc, s, s.delta_for(dt), verify, first_solve, schur
    )
    zp = jnp.clip(sc.A @ xp, sc.l, sc.u)
    r_prim, n_prim, r_dual, n_dual, _, _ = _residuals(xp, zp, yp, sc)
    # Duals of the reduced system must have the right sign for the active side.
    sign_bad = jnp.where(sc.eq, 0.0, jnp.where(lower, jnp.maximum(yp, 0.0), 0.0))
    sign_bad = sign_bad + jnp.where(sc.eq, 0.0, jnp.where(upper, jnp.maximum(-yp, 0.0), 0.0))
    sign_ok = _inf_norm(sign_bad * sc.E / sc.c) <= eps_abs + eps_rel * n_dual
    finite = jnp.all(jnp.isfinite(xp)) & jnp.all(jnp.isfinite(yp))
    ok = (
        finite
        & sign_ok
        & (r_prim <= eps_abs + eps_rel * n_prim)
        & (r_dual <= eps_abs + eps_rel * n_dual)
    )
    if verify and verified is not None:
        ok = ok & verified
    return _Polished(xp, zp, yp, r_prim, r_dual, finite, sign_ok, ok, lower, upper)


class _Final(NamedTuple):
    """The ADMM stage's result (scaled x, z, y), after its polish."""

    x: jax.Array
    z: jax.Array
    y: jax.Array
    status: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    iterations: jax.Array  # () int32 ADMM iterations
    rho: jax.Array


def _finite_or(v, fallback):
    return jnp.where(jnp.isfinite(v), v, fallback)


def _solve_qp_primal(
    P,
    q,
    A,
    l,
    u,
    init,
    s: QPSettings,
    skip=None,
    fallback=True,
    iterate=False,
    verify=False,
    schur_first=False,
):
    """Primal solve (never differentiated). Returns ``(lower, upper, QPSolution)``: the final
    active sides (scaled problem) and the solution with unscaled x, y, z.
    ``skip``: () bool or None, see ``solve_qp``'s ``active``. ``fallback`` (static; method
    "ipm" only): False runs no ADMM stage, a problem the IPM path did not solve ends with
    ``MAX_ITER_REACHED`` (:func:`solve_qp_batch`'s first pass). ``iterate`` (static; method
    "ipm" only) also returns the last interior-point iterate as an :class:`_Iterate`, for
    :func:`_polish_again`; ``verify`` (static) counts the IPM path's polish only where its
    candidate is KKT-optimal (:func:`_polish_checked`); ``schur_first`` (static; method "ipm"
    only) solves its first polish candidate through the IPM's Schur complement
    (:func:`_polish_solve_schur`)."""
    dt = P.dtype
    n, m = P.shape[0], A.shape[0]
    eps_abs, eps_rel = s.eps_for(dt)
    P = 0.5 * (P + P.T)
    sc = _scale_problem(P, q, A, l, u, s)
    if init is None:
        x0 = jnp.zeros(n, dt)
        z0 = jnp.zeros(m, dt)
        y0 = jnp.zeros(m, dt)
        rho0 = jnp.asarray(s.rho, dt)
    else:
        x0 = _finite_or(init.x.astype(dt) / sc.D, 0.0)
        y0 = _finite_or(init.y.astype(dt) * sc.c / sc.E, 0.0)
        z_init = init.z if init.z is not None else A @ init.x
        z0 = jnp.clip(_finite_or(z_init.astype(dt) * sc.E, 0.0), sc.l, sc.u)
        rho0 = jnp.asarray(s.rho, dt) if init.rho is None else init.rho.astype(dt)
        rho0 = jnp.clip(_finite_or(rho0, s.rho), s.rho_min, s.rho_max)

    if iterate and s.method != "ipm":
        raise ValueError("iterate=True needs method 'ipm'")
    ipm_iter = 0
    status0 = None
    if s.method == "ipm":
        # IPM first, then the polish from its last iterate (the exact KKT solution at the
        # active set it points to, kept only where it meets the tolerances): in float32 the
        # IPM often stalls just short of its complementarity test with the right active set.
        # The IPM runs in two phases (QPSettings.ipm_polish_after): to convergence or a few
        # iterations, the polish; the problems it did not solve resume the IPM and are polished
        # again. Where either succeeded, the ADMM starts frozen (SOLVED) at that solution.
        # Elsewhere it runs to its own status and certificates, from the IPM's last iterate
        # where that is near the solution (IPMState.near), else from the usual start (an
        # infeasible or unbounded problem's diverged iterate would delay the ADMM's
        # certificates).
        ks = _ipm_system(sc, s.unrolled())
        ist = _ipm_init(sc, eps_abs, eps_rel, stop=skip)
        first = s.ipm_max_iter if s.ipm_polish_after is None else s.ipm_polish_after
        first = min(first, s.ipm_max_iter)
        two_phase = first < s.ipm_max_iter
        # Phase 1 runs to convergence or `first` steps. Not also to a near iterate: the polish
        # from one needs more active-set corrections, and each costs the batch a factorization
        # of the KKT matrix (CPU, float32, 4096 problems of 15 x 30: 5.5 s with that stop,
        # 4.0 s without, 5.8 s in one phase).
        ist = _ipm_iterate(ist, sc, ks, s, eps_abs, eps_rel, first, jnp.ones((), bool))

        def polished(ist):
            zi = jnp.clip(jnp.where(sc.free, sc.A @ ist.x, ist.w), sc.l, sc.u)
            if s.polish:
                schur = ks if schur_first else None
                return _polish_checked(
                    ist.x, zi, ist.y, sc, s, eps_abs, eps_rel, verify, None, schur
                )
            # no polish asked for: only the IPM's own convergence counts
            return _Polished(
                ist.x,
                zi,
                ist.y,
                ist.primal_residual,
                ist.dual_residual,
                *[jnp.zeros((), bool)] * 3,
                *[jnp.zeros(m, bool)] * 2,
            )

        pol = polished(ist)
        if two_phase:
            # phase 2: only the problems the polish did not solve, to convergence
            again = ~pol.ok & ~ist.converged & ~ist.failed
            it1 = ist.iteration
            ist = _ipm_iterate(ist, sc, ks, s, eps_abs, eps_rel, s.ipm_max_iter, again)
            pol = _run_if(ist.iteration > it1, lambda _: polished(ist), pol)
        zi = jnp.clip(jnp.where(sc.free, sc.A @ ist.x, ist.w), sc.l, sc.u)
        # The ADMM's factorization must not run beside this polish's: jaxlib's batched LAPACK
        # kernels on CPU each block on the shared intra-op thread pool, and two at once can
        # deadlock it (seen on 2 cores). The barrier makes every ADMM input wait for the polish.
        ist, pol, sc, rho0, x0, z0, y0 = lax.optimization_barrier((ist, pol, sc, rho0, x0, z0, y0))
        if skip is not None:  # a skipped problem keeps its warm start, whatever the polish says
            pol = pol._replace(ok=pol.ok & ~skip)
        use = ist.near & jnp.all(jnp.isfinite(zi))
        x0, z0, y0 = (jnp.where(use, a, b) for a, b in ((ist.x, x0), (zi, z0), (ist.y, y0)))
        x0, z0, y0 = (jnp.where(pol.ok, a, b) for a, b in ((pol.x, x0), (pol.z, z0), (pol.y, y0)))
        done = ist.converged | pol.ok
        status0 = jnp.where(done, SOLVED, _RUNNING)
        ipm_iter = ist.iteration
        r_prim_ipm = jnp.where(pol.ok, pol.primal_residual, ist.primal_residual)
        r_dual_ipm = jnp.where(pol.ok, pol.dual_residual, ist.dual_residual)
    if skip is not None:
        # frozen at the warm start: the ADMM's loop only runs while a problem is _RUNNING
        status0 = jnp.where(skip, SKIPPED, _RUNNING if status0 is None else status0)
        # the warm start's own residuals on this problem
        rp0, _, rd0, _, _, _ = _residuals(x0, z0, y0, sc)

    def admm_and_polish(_):
        st = _admm(sc, x0, z0, y0, rho0, s, eps_abs, eps_rel, status0=status0)
        if skip is not None:
            st = st._replace(
                primal_residual=jnp.where(skip, rp0, st.primal_residual),
                dual_residual=jnp.where(skip, rd0, st.dual_residual),
            )
        xs, zs, ys = st.x, st.z, st.y
        status, r_prim, r_dual = st.status, st.primal_residual, st.dual_residual
        if s.polish:
            pol = _polish_checked(xs, zs, ys, sc, s, eps_abs, eps_rel)
            good = (
                ((status == SOLVED) | (status == MAX_ITER_REACHED))  # no polish on infeasible ones
                & pol.finite
                & pol.sign_ok
                & (pol.primal_residual <= jnp.maximum(r_prim, eps_abs))
                & (pol.dual_residual <= jnp.maximum(r_dual, eps_abs))
            )
            xs = jnp.where(good, pol.x, xs)
            ys = jnp.where(good, pol.y, ys)
            zs = jnp.where(good, pol.z, zs)
            r_prim = jnp.where(good, pol.primal_residual, r_prim)
            r_dual = jnp.where(good, pol.dual_residual, r_dual)
            status = jnp.where(good, SOLVED, status).astype(jnp.int32)
        return _Final(xs, zs, ys, status.astype(jnp.int32), r_prim, r_dual, st.iteration, st.rho)

    if s.method != "ipm":
        fin = admm_and_polish(None)
    else:
        # Problems the IPM path solved, and skipped ones, run neither the ADMM nor its polish
        # (their result is final): under vmap both then cost nothing in a batch where no
        # problem needs them (_run_if), where before the batch paid for the ADMM's
        # factorization and a second polish of every problem.
        rp_f = r_prim_ipm if skip is None else jnp.where(skip, rp0, r_prim_ipm)
        rd_f = r_dual_ipm if skip is None else jnp.where(skip, rd0, r_dual_ipm)
        frozen = _Final(
            x0, z0, y0, status0.astype(jnp.int32), rp_f, rd_f, jnp.zeros((), jnp.int32), rho0
        )
        if fallback:
            fin = _run_if(status0 == _RUNNING, admm_and_polish, frozen)
        else:
            # no ADMM stage: the problem is done where the polish verified it (or, without
            # a polish, where the IPM converged); an IPM-converged iterate the polish could
            # not confirm is left to the caller too, whose full solve polishes with its own
            # (larger) correction budget
            ok = pol.ok if s.polish else ist.converged
            fin = frozen._replace(status=jnp.where(ok, SOLVED, MAX_ITER_REACHED).astype(jnp.int32))
    out = _unscaled(fin, sc, ipm_iter)
    if iterate:
        # pol.x, pol.y: the first polish solve, at the set this iterate points to (where the
        # problem resumed the IPM in a second phase, that of its last iterate)
        return (*out, _Iterate(ist.x, zi, ist.y, pol.x, pol.y, pol.lower, pol.upper))
    return out


def _unscaled(fin: _Final, sc: _Scaled, ipm_iter=0):
    """``(lower, upper, QPSolution)`` of a final scaled iterate: the active sides for the
    derivative and the solution in the problem's own units (``ipm_iter`` interior-point
    steps are added to the count)."""
    xs, zs, ys = fin.x, fin.z, fin.y
    # Active sides for the derivative: OSQP rule on the final (scaled) iterate; on a polished
    # solution inactive rows have y = 0 exactly and active ones z = l or u exactly.
    lower, upper = _active_sets(zs, ys, sc.l, sc.u, sc.l_inf, sc.u_inf)
    x = _finite_or(sc.D * xs, 0.0)
    y = _finite_or(sc.E * ys / sc.c, 0.0)
    z = _finite_or(zs / sc.E, 0.0)
    return (
        lower,
        upper,
        QPSolution(
            x=x,
            y=y,
            z=z,
            status=fin.status,
            primal_residual=fin.primal_residual,
            dual_residual=fin.dual_residual,
            iterations=fin.iterations + ipm_iter,
            rho=fin.rho,
        ),
    )


class _Iterate(NamedTuple):
    """An interior-point iterate as the polish takes it (scaled): x (n,), z (m,) (the rows'
    values clipped to [l, u]), y (m,); with the polish's first solve from it, xp (n,), yp
    (m,) (the KKT solution at the set it points to) and that set (lower, upper: (m,) bool)."""

    x: jax.Array
    z: jax.Array
    y: jax.Array
    xp: jax.Array
    yp: jax.Array
    lower: jax.Array  # (m,) bool, the set xp, yp solve for (lower / upper side)
    upper: jax.Array


def _polish_again(P, q, A, l, u, it: _Iterate, ipm_iter, s: QPSettings):
    """:func:`solve_qp_batch`'s correction stage for one problem: the polish from the first
    pass's interior-point iterate ``it`` again, now with ``s.polish_active_set_iter``
    corrections, from the first pass's first solve (``it.xp``, ``it.yp``). The problem is
    scaled again (the same deterministic scaling as the first pass's), so the result is the
    one the first pass would have had with those corrections. Returns ``(lower, upper,
    QPSolution)``: ``SOLVED`` where the polish passes the first pass's checks (as there
    without ``verify``: a corrected candidate only where KKT-optimal, else the first one
    within the tolerances), else ``MAX_ITER_REACHED`` (left to the caller's full solve)."""
    dt = P.dtype
    eps_abs, eps_rel = s.eps_for(dt)
    sc = _scale_problem(0.5 * (P + P.T), q, A, l, u, s)
    # the first solve is the first pass's (not factored again)
    pol = _polish_checked(
        it.x, it.z, it.y, sc, s, eps_abs, eps_rel, first_solve=(it.xp, it.yp, it.lower, it.upper)
    )
    status = jnp.where(pol.ok, SOLVED, MAX_ITER_REACHED).astype(jnp.int32)
    fin = _Final(
        pol.x,
        pol.z,
        pol.y,
        status,
        pol.primal_residual,
        pol.dual_residual,
        jnp.zeros((), jnp.int32),
        jnp.asarray(s.rho, dt),
    )
    return _unscaled(fin, sc, ipm_iter)


@jax.custom_jvp
def _implicit_qp(P, q, A, l, u, x, y, lower, upper):
    """Identity on (x, y); the JVP differentiates the KKT conditions at the active set."""
    del P, q, A, l, u, lower, upper
    return x, y


def _qp_delta(dt):
    return 1e-12 if jnp.dtype(dt) == jnp.float64 else 1e-7


@_implicit_qp.defjvp
@jax.default_matmul_precision(_PRECISION)
def _implicit_qp_jvp(primals, tangents):
    P, _q, A, _l, _u, x, y, lower, upper = primals
    dP, dq, dA, dl, du = tangents[:5]  # tangents of x, y, masks are ignored (stop_gradient'ed)
    n = P.shape[0]
    Ps = 0.5 * (P + P.T)
    dPs = 0.5 * (dP + dP.T)
    lower = lower > 0.5
    upper = upper > 0.5
    active = lower | upper
    a = active.astype(P.dtype)
    # Active-set KKT system, tangent form:
    #   P dx + A_a' dy_a = -(dP x + dq + dA' y)
    #   A_a dx         = db_a - dA_a x,   dy_i = 0 on inactive rows.
    r1 = -(dPs @ x + dq + dA.T @ y)
    db = jnp.where(lower, dl, jnp.where(upper, du, 0.0))
    r2 = a * (db - dA @ x)
    rhs = jnp.concatenate([r1, r2])
    # A tiny regularization keeps degenerate active sets (dependent rows) finite; one step of
    # iterative refinement against the exact matrix removes its first-order effect.
    Kd = _kkt_matrix(Ps, A, active, _qp_delta(P.dtype) * (1.0 + _inf_norm(Ps)))
    K = _kkt_matrix_exact(Ps, A, active)
    lu = lu_factor(Kd)
    t = lu_solve(lu, rhs)
    t = t + lu_solve(lu, rhs - K @ t)
    dx = t[:n]
    dy = a * t[n:]
    return (x, y), (dx, dy)


@jax.default_matmul_precision(_PRECISION)
def _cast_problem(s: QPSettings, P, q, A, l, u):
    """(dtype, (P, q, A, l, u) as arrays of it): ``settings.dtype``, else the promoted one."""
    P, q, A, l, u = (jnp.asarray(v) for v in (P, q, A, l, u))
    if s.dtype is not None:
        dt = jnp.dtype(s.dtype)
    else:
        dt = jnp.result_type(P, q, A, l, u, jnp.float32)
    return dt, tuple(v.astype(dt) for v in (P, q, A, l, u))


def solve_qp(
    P: jax.Array,
    q: jax.Array,
    A: jax.Array,
    l: jax.Array,
    u: jax.Array,
    *,
    init: QPSolution | None = None,
    settings: QPSettings | None = None,
    active: jax.Array | None = None,
    **options,
) -> QPSolution:
    """Solve ``min 1/2 x'Px + q'x  s.t.  l <= Ax <= u`` (one problem; vmap for batches).

    Args:
      P: (n, n) symmetric PSD cost matrix (only its symmetric part is used).
      q: (n,) linear cost.
      A: (m, n) constraint matrix (m may be 0).
      l, u: (m,) bounds; ``l = u`` for equalities, ``-inf`` / ``+inf`` for one-sided rows.
      init: warm start from a previous solution (x, y; z and rho used when present).
      settings: :class:`QPSettings`; keyword ``options`` override its fields
        (e.g. ``max_iter=200, eps_abs=1e-5``).
      active: () bool, traced (None: True). False skips the problem: no iteration, the
        solution is the warm start (``init``, zeros without one) with status ``SKIPPED``, its
        residuals on this problem, and zero derivatives. Under ``vmap`` the solver's loops
        then run as many iterations as the active problems need (a rollout passes False once
        its robot has fallen, ``rollout.RolloutConfig.freeze_qps_after_fall``).

    Returns:
      :class:`QPSolution`. ``x`` and ``y`` are differentiable (forward and reverse) w.r.t.
      P, q, A, l, u by implicit differentiation at the final active set; ``x`` is finite even for
      infeasible or unbounded problems (then ``status`` says so).
    """
    s = _settings(settings, options)
    dt, (P, q, A, l, u) = _cast_problem(s, P, q, A, l, u)
    n = q.shape[-1]
    if P.shape != (n, n) or A.ndim != 2 or A.shape[1] != n or l.shape != (A.shape[0],):
        raise ValueError(
            f"shapes: P {P.shape}, q {q.shape}, A {A.shape}, l {l.shape}, u {u.shape}; "
            "expected P (n, n), q (n,), A (m, n), l (m,), u (m,) (vmap for batches)"
        )
    if u.shape != l.shape:
        raise ValueError(f"l {l.shape} and u {u.shape} differ")
    sg = lax.stop_gradient
    if init is not None:
        init = jax.tree_util.tree_map(sg, init)
    skip = None if active is None else ~jnp.asarray(active, bool)
    lower, upper, sol = _solve_qp_primal(sg(P), sg(q), sg(A), sg(l), sg(u), init, s, skip)
    x, y = _implicit_qp(P, q, A, l, u, sol.x, sol.y, lower.astype(dt), upper.astype(dt))
    if skip is not None:  # a skipped problem's x is its (stop-gradient) warm start
        x, y = jnp.where(skip, sol.x, x), jnp.where(skip, sol.y, y)
    return sol._replace(x=x, y=y)


# solve_qp_batch's default first pass for method "ipm": 7 steps, then the polish; the problems
# it does not verify get 2 corrections in the correction stage. With corrections inside the pass
# 6 steps were the best (docs/qp.md, "Batches"); with the stage, a seventh step cuts what the
# pass leaves (12 x 24: 26.4 -> 9.4 %) and so the stage's trips (3 -> 1 of B / 8): on an H100
# (float32, B = 65536, 2026-12-22, thirty-eighth session) 0.727 -> 0.640 us per QP at 12 x 24
# (8 steps: 0.69), every problem within 1.2e-6 of quadprog (docs/performance.md).
_BATCH_FIRST_IPM = 7
# The first pass's polish refines each solve once (QPSettings.polish_refine_iter, at most this):
# its results count only where KKT-verified, and on the benchmark's 512 problems per size
# (CPU, float32, 6 steps, 2 corrections) 0, 1, 2 and 3 refinements left the same 8 / 23
# problems unsolved, the solved ones within 6.7e-6 / 9.1e-7 / 7.8e-7 / 1.5e-6 of quadprog
# (12 x 24). Each refinement is a triangular solve with every factorization of the polish: on an
# H100 (float32, B = 65536) 3 -> 1 took solve_qp_batch from 0.948 to 0.848 us per QP at 12 x 24
# and from 1.470 to 1.333 at 15 x 30, every problem still within 1.2e-6 of quadprog.
_BATCH_FIRST_REFINE = 1
# The first pass's first polish solve goes through the IPM's Schur complement
# (_polish_solve_schur: an m x m Gauss-Jordan inverse instead of an (n + m) LU); its candidate
# counts only where KKT-verified, the corrections' solves stay LU. On an H100 (float32,
# B = 65536, 7 steps) the first pass took 0.585 -> 0.512 us per QP at 12 x 24 and 1.012 -> 0.937
# at 15 x 30, leaving 9.6 % / 18.9 % unverified instead of 9.4 % / 18.4 % (CPU, 512 problems
# per size: 49 / 97 against 48 / 95).
_BATCH_FIRST_SCHUR = True
# The first pass's interior-point steps refine their solves at most this often, by the form
# of their Newton system (caps of QPSettings.ipm_predictor_refine_iter, ipm_refine_iter):
# (predictor, corrector). With the dual form (1, 2) was the best (H100, float32, B = 65536,
# thirty-eighth session; no predictor refinement left 479 of 512 problems unverified on the
# CPU). With the primal form (D^-1 capped) the steps need none: 7 steps with (0, 0) leave as
# many problems unverified as with (1, 1) (H100, B = 65536: 13.3 % at 15 x 30, 7.2 % against
# 7.4 % at 12 x 24), and solve_qp_batch took 0.577 -> 0.518 us per QP at 15 x 30 and 0.282 ->
# 0.249 at 12 x 24 (gathered Schur polish, trips of B / 6 and B / 64; 2026-12-23, fortieth
# session). The tail keeps the settings' refinements.
_BATCH_FIRST_IPM_REFINE = {"primal": (0, 0), "dual": (1, 2)}
# The first pass's Newton-system form (QPSettings.ipm_form; None: the settings', which the tail
# keeps): "primal", an n x n matrix formed and inverted per step instead of m x m (D^-1 capped
# in float32, _ipm_primal_cap). Same H100 call, 7 steps, refinements (1, 1): the first pass
# 0.462 -> 0.253 us per QP at 12 x 24 (0.870 -> 0.507 at 15 x 30), leaving 9.8 % / 19.1 %
# unverified against the dual form's 10.9 % / 19.9 %; solve_qp_batch 0.558 -> 0.353 us
# (1.083 -> 0.716), every problem within 2.7e-6 of quadprog (docs/performance.md).
_BATCH_FIRST_FORM = "primal"
# solve_qp_batch's default trips: the correction stage gathers ceil(B / _BATCH_CORRECTION_DIV)
# problems at a time, the tail ceil(B / _BATCH_TAIL_DIV). With the gathered Schur polish
# (_SCHUR_ROWS) the first pass leaves 13.3 % of the benchmark's problems unverified at 15 x 30
# (7.2 % at 12 x 24), and after the stage's 2 corrections 0.6 % (none) are left for the tail:
# one trip of B / 6 and one of B / 64. On an H100 (float32, B = 65536, 2026-12-23, fortieth
# session) 15 x 30 took 0.664 us per QP with trips of B / 8 and B / 16 (two correction
# trips), 0.615 with B / 8 and B / 64, 0.577 with B / 6 and B / 64 (first-pass refinements
# (1, 1); 12 x 24: 0.276 / 0.275 / 0.282, within the noise).
_BATCH_CORRECTION_DIV = 6
_BATCH_TAIL_DIV = 64


def _batch_first_settings(s: QPSettings, steps: int, corrections: int) -> QPSettings:
    """The settings of :func:`solve_qp_batch`'s first pass (method "ipm") from the tail's
    ``s``: ``steps`` interior-point steps in one phase, then the polish with ``corrections``
    active-set corrections, its solves refined at most ``_BATCH_FIRST_REFINE`` times and the
    steps' at most ``_BATCH_FIRST_IPM_REFINE`` (of their form), in the form
    ``_BATCH_FIRST_FORM`` (None: the settings'); read when called, i.e. at trace time."""
    form = s.ipm_form if _BATCH_FIRST_FORM is None else _BATCH_FIRST_FORM
    refine = _BATCH_FIRST_IPM_REFINE[form]
    return dataclasses.replace(
        s,
        ipm_max_iter=steps,
        ipm_polish_after=None,
        polish_active_set_iter=corrections,
        polish_refine_iter=min(s.polish_refine_iter, _BATCH_FIRST_REFINE),
        ipm_predictor_refine_iter=min(s.ipm_predictor_refine_iter, refine[0]),
        ipm_refine_iter=min(s.ipm_refine_iter, refine[1]),
        ipm_form=form,
    )


def _batch_first_pass(P, q, A, l, u, s1: QPSettings, split: bool, schur: bool | None = None):
    """:func:`solve_qp_batch`'s first pass on one problem, settings ``s1``
    (:func:`_batch_first_settings`), no ADMM stage. ``split`` (static; method "ipm"): a polish
    counts only where KKT-verified and the last interior-point iterate is returned too, for
    the correction stage (:func:`_polish_again`): ``(lower, upper, QPSolution, _Iterate)``;
    else ``(lower, upper, QPSolution)``. ``schur`` (static): the first polish candidate
    through the IPM's Schur complement (None: ``_BATCH_FIRST_SCHUR`` for method "ipm")."""
    if schur is None:
        schur = s1.method == "ipm" and _BATCH_FIRST_SCHUR
    return _solve_qp_primal(
        P, q, A, l, u, None, s1, fallback=False, iterate=split, verify=split, schur_first=schur
    )


def solve_qp_batch(
    P: jax.Array,
    q: jax.Array,
    A: jax.Array,
    l: jax.Array,
    u: jax.Array,
    *,
    settings: QPSettings | None = None,
    first_iter: int | None = None,
    first_corrections: int = 2,
    correction_size: int | None = None,
    tail_size: int | None = None,
    **options,
) -> QPSolution:
    """Solve a batch of QPs (leading axis B) with its slow problems compacted.

    ``jax.vmap(solve_qp)`` runs every stage as long as the batch's slowest problem needs it (under
    ``vmap`` a loop's finished problems are masked, not removed). Here a first pass solves the whole
    batch with a short budget (method "ipm": ``first_iter`` interior-point steps in the primal n x n
    form, their solves unrefined, then the polish at the active set they point to, its first solve
    through an n x n Schur system of at most n of its rows (:func:`_polish_solve_schur`), at most
    one refinement per LU solve, no ADMM; method "admm": ``first_iter`` ADMM iterations). Method
    "ipm": the problems whose first polish is not KKT-verified are gathered, at most
    ``correction_size`` at a time, and polished again from the same interior-point iterate with
    ``first_corrections`` active-set corrections (each a factorization, which a whole batch would
    pay for as long as its slowest problem needs them). The problems still unsolved then are
    gathered, at most ``tail_size`` at a time, into a small batch that :func:`solve_qp` solves with
    the full ``settings`` from the start, and scattered back. Each problem's result is therefore the
    first pass's (or its correction stage's) where that solved it (method "ipm": a polish that
    passed its checks, the optimum that ``solve_qp`` finds to the polish's KKT tolerance, or without
    a polish converged residuals; "admm": ``SOLVED`` by ``solve_qp`` with ``max_iter = first_iter``)
    and otherwise exactly ``solve_qp``'s (status codes, infeasibility certificates and
    ``iterations`` included: the tail's own count, the first pass's spent steps aside). Derivatives
    are those of :func:`solve_qp` (implicit, at each problem's final active set). No warm start and
    no ``active`` mask: for those, vmap :func:`solve_qp`.

    Args:
      P: (B, n, n), q: (B, n), A: (B, m, n), l, u: (B, m): the problems, as :func:`solve_qp`'s.
      settings, options: as :func:`solve_qp` (the tail's settings; the first pass's are
        derived from them).
      first_iter: the first pass's budget (static; None: 7 interior-point steps, or
        ``max_iter // 8`` ADMM iterations).
      first_corrections: the first pass's active-set corrections of the polish (static,
        method "ipm"; a corrected candidate is kept only where it is KKT-optimal).
      correction_size: problems per trip of the correction stage (static, method "ipm";
        None: ``ceil(B / _BATCH_CORRECTION_DIV)``, B / 6). It runs ``ceil(unverified /
        correction_size)`` trips. 0: no correction stage, the first pass corrects the whole
        batch's polish (as long as its slowest problem needs).
      tail_size: problems per tail solve (static; None: ``ceil(B / _BATCH_TAIL_DIV)``, B /
        64). The tail loop runs ``ceil(unsolved / tail_size)`` times, each as long as its
        slowest problem needs: a batch with many infeasible problems (which all reach the
        tail, for their certificates) is faster with a larger ``tail_size``.

    Returns:
      :class:`QPSolution` with a leading batch axis.
    """
    s = _settings(settings, options)
    dt, (P, q, A, l, u) = _cast_problem(s, P, q, A, l, u)
    if q.ndim != 2 or P.shape != (*q.shape, q.shape[1]) or A.ndim != 3:
        raise ValueError(
            f"shapes: P {P.shape}, q {q.shape}, A {A.shape}; expected P (B, n, n), q (B, n), "
            "A (B, m, n), l, u (B, m)"
        )
    B, n = q.shape
    m = A.shape[1]
    if A.shape != (B, m, n) or l.shape != (B, m) or u.shape != (B, m):
        raise ValueError(
            f"shapes: A {A.shape}, l {l.shape}, u {u.shape}; "
            f"expected A ({B}, m, {n}), l, u ({B}, m)"
        )
    if first_corrections < 0:
        raise ValueError(f"first_corrections must be >= 0, got {first_corrections}")
    if first_iter is not None and first_iter < 1:
        raise ValueError(f"first_iter must be >= 1, got {first_iter}")
    if tail_size is not None and tail_size < 1:
        raise ValueError(f"tail_size must be >= 1, got {tail_size}")
    if correction_size is not None and correction_size < 0:
        raise ValueError(f"correction_size must be >= 0, got {correction_size}")
    # the correction stage: method "ipm" with a polish, corrections asked for and rows to
    # correct (without rows the polish has no corrections)
    split = s.method == "ipm" and s.polish and first_corrections > 0 and m > 0
    split = split and correction_size != 0 and B > 0
    if s.method == "ipm":
        first_iter = min(_BATCH_FIRST_IPM, s.ipm_max_iter) if first_iter is None else first_iter
        s1 = _batch_first_settings(s, first_iter, 0 if split else first_corrections)
    else:
        first_iter = max(1, s.max_iter // 8) if first_iter is None else first_iter
        s1 = dataclasses.replace(s, max_iter=first_iter)
    tail = min(-(-B // _BATCH_TAIL_DIV) if tail_size is None else tail_size, B)
    corr = min(-(-B // _BATCH_CORRECTION_DIV) if correction_size is None else correction_size, B)

    sg = lax.stop_gradient
    prob = tuple(sg(v) for v in (P, q, A, l, u))

    def compacted(solve, args, size, out):
        """Re-solve the problems ``out`` leaves with ``MAX_ITER_REACHED``, at most ``size`` at a
        time: ``solve(*args(idx))`` on the gathered indices ``idx`` gives their new
        ``(lower, upper, QPSolution)``, scattered back into ``out``. The loop runs
        ``ceil(count / size)`` trips; unused slots of the last one (fewer problems left than
        ``size``) take problem 0 again, and their scatter index B is out of range, so they are
        dropped."""

        def trip(c):
            res, need = c
            idx = jnp.nonzero(need, size=size, fill_value=0)[0]
            idx_s = jnp.where(jnp.arange(size) < jnp.sum(need), idx, B)
            new = solve(*args(idx))
            res = jax.tree_util.tree_map(lambda a, b: a.at[idx_s].set(b, mode="drop"), res, new)
            return res, need.at[idx_s].set(False, mode="drop")

        if not B:  # an empty batch has nothing to re-solve (and nothing to gather)
            return out
        return lax.while_loop(
            lambda c: jnp.any(c[1]), trip, (out, out[2].status == MAX_ITER_REACHED)
        )[0]

    def gather(idx, *extra):
        return (*(v[idx] for v in prob), *jax.tree_util.tree_map(lambda v: v[idx], extra))

    if split:
        # the first pass counts a polish only where KKT-optimal: the others are polished
        # again with corrections, which a candidate within the residual tolerances but not
        # optimal gets in the unsplit pass too (_polish keeps the first solve only where no
        # correction verified)
        *out, it = jax.vmap(lambda *a: _batch_first_pass(*a, s1, True))(*prob)
        s2 = dataclasses.replace(s1, polish_active_set_iter=first_corrections)
        again = jax.vmap(lambda *a: _polish_again(*a, s2))
        steps = out[2].iterations  # the first pass's interior-point steps
        out = compacted(again, lambda idx: gather(idx, it, steps), corr, tuple(out))
    else:
        out = jax.vmap(lambda *a: _batch_first_pass(*a, s1, False))(*prob)
    # the first pass (and its correction stage) ends an IPM problem it did not solve, or an
    # ADMM one out of iterations, with MAX_ITER_REACHED; certified infeasible ones keep their
    # status. Those go to the tail: solve_qp with the full settings.
    full = jax.vmap(lambda *a: _solve_qp_primal(*a, None, s))
    lower, upper, sol = compacted(full, gather, tail, out)
    x, y = jax.vmap(_implicit_qp)(P, q, A, l, u, sol.x, sol.y, lower.astype(dt), upper.astype(dt))
    return sol._replace(x=x, y=y)


# ---------------------------------------------------------------------------------------------
# Box QP
# ---------------------------------------------------------------------------------------------


def _box_fixed_solve(Ps, qs, xb, act, s: QPSettings):
    """x of ``min 1/2 x'Ps x + qs'x`` with the variables ``act`` fixed at ``xb`` (scaled box QP).

    One SPD system ``M x = rhs``, ``M = F Ps F + diag(act)`` (F = diag(free)), regularized by
    :meth:`QPSettings.delta_for` and refined ``polish_refine_iter`` times against the exact M;
    shared by the polish and the active-set steps.
    """
    dt = Ps.dtype
    eye = jnp.eye(Ps.shape[0], dtype=dt)
    fa = act.astype(dt)
    M = (1.0 - fa)[:, None] * Ps * (1.0 - fa)[None, :] + jnp.diag(fa)
    M = M + s.delta_for(dt) * eye
    rhs = (1.0 - fa) * (-qs - Ps @ xb) + fa * xb
    cf = cho_factor(M, lower=True)
    x = cho_solve(cf, rhs)
    for _ in range(s.polish_refine_iter):
        Mex = M - s.delta_for(dt) * eye
        x = x + cho_solve(cf, rhs - Mex @ x)
    return x


class _BoxAS(NamedTuple):
    """Carry of the box QP's active-set loop (scaled problem, one problem's shapes)."""

    k: jax.Array  # () int32 steps taken
    x: jax.Array  # (n,) solution of the equality-constrained problem of the current set
    y: jax.Array  # (n,) its bound duals (OSQP sign; 0 off the set)
    lower: jax.Array  # (n,) bool, at the lower bound
    upper: jax.Array  # (n,) bool, at the upper bound
    ok: jax.Array  # () bool, (x, y) satisfies the KKT conditions


def _box_active_set(Ps, qs, ls, us, l_inf, u_inf, lower, upper, s: QPSettings, stop=None):
    """Primal-dual active-set method for ``min 1/2 x'Ps x + qs'x, ls <= x <= us`` (scaled).

    Starting from the guessed sets ``lower`` / ``upper``, each step fixes their variables at
    the bounds, solves ``Ps_FF x_F = -(qs + Ps x_A)_F`` for the free ones (one Cholesky of the
    masked, regularized matrix, with refinement), takes the duals ``y_A = -(Ps x + qs)_A`` and
    re-guesses the sets by the semismooth-Newton rule ``upper: y + (x - us) > 0``, ``lower:
    y + (x - ls) < 0`` (equal weights: the problem is Jacobi-scaled). It stops at a KKT point
    (free variables inside their bounds, duals of the right sign, to :func:`_polish_kkt_tol`) or
    after ``box_active_set_iter`` steps. Finite termination holds for M-matrices; in general it
    can cycle, hence the step budget and the ADMM fallback of :func:`_box_primal`.
    """
    tol = _polish_kkt_tol(Ps.dtype)
    lf = jnp.where(l_inf, 0.0, ls)  # finite stand-ins: infinite bounds are never active
    uf = jnp.where(u_inf, 0.0, us)
    no_eq = jnp.zeros(l_inf.shape, bool)

    def solve(lower, upper):
        act = lower | upper
        xb = jnp.where(lower, lf, jnp.where(upper, uf, 0.0))
        x = jnp.where(act, xb, _box_fixed_solve(Ps, qs, xb, act, s))
        y = jnp.where(act, -(Ps @ x + qs), 0.0)
        return x, y

    def kkt_ok(x, y, lower, upper):
        errs = _row_kkt_errors(x, y, lower, upper, ls, us, l_inf, u_inf, no_eq, qs)
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
        return finite & (jnp.max(jnp.stack(errs)) <= tol)

    def step(c: _BoxAS) -> _BoxAS:
        upper = (~u_inf) & (c.y + (c.x - uf) > 0.0)
        lower = (~l_inf) & (c.y + (c.x - lf) < 0.0) & ~upper
        x, y = solve(lower, upper)
        return _BoxAS(c.k + 1, x, y, lower, upper, kkt_ok(x, y, lower, upper))

    x, y = solve(lower, upper)
    ok0 = kkt_ok(x, y, lower, upper)
    # a stopped (skipped) problem takes no step: its ok only ends the loop, nobody uses it
    c0 = _BoxAS(jnp.ones((), jnp.int32), x, y, lower, upper, ok0 if stop is None else ok0 | stop)
    return lax.while_loop(lambda c: (c.k < s.box_active_set_iter) & ~c.ok, step, c0)


def _box_primal(P, q, lb, ub, init, s: QPSettings, skip=None):
    """ADMM for min 1/2 x'Px + q'x, lb <= x <= ub with A = I, scalar rho adapted freely.
    ``skip``: () bool or None, see ``solve_qp``'s ``active``.

    Jacobi scaling x = D xs (D = 1/sqrt(diag P)); one eigendecomposition of the scaled P makes
    (Ps + (sigma + rho) I)^-1 available for every rho without re-factoring.
    """
    dt = P.dtype
    n = P.shape[0]
    eps_abs, eps_rel = s.eps_for(dt)
    P = 0.5 * (P + P.T)
    l_inf = lb <= -_INF
    u_inf = ub >= _INF
    dg = jnp.diag(P)
    D = jnp.where(dg > 1e-8, 1.0 / jnp.sqrt(jnp.maximum(dg, 1e-8)), 1.0) if s.scaling_iter else 1.0
    D = jnp.ones(n, dt) * D
    Ps = D[:, None] * P * D[None, :]
    qs = D * q
    c = 1.0 / jnp.clip(
        jnp.maximum(jnp.mean(jnp.max(jnp.abs(Ps), axis=0)), _inf_norm(qs)), 1e-4, 1e4
    )
    Ps, qs = c * Ps, c * qs
    ls = jnp.where(l_inf, -_INF, jnp.maximum(lb, -_INF) / D)
    us = jnp.where(u_inf, _INF, jnp.minimum(ub, _INF) / D)
    lam, V = jnp.linalg.eigh(Ps)
    lam = jnp.maximum(lam, 0.0)
    pinf = jnp.any(lb > ub)

    def kinv(rho, b):
        return V @ ((V.T @ b) / (lam + s.sigma + rho))

    if init is None:
        x0 = jnp.clip(jnp.zeros(n, dt), ls, us)
        y0 = jnp.zeros(n, dt)
        rho0 = jnp.asarray(s.rho, dt)
    else:
        x0 = _finite_or(init.x.astype(dt) / D, 0.0)
        y0 = _finite_or(init.y.astype(dt) * D * c, 0.0)
        rho0 = jnp.asarray(s.rho, dt) if init.rho is None else init.rho.astype(dt)
        rho0 = jnp.clip(_finite_or(rho0, s.rho), s.rho_min, s.rho_max)
    z0 = jnp.clip(x0, ls, us)
    pre_solved = jnp.zeros((), bool)
    if s.box_active_set_iter > 0:
        # Exact active-set steps first; ADMM only continues (from their last iterate) where
        # they did not reach a KKT point.
        lo0, up0 = _active_sets(z0, y0, ls, us, l_inf, u_inf)
        pre = _box_active_set(Ps, qs, ls, us, l_inf, u_inf, lo0, up0, s, stop=skip)
        pre_solved = pre.ok & ~pinf
        take = jnp.ones((), bool) if skip is None else ~skip  # a skipped problem keeps its start
        x0 = jnp.where(take & jnp.all(jnp.isfinite(pre.x)), pre.x, x0)
        y0 = jnp.where(take & jnp.all(jnp.isfinite(pre.y)), pre.y, y0)
        z0 = jnp.clip(x0, ls, us)

    def step(rho, c3):
        x, z, y = c3
        xt = kinv(rho, s.sigma * x - qs + rho * z - y)
        xn = s.alpha * xt + (1.0 - s.alpha) * x
        zeta = s.alpha * xt + (1.0 - s.alpha) * z
        zn = jnp.clip(zeta + y / rho, ls, us)
        yn = y + rho * (zeta - zn)
        return xn, zn, yn

    def residuals(x, z, y):
        Px = Ps @ x
        rp = _inf_norm(D * (x - z))
        npn = jnp.maximum(_inf_norm(D * x), _inf_norm(D * z))
        w = 1.0 / (c * D)
        rd = _inf_norm(w * (Px + qs + y))
        nd = jnp.maximum(jnp.maximum(_inf_norm(w * Px), _inf_norm(w * y)), _inf_norm(w * qs))
        sp = _safe_div(_inf_norm(x - z), jnp.maximum(_inf_norm(x), _inf_norm(z)), 1e-30)
        sd = _safe_div(
            _inf_norm(Px + qs + y),
            jnp.maximum(jnp.maximum(_inf_norm(Px), _inf_norm(y)), _inf_norm(qs)),
            1e-30,
        )
        return rp, npn, rd, nd, sp, sd

    def chunk(st: QPState):
        def one(_, cc):
            x, z, y, _, _ = cc
            xn, zn, yn = step(st.rho, (x, z, y))
            return xn, zn, yn, x, y

        x, z, y, xp, yp = lax.fori_loop(
            0,
            s.check_interval,
            one,
            (st.x, st.z, st.y, st.x_prev, st.y_prev),
            unroll=_unroll(s.unrolled(), s.check_interval),
        )
        it = st.iteration + s.check_interval
        rp, npn, rd, nd, sp, sd = residuals(x, z, y)
        converged = (rp <= eps_abs + eps_rel * npn) & (rd <= eps_abs + eps_rel * nd)
        dx = x - xp
        dxn = _inf_norm(D * dx)
        tol = s.eps_dinf * dxn
        Adx = D * dx
        rec = jnp.all(
            jnp.where(
                l_inf & u_inf,
                True,
                jnp.where(u_inf, Adx >= -tol, jnp.where(l_inf, Adx <= tol, jnp.abs(Adx) <= tol)),
            )
        )
        dinf = (
            (dxn > 1e-30)
            & (_inf_norm((Ps @ dx) / D) / c <= tol)
            & (jnp.dot(qs, dx) / c <= -tol)
            & rec
        )
        status = jnp.where(
            converged,
            SOLVED,
            jnp.where(
                dinf, DUAL_INFEASIBLE, jnp.where(it >= s.max_iter, MAX_ITER_REACHED, _RUNNING)
            ),
        ).astype(jnp.int32)
        rho = st.rho
        if s.adaptive_rho:
            ratio = jnp.where((sp > 0) & (sd > 0), jnp.sqrt(_safe_div(sp, sd, 1e-30)), 1.0)
            change = (ratio > s.adaptive_rho_tolerance) | (ratio < 1.0 / s.adaptive_rho_tolerance)
            rho = jnp.where(
                change & (status == _RUNNING), jnp.clip(rho * ratio, s.rho_min, s.rho_max), rho
            )
        return QPState(it, x, z, y, xp, yp, rp, rd, status, rho)

    if s.box_active_set_iter > 0 or skip is not None:
        rp0, _, rd0, _, _, _ = residuals(x0, z0, y0)
        if s.box_active_set_iter == 0:  # only a skipped problem reports its start's residuals
            rp0, rd0 = (jnp.where(skip, r, jnp.inf) for r in (rp0, rd0))
    else:
        rp0 = rd0 = jnp.asarray(jnp.inf, dt)
    status0 = jnp.where(pinf, PRIMAL_INFEASIBLE, jnp.where(pre_solved, SOLVED, _RUNNING))
    if skip is not None:  # frozen at the warm start: the loop only runs while _RUNNING
        status0 = jnp.where(skip, SKIPPED, status0)
    st0 = QPState(
        jnp.zeros((), jnp.int32),
        x0,
        z0,
        y0,
        x0,
        y0,
        rp0,
        rd0,
        status0.astype(jnp.int32),
        rho0,
    )
    st = lax.while_loop(lambda st: st.status == _RUNNING, chunk, st0)
    xs, zs, ys = st.x, st.z, st.y
    status, rp, rd = st.status, st.primal_residual, st.dual_residual

    if s.polish:
        lower = (~l_inf) & (zs - ls < -ys)
        upper = (~u_inf) & (us - zs < ys) & ~lower
        act = lower | upper
        fa = act.astype(dt)
        xb = jnp.where(lower, ls, jnp.where(upper, us, 0.0))
        xp_ = jnp.clip(_box_fixed_solve(Ps, qs, xb, act, s), ls, us)
        yp_ = fa * (-(Ps @ xp_ + qs))
        rpp, _, rdp, ndp, _, _ = residuals(xp_, xp_, yp_)
        sign_bad = _inf_norm(
            jnp.where(lower, jnp.maximum(yp_, 0.0), 0.0)
            + jnp.where(upper, jnp.maximum(-yp_, 0.0), 0.0)
        )
        good = ((status == SOLVED) | (status == MAX_ITER_REACHED)) & jnp.all(jnp.isfinite(xp_))
        good = good & (rdp <= jnp.maximum(rd, eps_abs)) & (sign_bad / c <= eps_abs + eps_rel * ndp)
        good = good & ~pre_solved  # already exact
        xs = jnp.where(good, xp_, xs)
        zs = jnp.where(good, xp_, zs)
        ys = jnp.where(good, yp_, ys)
        rp = jnp.where(good, rpp, rp)
        rd = jnp.where(good, rdp, rd)
        status = jnp.where(good, SOLVED, status).astype(jnp.int32)

    # Primal infeasible box (lb > ub somewhere): report the midpoint-clipped point.
    x = _finite_or(D * xs, 0.0)
    x_inf = jnp.clip(jnp.zeros_like(x), jnp.minimum(lb, ub), jnp.maximum(lb, ub))
    x = jnp.where(pinf, _finite_or(x_inf, 0.0), x)
    y = _finite_or(ys / (c * D), 0.0)
    z = _finite_or(D * zs, 0.0)
    lower = (~l_inf) & (zs - ls < -ys) & ~pinf
    upper = (~u_inf) & (us - zs < ys) & ~lower & ~pinf
    return lower, upper, QPSolution(x, y, z, status, rp, rd, st.iteration, st.rho)


@jax.custom_jvp
def _implicit_box(P, q, lb, ub, x, y, lower, upper):
    del P, q, lb, ub, lower, upper
    return x, y


@_implicit_box.defjvp
@jax.default_matmul_precision(_PRECISION)
def _implicit_box_jvp(primals, tangents):
    P, _q, _lb, _ub, x, y, lower, upper = primals
    dP, dq, dlb, dub = tangents[:4]
    n = P.shape[0]
    Ps = 0.5 * (P + P.T)
    dPs = 0.5 * (dP + dP.T)
    a = jnp.maximum(lower, upper)
    f = 1.0 - a
    # x_A = b_A;  P_FF dx_F = -(dP x + dq + P dx_A)_F  -> one SPD system M dx = rhs with
    # M = F P F + diag(a), F = diag(free).
    db = lower * dlb + upper * dub
    rhs = f * (-(dPs @ x + dq) - Ps @ (a * db)) + a * db
    M = f[:, None] * Ps * f[None, :] + jnp.diag(a)
    M = M + _qp_delta(P.dtype) * (1.0 + _inf_norm(Ps)) * jnp.eye(n, dtype=P.dtype)
    cf = cho_factor(M, lower=True)
    dx = cho_solve(cf, rhs)
    # y = -(P x + q) on active bounds, 0 on free ones.
    dy = a * (-(dPs @ x + Ps @ dx + dq))
    return (x, y), (dx, dy)


@jax.default_matmul_precision(_PRECISION)
def solve_box_qp(
    P: jax.Array,
    q: jax.Array,
    lb: jax.Array,
    ub: jax.Array,
    *,
    init: QPSolution | None = None,
    settings: QPSettings | None = None,
    active: jax.Array | None = None,
    **options,
) -> QPSolution:
    """Solve ``min 1/2 x'Px + q'x  s.t.  lb <= x <= ub`` (cheaper than :func:`solve_qp`).

    Args:
      P: (n, n) symmetric PSD; q: (n,); lb, ub: (n,) (``-inf`` / ``+inf`` allowed).
      init, settings, active, options: as for :func:`solve_qp`.

    Returns:
      :class:`QPSolution` with ``y: (n,)`` the bound duals (``y > 0``: upper bound active) and
      ``z`` the projected x. ``lb > ub`` anywhere gives ``PRIMAL_INFEASIBLE``.
    """
    s = _settings(settings, options)
    P, q, lb, ub = (jnp.asarray(v) for v in (P, q, lb, ub))
    dt = jnp.dtype(s.dtype) if s.dtype is not None else jnp.result_type(P, q, lb, ub, jnp.float32)
    P, q, lb, ub = (v.astype(dt) for v in (P, q, lb, ub))
    n = q.shape[-1]
    if P.shape != (n, n) or lb.shape != (n,) or ub.shape != (n,):
        raise ValueError(f"shapes: P {P.shape}, q {q.shape}, lb {lb.shape}, ub {ub.shape}")
    sg = lax.stop_gradient
    if init is not None:
        init = jax.tree_util.tree_map(sg, init)
    skip = None if active is None else ~jnp.asarray(active, bool)
    lower, upper, sol = _box_primal(sg(P), sg(q), sg(lb), sg(ub), init, s, skip)
    x, y = _implicit_box(P, q, lb, ub, sol.x, sol.y, lower.astype(dt), upper.astype(dt))
    if skip is not None:  # a skipped problem's x is its (stop-gradient) warm start
        x, y = jnp.where(skip, sol.x, x), jnp.where(skip, sol.y, y)
    return sol._replace(x=x, y=y)
