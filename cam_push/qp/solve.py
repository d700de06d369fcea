"""``solve_qp``: the general QP ``min 1/2 x'Px + q'x  s.t.  l <= Ax <= u`` as a pipeline.

1. Cast and check: the dtype (``QPSettings.dtype`` or the promoted one), the shapes; the
   tolerances cast to the dtype.
2. Scale: symmetrize P, Ruiz equilibration and cost scaling (:mod:`cam_push.qp.scaling`); the
   warm start mapped into the scaled problem (:func:`warm_start`).
3. Method: ``"admm"`` (:mod:`cam_push.qp.admm`) from the warm start, or ``"ipm"``
   (:func:`ipm_stage`): the interior-point method in two phases, each followed by the polish,
   and the ADMM only for the problems those did not solve, from the interior-point iterate
   where it is near a solution (infeasible and unbounded problems get the ADMM's
   certificates).
4. Polish the ADMM's iterate (:mod:`cam_push.qp.polish`), kept where it does not worsen the
   residuals and its duals have the right signs (:func:`admm_stage`).
5. Unscale (:func:`unscale`), with the final active sides for the derivative.
6. Differentiate: ``x`` and ``y`` through :func:`cam_push.qp.implicit.implicit_solution`
   (steps 2-5 run on ``stop_gradient``-ed inputs and are never differentiated).

Under ``vmap`` every early-exit loop freezes its finished problems, and the stages a problem
does not need (the second phase, the ADMM) run inside batch-level "ifs"
(:func:`cam_push.qp.control.run_if`): batched and single solves agree.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cam_push.qp import admm, ipm
from cam_push.qp.admm import Start
from cam_push.qp.control import finite_or, run_if
from cam_push.qp.implicit import implicit_solution
from cam_push.qp.polish import Polished, SchurOptions, active_sets, polish_checked
from cam_push.qp.scaling import Scaled, residuals, scale_problem
from cam_push.qp.types import (
    MAX_ITER_REACHED,
    PRECISION,
    RUNNING,
    SKIPPED,
    SOLVED,
    QPSettings,
    QPSolution,
    Tolerances,
)


@jax.default_matmul_precision(PRECISION)
def cast_problem(s: QPSettings, P, q, A, l, u):
    """(dtype, (P, q, A, l, u) as arrays of it): ``s.dtype``, else the promoted one (at least
    float32)."""
    P, q, A, l, u = (jnp.asarray(v) for v in (P, q, A, l, u))
    if s.dtype is not None:
        dt = jnp.dtype(s.dtype)
    else:
        dt = jnp.result_type(P, q, A, l, u, jnp.float32)
    return dt, tuple(v.astype(dt) for v in (P, q, A, l, u))


def warm_start(init: QPSolution | None, A, sc: Scaled, s: QPSettings) -> Start:
    """The ADMM's start in the scaled problem: zeros and ``admm.rho`` without ``init``, else
    its x, y (z and rho where present; non-finite entries replaced), z clipped to the bounds."""
    a = s.admm
    dt = sc.P.dtype
    n, m = sc.P.shape[0], sc.A.shape[0]
    if init is None:
        return Start(jnp.zeros(n, dt), jnp.zeros(m, dt), jnp.zeros(m, dt), jnp.asarray(a.rho, dt))
    x0 = finite_or(init.x.astype(dt) / sc.D, 0.0)
    y0 = finite_or(init.y.astype(dt) * sc.c / sc.E, 0.0)
    z_init = init.z if init.z is not None else A @ init.x
    z0 = jnp.clip(finite_or(z_init.astype(dt) * sc.E, 0.0), sc.l, sc.u)
    rho0 = jnp.asarray(a.rho, dt) if init.rho is None else init.rho.astype(dt)
    rho0 = jnp.clip(finite_or(rho0, a.rho), a.rho_min, a.rho_max)
    return Start(x0, z0, y0, rho0)


class ScaledResult(NamedTuple):
    """A final iterate of the scaled problem: x (n,), z (m,), y (m,), with its status,
    unscaled residuals, the iterations of its last stage and rho (all ())."""

    x: jax.Array
    z: jax.Array
    y: jax.Array
    status: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    iterations: jax.Array
    rho: jax.Array


class PrimalSolve(NamedTuple):
    """The primal result of a solve: the active sides ``lower``, ``upper`` ((m,) bool, scaled
    problem's final iterate; they fix the derivative's active set) and the unscaled
    ``solution`` (:class:`QPSolution`, not yet differentiable)."""

    lower: jax.Array
    upper: jax.Array
    solution: QPSolution


def unscale(fin: ScaledResult, sc: Scaled, extra_iterations=0) -> PrimalSolve:
    """Step 5: the solution in the problem's own units (``x = D xs``, ``y = E ys / c``,
    ``z = zs / E``; non-finite entries 0) and the active sides by OSQP's rule on the scaled
    iterate (on a polished solution inactive rows have y = 0 exactly and active ones z = l or
    u exactly). ``extra_iterations`` (the interior-point steps) are added to the count."""
    xs, zs, ys = fin.x, fin.z, fin.y
    lower, upper = active_sets(zs, ys, sc.l, sc.u, sc.l_inf, sc.u_inf)
    return PrimalSolve(
        lower,
        upper,
        QPSolution(
            x=finite_or(sc.D * xs, 0.0),
            y=finite_or(sc.E * ys / sc.c, 0.0),
            z=finite_or(zs / sc.E, 0.0),
            status=fin.status,
            primal_residual=fin.primal_residual,
            dual_residual=fin.dual_residual,
            iterations=fin.iterations + extra_iterations,
            rho=fin.rho,
        ),
    )


class Skipped(NamedTuple):
    """The problems :func:`solve_qp` skips (``active=False``) and their warm start's own
    residuals on the problem, which they report."""

    mask: jax.Array  # () bool
    primal_residual: jax.Array  # ()
    dual_residual: jax.Array  # ()


class IPMStage(NamedTuple):
    """The interior-point stage's result (scaled problem).

    Attributes:
      scaled: the scaled problem, after the barrier that orders the ADMM after the polish
        (the later stages take it from here).
      iterate: the last :class:`cam_push.qp.ipm.IPMState`.
      z: (m,) its row values clipped to [l, u] (free rows: ``A x``).
      polished: the :class:`cam_push.qp.polish.Polished` of the last polish (from the first
        phase's iterate, or from the second phase's where a problem resumed).
      done: () bool, the method converged or the polish succeeded (a skipped problem: False).
      start: where the ADMM continues: the polish where it succeeded, else the iterate where
        it is near a solution, else the warm start.
      primal_residual, dual_residual: () the polish's where it succeeded, else the iterate's.
    """

    scaled: Scaled
    iterate: ipm.IPMState
    z: jax.Array
    polished: Polished
    done: jax.Array
    start: Start
    primal_residual: jax.Array
    dual_residual: jax.Array


def ipm_stage(
    sc: Scaled,
    start: Start,
    s: QPSettings,
    tol: Tolerances,
    skip=None,
    verify: bool = False,
    schur: SchurOptions | None = None,
) -> IPMStage:
    """Step 3 for method "ipm": the interior-point method, then the polish from its last
    iterate (the exact KKT solution at the active set it points to, kept only where it meets
    the tolerances: in float32 the method often stalls just short of its complementarity test
    with the right active set).

    Two phases (``IPMSettings.polish_after``): to convergence or that many steps, the polish;
    the problems it did not solve resume (to ``max_iter`` steps in all) and are polished again.
    ``verify`` (static): a polish counts only where KKT-verified. ``schur``: None, or the
    polish's first solve through the method's Schur complement (:func:`cam_push.qp.polish.
    schur_solve`). ``skip``: () bool or None, a skipped problem runs no step and is never done.
    """
    ks = ipm.system(sc, s.unrolled(), s.ipm.gj_block)
    ist = ipm.init(sc, tol, s.ipm.near_factor, stop=skip)
    first = s.ipm.first_phase
    # Phase 1 runs to convergence or `first` steps; not also to a near iterate: the polish
    # from one needs more active-set corrections, each a factorization of the KKT matrix for
    # the whole batch.
    ist = ipm.iterate(ist, sc, ks, s, tol, first, jnp.ones((), bool))
    system = None if schur is None else ks

    def polished(ist):
        zi = jnp.clip(jnp.where(sc.free, sc.A @ ist.x, ist.w), sc.l, sc.u)
        if s.polish.enabled:
            return polish_checked(ist.x, zi, ist.y, sc, s, tol, verify, None, schur, system)
        # no polish asked for: only the method's own convergence counts
        m = sc.A.shape[0]
        return Polished(
            ist.x,
            zi,
            ist.y,
            ist.primal_residual,
            ist.dual_residual,
            *[jnp.zeros((), bool)] * 3,
            *[jnp.zeros(m, bool)] * 2,
        )

    pol = polished(ist)
    if first < s.ipm.max_iter:
        # phase 2: only the problems the polish did not solve, to convergence
        again = ~pol.ok & ~ist.converged & ~ist.failed
        it1 = ist.iteration
        ist = ipm.iterate(ist, sc, ks, s, tol, s.ipm.max_iter, again)
        pol = run_if(ist.iteration > it1, lambda _: polished(ist), pol)
    zi = jnp.clip(jnp.where(sc.free, sc.A @ ist.x, ist.w), sc.l, sc.u)
    # The ADMM's factorization must not run beside this polish's: jaxlib's batched LAPACK
    # kernels on CPU each block on the shared intra-op thread pool, and two at once can
    # deadlock it. The barrier makes every ADMM input wait for the polish.
    ist, pol, sc, start = lax.optimization_barrier((ist, pol, sc, start))
    if skip is not None:  # a skipped problem keeps its warm start, whatever the polish says
        pol = pol._replace(ok=pol.ok & ~skip)
    use = ist.near & jnp.all(jnp.isfinite(zi))
    x0, z0, y0 = (
        jnp.where(use, a, b) for a, b in ((ist.x, start.x), (zi, start.z), (ist.y, start.y))
    )
    x0, z0, y0 = (jnp.where(pol.ok, a, b) for a, b in ((pol.x, x0), (pol.z, z0), (pol.y, y0)))
    return IPMStage(
        scaled=sc,
        iterate=ist,
        z=zi,
        polished=pol,
        done=ist.converged | pol.ok,
        start=Start(x0, z0, y0, start.rho),
        primal_residual=jnp.where(pol.ok, pol.primal_residual, ist.primal_residual),
        dual_residual=jnp.where(pol.ok, pol.dual_residual, ist.dual_residual),
    )


def admm_stage(
    sc: Scaled,
    start: Start,
    s: QPSettings,
    tol: Tolerances,
    status0=None,
    skipped: Skipped | None = None,
) -> ScaledResult:
    """Steps 3-4 for the ADMM: its iterations from ``start`` (``status0``: see
    :func:`cam_push.qp.admm.run`), then the polish, accepted where the ADMM ended SOLVED or
    MAX_ITER_REACHED (not on infeasible problems), its candidate is finite with duals of the
    right sign and its residuals are not worse than the iterate's. ``skipped``: the skipped
    problems report their start's residuals."""
    st = admm.run(sc, start, s, tol, status0=status0)
    if skipped is not None:
        st = st._replace(
            primal_residual=jnp.where(skipped.mask, skipped.primal_residual, st.primal_residual),
            dual_residual=jnp.where(skipped.mask, skipped.dual_residual, st.dual_residual),
        )
    xs, zs, ys = st.x, st.z, st.y
    status, r_prim, r_dual = st.status, st.primal_residual, st.dual_residual
    if s.polish.enabled:
        pol = polish_checked(xs, zs, ys, sc, s, tol)
        good = (
            ((status == SOLVED) | (status == MAX_ITER_REACHED))  # no polish on infeasible ones
            & pol.finite
            & pol.sign_ok
            & (pol.primal_residual <= jnp.maximum(r_prim, tol.eps_abs))
            & (pol.dual_residual <= jnp.maximum(r_dual, tol.eps_abs))
        )
        xs = jnp.where(good, pol.x, xs)
        ys = jnp.where(good, pol.y, ys)
        zs = jnp.where(good, pol.z, zs)
        r_prim = jnp.where(good, pol.primal_residual, r_prim)
        r_dual = jnp.where(good, pol.dual_residual, r_dual)
        status = jnp.where(good, SOLVED, status).astype(jnp.int32)
    return ScaledResult(xs, zs, ys, status.astype(jnp.int32), r_prim, r_dual, st.iteration, st.rho)


def prepare(P, q, A, l, u, init, s: QPSettings) -> tuple[Scaled, Start]:
    """Step 2: the scaled problem (P symmetrized) and the warm start in it."""
    sc = scale_problem(0.5 * (P + P.T), q, A, l, u, s)
    return sc, warm_start(init, A, sc, s)


def solve_primal(P, q, A, l, u, init, s: QPSettings, tol: Tolerances, skip=None) -> PrimalSolve:
    """Steps 2-5 of one problem (never differentiated): arrays of one dtype, ``tol`` cast to
    it, ``skip`` (() bool or None) as :func:`solve_qp`'s ``not active``."""
    sc, start = prepare(P, q, A, l, u, init, s)
    if s.method == "admm":
        status0 = None
    else:
        stage = ipm_stage(sc, start, s, tol, skip)
        sc, start = stage.scaled, stage.start
        status0 = jnp.where(stage.done, SOLVED, RUNNING)
    skipped = None
    if skip is not None:
        # frozen at the warm start: the ADMM's loop only runs while a problem is RUNNING, and
        # it reports the warm start's own residuals on this problem
        status0 = jnp.where(skip, SKIPPED, RUNNING if status0 is None else status0)
        r0 = residuals(start.x, start.z, start.y, sc)
        skipped = Skipped(skip, r0.primal, r0.dual)
    if s.method == "admm":
        return unscale(admm_stage(sc, start, s, tol, status0, skipped), sc)
    # Problems the interior-point stage solved, and skipped ones, run neither the ADMM nor its
    # polish (their result is final): under vmap both then cost nothing in a batch where no
    # problem needs them.
    rp, rd = stage.primal_residual, stage.dual_residual
    if skipped is not None:
        rp = jnp.where(skip, skipped.primal_residual, rp)
        rd = jnp.where(skip, skipped.dual_residual, rd)
    frozen = ScaledResult(
        start.x,
        start.z,
        start.y,
        status0.astype(jnp.int32),
        rp,
        rd,
        jnp.zeros((), jnp.int32),
        start.rho,
    )
    fin = run_if(
        status0 == RUNNING, lambda _: admm_stage(sc, start, s, tol, status0, skipped), frozen
    )
    return unscale(fin, sc, stage.iterate.iteration)


def solve_qp(
    P: jax.Array,
    q: jax.Array,
    A: jax.Array,
    l: jax.Array,
    u: jax.Array,
    *,
    init: QPSolution | None = None,
    settings: QPSettings | None = None,
    tolerances: Tolerances | None = None,
    active: jax.Array | None = None,
) -> QPSolution:
    """Solve ``min 1/2 x'Px + q'x  s.t.  l <= Ax <= u`` (one problem; vmap for batches).

    Args:
      P: (n, n) symmetric PSD cost matrix (only its symmetric part is used).
      q: (n,) linear cost.
      A: (m, n) constraint matrix (m may be 0).
      l, u: (m,) bounds; ``l = u`` for equalities, ``-inf`` / ``+inf`` for one-sided rows.
      init: warm start from a previous solution (x, y; z and rho used when present).
      settings: :class:`QPSettings` (static; None: the defaults).
      tolerances: :class:`Tolerances` (traced; None: ``settings.tolerances``).
      active: () bool, traced (None: True). False skips the problem: no iteration, the
        solution is the warm start (``init``, zeros without one) with status ``SKIPPED``, its
        residuals on this problem, and zero derivatives. Under ``vmap`` the solver's loops
        then run as many iterations as the active problems need.

    Returns:
      :class:`QPSolution`. ``x`` and ``y`` are differentiable (forward and reverse) w.r.t.
      P, q, A, l, u by implicit differentiation at the final active set; ``x`` is finite even for
      infeasible or unbounded problems (then ``status`` says so).
    """
    s = QPSettings() if settings is None else settings
    # 1. cast and check
    dt, (P, q, A, l, u) = cast_problem(s, P, q, A, l, u)
    n = q.shape[-1]
    if P.shape != (n, n) or A.ndim != 2 or A.shape[1] != n or l.shape != (A.shape[0],):
        raise ValueError(
            f"shapes: P {P.shape}, q {q.shape}, A {A.shape}, l {l.shape}, u {u.shape}; "
            "expected P (n, n), q (n,), A (m, n), l (m,), u (m,) (vmap for batches)"
        )
    if u.shape != l.shape:
        raise ValueError(f"l {l.shape} and u {u.shape} differ")
    tol = (s.tolerances if tolerances is None else tolerances).cast(dt)
    sg = lax.stop_gradient
    if init is not None:
        init = jax.tree_util.tree_map(sg, init)
    skip = None if active is None else ~jnp.asarray(active, bool)
    # 2-5. the primal solve
    lower, upper, sol = solve_primal(sg(P), sg(q), sg(A), sg(l), sg(u), init, s, tol, skip)
    # 6. the derivatives
    x, y = implicit_solution(
        "rows", P, q, A, l, u, sol.x, sol.y, lower.astype(dt), upper.astype(dt)
    )
    if skip is not None:  # a skipped problem's x is its (stop-gradient) warm start
        x, y = jnp.where(skip, sol.x, x), jnp.where(skip, sol.y, y)
    return sol._replace(x=x, y=y)
