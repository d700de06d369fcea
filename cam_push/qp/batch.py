"""``solve_qp_batch``: a batch of QPs with its slow problems compacted.

Under ``vmap`` every stage runs as long as the batch's slowest problem needs it (a loop's
finished problems are masked, not removed). Here the stages are (``BatchSettings``):

1. First pass over the whole batch with a short budget (:func:`first_pass`; method "ipm":
   ``ipm_steps`` interior-point steps in one phase, then the polish at the active set they
   point to, no ADMM; method "admm": ``admm_iter`` ADMM iterations).
2. Correction stage (method "ipm"): the problems whose first polish is not KKT-verified are
   gathered, ``correction_size`` at a time, and polished again from the same interior-point
   iterate with ``corrections`` active-set corrections (:func:`correct`; each correction is a
   factorization, which a whole batch would pay for as long as its slowest problem needs).
3. Tail: the problems still unsolved are gathered, ``tail_size`` at a time, and solved by
   :func:`cam_push.qp.solve_qp`'s primal solve with the full settings from the start.
4. Derivatives: :func:`cam_push.qp.implicit.implicit_solution` at each problem's final
   active set, as :func:`cam_push.qp.solve_qp`'s.

Gathering uses ``jnp.nonzero`` with a static size inside a ``while_loop`` of
``ceil(count / size)`` trips (:func:`compacted`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from cam_push.qp.implicit import implicit_solution
from cam_push.qp.polish import Candidate, SchurOptions, polish_checked
from cam_push.qp.scaling import scale_problem
from cam_push.qp.solve import (
    PrimalSolve,
    ScaledResult,
    cast_problem,
    ipm_stage,
    prepare,
    solve_primal,
    unscale,
)
from cam_push.qp.types import (
    MAX_ITER_REACHED,
    SOLVED,
    BatchSettings,
    QPSettings,
    QPSolution,
    Tolerances,
)


def first_pass_settings(s: QPSettings, b: BatchSettings, corrections: int) -> QPSettings:
    """The first pass's settings (method "ipm") from the tail's ``s``: ``b.ipm_steps`` steps
    (at most ``s.ipm.max_iter``) in one phase and ``b.ipm_form``, the steps' and the polish's
    refinements capped by ``b``, and ``corrections`` active-set corrections."""
    i, p = s.ipm, s.polish
    ipm = dataclasses.replace(
        i,
        max_iter=min(b.ipm_steps, i.max_iter),
        polish_after=None,
        form=b.ipm_form,
        predictor_refine_iter=min(i.predictor_refine_iter, b.ipm_predictor_refine_iter),
        refine_iter=min(i.refine_iter, b.ipm_refine_iter),
    )
    polish = dataclasses.replace(
        p, active_set_iter=corrections, refine_iter=min(p.refine_iter, b.polish_refine_iter)
    )
    return dataclasses.replace(s, ipm=ipm, polish=polish)


class Iterate(NamedTuple):
    """An interior-point iterate as the polish takes it (scaled): x (n,), z (m,) (the rows'
    values clipped to [l, u]), y (m,); with the polish's first solve from it, ``first``
    (the KKT solution at the set it points to, and that set)."""

    x: jax.Array
    z: jax.Array
    y: jax.Array
    first: Candidate


class FirstPass(NamedTuple):
    """The first pass's result on one problem: its :class:`cam_push.qp.solve.PrimalSolve`
    (``SOLVED`` where done, else ``MAX_ITER_REACHED``) and the last interior-point
    :class:`Iterate` (for the correction stage)."""

    primal: PrimalSolve
    iterate: Iterate


def first_pass(P, q, A, l, u, s1: QPSettings, tol: Tolerances, b: BatchSettings, verify: bool):
    """The first pass (method "ipm") on one problem, settings ``s1``
    (:func:`first_pass_settings`): the interior-point stage without an ADMM stage. A problem
    is done where its polish succeeded (``verify``, static: only where KKT-verified; without a
    polish, where the method converged); an iterate the polish could not confirm is left to
    the later stages, whose polish has the full correction budget. Returns a
    :class:`FirstPass`."""
    sc, start = prepare(P, q, A, l, u, None, s1)
    schur = SchurOptions(b.schur_rows, b.schur_refine_iter) if b.schur_first_solve else None
    stage = ipm_stage(sc, start, s1, tol, None, verify, schur)
    pol, ist = stage.polished, stage.iterate
    ok = pol.ok if s1.polish.enabled else ist.converged
    fin = ScaledResult(
        stage.start.x,
        stage.start.z,
        stage.start.y,
        jnp.where(ok, SOLVED, MAX_ITER_REACHED).astype(jnp.int32),
        stage.primal_residual,
        stage.dual_residual,
        jnp.zeros((), jnp.int32),
        stage.start.rho,
    )
    # pol's candidate: the first polish solve, at the set this iterate points to (where the
    # problem resumed the method in a second phase, that of its last iterate)
    first = Candidate(pol.x, pol.y, pol.lower, pol.upper)
    return FirstPass(
        unscale(fin, stage.scaled, ist.iteration), Iterate(ist.x, stage.z, ist.y, first)
    )


def correct(P, q, A, l, u, it: Iterate, ipm_iter, s: QPSettings, tol: Tolerances) -> PrimalSolve:
    """The correction stage for one problem: the polish from the first pass's iterate ``it``
    again, now with ``s.polish.active_set_iter`` corrections, from the first pass's first
    solve (``it.first``, not factored again). The problem is scaled again (the same
    deterministic scaling), so the result is the one the first pass would have had with those
    corrections. ``SOLVED`` where the polish passes the first pass's checks (a corrected
    candidate only where KKT-optimal, else the first one within the tolerances), else
    ``MAX_ITER_REACHED`` (left to the tail); ``ipm_iter``: the first pass's steps."""
    dt = P.dtype
    sc = scale_problem(0.5 * (P + P.T), q, A, l, u, s)
    pol = polish_checked(it.x, it.z, it.y, sc, s, tol, first=it.first)
    fin = ScaledResult(
        pol.x,
        pol.z,
        pol.y,
        jnp.where(pol.ok, SOLVED, MAX_ITER_REACHED).astype(jnp.int32),
        pol.primal_residual,
        pol.dual_residual,
        jnp.zeros((), jnp.int32),
        jnp.asarray(s.admm.rho, dt),
    )
    return unscale(fin, sc, ipm_iter)


def compacted(solve, args, size: int, out: PrimalSolve, batch: int) -> PrimalSolve:
    """Re-solve the problems ``out`` leaves with ``MAX_ITER_REACHED``, at most ``size`` at a
    time: ``solve(*args(idx))`` on the gathered indices ``idx (size,)`` gives their new
    :class:`PrimalSolve`, scattered back into ``out``. The loop runs ``ceil(count / size)``
    trips; unused slots of the last one (fewer problems left than ``size``) take problem 0
    again, and their scatter index ``batch`` is out of range, so they are dropped."""

    def trip(c):
        res, need = c
        idx = jnp.nonzero(need, size=size, fill_value=0)[0]
        idx_s = jnp.where(jnp.arange(size) < jnp.sum(need), idx, batch)
        new = solve(*args(idx))
        res = jax.tree_util.tree_map(lambda a, b: a.at[idx_s].set(b, mode="drop"), res, new)
        return res, need.at[idx_s].set(False, mode="drop")

    if not batch:  # an empty batch has nothing to re-solve (and nothing to gather)
        return out
    need = out.solution.status == MAX_ITER_REACHED
    return lax.while_loop(lambda c: jnp.any(c[1]), trip, (out, need))[0]


def solve_qp_batch(
    P: jax.Array,
    q: jax.Array,
    A: jax.Array,
    l: jax.Array,
    u: jax.Array,
    *,
    settings: QPSettings | None = None,
    tolerances: Tolerances | None = None,
    batch: BatchSettings | None = None,
) -> QPSolution:
    """Solve a batch of QPs (leading axis B) with its slow problems compacted (module
    docstring).

    Each problem's result is the first pass's (or its correction stage's) where that solved it
    (method "ipm": a polish that passed its checks, the optimum :func:`cam_push.qp.solve_qp`
    finds to the polish's KKT tolerance, or without a polish converged residuals; "admm":
    ``SOLVED`` by the ADMM with ``max_iter = admm_iter``) and otherwise exactly
    :func:`cam_push.qp.solve_qp`'s (status codes, infeasibility certificates and
    ``iterations`` included: the tail's own count, the first pass's spent steps aside).
    Derivatives are those of :func:`cam_push.qp.solve_qp` (implicit, at each problem's final
    active set). No warm start and no ``active`` mask: for those, vmap
    :func:`cam_push.qp.solve_qp`.

    Args:
      P: (B, n, n), q: (B, n), A: (B, m, n), l, u: (B, m): the problems, as
        :func:`cam_push.qp.solve_qp`'s.
      settings, tolerances: as :func:`cam_push.qp.solve_qp` (the tail's settings; the first
        pass's are derived from them, :func:`first_pass_settings`).
      batch: :class:`BatchSettings` (static; None: the defaults).

    Returns:
      :class:`QPSolution` with a leading batch axis.
    """
    s = QPSettings() if settings is None else settings
    b = BatchSettings() if batch is None else batch
    dt, (P, q, A, l, u) = cast_problem(s, P, q, A, l, u)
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
    tol = (s.tolerances if tolerances is None else tolerances).cast(dt)
    ipm = s.method == "ipm"
    # the correction stage: method "ipm" with a polish, corrections asked for and rows to
    # correct (without rows the polish has no corrections)
    split = ipm and s.polish.enabled and b.corrections > 0 and m > 0
    split = split and b.correction_size != 0 and B > 0
    if ipm:
        s1 = first_pass_settings(s, b, 0 if split else b.corrections)
    else:
        first_iter = max(1, s.admm.max_iter // 8) if b.admm_iter is None else b.admm_iter
        s1 = dataclasses.replace(s, admm=dataclasses.replace(s.admm, max_iter=first_iter))
    tail = min(-(-B // b.tail_div) if b.tail_size is None else b.tail_size, B)
    corr = min(-(-B // b.correction_div) if b.correction_size is None else b.correction_size, B)

    sg = lax.stop_gradient
    prob = tuple(sg(v) for v in (P, q, A, l, u))

    def gather(idx, *extra):
        return (*(v[idx] for v in prob), *jax.tree_util.tree_map(lambda v: v[idx], extra))

    # 1. first pass
    if ipm:
        first = jax.vmap(lambda *a: first_pass(*a, s1, tol, b, split))(*prob)
        out = first.primal
    else:
        out = jax.vmap(lambda *a: solve_primal(*a, None, s1, tol))(*prob)
    # 2. correction stage: the first pass counted a polish only where KKT-optimal; the others
    # are polished again with corrections, which a candidate within the residual tolerances
    # but not optimal gets inside an unsplit first pass too (the polish keeps the first solve
    # only where no correction verified)
    if split:
        s2 = dataclasses.replace(
            s1, polish=dataclasses.replace(s1.polish, active_set_iter=b.corrections)
        )
        again = jax.vmap(lambda *a: correct(*a, s2, tol))
        steps = out.solution.iterations  # the first pass's interior-point steps
        out = compacted(again, lambda idx: gather(idx, first.iterate, steps), corr, out, B)
    # 3. tail: the first pass (and its correction stage) ends a problem it did not solve with
    # MAX_ITER_REACHED; certified infeasible ones keep their status
    full = jax.vmap(lambda *a: solve_primal(*a, None, s, tol))
    lower, upper, sol = compacted(full, gather, tail, out, B)
    # 4. derivatives
    x, y = jax.vmap(functools.partial(implicit_solution, "rows"))(
        P, q, A, l, u, sol.x, sol.y, lower.astype(dt), upper.astype(dt)
    )
    return sol._replace(x=x, y=y)
